"""The pose of one frame from its voted keypoints: the joint PnP over the views whose evidence supports it,
with evidence-driven view rejection (``Predictor``, "View rejection"), and the ``PosePrediction`` it gives."""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from typing import Any, NamedTuple, Sequence

import numpy as np

from .validity import (ValidityRule, evidence_error, joint_mask_floor, own_detections, view_support_error,
                       whitened_residuals)

__all__ = ["PosePrediction", "FrameSetup", "solve_frame", "solve_views", "view_subsets", "view_scores",
           "partial_disagreement"]


class FrameSetup(NamedTuple):
    """What the solve of a frame needs of its predictor: the model keypoints (K, 3) m, the intrinsics
    (V, 3, 3) and camera <- reference transforms (V of (4, 4)) of the views, the solver's keyword
    arguments, the validity rule, the views' names in messages and the model's outline points (M, 3) (None:
    the rule's outline test is skipped)."""
    keypoints_3d: np.ndarray
    K: np.ndarray
    T_cam_ref: Sequence
    pnp_kwargs: dict
    rule: ValidityRule
    view_names: Sequence[str]
    hull_points_3d: np.ndarray | None = None


@dataclass
class PosePrediction:
    """Pose of the object in one image (pair).

    R: (3, 3), t: (3,) m, the object in the left camera (``x = R X + t``); see ``valid``.
    valid: the evidence supports the pose (see ``Predictor``, "Validity"): a converged solve whose every
        used view has a plausible mask and enough voting support, and whose reprojection passes the
        chi-square test against the keypoint covariances. False: R, t are NaN, or the solved pose kept
        for inspection (never an identity pose), and ``error`` says why.
    keypoints_px: (V, K, 2) voted keypoints per view (V = 1 for mono, 2 for a pair, the rig's cameras in
        the order of ``T_cam_ref`` for "parallel" with a rig), px.
    keypoint_cov_px2: (V, K, 2, 2) their covariances (Eq. 2.4 plus ``cov_floor_px2``, times
        ``keypoint_cov_scale``), px^2.
    keypoint_valid: (V, K) bool, keypoints voting could place.
    masks: (V, H, W) bool object masks after the priors.
    view_scores: (V,) the solver's view scores (``PnPResult.view_scores``: sum of the traces of each view's
        4 lowest-variance keypoints, px^2; inf with < 4 valid keypoints).
    views_used: (V,) bool, views the solver kept.
    pnp: the solver's ``PnPResult`` (None when it did not run).
    timings_ms: "network", "voting", "priors", "pnp", "total" (batch stages shared evenly by its images).
    error: why ``valid`` is False, else None.
    pose_cov: (6, 6) the solver's pose covariance ``PnPResult.cov`` (rotation error in rad on the left in the
        left camera frame, then translation in m; NaN where the solver gives none), None when it did not run.
    view_errors: (V,) why each view the pose does not use was left out (its mask, its voting support, its
        disagreement with the other views, or the solver's variance test), None for the views it uses.
    confidence: in [0, 1], the calibrated probability that the pose is within 2 cm (ADD(-S)) of the truth
        (:mod:`mvpvnet.predict.confidence`; 0 when not valid); None when the predictor has no calibration.
    keypoint_inlier_ratio: (V, K) the RANSAC inlier ratio of each voted keypoint (None: not given).
    mask_score: (V,) the mean foreground probability of the segmentation over each view's mask (None: not given).
    """

    R: np.ndarray
    t: np.ndarray
    valid: bool
    keypoints_px: np.ndarray
    keypoint_cov_px2: np.ndarray
    keypoint_valid: np.ndarray
    masks: np.ndarray
    view_scores: np.ndarray
    views_used: np.ndarray
    pnp: Any = None
    timings_ms: dict = field(default_factory=dict)
    error: str | None = None
    pose_cov: np.ndarray | None = None
    view_errors: list = field(default_factory=list)
    confidence: float | None = None
    keypoint_inlier_ratio: np.ndarray | None = None
    mask_score: np.ndarray | None = None


