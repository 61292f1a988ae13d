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
from typing import NamedTuple

import numpy as np

__all__ = ["whitened_keypoint_errors", "scale_from_whitened", "MEDIAN_CHI2_2", "SCALE_RANGE", "pose_error_vector",
           "FrameOutcomes", "frame_outcomes", "calibrate_system", "coverage", "auroc", "reliability"]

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


# ------------------------------------------------------------------------------ frames with known poses
def pose_error_vector(R_est, t_est, R_true, t_true) -> np.ndarray:
    """(6,) e = (rotvec(R_est R_true^T), t_est - t_true): the parameterisation of ``PnPResult.cov``."""
    import cv2
    R = np.asarray(R_est, np.float64) @ np.asarray(R_true, np.float64).T
    return np.concatenate([cv2.Rodrigues(R)[0].ravel(), np.asarray(t_est, np.float64).reshape(3)
                           - np.asarray(t_true, np.float64).reshape(3)])


class FrameOutcomes(NamedTuple):
    """Per frame (N,) of a predictor run over frames with known poses: ``posed`` (a finite solved pose, valid or
    not), ``valid``, ``error_m`` (ADD(-S) of the network's keypoints; inf without a pose), ``d2`` (squared
    Mahalanobis error of the pose under ``pose_cov``, 6 dof; NaN without one), ``confidence`` (NaN without a
    calibration), ``views_used`` (count), ``features`` (N, F) (:func:`mvpvnet.predict.confidence.frame_features`,
    NaN rows for frames not valid)."""
    posed: np.ndarray
    valid: np.ndarray
    error_m: np.ndarray
    d2: np.ndarray
    confidence: np.ndarray
    views_used: np.ndarray
    features: np.ndarray


def frame_outcomes(predictor, samples, symmetric: bool, image_scale: float = 1.0, progress: bool = False,
                   desc: str = "frames") -> FrameOutcomes:
    """Run ``predictor`` over ``samples`` (``StereoSample``s with R, t: a dataset's frames, or any iterable of
    them; images resized by ``image_scale`` to the network's) and collect :class:`FrameOutcomes`."""
    from tqdm.auto import tqdm

    from ..checkpoint import ImageRescale
    from ..predict.confidence import FEATURES, frame_features
    from .errors import add_error_m, adds_error_m
    rows = []
    X = predictor.keypoints_3d
    for s in tqdm(samples, desc=desc, disable=not progress, leave=False, dynamic_ncols=True):
        rescale = ImageRescale.of(s.left.shape, image_scale)
        images = [rescale.image(s.left)] + ([rescale.image(s.right)] if predictor.views >= 2 else [])
        p = predictor.predict(*images)
        posed = p.pnp is not None and bool(np.all(np.isfinite(p.R)) and np.all(np.isfinite(p.t)))
        err, d2 = float("inf"), float("nan")
        feats = np.full(len(FEATURES), np.nan)
        if posed:
            err = float((adds_error_m if symmetric else add_error_m)(p.R, p.t, s.R, np.asarray(s.t).reshape(3), X))
            C = p.pose_cov
            if C is not None and np.all(np.isfinite(C)):
                e = pose_error_vector(p.R, p.t, s.R, s.t)
                try:
                    d2 = float(e @ np.linalg.solve(C, e))
                except np.linalg.LinAlgError:
                    pass
            if p.valid:
                feats = frame_features(p, X, predictor.K, predictor.T_cam_ref, predictor.hull_points_3d,
                                       predictor.depth_range_m)
        conf = float("nan") if p.confidence is None else float(p.confidence)
        rows.append((posed, bool(p.valid), err, d2, conf, int(np.sum(p.views_used)), feats))
    if not rows:
        raise ValueError("samples: no frames")
    cols = list(zip(*rows))
    return FrameOutcomes(np.array(cols[0], bool), np.array(cols[1], bool), np.array(cols[2]), np.array(cols[3]),
                         np.array(cols[4]), np.array(cols[5], int), np.stack(cols[6]))


def calibrate_system(predictor, samples, symmetric: bool, image_scale: float = 1.0, progress: bool = False):
    """The ``FrameCalibration`` of ``predictor``'s system fitted on ``samples`` (frames with known poses the
    network was not trained on), and the outcomes it was fitted on. The predictor's own calibration, if any,
    is set aside for the measurement."""
    from ..predict.confidence import fit_frame_calibration
    saved, predictor.calibration = predictor.calibration, None
    try:
        out = frame_outcomes(predictor, samples, symmetric, image_scale, progress, desc=f"calibrate {predictor.mode}")
    finally:
        predictor.calibration = saved
    v = out.valid
    cal = fit_frame_calibration(out.features[v], out.error_m[v], out.d2[v], out.views_used[v])
    return cal, out


# ------------------------------------------------------------------------------ how well it holds
def coverage(d2) -> dict:
    """Shares of squared Mahalanobis errors (6 dof) inside the 50 % and 95 % ellipsoids, and k =
    sqrt(median d2 / median chi2(6)) (1: calibrated; > 1: the standard deviations too small by k)."""
    from ..predict.confidence import CHI2_6
    d2 = np.asarray(d2, np.float64)
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        return {"n": 0, "in50": float("nan"), "in95": float("nan"), "k": float("nan")}
    return {"n": int(d2.size), "in50": float(np.mean(d2 <= CHI2_6[0.5])), "in95": float(np.mean(d2 <= CHI2_6[0.95])),
            "k": float(np.sqrt(np.median(d2) / CHI2_6[0.5]))}


def auroc(score, label) -> float:
    """Area under the ROC curve of ``score`` (N,) for boolean ``label`` (N,) (ties count half); NaN when
    one class is empty."""
    s = np.asarray(score, np.float64)
    y = np.asarray(label, bool)
    pos, neg = s[y], s[~y]
    if not len(pos) or not len(neg):
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def reliability(confidence, label, bins: int = 5) -> list:
    """[(low, high, frames, mean confidence, share right)] per equal-width confidence bin with frames."""
    c = np.asarray(confidence, np.float64)
    y = np.asarray(label, bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (c >= lo) & ((c < hi) | (hi == 1.0) & (c <= hi))
        if m.any():
            out.append((float(lo), float(hi), int(m.sum()), float(c[m].mean()), float(y[m].mean())))
    return out

