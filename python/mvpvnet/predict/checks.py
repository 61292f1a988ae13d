"""The checks of a Predictor's arguments and images: each raises a ValueError that names the argument."""
from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry import check_rigid_transform
from ..nets.pvnet import normalize_rgb

__all__ = ["PRIORS", "check_priors", "check_keypoints_3d", "check_rig", "as_image_batch", "check_image_size",
           "check_depth_range", "check_hull_points", "check_size"]

PRIORS = ("detection", "unimodal")


def check_priors(priors) -> frozenset:
    """``priors`` of a Predictor as a set of names: True (both), False / None (none), or names from ``PRIORS``."""
    if priors is True:
        return frozenset(PRIORS)
    if priors is False or priors is None:
        return frozenset()
    names = frozenset(priors)
    if not names <= set(PRIORS):
        raise ValueError(f"priors: expected True, False or names from {PRIORS}, got {sorted(names)}")
    return names


def check_keypoints_3d(keypoints_3d, num_keypoints: int) -> np.ndarray:
    """(K, 3) finite float64 model keypoints, as many as the network predicts and at least the 4 PnP needs."""
    kp3 = np.asarray(keypoints_3d, np.float64)
    if kp3.ndim != 2 or kp3.shape[1] != 3 or not np.all(np.isfinite(kp3)):
        raise ValueError(f"keypoints_3d: expected finite (K, 3), got shape {kp3.shape}")
    if kp3.shape[0] != num_keypoints:
        raise ValueError(f"keypoints_3d: {kp3.shape[0]} keypoints but the net predicts {num_keypoints}")
    if kp3.shape[0] < 4:
        raise ValueError(f"keypoints_3d: PnP needs >= 4 keypoints, got {kp3.shape[0]}")
    return kp3


def check_rig(T_cam_ref, mode: str) -> list:
    """``T_cam_ref`` checked: a list of (4, 4) rigid transforms, as many as ``mode`` can use."""
    try:
        mats = [np.asarray(T) for T in T_cam_ref]  # the kind of number is check_rigid_transform's to check
    except (TypeError, ValueError):
        raise ValueError("T_cam_ref: expected a sequence of (4, 4) camera <- reference transforms") from None
    if mode == "mono":
        raise ValueError("T_cam_ref: mode 'mono' uses one camera; pass T_cam_ref=None")
    if len(mats) < 2 or (mode == "stereo" and len(mats) != 2):
        need = "2 (the stereo network sees one pair)" if mode == "stereo" else ">= 2"
        raise ValueError(f"T_cam_ref: mode {mode!r} takes {need} transforms, got {len(mats)}")
    return [check_rigid_transform(T, f"T_cam_ref[{v}]") for v, T in enumerate(mats)]


def as_image_batch(images, name: str):
    """RGB images -> (ImageNet-normalised (B, 3, H, W) float tensor, whether they came as a batch).

    images: numpy uint8 (H, W, 3) / (B, H, W, 3), or tensors (3, H, W) / (B, 3, H, W), uint8 or float in [0, 1];
    ``name`` names the argument in errors.
    """
    if isinstance(images, np.ndarray):
        if images.ndim not in (3, 4) or images.shape[-1] != 3:
            raise ValueError(f"{name}: expected numpy (H, W, 3) or (B, H, W, 3) RGB, got shape {images.shape}")
        if images.dtype != np.uint8:
            raise ValueError(f"{name}: expected uint8 numpy RGB, got {images.dtype}")
        batched = images.ndim == 4
    elif isinstance(images, torch.Tensor):
        if images.ndim not in (3, 4):
            raise ValueError(f"{name}: expected (3, H, W) or (B, 3, H, W) tensor, got shape {tuple(images.shape)}")
        batched = images.ndim == 4
    else:
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(images).__name__}")
    try:
        x = normalize_rgb(images)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from e
    return x, batched


PRINCIPAL_POINT_RANGE = (0.3, 0.7)  # (cx + 0.5) / W and (cy + 0.5) / H of an image that fits its K


def check_image_size(K: np.ndarray, H: int, W: int, k_source: str = "K", k_image_size=None) -> None:
    """ValueError when H x W images cannot be the images the (V, 3, 3) intrinsics ``K`` belong to: not the
    ``k_image_size`` (W, H) they were stored with, or, where that size is not known, the principal point outside
    the central part of the image (another resolution, a crop). ``k_source`` names where K came from."""
    if k_image_size is not None:
        if (W, H) != tuple(k_image_size):
            raise ValueError(f"left: images of {W}x{H} px, but the intrinsics of {k_source} are those of "
                             f"{k_image_size[0]}x{k_image_size[1]} images (resize the images to that size, or pass "
                             "the K of yours; mvpvnet-predict rescales for you)")
        return
    lo, hi = PRINCIPAL_POINT_RANGE
    for Kv in K:
        fu, fv = (Kv[0, 2] + 0.5) / max(W, 1), (Kv[1, 2] + 0.5) / max(H, 1)
        if not (lo <= fu <= hi and lo <= fv <= hi):
            implied = (int(round(2 * Kv[0, 2] + 1)), int(round(2 * Kv[1, 2] + 1)))
            hint = (" (resize the images to the size the network was trained on, or pass the K of yours; "
                    "mvpvnet-predict rescales for you)" if k_source != "K" else " (pass the K of these images)")
            raise ValueError(f"left: images of {W}x{H} px do not fit the intrinsics of {k_source} (principal "
                             f"point ({Kv[0, 2]:.1f}, {Kv[1, 2]:.1f}), images of about "
                             f"{implied[0]}x{implied[1]} px){hint}")


def check_depth_range(depth_range_m):
    """``depth_range_m`` of a Predictor: None, or (near, far) m with 0 < near <= far, finite."""
    if depth_range_m is None:
        return None
    try:
        near, far = (float(z) for z in depth_range_m)
    except (TypeError, ValueError):
        raise ValueError(f"depth_range_m: expected (near, far) in metres, got {depth_range_m!r}") from None
    if not (0 < near <= far and math.isfinite(far)):
        raise ValueError(f"depth_range_m: expected 0 < near <= far, finite, got {depth_range_m!r}")
    return near, far


def check_hull_points(hull_points_3d):
    """``hull_points_3d`` of a Predictor: None, or finite (M, 3) model points, M >= 3, as float64."""
    if hull_points_3d is None:
        return None
    hull_points_3d = np.asarray(hull_points_3d, np.float64)
    if hull_points_3d.ndim != 2 or hull_points_3d.shape[1] != 3 or len(hull_points_3d) < 3 \
            or not np.all(np.isfinite(hull_points_3d)):
        raise ValueError(f"hull_points_3d: expected finite (M, 3) model points, M >= 3, got shape "
                         f"{hull_points_3d.shape}")
    return hull_points_3d


def check_size(size, name: str) -> tuple[int, int] | None:
    """None, or (width, height) of an image: two positive integers."""
    if size is None:
        return None
    try:
        w, h = size
        ok = all(float(v) == int(v) and int(v) >= 1 for v in (w, h))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name}: expected (width, height), positive integers, got {size!r}")
    return int(w), int(h)