def view_subsets(views: list, scores: np.ndarray, exhaustive_up_to: int = 4):
    """The sets of views to solve from, in order of preference: more views first, then those holding the
    reference camera (view 0, the camera of the pose and of Mono: a frame Mono solves is never lost), then the
    lower summed view score (the less variance). Every subset for up to ``exhaustive_up_to`` views; beyond,
    the views dropped one at a time from the worst score down, then each view alone."""
    n = len(views)
    if n <= exhaustive_up_to:
        for size in range(n, 0, -1):
            yield from (list(c) for c in sorted(combinations(views, size),
                                                key=lambda c: (0 not in c, float(sum(scores[list(c)])))))
        return
    order = sorted(views, key=lambda v: float(scores[v]))
    for size in range(n, 1, -1):
        yield order[:size]
    yield from ([v] for v in sorted(order, key=lambda v: v != 0))


def view_scores(cov: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(V,) sum of the 4 smallest covariance traces among valid keypoints; inf with fewer than 4."""
    tr = np.where(valid, np.trace(cov, axis1=-2, axis2=-1), np.inf)
    tr = np.sort(tr, axis=-1)[..., :4]
    return np.where(np.isfinite(tr).all(-1), tr.sum(-1), np.inf)


def solve_frame(setup: FrameSetup, mean, cov, kvalid, masks, ratios=None, mask_scores=None) -> PosePrediction:
    """The pose of one frame from the views whose evidence supports it (``Predictor``, "View rejection").

    mean: (V, K, 2) voted keypoints px; cov: (V, K, 2, 2) px^2; kvalid: (V, K) bool; masks: (V, H, W) bool;
    ratios: (V, K) RANSAC inlier ratios (None: the voting-support test is skipped); mask_scores: (V,) the mean
    object probability over each mask (None: every mask counts as the network's own detection).
    """
    V = len(setup.T_cam_ref)
    names = setup.view_names
    scores = view_scores(cov, kvalid)
    usable = [v for v in range(V) if kvalid[v].sum() >= 4]
    if not usable:
        return PosePrediction(np.full((3, 3), np.nan), np.full(3, np.nan), False, keypoints_px=mean,
                              keypoint_cov_px2=cov, keypoint_valid=kvalid, masks=masks, view_scores=scores,
                              views_used=np.zeros(V, bool), pnp=None, error="no view with 4 or more voted keypoints",
                              view_errors=[f"view {n}: fewer than 4 voted keypoints" for n in names])
    view_errors = [None if v in usable else f"view {names[v]}: fewer than 4 voted keypoints" for v in range(V)]
    own = own_detections(mask_scores)
    for v in usable:
        view_errors[v] = view_support_error(masks[v], kvalid[v], setup.rule,
                                            None if ratios is None else ratios[v], names[v], mean[v], cov[v])
        if view_errors[v] is None and own is not None and not own[v]:  # it joins views that pass, as partial ones do
            view_errors[v] = f"view {names[v]}: the detection prior made its mask (the network found no object pixel)"
    supported = [v for v in usable if view_errors[v] is None]
    # a partial mask (below N_min, above the joint floor) joins views that pass, never stands alone
    partial = [v for v in usable if view_errors[v] is not None and view_support_error(
        masks[v], kvalid[v], setup.rule, None if ratios is None else ratios[v], names[v], mean[v], cov[v],
        joint_mask_floor(setup.rule)) is None]
    solved = {}

    def solve(views):  # each set of views solved once (the disagreement test asks for single views again)
        key = tuple(views)
        if key not in solved:
            solved[key] = solve_views(setup, list(views), mean, cov, kvalid, masks, ratios, scores, own)
        return solved[key]

    first = None
    for views in view_subsets(sorted(supported + partial), scores):
        if not set(views) & set(supported):
            continue
        pred = solve(views)
        if pred.valid:
            odd = partial_disagreement(setup, pred, partial, solve)
            if odd is None:
                break
            view_errors[odd[0]] = f"view {names[odd[0]]}: left out: its partial mask {odd[1]}"
            pred.valid, pred.error = False, view_errors[odd[0]]
        first = first or pred
    else:  # no subset of views gives a supported pose: the solve of them all, kept for inspection
        pred = first if first is not None else solve(usable)
    if pred.valid:
        pred, disagree = settle_disagreement(setup, pred, supported, solve)
        for w, why in disagree:
            view_errors[w] = f"view {names[w]}: left out: it {why}"
    pred.view_errors = left_out_reasons(setup, pred, view_errors, mean, cov, kvalid)
    return pred


def object_diameter(keypoints_3d: np.ndarray) -> float:
    """The largest distance between two model keypoints (K, 3), m."""
    d = keypoints_3d[:, None, :] - keypoints_3d[None, :, :]
    return float(np.sqrt((d ** 2).sum(-1)).max())


def lateral_distance(t: np.ndarray, t_ref: np.ndarray) -> float:
    """The distance (m) of the point ``t`` (3,) from the line of sight through ``t_ref`` (3,)."""
    ray = t_ref / np.linalg.norm(t_ref)
    return float(np.linalg.norm(t - (t @ ray) * ray))


def partial_disagreement(setup: FrameSetup, pred: PosePrediction, partial, solve) -> tuple | None:
    """(view, why) for a used view with a partial mask whose keypoints alone place the object elsewhere across
    the line of sight (:func:`lateral_distance`, farther than ``views_agree_fraction`` of the object's size) than
    the other used views do -- a partial detection of something else, whose wide covariances the reprojection
    test would let pass -- or None when every one agrees. ``solve``: views -> their ``PosePrediction``."""
    tol = setup.rule.views_agree_fraction * object_diameter(setup.keypoints_3d)
    used = [int(v) for v in np.flatnonzero(pred.views_used)]
    for w in (v for v in used if v in partial):
        alone, others = solve([w]), solve([v for v in used if v != w])
        if not (np.all(np.isfinite(alone.t)) and np.all(np.isfinite(others.t))):
            return w, "gives no pose of its own to compare with the other views'"
        dist = lateral_distance(alone.t, others.t)
        if dist > tol:
            return w, f"places the object {dist * 1e3:.0f} mm across the line of sight from the other views' pose"
    return None


def settle_disagreement(setup: FrameSetup, pred: PosePrediction, supported, solve) -> tuple[PosePrediction, list]:
    """(the frame's pose, [(view, why)] for the views that support, alone, another pose than it); ``solve``:
    views -> their ``PosePrediction`` (:func:`solve_views`).

    Two sets of views that each support a pose of their own (a right image of another scene, a false
    detection that votes consistently) leave nothing to say which one is right: the pose of the set that
    holds the reference camera is kept -- what Mono gives -- also when the solver's own variance test had
    dropped the reference camera from ``pred``; without the reference camera among them, the frame is
    invalid. The poses are compared across the line of sight (:func:`lateral_distance`), where one view
    places an object well, not in depth, where it does not; closer than ``views_agree_fraction`` of the
    object's diameter (the keypoints' extent), they count as one."""
    tol = setup.rule.views_agree_fraction * object_diameter(setup.keypoints_3d)
    names = setup.view_names
    used = ", ".join(names[v] for v in np.flatnonzero(pred.views_used))
    found = {}  # view -> (its pose alone, the distance)
    for w in supported:
        alone = None if pred.views_used[w] else solve([w])
        dist = lateral_distance(alone.t, pred.t) if alone is not None and alone.valid else 0.0
        if dist > tol:
            found[w] = (alone, dist)
    if not found:
        return pred, []

    def why(dist, other, supports="supports alone"):
        return f"{supports} a pose {dist * 1e3:.0f} mm across the line of sight from that of {other}"

    if pred.views_used[0]:
        return pred, [(w, why(d, f"view(s) {used}")) for w, (_, d) in found.items()]
    if 0 in found:
        reference, dist = found[0]
        return reference, [(v, why(dist, f"the reference camera {names[0]}", "supports"))
                           for v in np.flatnonzero(pred.views_used)]
    w, (_, dist) = next(iter(found.items()))
    pred.valid = False
    pred.error = f"the views disagree: view {names[w]} {why(dist, f'view(s) {used}')}"
    return pred, [(w, why(dist, f"view(s) {used}"))]


def left_out_reasons(setup: FrameSetup, pred, view_errors, mean, cov, kvalid) -> list:
    """Why each view the pose does not use was left out (None for the views it uses)."""
    names = setup.view_names
    out = list(view_errors)
    for v in range(len(setup.T_cam_ref)):
        if pred.views_used[v]:
            out[v] = None
        elif out[v] is None:
            why = "the solver's variance test rejected it"
            if pred.valid:
                try:
                    d2 = whitened_residuals(pred.R, pred.t, setup.keypoints_3d, setup.K[v], setup.T_cam_ref[v],
                                            mean[v], cov[v], kvalid[v])
                    why = (f"its keypoints do not fit the pose of the other views (mean whitened squared "
                           f"residual {float(np.mean(d2)):.3g})")
                except np.linalg.LinAlgError:
                    why = "a singular keypoint covariance"
            out[v] = f"view {names[v]}: left out: {why}"
    return out

def solve_views(setup: FrameSetup, views, mean, cov, kvalid, masks, ratios, scores, own=None) -> PosePrediction:
    """Solve the joint PnP over ``views`` (indices into the rig) and test the evidence of the views used
    (``own``: (V,) bool, the views whose mask is the network's own detection; None: all)."""
    from ..pnp.api import solve_multiview_pnp  # the compiled solver loads on first use

    V = len(setup.T_cam_ref)
    nan_R, nan_t = np.full((3, 3), np.nan), np.full(3, np.nan)
    common = dict(keypoints_px=mean, keypoint_cov_px2=cov, keypoint_valid=kvalid, masks=masks, view_scores=scores)
    try:
        res = solve_multiview_pnp(
            setup.keypoints_3d,
            [mean[v] for v in views],
            [setup.K[v] for v in views],
            [setup.T_cam_ref[v] for v in views],
            [cov[v] for v in views],
            valid=[kvalid[v] for v in views],
            **setup.pnp_kwargs,
        )
    except ValueError as e:  # degenerate keypoints; the solver validates before Ceres runs
        return PosePrediction(nan_R, nan_t, False, views_used=np.zeros(V, bool), pnp=None,
                              error=f"PnP: {e}", **common)
    solver_scores = getattr(res, "view_scores", None)
    if solver_scores is not None and not np.all(np.isnan(np.asarray(solver_scores, float))):
        scores = scores.copy()
        scores[views] = np.asarray(solver_scores, np.float64)
        common["view_scores"] = scores
    used = np.zeros(V, bool)
    used[views] = np.asarray(res.views_used, bool)
    R, t = np.asarray(res.R, np.float64), np.asarray(res.t, np.float64).reshape(3)
    finite = bool(np.all(np.isfinite(R)) and np.all(np.isfinite(t)))
    ok = finite and bool(res.converged)
    error = None if ok else ("PnP returned a non-finite pose" if not finite else
                             "PnP did not converge (iteration limit, a keypoint behind a camera, or a pose at infinity)")
    if ok:
        error = evidence_error(R, t, keypoints_3d=setup.keypoints_3d, K=setup.K, T_cam_ref=setup.T_cam_ref,
                               keypoints_px=mean, keypoint_cov_px2=cov, keypoint_valid=kvalid, masks=masks,
                               views_used=used, rule=setup.rule, inlier_ratio=ratios,
                               view_names=setup.view_names, hull_points_3d=setup.hull_points_3d, own_detection=own)
        ok = error is None
    # a pose that did not converge or that the evidence does not support is kept for inspection
    return PosePrediction(R if finite else nan_R, t if finite else nan_t, ok, views_used=used, pnp=res,
                          error=error, pose_cov=np.asarray(res.cov, np.float64), **common)
