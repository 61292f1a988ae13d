"""Multi-view PnP: the object pose from 2D keypoints seen by 1, 2 or N calibrated cameras.

Thin Python face of the C++/Ceres solver ``mvpvnet._mvpnp`` (thesis Eqs. 3.1 / 3.2; the corrected
equations are in docs/conventions.md, "Solver"). There is one implementation for every number of
views; ``solve_pnp`` (one view, PVNet's uncertainty PnP) and ``solve_stereo_pnp`` (rectified stereo)
are views of it.

Conventions: metres and pixels, float64. A pose (R, t) maps model points into the reference camera,
``x_ref = R @ X + t``; view v has intrinsics K_v and extrinsic T_v = camera_v <- reference, so
view v sees ``R_v (R X + t) + t_v``. For a rectified stereo rig the reference is the left camera and
T_right = [I | (-baseline, 0, 0)].

Residual of keypoint i in view v: ``r = pi(K_v x_v) - x_vi`` (px). Weightings:

- ``"mahalanobis"`` (default, Eq. 3.2 as meant): ``L^T r`` with ``L L^T = Sigma^-1``, so the squared
  norm is ``r^T Sigma^-1 r``;
- ``"none"`` (Eq. 3.1): plain pixel residuals;
- ``"inverse_cov"``: ``Sigma^-1 r`` (squares the weights; the variant of some public code, for ablation).

Without covariances every weighting is ``"none"``. The pose is refined by Levenberg-Marquardt
(``ceres::TinySolver``, analytic Jacobian); a robust loss ``"huber"`` / ``"cauchy"`` enters as the
residual ``sqrt(rho(s) / s) r`` (s = |weighted r|^2), whose squared norm is rho(s). The reported
``cost`` is the minimiser's final cost, ``0.5 * sum rho(|weighted r|^2)`` over the views used
(rho = identity without a robust loss).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from .. import _mvpnp
from ..geometry import stereo_right_transform
from .checks import (
    as_iterations,
    as_number,
    check_not_collinear,
    check_real,
    check_real_list,
    check_rigid,
    pose_matrix,
)

__all__ = [
    "PnPResult",
    "PnPBatchResult",
    "solve_pnp",
    "solve_stereo_pnp",
    "solve_multiview_pnp",
    "solve_stereo_pnp_batch",
    "stereo_rig",
    "epnp",
    "p3p4",
    "WEIGHTINGS",
    "INITS",
    "LOSSES",
]

# The option names, from the one table in the C++ library (cpp/pnp/mvpnp.h); the first is the default.
WEIGHTINGS = tuple(_mvpnp.WEIGHTINGS)
INITS = tuple(_mvpnp.INITS)
LOSSES = tuple(_mvpnp.LOSSES)
# The options' defaults, those of the library's options struct (mvpnp::Options).
_DEFAULTS = _mvpnp.PnPOptions()
_EYE4 = np.eye(4)
_EYE4.setflags(write=False)


class PnPResult(NamedTuple):
    """Result of one solve.

    R: (3, 3) rotation and t: (3,) translation (m) of the object in the reference camera
    (``x_ref = R @ X + t``). cost: the final cost ``0.5 * sum rho(|weighted residual|^2)`` of
    the Levenberg-Marquardt minimiser (weighted as chosen; views rejected or unused contribute
    nothing; NaN when the starting pose puts a used keypoint behind its camera). rms_px: (V,)
    plain pixel RMS reprojection error of each view over its valid keypoints, rejected views
    included (NaN for a view without valid keypoints). iterations: Levenberg-Marquardt steps
    tried, accepted or rejected. converged: the minimiser stopped on a convergence test
    (gradient, step, cost or cost change too small, not the iteration limit), every used
    keypoint lies in front of its camera, and the pose is not at infinity: in some used view its
    keypoints project 0.1 px or more apart (RMS spread; a start far away stalls there).
    views_used: (V,) bool, False for a view rejected by the variance test or without valid
    keypoints. init: the initialisation that ran ("lowest_variance", "triangulate", "epnp" or
    "given"; "epnp" also when the 4-point lowest-variance set was degenerate). view_scores: (V,)
    float, px^2, the score by which the solver picks the best view and rejects the worst (lower =
    more certain): the sum of the covariance traces of the view's 4 lowest-variance valid
    keypoints (with k < 4 valid keypoints, that sum times 4 / k); inf for a view without valid
    keypoints; NaN for every view when no covariances were given (there is no score then).
    cov: (6, 6) float, the Gauss-Newton covariance of the pose error
    ``e = (rotvec(R @ R_true.T), t - t_true)``: first the rotation error in rad, a perturbation on the
    left in the reference (left camera) frame, then the translation error in m, both in the reference
    frame; ``e @ inv(cov) @ e`` is then chi-square with 6 degrees of freedom when the keypoint noise
    follows the given covariances. All NaN without covariances, with a robust loss, when the solve
    did not converge, or when the problem is rank-deficient (docs/solver.md, "Pose covariance").
    """

    R: np.ndarray
    t: np.ndarray
    cost: float
    rms_px: np.ndarray
    iterations: int
    converged: bool
    views_used: np.ndarray
    init: str
    view_scores: np.ndarray
    cov: np.ndarray


class PnPBatchResult(NamedTuple):
    """Stacked results of B stereo problems (see PnPResult for the meaning of each field).

    R (B, 3, 3), t (B, 3), cost (B,), rms_px (B, 2), iterations (B,), converged (B,) bool,
    views_used (B, 2) bool, view_scores (B, 2), cov (B, 6, 6), error (B,) str: empty where the problem
    was solved, else the message a single solve would have raised (the row's numbers are then
    NaN / False / 0). One bad problem never stops the batch.
    """

    R: np.ndarray
    t: np.ndarray
    cost: np.ndarray
    rms_px: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    views_used: np.ndarray
    error: np.ndarray
    view_scores: np.ndarray
    cov: np.ndarray


# The solver returns its results in these classes, filled field by field by name.
_mvpnp.set_result_classes(PnPResult, PnPBatchResult)


def _check_pose_init(init, initial_pose):
    # The names themselves are checked in C++ against its table; this pairing is checked here.
    if initial_pose is not None and isinstance(init, str) and init in INITS and init != "given":
        raise ValueError(f"initial_pose: only used with init='given' or init=None, not init={init!r}")


def _options(weighting, init, reject_ratio, loss, loss_scale_px, initial_pose, max_iterations) -> _mvpnp.PnPOptions:
    """The options of one solve as the solver takes them: numbers and the pose converted here, the
    option names then in C++ (each error names its argument; value ranges are checked by the solve)."""
    return _mvpnp.PnPOptions(
        weighting=weighting, init=init, reject_ratio=as_number(reject_ratio, "reject_ratio"), loss=loss,
        loss_scale_px=as_number(loss_scale_px, "loss_scale_px"), initial_pose=pose_matrix(initial_pose),
        max_iterations=as_iterations(max_iterations),
    )


def stereo_rig(baseline: float) -> list[np.ndarray]:
    """T_cam_ref of a rectified horizontal stereo rig: [I, [I | (-baseline, 0, 0)]], two (4, 4).

    baseline: m, > 0. The left camera is the reference.
    """
    b = as_number(baseline, "baseline")
    if not (math.isfinite(b) and b > 0.0):
        raise ValueError(f"baseline: must be finite and > 0 m, got {baseline!r}")
    return [np.eye(4), stereo_right_transform(b)]


def solve_multiview_pnp(
    object_points,
    points: Sequence,
    K,
    T_cam_ref: Sequence,
    cov: Sequence | None = None,
    *,
    valid: Sequence | None = None,
    weighting: str = _DEFAULTS.weighting,
    init: str | None = None,
    reject_ratio: float = _DEFAULTS.reject_ratio,
    loss: str = _DEFAULTS.loss,
    loss_scale_px: float = _DEFAULTS.loss_scale_px,
    initial_pose=None,
    max_iterations: int = _DEFAULTS.max_iterations,
) -> PnPResult:
    """Joint PnP over V calibrated views (thesis Eq. 3.2 generalised to N cameras).

    Args:
        object_points: (N, 3) model keypoints, m (N >= 4).
        points: list of V arrays (N, 2), the keypoints detected in each view, px.
        K: (3, 3) intrinsics shared by all views, or a list of V (3, 3).
        T_cam_ref: list of V (4, 4) extrinsics, camera_v <- reference (use I for the reference).
        cov: None, or a list of V arrays (N, 2, 2) of keypoint covariances, px^2 (symmetric,
            positive definite where valid).
        valid: None (all usable) or a list of V (N,) bool, or numbers 0 / 1 (entries may be None); False
            marks a keypoint unusable in that view, its point / covariance may then hold anything, even NaN.
        weighting: "mahalanobis" (default), "none" or "inverse_cov" (see the module docstring).
        init: None picks "given" when initial_pose is set, else "lowest_variance" with covariances,
            else "epnp". "lowest_variance": P3P on every triple of the 4 lowest-variance keypoints of
            the best view (lowest score = sum of those 4 traces), the candidate with the lowest
            weighted cost over all observations kept; "epnp": EPnP on all valid keypoints of the
            best view (the view with the most keypoints without covariances); "triangulate": two
            rectified views, disparity -> depth, then Kabsch; "given": initial_pose.
        reject_ratio: with covariances, the worst view is dropped when its score exceeds
            reject_ratio times the best view's (thesis 3.1.1); >= 1, ``math.inf`` disables.
        loss: robust loss "none", "huber" or "cauchy", applied per keypoint to the squared
            weighted residual.
        loss_scale_px: the loss scale, in units of the weighted residual (px for weighting="none",
            standard deviations for "mahalanobis").
        initial_pose: (R, t) or a (4, 4) matrix, the starting pose in the reference frame.
        max_iterations: at most this many Levenberg-Marquardt steps, 1 ..
            ``MAX_ITERATIONS_LIMIT`` (10^6).

    Returns:
        PnPResult. A solve that hits the iteration limit or fails returns ``converged=False``.

    Raises:
        ValueError naming the argument: non-finite values, complex / bool / object arrays, fewer
        than 4 usable keypoints, a non-symmetric or non-positive-definite covariance, mismatched
        shapes, bad options (a bool or string baseline, max_iterations outside [1, 10^6], an integer
        that does not fit), a mask holding anything but bools or 0 / 1, a non-rigid initial_pose or
        T_cam_ref, object points on one line, image keypoints that coincide (spread < 0.1 px) or lie
        on one line in every view, no usable view.
    """
    _check_pose_init(init, initial_pose)
    if not isinstance(points, (list, tuple)):
        raise ValueError("points: expected a list of (N, 2) arrays, one per view")
    if not isinstance(T_cam_ref, (list, tuple)):
        raise ValueError("T_cam_ref: expected a list of (4, 4) arrays, one per view")
    Ks = list(K) if isinstance(K, (list, tuple)) else [K] * len(points)
    check_real(object_points, "object_points")
    check_real_list(list(points), "points")
    check_real_list(Ks, "K")
    check_real_list(list(T_cam_ref), "T_cam_ref")
    if cov is not None:
        check_real_list(list(cov), "cov", allow_none=True)
    for v, T in enumerate(T_cam_ref):
        if T is not None:
            try:
                Tv = np.asarray(T, np.float64)
            except (TypeError, ValueError):
                continue
            if Tv.shape == (4, 4):
                check_rigid(Tv, f"T_cam_ref[{v}]")
    return _mvpnp.solve(
        object_points, list(points), Ks, list(T_cam_ref),
        cov=None if cov is None else list(cov), valid=None if valid is None else list(valid),
        options=_options(weighting, init, reject_ratio, loss, loss_scale_px, initial_pose, max_iterations),
    )


def solve_stereo_pnp(
    object_points,
    left_points,
    right_points,
    K,
    baseline: float,
    left_cov=None,
    right_cov=None,
    *,
    left_valid=None,
    right_valid=None,
    weighting: str = _DEFAULTS.weighting,
    init: str | None = None,
    reject_ratio: float = _DEFAULTS.reject_ratio,
    loss: str = _DEFAULTS.loss,
    loss_scale_px: float = _DEFAULTS.loss_scale_px,
    initial_pose=None,
    max_iterations: int = _DEFAULTS.max_iterations,
) -> PnPResult:
    """Joint left/right PnP on a rectified horizontal stereo pair (thesis Eqs. 3.1 / 3.2).

    Args:
        object_points: (N, 3) model keypoints, m (N >= 4).
        left_points, right_points: (N, 2) keypoints in the left / right image, px.
        K: (3, 3) intrinsics shared by both cameras.
        baseline: m, > 0; the right camera sits at +baseline along the left camera's x axis, so
            u_right = u_left - fx * baseline / Z.
        left_cov, right_cov: None, or (N, 2, 2) keypoint covariances, px^2 (both or neither).
        left_valid, right_valid: None or (N,) bool; False = keypoint unusable in that view.
        weighting, init, reject_ratio, loss, loss_scale_px, initial_pose, max_iterations:
            as in ``solve_multiview_pnp``.

    Returns:
        PnPResult with the pose in the left camera; rms_px and views_used are (2,) = (left, right).

    Raises:
        ValueError naming the argument (``left_cov``, ``right_points``, ``baseline``, ...).

    Example:
        >>> res = solve_stereo_pnp(X, uv_left, uv_right, K, 0.12, cov_left, cov_right)
        >>> res.R, res.t, res.rms_px, res.converged
    """
    _check_pose_init(init, initial_pose)
    for x, nm in ((object_points, "object_points"), (left_points, "left_points"), (right_points, "right_points"),
                  (K, "K")):
        check_real(x, nm)
    check_real(left_cov, "left_cov", allow_none=True)
    check_real(right_cov, "right_cov", allow_none=True)
    return _mvpnp.solve_stereo(
        object_points, left_points, right_points, K, as_number(baseline, "baseline"),
        left_cov=left_cov, right_cov=right_cov, left_valid=left_valid, right_valid=right_valid,
        options=_options(weighting, init, reject_ratio, loss, loss_scale_px, initial_pose, max_iterations),
    )


def solve_pnp(
    object_points,
    points,
    K,
    cov=None,
    *,
    valid=None,
    weighting: str = _DEFAULTS.weighting,
    init: str | None = None,
    loss: str = _DEFAULTS.loss,
    loss_scale_px: float = _DEFAULTS.loss_scale_px,
    initial_pose=None,
    max_iterations: int = _DEFAULTS.max_iterations,
) -> PnPResult:
    """Single-view PnP, with covariances PVNet's uncertainty-driven PnP.

    Args:
        object_points: (N, 3) model keypoints, m (N >= 4).
        points: (N, 2) image keypoints, px.
        K: (3, 3) intrinsics.
        cov: None or (N, 2, 2) covariances, px^2.
        valid: None or (N,) bool.
        weighting, init ("triangulate" does not apply), loss, loss_scale_px, initial_pose,
            max_iterations: as in ``solve_multiview_pnp``.

    Returns:
        PnPResult (rms_px and views_used have one entry).

    Raises:
        ValueError naming the argument (``points``, ``cov``, ``K``, ...).
    """
    _check_pose_init(init, initial_pose)
    check_real(object_points, "object_points")
    check_real(points, "points")
    check_real(K, "K")
    check_real(cov, "cov", allow_none=True)
    # One view: nothing to reject, reject_ratio stays at its default.
    return _mvpnp.solve(
        object_points, [points], [K], [_EYE4],
        cov=None if cov is None else [cov], valid=None if valid is None else [valid], mono=True,
        options=_options(weighting, init, _DEFAULTS.reject_ratio, loss, loss_scale_px, initial_pose, max_iterations),
    )


def solve_stereo_pnp_batch(
    object_points,
    left_points,
    right_points,
    K,
    baseline,
    left_cov=None,
    right_cov=None,
    *,
    left_valid=None,
    right_valid=None,
    weighting: str = _DEFAULTS.weighting,
    init: str | None = None,
    reject_ratio: float = _DEFAULTS.reject_ratio,
    loss: str = _DEFAULTS.loss,
    loss_scale_px: float = _DEFAULTS.loss_scale_px,
    initial_pose=None,
    max_iterations: int = _DEFAULTS.max_iterations,
    n_threads: int | None = None,
) -> PnPBatchResult:
    """B independent ``solve_stereo_pnp`` problems, solved in C++ on all cores without the GIL.

    Args:
        object_points: (B, N, 3) or (N, 3) shared, m.
        left_points, right_points: (B, N, 2), px.
        K: (3, 3) shared or (B, 3, 3).
        baseline: scalar or (B,), m.
        left_cov, right_cov: None or (B, N, 2, 2), px^2.
        left_valid, right_valid: None or (B, N) bool (or numbers 0 / 1).
        initial_pose: None, (4, 4) shared or (B, 4, 4); with init=None it means init="given".
        n_threads: worker threads; None = every core.
        Other options as in ``solve_stereo_pnp``, shared by all problems.

    Returns:
        PnPBatchResult; a problem with bad input has its message in ``error[b]`` (the others are
        solved), and row b equals what ``solve_stereo_pnp`` returns for problem b.

    Raises:
        ValueError for arguments that concern the whole batch (array shapes, kinds of number, masks
        that are not bools or 0 / 1, options).
    """
    _check_pose_init(init, initial_pose)
    for x, nm in ((object_points, "object_points"), (left_points, "left_points"), (right_points, "right_points"),
                  (K, "K"), (baseline, "baseline")):
        check_real(x, nm)
    check_real(left_cov, "left_cov", allow_none=True)
    check_real(right_cov, "right_cov", allow_none=True)
    left = np.asarray(left_points, np.float64)
    if left.ndim != 3 or left.shape[2] != 2:
        raise ValueError(f"left_points: expected shape (B, N, 2), got {left.shape}")
    try:
        base = np.broadcast_to(np.asarray(baseline, np.float64), (left.shape[0],))
    except (ValueError, TypeError):
        raise ValueError(f"baseline: expected a scalar or shape ({left.shape[0]},)") from None
    T0 = None
    if initial_pose is not None:
        if isinstance(initial_pose, (tuple, list)) and len(initial_pose) == 2 and np.shape(initial_pose[0]) == (3, 3):
            T0 = pose_matrix(initial_pose)
        else:
            try:
                T0 = np.asarray(initial_pose, np.float64)
            except (TypeError, ValueError):
                raise ValueError("initial_pose: expected (R, t), a (4, 4) or a (B, 4, 4) array") from None
            if T0.ndim not in (2, 3) or T0.shape[-2:] != (4, 4):
                raise ValueError(f"initial_pose: expected (R, t), a (4, 4) or a (B, 4, 4) array, got shape {T0.shape}")
            check_real(initial_pose, "initial_pose")
            check_rigid(T0, "initial_pose")
    if n_threads is None:
        n_threads = 0
    n_threads = as_number(n_threads, "n_threads", int)
    if not 0 <= n_threads <= 4096:
        raise ValueError(f"n_threads: expected 0..4096 (0 or None = every core), got {n_threads}")
    # The starting poses go per problem, beside the shared options.
    return _mvpnp.solve_stereo_batch(
        object_points, left, right_points, K, base,
        left_cov=left_cov, right_cov=right_cov, left_valid=left_valid, right_valid=right_valid,
        initial_pose=T0, n_threads=n_threads,
        options=_options(weighting, init, reject_ratio, loss, loss_scale_px, None, max_iterations),
    )


def epnp(object_points, points, K) -> tuple[np.ndarray, np.ndarray]:
    """Classic EPnP (Lepetit et al. 2009) in C++: (N, 3) m, (N, 2) px, K (3, 3) -> R (3, 3), t (3,).

    The same algorithm as ``cv2.solvePnP(..., flags=cv2.SOLVEPNP_EPNP)``; used for initialisation.
    Raises ValueError for N < 4, non-finite input or a degenerate configuration.
    """
    for x, nm in ((object_points, "object_points"), (points, "points"), (K, "K")):
        check_real(x, nm)
    check_not_collinear(object_points, points)
    R, t = _mvpnp.epnp(object_points, points, K)
    return R, t


def p3p4(object_points, points, K) -> tuple[np.ndarray, np.ndarray]:
    """Classic PnP on exactly 4 points in C++: (4, 3) m, (4, 2) px, K (3, 3) -> R (3, 3), t (3,).

    P3P (Grunert's quartic) on each triple of points, disambiguated by the reprojection error on all
    four: the "lowest_variance" initialisation. (EPnP is unreliable with only 4 points.)
    Raises ValueError for bad shapes, non-finite input or when no solution exists.
    """
    for x, nm in ((object_points, "object_points"), (points, "points"), (K, "K")):
        check_real(x, nm)
    check_not_collinear(object_points, points)
    R, t = _mvpnp.p3p4(object_points, points, K)
    return R, t
