"""Training and validation items of a network: which camera views go into one item, resized and augmented.

Per system (:mod:`mvpvnet.systems`): mono trains on the left view; parallel on left and right as two
separate single-view items; stereo on the (left, right) pair in one item. Images are resized by
``data.image_scale`` with :class:`mvpvnet.checkpoint.ImageRescale`, the rule the evaluation uses too.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .augment import Augmenter
from ..checkpoint import ImageRescale
from ..systems import image_views, network_views, require_system

__all__ = ["ViewSampleSet", "view_layout", "resize_views", "sample_views"]


def view_layout(system: str) -> tuple[tuple[int, ...], ...]:
    """Views fed to the network per training item: mono = left only; parallel = left and right as two
    separate single-view items; stereo = the (left, right) pair in one item."""
    views = tuple(range(image_views(require_system(system, "system"))))
    if network_views(system) == len(views):
        return (views,)  # every view in one item
    return tuple((v,) for v in views)  # each view an item of its own


def resize_views(images: np.ndarray, masks: np.ndarray, keypoints_px: np.ndarray, K: np.ndarray, scale: float):
    """Resize V views by ``scale``: images (V,H,W,3), masks (V,H,W), keypoints (V,K,2) px, K (3,3).

    Pixel centres map as u' = s (u + 0.5) - 0.5, so K's principal point moves the same way.
    """
    if scale == 1.0:
        return images, masks, keypoints_px, K
    V = masks.shape[0]
    rescale = ImageRescale.of(masks.shape[1:], scale)
    imgs = np.stack([rescale.image(images[v]) for v in range(V)])
    msk = np.stack([rescale.mask(masks[v]) for v in range(V)])
    return imgs, msk, rescale.network_px(keypoints_px), rescale.intrinsics(K)


def sample_views(sample, views: Sequence[int]):
    """StereoSample -> (images (V,H,W,3) uint8, masks (V,H,W) bool, keypoints (V,K,2) px) for ``views``."""
    imgs = [sample.left, sample.right]
    masks = [sample.mask_left, sample.mask_right]
    kps = [sample.keypoints_left, sample.keypoints_right]
    for v in views:
        if imgs[v] is None or masks[v] is None:
            raise ValueError(f"{sample.path}: view {v} has no image or mask")
    return (np.stack([np.asarray(imgs[v], np.uint8) for v in views]),
            np.stack([np.asarray(masks[v], bool) for v in views]),
            np.stack([np.asarray(kps[v], np.float64) for v in views]))


class ViewSampleSet(Dataset):
    """Training/validation items for a network: ``item -> dict(image (3V,H,W) float32 normalised,
    mask (V,H,W) bool, keypoints (V,K,2) float32 px, mask_pixels (V,) int64 before augmentation)``.

    The augmentation of item j in epoch e draws from ``default_rng((seed, e, j))``: identical across
    worker counts, processes and resumes. Damaged frames (``SampleError``) are replaced by the next
    frame and counted in ``skipped`` (per process).
    """

    def __init__(self, dataset, indices: Sequence[int], system: str, *, augment_cfg: dict | None = None,
                 image_scale: float = 1.0, seed: int = 0, cache: bool = False):
        self.dataset = dataset
        self.indices = list(indices)
        if not self.indices:
            raise ValueError("indices: no samples to train on")
        self.layout = view_layout(system)
        self.views = len(self.layout[0])
        self.items = [(i, lay) for i in self.indices for lay in self.layout]
        self.image_scale = float(image_scale)
        self.seed = int(seed)
        self.epoch = 0
        self.augmenter = None
        if augment_cfg is not None and augment_cfg.get("enabled", True):
            self.augmenter = Augmenter(augment_cfg, allow_rotation=(self.views == 1), seed=seed)
        self._cache: dict[int, Any] | None = {} if cache else None
        self.skipped = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def _load(self, i: int):
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        s = self.dataset[i]
        if self._cache is not None:
            self._cache[i] = s
        return s

    def load_views(self, j: int):
        """Raw (scaled) views of item j: images, masks, keypoints, K, baseline."""
        from ..data.tod_labels import SampleError
        for attempt in range(len(self.items)):
            i, lay = self.items[(j + attempt) % len(self.items)]
            try:
                s = self._load(i)
            except SampleError:
                self.skipped += 1
                continue
            imgs, masks, kps = sample_views(s, lay)
            imgs, masks, kps, K = resize_views(imgs, masks, kps, np.asarray(s.K, np.float64), self.image_scale)
            return imgs, masks, kps, K, float(s.baseline)
        raise ValueError("every sample of the set is damaged")

    def __getitem__(self, j: int) -> dict:
        from ..nets.pvnet import normalize_rgb
        imgs, masks, kps, K, baseline = self.load_views(j)
        mask_pixels = masks.reshape(masks.shape[0], -1).sum(1)
        if self.augmenter is not None:
            rng = np.random.default_rng((self.seed, self.epoch, j))
            fb = K[0, 0] * baseline
            # the replaced background is a plane at least 1 m away: disparity up to f*b / 1 m
            out = self.augmenter(imgs, masks, kps, rng, center_px=(K[0, 2], K[1, 2]),
                                 max_background_shift_px=fb / 1.0 if self.views == 2 else 0.0)
            imgs, masks, kps = out
        image = normalize_rgb(imgs).reshape(-1, imgs.shape[1], imgs.shape[2])  # (V,3,H,W) -> (3V,H,W)
        return {"image": image, "mask": torch.from_numpy(np.ascontiguousarray(masks)),
                "keypoints": torch.from_numpy(kps.astype(np.float32)),
                "mask_pixels": torch.from_numpy(mask_pixels.astype(np.int64))}

