"""How far to trust a solved frame: its confidence that the pose is right, and the calibrated pose covariance.

The validity rule (:mod:`mvpvnet.predict.validity`) refuses what the evidence contradicts; on frames unlike
the training frames wrong poses still pass it, and the solver's covariance, propagated from the voting's,
is too small. A :class:`FrameCalibration`, fitted on frames with known poses that the network was not
trained on (``mvpvnet-calibrate``, stored in the checkpoint per system), adds three things:

- ``confidence``: a logistic model of the evidence (:data:`FEATURES`) that predicts whether the pose is
  within ``right_m`` (2 cm ADD(-S)) of the truth;
- ``plausibility``: a second one, for whether the pose is within ``wrong_m`` (5 cm), and
  ``min_plausibility``: below it a pose is not valid, chosen on the calibration frames (with the
  plausibilities of a cross-validated fit, not those of the frames' own fit) so that of the poses left valid
  at most 2 % are more than 5 cm off and none more than 10 cm -- unless that refuses more than a tenth of
  the poses within 2 cm, where the threshold stops at what keeps nine tenths of them
  (:func:`choose_min_confidence`);
- ``pose_cov_scale``: a factor on ``pose_cov`` per number of views used, fitted so that the squared
  Mahalanobis errors of the calibration poses the gate keeps follow chi-square(6) at its 50 % and 95 %
  quantiles.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from ..voting.options import real
from .validity import silhouette_iou, whitened_residuals

__all__ = ["FEATURES", "FrameCalibration", "frame_features", "fit_logistic", "logistic", "choose_min_confidence",
           "fit_cov_scale", "fit_frame_calibration", "apply_calibration", "CHI2_6"]

# what separates right from wrong poses (benchmarks/validity.py): the fit of the mask to the model's outline at
# the pose (best and worst used view), the voting support, the reprojection residuals against the covariances,
# the keypoints' spread, the views the pose rests on and how far outside the training depths it lies
FEATURES = ("outline_iou_max", "outline_iou_min", "inlier_ratio", "log_chi2_per_obs", "log_keypoint_std_px",
            "views_used", "log_depth_outside", "mask_score_min")
CHI2_6 = {0.5: 5.348120627447122, 0.95: 12.591587243743977}  # quantiles of chi-square with 6 dof (pose errors)
COV_SCALE_RANGE = (1e-2, 1e6)
# the ellipsoids pose_cov is fitted to (level, tolerance): half of the errors inside the 50 % one within 10
# points, 95 % inside the 95 % one within 4
COVERAGE_LEVELS = ((0.5, 0.10), (0.95, 0.04))
MIN_FRAMES_PER_BUCKET = 5  # fewer calibration poses with a number of views: that number takes the pooled scale


class FrameCalibration(NamedTuple):
    """The calibration of one system (module docstring). ``mean``/``std``: (F,) the standardisation of the
    features of ``features``; confidence = sigmoid(bias + weights . (x - mean) / std), plausibility likewise
    with ``plausible_weights`` and ``plausible_bias``. ``pose_cov_scale``: views used (a string key; "all" for
    the pooled value) -> factor on ``pose_cov``."""
    features: tuple
    mean: np.ndarray
    std: np.ndarray
    weights: np.ndarray
    bias: float
    plausible_weights: np.ndarray
    plausible_bias: float
    min_plausibility: float
    pose_cov_scale: dict
    right_m: float = 0.02
    wrong_m: float = 0.05
    frames: int = 0

    def confidence(self, x: np.ndarray) -> np.ndarray:
        """(...,) the probability that the pose is within ``right_m``, from features (..., F)."""
        return logistic(self.bias + standardise(x, self.mean, self.std) @ self.weights)

    def plausibility(self, x: np.ndarray) -> np.ndarray:
        """(...,) the probability that the pose is within ``wrong_m``, from features (..., F)."""
        return logistic(self.plausible_bias + standardise(x, self.mean, self.std) @ self.plausible_weights)

    def cov_scale(self, views_used: int) -> float:
        return float(self.pose_cov_scale.get(str(int(views_used)), self.pose_cov_scale["all"]))

    def to_dict(self) -> dict:
        """Plain lists and numbers (a checkpoint field, an exported network's JSON metadata)."""
        vec = lambda a: [float(v) for v in a]  # noqa: E731
        return {"features": list(self.features), "mean": vec(self.mean), "std": vec(self.std),
                "weights": vec(self.weights), "bias": float(self.bias),
                "plausible_weights": vec(self.plausible_weights), "plausible_bias": float(self.plausible_bias),
                "min_plausibility": float(self.min_plausibility),
                "pose_cov_scale": {str(k): float(v) for k, v in self.pose_cov_scale.items()},
                "right_m": float(self.right_m), "wrong_m": float(self.wrong_m), "frames": int(self.frames)}

    @classmethod
    def from_dict(cls, d, source: str = "calibration") -> "FrameCalibration":
        """From :meth:`to_dict`'s form; ValueError naming ``source`` and the field when it is not that."""
        if isinstance(d, cls):
            return d
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a mapping of the calibration's fields, got {type(d).__name__}")
        vectors = ("mean", "std", "weights", "plausible_weights")
        numbers = (("bias", -math.inf, math.inf), ("plausible_bias", -math.inf, math.inf),  # finite
                   ("min_plausibility", 0.0, 1.0), ("right_m", 0.0, math.inf), ("wrong_m", 0.0, math.inf))
        missing = [k for k in ("features", *vectors, *(n for n, _, _ in numbers), "pose_cov_scale") if k not in d]
        if missing:
            raise ValueError(f"{source}: missing field(s) {', '.join(missing)}")
        features = tuple(d["features"])
        if features != FEATURES:
            raise ValueError(f"{source}: features: expected {list(FEATURES)} (this version's), got {list(features)}")
        arrays = {}
        for k in vectors:
            try:
                a = np.asarray(d[k], np.float64)
            except (TypeError, ValueError):
                a = None
            if a is None or a.shape != (len(FEATURES),) or not np.all(np.isfinite(a)) or (k == "std" and np.any(a <= 0)):
                raise ValueError(f"{source}: {k}: expected {len(FEATURES)} finite numbers" + (" > 0" if k == "std" else ""))
            arrays[k] = a
        scalars = {k: real(d[k], f"{source}: {k}", lo, hi) for k, lo, hi in numbers}
        scale = d["pose_cov_scale"]
        if not isinstance(scale, dict) or "all" not in scale:
            raise ValueError(f"{source}: pose_cov_scale: expected a mapping of views used (and 'all') to numbers > 0")
        scale = {str(k): real(v, f"{source}: pose_cov_scale[{k!r}]", 0.0, math.inf, open_lo=True)
                 for k, v in scale.items()}
        return cls(features, arrays["mean"], arrays["std"], arrays["weights"], scalars["bias"],
                   arrays["plausible_weights"], scalars["plausible_bias"], scalars["min_plausibility"],
                   scale, scalars["right_m"], scalars["wrong_m"],
                   int(d.get("frames", 0)))


def logistic(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))


