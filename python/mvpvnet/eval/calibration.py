"""How over-confident a trained network's voting covariances are: the keypoint covariance scale.

RANSAC voting's covariance (thesis Eq. 2.4) measures how the hypotheses spread, not how far the winner
is from the truth: a network whose votes agree on a slightly wrong place reports a tight covariance.
``keypoint_cov_scale`` measures the gap on frames with known keypoints: with r the voted keypoint's
error and Sigma its covariance (floor included), r^T Sigma^-1 r follows chi-square(2) when Sigma is
right, so the scale is median(r^T Sigma^-1 r) / median(chi2(2)) (= 2 ln 2). Training measures it on
its validation frames at every validation and stores it in the checkpoint (``keypoint_cov_scale``),
where ``Predictor`` multiplies every covariance by it: the reprojection test of the validity rule and
``pose_cov`` then describe the network's real keypoint errors, not the votes' spread. Validation frames
show seen textures; on unseen ones the errors are larger still (benchmarks/pose_cov_coverage.py).
"""
from __future__ import annotations

import math
import numpy as np

__all__ = ["whitened_keypoint_errors", "scale_from_whitened", "MEDIAN_CHI2_2", "SCALE_RANGE"]

MEDIAN_CHI2_2 = 2.0 * math.log(2.0)
SCALE_RANGE = (1.0, 1.0e4)  # never more confident than voting says; beyond 1e4 the votes mean nothing


def whitened_keypoint_errors(pred_px, cov_px2, true_px, valid=None) -> np.ndarray:
    """r^T Sigma^-1 r of every keypoint whose prediction, covariance and truth are finite.

    pred_px, true_px: (..., K, 2) px; cov_px2: (..., K, 2, 2); valid: (..., K) bool or None. Returns (M,).
    """
    p, t, c = (np.asarray(a, np.float64) for a in (pred_px, true_px, cov_px2))
    if p.shape != t.shape or p.shape[-1] != 2 or c.shape != p.shape + (2,):
        raise ValueError(f"pred_px, cov_px2, true_px: expected (..., K, 2), (..., K, 2, 2), (..., K, 2), got "
                         f"{p.shape}, {c.shape}, {t.shape}")
    r = (p - t).reshape(-1, 2)
    c = c.reshape(-1, 2, 2)
    ok = np.isfinite(r).all(1) & np.isfinite(c).all((1, 2)) & (np.linalg.det(c) > 0)
    if valid is not None:
        ok &= np.asarray(valid, bool).reshape(-1)
    r, c = r[ok], c[ok]
    return np.einsum("ni,nij,nj->n", r, np.linalg.inv(c), r) if len(r) else np.zeros(0)


def scale_from_whitened(d2: np.ndarray) -> float | None:
    """The covariance scale (module docstring) from whitened keypoint errors ``d2`` (M,): their median over
    chi-square(2)'s, clipped to ``SCALE_RANGE``; None when there are none."""
    d2 = np.asarray(d2, np.float64)
    if d2.size == 0:
        return None
    return float(np.clip(np.median(d2) / MEDIAN_CHI2_2, *SCALE_RANGE))
