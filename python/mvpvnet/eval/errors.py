"""Pose and mask errors of thesis §4.2, pure numpy (metres, pixels, degrees).

Every pose metric takes the same argument order ``(R_est, t_est, R_gt, t_gt, points)``; R may be
(3,3) or batched (B,3,3) with t (3,) or (B,3); points are (N,3) in the model frame. Unbatched calls
return a numpy float, batched calls a (B,) array.

What the errors are aggregated into (per-sample records, test-set summaries, the failure rule) is
:mod:`mvpvnet.eval.scoring`.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "keypoint_errors_m",
    "add_error_m",
    "adds_error_m",
    "projection_error_px",
    "rotation_error_deg",
    "translation_error_m",
    "mask_iou",
    "mask_correct",
    "auc",
    "check_rotation",
    "check_translation",
    "check_points",
]


# ----------------------------------------------------------------------------------------- helpers
def check_rotation(R, name):
    """R as float64 (3,3) or (B,3,3), else ValueError naming ``name``."""
    a = np.asarray(R, dtype=np.float64)
    if a.ndim not in (2, 3) or a.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3) or (B, 3, 3), got {a.shape}")
    return a


def check_translation(t, name):
    """t as float64 (3,) or (B,3) (a (3,1) column is flattened), else ValueError naming ``name``."""
    a = np.asarray(t, dtype=np.float64)
    if a.shape == (3, 1):
        a = a.reshape(3)
    if a.ndim not in (1, 2) or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (B, 3), got {a.shape}")
    return a


def check_points(points, name="points"):
    """Points as float64 (N,3) with N >= 1, else ValueError naming ``name``."""
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise ValueError(f"{name}: expected shape (N, 3) with N >= 1, got {a.shape}")
    return a


def _pose_pair(R_est, t_est, R_gt, t_gt):
    Re, te = check_rotation(R_est, "R_est"), check_translation(t_est, "t_est")
    Rg, tg = check_rotation(R_gt, "R_gt"), check_translation(t_gt, "t_gt")
    batch = [x.shape[0] for x in (Re, Rg) if x.ndim == 3] + [x.shape[0] for x in (te, tg) if x.ndim == 2]
    if len(set(batch)) > 1:
        raise ValueError(f"R_est, t_est, R_gt, t_gt: batch sizes differ {batch}")
    return Re, te, Rg, tg, bool(batch)


def _apply(R, t, X):
    # (…,3,3), (…,3), (N,3) -> (…,N,3)
    return np.einsum("...ij,nj->...ni", R, X) + t[..., None, :]


def _out(x, batched):
    return x if batched else np.float64(x.reshape(()) if np.ndim(x) else x)


# ------------------------------------------------------------------------------------ pose errors
def keypoint_errors_m(R_est, t_est, R_gt, t_gt, points) -> np.ndarray:
    """Per-point 3D distance (m) between the points under the estimated and true poses -> (…, N)."""
    Re, te, Rg, tg, _ = _pose_pair(R_est, t_est, R_gt, t_gt)
    X = check_points(points)
    return np.linalg.norm(_apply(Re, te, X) - _apply(Rg, tg, X), axis=-1)


def add_error_m(R_est, t_est, R_gt, t_gt, points):
    """ADD (m): mean distance between corresponding points under the two poses."""
    _, _, _, _, batched = _pose_pair(R_est, t_est, R_gt, t_gt)
    return _out(keypoint_errors_m(R_est, t_est, R_gt, t_gt, points).mean(axis=-1), batched)


def adds_error_m(R_est, t_est, R_gt, t_gt, points, chunk: int = 1024):
    """ADD-S (m): mean over the true points of the distance to the closest estimated point
    (Hinterstoisser et al., as in PVNet: avg over x1 of min over x2 |(R x1 + t) - (R_est x2 + t_est)|).

    Brute force in chunks of ``chunk`` true points (memory O(chunk·N)); exact.
    """
    Re, te, Rg, tg, batched = _pose_pair(R_est, t_est, R_gt, t_gt)
    X = check_points(points)
    est, gt = _apply(Re, te, X), _apply(Rg, tg, X)
    est, gt = np.broadcast_arrays(est, gt)
    lead = est.shape[:-2]
    est2, gt2 = est.reshape(-1, *est.shape[-2:]), gt.reshape(-1, *gt.shape[-2:])
    closest = np.empty(est2.shape[:-1])
    for b in range(est2.shape[0]):  # one pose at a time: memory O(chunk·N), not O(B·chunk·N)
        for s in range(0, X.shape[0], chunk):
            d = np.linalg.norm(gt2[b, s:s + chunk, None, :] - est2[b, None, :, :], axis=-1)
            closest[b, s:s + chunk] = d.min(axis=-1)
    return _out(closest.mean(axis=-1).reshape(lead), batched)


def projection_error_px(R_est, t_est, R_gt, t_gt, points, K):
    """Mean 2D distance (px) between the points projected with the estimated and the true pose.

    K: (3,3) intrinsics. A point behind the camera (Z <= 0) under either pose has an infinite error.
    """
    Re, te, Rg, tg, batched = _pose_pair(R_est, t_est, R_gt, t_gt)
    X = check_points(points)
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")

    def proj(R, t):
        c = _apply(R, t, X)
        z = c[..., 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (c @ K.T)[..., :2] / z
        return uv, z[..., 0] > 0

    uv_e, ok_e = proj(Re, te)
    uv_g, ok_g = proj(Rg, tg)
    err = np.linalg.norm(uv_e - uv_g, axis=-1)
    err = np.where(ok_e & ok_g, err, np.inf)
    return _out(err.mean(axis=-1), batched)


def rotation_error_deg(R_est, R_gt):
    """Angle (degrees) of R_est·R_gtᵀ, from the chord ‖R_est − R_gt‖_F = 2√2·sin(θ/2) (exact near 0)."""
    Re, Rg = check_rotation(R_est, "R_est"), check_rotation(R_gt, "R_gt")
    batched = Re.ndim == 3 or Rg.ndim == 3
    chord = np.linalg.norm(Re - Rg, axis=(-2, -1)) / (2.0 * np.sqrt(2.0))
    return _out(np.degrees(2.0 * np.arcsin(np.clip(chord, 0.0, 1.0))), batched)


def translation_error_m(t_est, t_gt):
    """Euclidean distance (m) between translations."""
    te, tg = check_translation(t_est, "t_est"), check_translation(t_gt, "t_gt")
    return _out(np.linalg.norm(te - tg, axis=-1), te.ndim == 2 or tg.ndim == 2)


# ------------------------------------------------------------------------------------------ masks
def _mask(m, name):
    a = np.asarray(m)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a (H, W) mask, got shape {a.shape}")
    return a.astype(bool) if a.dtype != bool else a


def mask_iou(pred, gt) -> float:
    """Intersection over union of two (H,W) masks; 1.0 when both are empty."""
    p, g = _mask(pred, "pred"), _mask(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt: shapes differ, {p.shape} vs {g.shape}")
    union = np.logical_or(p, g).sum()
    return 1.0 if union == 0 else float(np.logical_and(p, g).sum() / union)


def mask_correct(pred, gt, min_fraction: float = 0.7) -> bool:
    """Mask AP70 test of one sample: IoU(pred, gt) >= min_fraction.

    The thesis's "mask labels correct for at least 70% of the pixels" is PVNet's mask AP, which
    thresholds the IoU (plain pixel accuracy would be ~1 for any small object).
    """
    if not 0.0 <= float(min_fraction) <= 1.0:
        raise ValueError(f"min_fraction: must be in [0, 1], got {min_fraction}")
    return mask_iou(pred, gt) >= float(min_fraction)


# -------------------------------------------------------------------------------------------- AUC
def auc(errors_m, max_threshold_m: float = 0.10) -> float:
    """Area under accuracy(τ) = share of errors < τ for τ in [0, max_threshold_m], normalised to [0,1].

    Exact integral: mean(clip(1 − e/T, 0, 1)). NaN / inf errors count as misses. Empty -> NaN.
    """
    T = float(max_threshold_m)
    if not T > 0:
        raise ValueError(f"max_threshold_m: must be > 0, got {max_threshold_m}")
    e = np.asarray(errors_m, np.float64).reshape(-1)
    if e.size == 0:
        return float("nan")
    if np.any(e[np.isfinite(e)] < 0):
        raise ValueError("errors_m: negative errors")
    e = np.where(np.isfinite(e), e, np.inf)
    return float(np.mean(np.clip(1.0 - e / T, 0.0, 1.0)))