def standardise(X, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(..., F) features (..., F) standardised by ``mean`` and ``std`` (F,); a feature that is not finite (NaN:
    not computable) counts as its mean (0), as in the fit."""
    X = np.asarray(X, np.float64)
    return np.where(np.isfinite(X), (X - mean) / std, 0.0)


def frame_features(pred, keypoints_3d: np.ndarray, K: np.ndarray, T_cam_ref: Sequence,
                   hull_points_3d: np.ndarray | None = None, depth_range_m=None) -> np.ndarray:
    """(F,) the evidence of a solved frame, in the order of :data:`FEATURES`; NaN where a feature cannot be
    computed (no outline points, no inlier ratios, no depth range). ``pred``: a ``PosePrediction`` with a
    finite pose (its ``keypoint_inlier_ratio`` may be None); K: (V, 3, 3); T_cam_ref: V (4, 4)."""
    ratios = pred.keypoint_inlier_ratio
    scores = getattr(pred, "mask_score", None)
    used = np.flatnonzero(pred.views_used)
    ious, support, stat, n_obs, stds = [], [], 0.0, 0, []
    for v in used:
        kv = pred.keypoint_valid[v].astype(bool)
        d2 = whitened_residuals(pred.R, pred.t, keypoints_3d, K[v], T_cam_ref[v], pred.keypoints_px[v],
                                pred.keypoint_cov_px2[v], kv)
        stat += float(np.sum(d2))
        n_obs += len(d2)
        stds.append(np.median(np.sqrt(np.trace(pred.keypoint_cov_px2[v][kv], axis1=-2, axis2=-1))))
        if ratios is not None:
            support.append(float(np.mean(ratios[v][kv])))
        if hull_points_3d is not None:
            ious.append(silhouette_iou(pred.R, pred.t, hull_points_3d, K[v], T_cam_ref[v], pred.masks[v]))
    nan = float("nan")
    depth = nan
    if depth_range_m is not None:
        z = float(pred.t[2])
        near, far = depth_range_m
        depth = math.log(max(near / z, z / far, 1.0)) if z > 0 else 10.0
    chi2 = stat / max(n_obs, 1)
    return np.array([max(ious) if ious else nan, min(ious) if ious else nan,
                     float(np.mean(support)) if support else nan,
                     math.log(max(chi2, 1e-6)) if math.isfinite(chi2) else 10.0,
                     math.log(max(float(np.median(stds)), 1e-3)) if stds else nan,
                     float(len(used)), depth,
                     float(np.min(np.asarray(scores)[used])) if scores is not None and len(used) else nan])


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1.0, iterations: int = 50):
    """(mean (F,), std (F,), weights (F,), bias) of the L2-regularised logistic regression of labels ``y`` (N,)
    bool on features ``X`` (N, F), standardised (NaN -> the mean; a constant feature gets std 1); Newton's
    method. ``l2`` penalises the weights, not the bias."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    if X.ndim != 2 or len(X) != len(y) or len(y) == 0:
        raise ValueError(f"X, y: expected (N, F) and (N,), N >= 1, got {X.shape} and {y.shape}")
    finite = np.isfinite(X)
    mean = np.where(finite, X, 0.0).sum(0) / np.maximum(finite.sum(0), 1)  # a feature never given: mean 0
    Z = standardise(X, mean, 1.0)
    std = Z.std(0)
    std = np.where(std > 1e-9, std, 1.0)
    Z = np.hstack([Z / std, np.ones((len(Z), 1))])
    w = np.zeros(Z.shape[1])
    reg = np.full(Z.shape[1], float(l2))
    reg[-1] = 0.0
    for _ in range(iterations):
        p = logistic(Z @ w)
        grad = Z.T @ (p - y) + reg * w
        H = (Z * (p * (1 - p))[:, None]).T @ Z + np.diag(reg + 1e-9)
        step = np.linalg.solve(H, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return mean, std, w[:-1], float(w[-1])


def choose_min_confidence(confidence: np.ndarray, error_m: np.ndarray, wrong_m: float = 0.05,
                          never_m: float = 0.10, max_wrong_share: float = 0.02, right_m: float = 0.02,
                          keep_right: float = 0.9) -> float:
    """The threshold on the confidences (N,) of frames with pose errors (N,) m: the least c (0 or one of the
    confidences) at which, of the frames with confidence >= c, at most ``max_wrong_share`` are more than
    ``wrong_m`` off and none more than ``never_m`` -- but never so strict that fewer than ``keep_right`` of the
    frames within ``right_m`` keep their pose: a rule that refuses most right poses is of no use either."""
    c = np.asarray(confidence, np.float64)
    e = np.asarray(error_m, np.float64)
    right = np.sort(c[e < right_m])
    cap = float(right[int(math.floor((1.0 - keep_right) * len(right)))]) if len(right) else 1.0
    for threshold in np.concatenate([[0.0], np.sort(c)]):
        if threshold >= cap:
            return cap
        kept = e[c >= threshold]
        if len(kept) and np.mean(kept > wrong_m) <= max_wrong_share and not np.any(kept > never_m):
            return float(threshold)
    return cap


def fit_cov_scale(d2: np.ndarray) -> float:
    """The factor s on a covariance that makes squared Mahalanobis errors ``d2`` (M,) (6 dof) fit chi-square(6) at
    the levels of ``COVERAGE_LEVELS``: of the factors between what the 50 % and the 95 % quantiles ask alone
    (median(d2) / chi2_50, q95(d2) / chi2_95), the one whose worst miss of a level, in units of its tolerance,
    is least (the middle one of a tie), clipped to ``COV_SCALE_RANGE``; the errors then divide by s. Errors
    heavier-tailed than a Gaussian's cannot meet both quantiles with one factor: this shares the miss."""
    d2 = np.asarray(d2, np.float64)
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        raise ValueError("d2: no finite squared errors to calibrate from")
    asks = [max(float(np.quantile(d2, q)), 1e-300) / CHI2_6[q] for q, _ in COVERAGE_LEVELS]
    grid = np.geomspace(min(asks), max(asks), 129)
    miss = np.array([max(abs(float(np.mean(d2 <= CHI2_6[q] * s)) - q) / tol for q, tol in COVERAGE_LEVELS)
                     for s in grid])
    best = np.flatnonzero(miss <= miss.min() + 1e-12)
    return float(np.clip(grid[best[len(best) // 2]], *COV_SCALE_RANGE))


def _cross_validated(X: np.ndarray, y: np.ndarray, whole: tuple, folds: int, l2: float, seed: int) -> np.ndarray:
    """(N,) each frame's probability from a logistic model fitted on the other folds (``whole``, the
    :func:`fit_logistic` of all frames, where a fold's complement holds one class only)."""
    N = len(X)
    out = np.empty(N)
    fold = np.random.default_rng(seed).permutation(N) % max(2, min(folds, N))
    for k in np.unique(fold):
        test = fold == k
        m, s, w, b = whole if y[~test].all() or not y[~test].any() else fit_logistic(X[~test], y[~test], l2)
        out[test] = logistic(b + standardise(X[test], m, s) @ w)
    return out


def fit_frame_calibration(features: np.ndarray, error_m: np.ndarray, d2: np.ndarray, views_used: np.ndarray,
                          right_m: float = 0.02, wrong_m: float = 0.05, folds: int = 5, l2: float = 1.0,
                          seed: int = 0) -> FrameCalibration:
    """Fit a :class:`FrameCalibration` on the N calibration frames the validity rule calls valid: their
    features (N, F), pose errors (N,) m (ADD(-S)), squared Mahalanobis errors of their pose under
    ``pose_cov`` (N,) (6 dof; NaN where the solver gave none) and numbers of views used (N,).

    Both logistic models are fitted on all of them; ``min_plausibility`` is chosen with the plausibilities of
    a ``folds``-fold cross-validated fit (a frame's value from a model not fitted on it); the covariance
    scales per number of views used."""
    X = np.asarray(features, np.float64)
    e = np.asarray(error_m, np.float64)
    d2 = np.asarray(d2, np.float64)
    nv = np.asarray(views_used, int)
    N = len(X)
    if not (len(e) == len(d2) == len(nv) == N) or X.ndim != 2 or X.shape[1] != len(FEATURES):
        raise ValueError(f"features, error_m, d2, views_used: expected (N, {len(FEATURES)}) and three (N,), got "
                         f"{X.shape}, {e.shape}, {d2.shape}, {nv.shape}")
    right, plausible = e < right_m, e < wrong_m
    if right.all() or not right.any():
        raise ValueError(f"calibration frames: need valid poses both right (< {right_m * 100:g} cm) and wrong; got "
                         f"{int(right.sum())} right of {N} valid")
    mean, std, w, b = fit_logistic(X, right, l2)
    if plausible.all():  # no pose 5 cm off to learn from: every valid pose stays valid
        pw, pb, min_plausibility = np.zeros_like(w), 50.0, 0.0
        kept = np.ones(N, bool)
    else:
        whole = fit_logistic(X, plausible, l2)
        pw, pb = whole[2], whole[3]
        held_out = _cross_validated(X, plausible, whole, folds, l2, seed)
        min_plausibility = choose_min_confidence(held_out, e, wrong_m=wrong_m, right_m=right_m)
        kept = held_out >= min_plausibility
    # the covariance describes the poses the gate lets through: a false detection half a metre off is the
    # gate's to refuse, and would make any covariance fit it
    ok = np.isfinite(d2) & kept
    if not ok.any():
        raise ValueError("calibration frames: no valid pose with a covariance that the gate keeps")
    scales = {"all": fit_cov_scale(d2[ok])}
    for n in np.unique(nv[ok]):
        if (nv[ok] == n).sum() >= MIN_FRAMES_PER_BUCKET:
            scales[str(int(n))] = fit_cov_scale(d2[ok & (nv == n)])
    return FrameCalibration(FEATURES, mean, std, w, b, pw, pb, min_plausibility, scales, float(right_m),
                            float(wrong_m), N)


def apply_calibration(calibration: FrameCalibration, pred, features: np.ndarray | None) -> None:
    """Set ``pred.confidence`` (0 for a frame that is not valid), scale ``pred.pose_cov`` by the factor for its
    number of used views, and call a valid pose less plausible than ``min_plausibility`` invalid, saying why."""
    n_used = int(np.sum(pred.views_used))
    if pred.pose_cov is not None and n_used:
        pred.pose_cov = pred.pose_cov * calibration.cov_scale(n_used)
    pred.confidence = 0.0
    if not pred.valid or features is None:
        return
    plausible = float(calibration.plausibility(features))
    if plausible < calibration.min_plausibility:
        pred.valid = False
        pred.error = (f"the evidence looks like that of poses more than {calibration.wrong_m * 100:g} cm off: "
                      f"plausibility {plausible:.2f} < {calibration.min_plausibility:.2f}, the least the calibration "
                      "frames allow")
        return
    pred.confidence = float(calibration.confidence(features))
