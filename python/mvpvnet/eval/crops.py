"""The ground-truth crop, an oracle evaluation protocol: every view cropped around the projected ground-truth
centre of the object, as KeyPose's ``predict.py`` (180 x 120 at its scale) and KVN's TOD loader (224 x 126) do,
against the thesis's whole images. It hands the network the object's position, so its rows are named as an oracle
in every table (``mvpvnet-eval --crop gt WxH``).
"""
from __future__ import annotations

import numpy as np

from ..geometry import project

__all__ = ["parse_crop", "crop_origin", "gt_crops", "crop_label"]


def parse_crop(value, name: str = "--crop") -> tuple[int, int]:
    """``"WxH"`` (or a (W, H) pair) -> (W, H), positive ints."""
    try:
        w, h = (int(v) for v in (value.lower().split("x") if isinstance(value, str) else value))
    except (TypeError, ValueError, AttributeError):
        raise ValueError(f"{name}: expected WxH (e.g. 180x120), got {value!r}") from None
    if w < 16 or h < 16:
        raise ValueError(f"{name}: expected a crop of at least 16x16 px, got {w}x{h}")
    return w, h


def crop_label(crop) -> str:
    """The suffix of a system's label under the ground-truth crop."""
    return f" (GT crop {crop[0]}x{crop[1]}, oracle)"


def crop_origin(centre_px, crop, image_hw) -> tuple[int, int]:
    """Top-left (x0, y0) of the crop (W, H) centred on ``centre_px`` (u, v), moved inside an image (H, W)."""
    W, H = crop
    h_img, w_img = image_hw[:2]
    if W > w_img or H > h_img:
        raise ValueError(f"crop: {W}x{H} px is larger than the {w_img}x{h_img} images")
    x0 = int(round(centre_px[0] + 0.5 - W / 2))
    y0 = int(round(centre_px[1] + 0.5 - H / 2))
    return min(max(x0, 0), w_img - W), min(max(y0, 0), h_img - H)


def gt_crops(sample, keypoints_3d: np.ndarray, crop, views: int, shared: bool = False):
    """The first ``views`` views of ``sample`` (a StereoSample) cropped around the projection of the ground-truth
    object centre (the last of ``keypoints_3d``, the centre keypoint): (images, their (3, 3) intrinsics, (x0, y0)
    offsets). ``shared``: both views in the left view's window (a stacked stereo network relates the two views
    by their columns, as in its training crops)."""
    K = np.asarray(sample.K, np.float64)
    centre = np.asarray(keypoints_3d, np.float64)[-1:]
    shifts = [np.zeros(3), np.array([float(sample.baseline), 0.0, 0.0])]
    images = [sample.left, sample.right][:views]
    offsets = []
    for v, img in enumerate(images):
        if shared and v:
            offsets.append(offsets[0])
            continue
        uv = project(centre, K, sample.R, np.asarray(sample.t, np.float64) - shifts[v])[0]
        offsets.append(crop_origin(uv, crop, img.shape))
    W, H = crop
    crops = [img[y0:y0 + H, x0:x0 + W] for img, (x0, y0) in zip(images, offsets)]
    Ks = []
    for x0, y0 in offsets:
        Kc = K.copy()
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
        Ks.append(Kc)
    return crops, Ks, offsets
