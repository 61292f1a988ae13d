"""How a user's frames become the network's images: rectification through a calibrated rig, or a resize
to the network's pixel scale, and the Predictor for the images that come out."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..checkpoint import ImageRescale, predictor_kwargs
from ..geometry import scale_intrinsics, stereo_right_transform
from ..systems import image_views
from .predictor import Predictor

__all__ = ["InputGeometry", "input_geometry", "input_predictor"]


@dataclass
class InputGeometry:
    """How input frames become the network's images, and what the outputs are relative to.

    native: rectified images at the input (rig) resolution -- the frame of the reported pixels;
    network: the same resized so the focal length equals the network's (``rescale``).
    """
    K_native: np.ndarray
    K_net: np.ndarray
    T_right: np.ndarray
    baseline: float | None
    rescale: object  # checkpoint.ImageRescale native -> network
    rig: object = None  # StereoRig at the native scale
    rig_net: object = None  # StereoRig rectifying directly to the network's scale
    layout: str = "horizontal"
    R_cam_rect: np.ndarray = field(default_factory=lambda: np.eye(3))

    def network_images(self, left, right):
        if self.rig_net is not None:
            return self.rig_net.rectify(left, right)
        return self.rescale.image(left), None if right is None else self.rescale.image(right)

    def native_images(self, left, right):
        if self.rig is not None:
            return self.rig.rectify(left, right)
        return left, right

    def summary(self) -> dict:
        d = {"K_rectified": self.K_native.tolist(), "rectified_size": [self.rescale.width, self.rescale.height],
             "K_network": self.K_net.tolist(), "network_size": list(self.rescale.size[::-1]),
             "baseline_m": self.baseline, "T_right": self.T_right.tolist(), "layout": self.layout}
        if self.rig is not None:
            d["calibration"] = self.rig.summary()
        return d


def _implied_size(K, meta: dict) -> tuple[float, float, float]:
    """(w, h) of the images a K belongs to -- the checkpoint's ``image_size``, or (older checkpoints) guessed
    from its principal point, about the centre -- and the tolerance in px of the guess."""
    if meta.get("image_size") is not None:
        return float(meta["image_size"][0]), float(meta["image_size"][1]), 1.0
    w, h = 2.0 * (K[0, 2] + 0.5), 2.0 * (K[1, 2] + 0.5)
    return w, h, 0.1 * max(w, h) + 8


def input_geometry(meta: dict, shape, *, rig=None, camera=None) -> InputGeometry:
    """Geometry for frames of ``shape`` (H, W, ...) given the checkpoint ``meta`` and either a
    StereoRig (raw images), a source camera (K, baseline, (w, h)) of rectified images, or neither
    (rectified images at the network's resolution, or at the stored one before ``image_scale``)."""
    K_ck = np.asarray(meta["K"], np.float64)
    f_net = float(K_ck[0, 0])
    h, w = int(shape[0]), int(shape[1])
    if rig is not None:
        rig.check_image(np.empty((h, w, 0)), "left")
        rig_net = rig.for_network(K_ck)
        rescale = ImageRescale(rig.rectified_size[1], rig.rectified_size[0], rig_net.scale)
        return InputGeometry(rig.K, rig_net.K, rig.T_right, rig.baseline, rescale, rig, rig_net, rig.layout, rig.R1.T)
    baseline = meta.get("baseline")
    if camera is not None:
        K_img, baseline, size, where = camera
        if size != (w, h):
            raise ValueError(f"{where}: camera is {size[0]}x{size[1]} but the images are {w}x{h}")
        scale = f_net / float(K_img[0, 0])
    else:
        iw, ih, tol = _implied_size(K_ck, meta)
        s_ck = float(meta.get("image_scale") or 1.0)
        if abs(w - iw) <= tol and abs(h - ih) <= tol:
            scale = 1.0
            K_img = K_ck
        elif s_ck != 1.0 and abs(w * s_ck - iw) <= tol and abs(h * s_ck - ih) <= tol:
            scale = s_ck
            K_img = scale_intrinsics(K_ck, 1.0 / s_ck, 1.0 / s_ck)
        else:
            raise ValueError(f"input: images are {w}x{h} but the network's K (fx={f_net:.1f}, cx={K_ck[0, 2]:.1f}, "
                             f"cy={K_ck[1, 2]:.1f}) belongs to images of about {iw:.0f}x{ih:.0f}; give the "
                             "calibration of your camera")
    rescale = ImageRescale(h, w, scale)
    T_right = stereo_right_transform(float(baseline)) if baseline else np.eye(4)
    return InputGeometry(np.asarray(K_img, np.float64), rescale.intrinsics(K_img), T_right,
                         None if baseline is None else float(baseline), rescale)


def input_predictor(net, meta: dict, geom: InputGeometry, mode: str, *, device=None, priors=True, **kwargs):
    """A Predictor for the network images of ``geom``; non-horizontal rigs get their true right-camera
    transform (mono and parallel only: a stereo network has learnt horizontal disparities)."""
    if image_views(mode) == 2:
        if not geom.baseline:
            raise ValueError(f"mode {mode!r}: needs a stereo baseline (from the checkpoint or a calibration)")
        if geom.layout != "horizontal" and mode == "stereo":
            raise ValueError(f"calibration: the rectified rig is {geom.layout} (camera 2 "
                             f"{'below/above' if geom.layout == 'vertical' else 'left of'} camera 1); a stereo "
                             "network is trained on horizontal pairs with the right camera on the right: use "
                             "mode='parallel' or mode='mono'" + (", or swap the cameras" if geom.layout !=
                                                                 "vertical" else ""))
    kwargs = {**predictor_kwargs(meta, mode), **kwargs}
    rig = None
    if image_views(mode) == 2 and geom.layout != "horizontal":
        rig = [np.eye(4), np.asarray(geom.T_right, np.float64)]
    return Predictor(net, np.asarray(meta["keypoints_3d"], np.float64), geom.K_net,
                     geom.baseline if image_views(mode) == 2 else None, mode=mode, priors=priors, device=device,
                     T_cam_ref=rig, **kwargs)
