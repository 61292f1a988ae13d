"""The validity rule: does the evidence of a frame support the solved pose?

A prediction is valid only when the solve converged to a finite pose and, for every view the solver used, (1)
the mask holds at most ``max_mask_fraction`` of the image, and at least ``min_mask_pixels`` pixels (the
detection prior's N_min) in at least one used view whose mask is the network's own detection -- not one the
detection prior made because the network found no object pixel (:func:`own_detections`) -- and
``min_joint_mask_fraction`` of N_min in every other one (a partial mask votes keypoints as right as a whole one;
test (6) judges whether they fit), (2) the mean RANSAC inlier ratio of its voted keypoints is at least
``min_inlier_ratio``, its voted keypoints lie within one image size of the image and their median standard
deviation (the root of the covariance's trace) is at most ``max_keypoint_std_fraction`` of the image's larger
side -- votes that agree on nothing place keypoints thousands of pixels away with covariances larger than the
image, and such covariances would let the reprojection test pass anything -- (3) no keypoint lies behind the camera, (4) where the network's training
depths are known (the checkpoint's ``depth_range_m``), the pose lies within them widened by ``depth_margin``,
(5) where the model's outline is known (the checkpoint's ``hull_points_3d``), the mask of at least one used
view overlaps the model's outline projected at the pose by an IoU of at least ``min_silhouette_iou`` (one: the
mask of another view may be partial while its keypoints are right), and (6) over all used observations the
whitened reprojection residuals of the pose, ``sum r^T Sigma^-1 r`` (Sigma the keypoint covariance), do not
exceed the ``chi2_quantile`` quantile of chi^2(2N), N the number of keypoint observations used: what the
residuals of the true pose stay below with that probability when the covariances are right.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["ValidityRule", "evidence_error", "view_support_error", "whitened_residuals", "chi2_quantile",
           "MIN_INLIER_RATIO", "MAX_MASK_FRACTION", "MAX_KEYPOINT_STD_FRACTION", "CHI2_QUANTILE",
           "VIEWS_AGREE_FRACTION", "DEPTH_MARGIN",
           "MIN_SILHOUETTE_IOU", "JOINT_MASK_FRACTION", "silhouette_iou", "joint_mask_floor", "own_detections"]

# A field of random directions gives a RANSAC winner about 0.05-0.15 of the pixels (a 8 degree cone of
# 180); a trained network 0.4-1.
MIN_INLIER_RATIO = 0.2
MAX_MASK_FRACTION = 0.5  # a mask over most of the image is no single object on a table
# the used views of a trained network: median keypoint std 3-7 px on 640x360 images; garbage: 3000-16000 px
MAX_KEYPOINT_STD_FRACTION = 0.1
CHI2_QUANTILE = 0.999  # the reprojection test: 99.9 % quantile of chi^2(2N)
VIEWS_AGREE_FRACTION = 0.5  # two single-view poses farther apart than this times the object's size disagree
# a pose nearer or farther than the depths the network was trained at, by more than this factor, is not what it
# learnt to see: a focal length twice too long puts a true pose at twice its depth, a false detection anywhere
DEPTH_MARGIN = 1.1
# the mask against the model's outline at the pose (IoU of the mask and the projected model hull)
MIN_SILHOUETTE_IOU = 0.45  # chosen on fresh scenes of a seed no table reports (31337): right poses 0.49-0.7
# a view beside one whose mask holds N_min may hold this share of it: on fresh scenes partial masks of 100-370 px
# (N_min 375) voted keypoints 1-4 px off, and the view left out cost the frame its depth (64-100 mm off)
JOINT_MASK_FRACTION = 0.25


class ValidityRule(NamedTuple):
    """The thresholds of the rule (module docstring); ``chi2_quantile=False`` switches test (4) off."""
    min_mask_pixels: int = 50
    max_mask_fraction: float = MAX_MASK_FRACTION
    min_inlier_ratio: float = MIN_INLIER_RATIO
    chi2_quantile: float | bool = CHI2_QUANTILE
    max_keypoint_std_fraction: float = MAX_KEYPOINT_STD_FRACTION
    views_agree_fraction: float = VIEWS_AGREE_FRACTION
    depth_range_m: tuple | None = None  # (near, far) m the network was trained at; None: not tested
    depth_margin: float = DEPTH_MARGIN
    min_silhouette_iou: float = MIN_SILHOUETTE_IOU
    min_joint_mask_fraction: float = JOINT_MASK_FRACTION


def joint_mask_floor(rule: ValidityRule) -> int:
    """The fewest mask pixels of a view used beside another whose mask holds ``rule.min_mask_pixels``."""
    return max(1, math.ceil(rule.min_joint_mask_fraction * rule.min_mask_pixels))


def own_detections(mask_scores) -> np.ndarray | None:
    """(V,) bool: whether each view's mask is the network's own detection, from the mean object probability of
    the segmentation over each mask (V,) (``PosePrediction.mask_score``; None -> None: not known). The network's
    mask holds only pixels it calls object (probability > 0.5); the detection prior fills a mask only where that
    one is empty, with pixels the network called background, so its mean stays at or below 0.5. On the demo's
    calibration frames 4 of the 5 otherwise valid poses that used such a mask were 266-862 mm off (ADD-S): the
    prior's pixels make a prediction, not the evidence for one."""
    return None if mask_scores is None else np.asarray(mask_scores, np.float64) > 0.5


def chi2_quantile(q: float, dof: int) -> float:
    """The ``q`` quantile of chi^2(dof) (Wilson-Hilferty; for q <= 0.999 the relative error is below 1.5 % at
    dof = 4 and below 0.15 % from dof = 36, the 18 keypoint observations of a stereo frame)."""
    from statistics import NormalDist
    k = float(dof)
    z = NormalDist().inv_cdf(float(q))
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


def view_support_error(mask: np.ndarray, keypoint_valid: np.ndarray, rule: ValidityRule,
                       inlier_ratio: np.ndarray | None = None, name: str = "left", keypoints_px: np.ndarray | None = None,
                       keypoint_cov_px2: np.ndarray | None = None, min_mask_pixels: int | None = None) -> str | None:
    """Tests (1) and (2) of one view, which need no pose: why its mask (H, W) or its voting support (the
    RANSAC inlier ratios (N,) of its valid keypoints, the keypoints (N, 2) px and their covariances
    (N, 2, 2) px^2; each None: not tested) rule it out, or None. min_mask_pixels: the fewest mask pixels
    (None: ``rule.min_mask_pixels``; :func:`joint_mask_floor` for a view used beside another)."""
    kv = keypoint_valid.astype(bool)
    H, W = mask.shape
    area = int(mask.sum())
    total = mask.size
    least = rule.min_mask_pixels if min_mask_pixels is None else int(min_mask_pixels)
    if area < least:
        what = (f"the detection prior's {least}" if least == rule.min_mask_pixels else
                f"the {least} a view used beside another needs")
        return f"view {name}: mask of {area} px, fewer than {what}"
    if area > rule.max_mask_fraction * total:
        return (f"view {name}: mask covers {area / total:.0%} of the image (> "
                f"{rule.max_mask_fraction:.0%}): no single object")
    if inlier_ratio is not None:
        support = float(np.mean(inlier_ratio[kv]))
        if support < rule.min_inlier_ratio:
            return (f"view {name}: mean voting inlier ratio {support:.2f} < {rule.min_inlier_ratio:.2f} "
                    f"(the vector field does not agree on the keypoints)")
    if keypoints_px is not None and kv.any():
        u, v = keypoints_px[kv, 0], keypoints_px[kv, 1]
        if np.any((u < -W) | (u > 2 * W) | (v < -H) | (v > 2 * H)):
            return f"view {name}: voted keypoints more than an image size outside the {W}x{H} image"
    if keypoint_cov_px2 is not None and kv.any():
        std = float(np.sqrt(max(np.median(np.trace(keypoint_cov_px2[kv], axis1=-2, axis2=-1)), 0.0)))
        if not std <= rule.max_keypoint_std_fraction * max(H, W):
            return (f"view {name}: median keypoint standard deviation {std:.0f} px > "
                    f"{rule.max_keypoint_std_fraction:.0%} of the image (the votes agree on nothing)")
    return None


def whitened_residuals(R: np.ndarray, t: np.ndarray, keypoints_3d: np.ndarray, K: np.ndarray, T_cam_ref: np.ndarray,
                       keypoints_px: np.ndarray, keypoint_cov_px2: np.ndarray, keypoint_valid: np.ndarray) -> np.ndarray:
    """r^T Sigma^-1 r (M,) of one view's valid keypoints at the pose (R, t); inf for a keypoint behind the
    camera. K: (3, 3), T_cam_ref: (4, 4), keypoints_px: (N, 2), keypoint_cov_px2: (N, 2, 2), keypoint_valid:
    (N,). LinAlgError for a singular covariance."""
    kv = keypoint_valid.astype(bool)
    x = (T_cam_ref[:3, :3] @ (keypoints_3d @ R.T + t).T).T + T_cam_ref[:3, 3]
    if np.any(x[kv, 2] <= 0):
        return np.full(int(kv.sum()), np.inf)
    uv = (x @ K.T)[:, :2] / (x @ K.T)[:, 2:]
    r = (uv - keypoints_px)[kv]
    return np.einsum("ni,nij,nj->n", r, np.linalg.inv(keypoint_cov_px2[kv]), r)


def silhouette_iou(R: np.ndarray, t: np.ndarray, hull_points_3d: np.ndarray, K: np.ndarray, T_cam_ref: np.ndarray,
                   mask: np.ndarray) -> float:
    """IoU of ``mask`` (H, W) bool and the model's outline at the pose (R, t): the convex hull of its hull
    points (M, 3), projected with K (3, 3) through T_cam_ref (4, 4). 0 when the model is behind the camera."""
    import cv2

    x = (T_cam_ref[:3, :3] @ (hull_points_3d @ R.T + t).T).T + T_cam_ref[:3, 3]
    if np.any(x[:, 2] <= 1e-6):
        return 0.0
    uv = (x @ K.T)[:, :2] / (x @ K.T)[:, 2:]
    H, W = mask.shape
    if not np.all(np.abs(uv) < 4 * max(H, W)):  # far outside: no overlap to speak of, and int32-safe
        return 0.0
    outline = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(outline, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    outline = outline.astype(bool)
    union = int((outline | mask).sum())
    return float((outline & mask).sum()) / union if union else 0.0


def evidence_error(R: np.ndarray, t: np.ndarray, *, keypoints_3d: np.ndarray, K: np.ndarray, T_cam_ref: Sequence,
                   keypoints_px: np.ndarray, keypoint_cov_px2: np.ndarray, keypoint_valid: np.ndarray,
                   masks: np.ndarray, views_used: np.ndarray, rule: ValidityRule,
                   inlier_ratio: np.ndarray | None = None, view_names: Sequence[str] | None = None,
                   hull_points_3d: np.ndarray | None = None, own_detection: np.ndarray | None = None) -> str | None:
    """Why the evidence does not support the pose (R, t) under ``rule``, or None when it does.

    R: (3, 3), t: (3,) m, the object in the reference camera. keypoints_3d: (N, 3) m. K: (V, 3, 3).
    T_cam_ref: V (4, 4) camera <- reference transforms. keypoints_px: (V, N, 2); keypoint_cov_px2:
    (V, N, 2, 2); keypoint_valid: (V, N) bool; masks: (V, H, W) bool; views_used: (V,) bool, the views
    the solver kept (only they are tested); inlier_ratio: (V, N) RANSAC inlier ratios (None: test (2) is
    skipped); view_names: how messages name the views (default "left", "right", "camera 2", ...);
    hull_points_3d: (M, 3) the model's outline points (None: test (5) is skipped); own_detection: (V,) bool,
    the views whose mask is the network's own detection (:func:`own_detections`; None: every view's).
    """
    V = len(T_cam_ref)
    names = view_names or ("left", "right", *(f"camera {v}" for v in range(2, V)))[:V]
    if rule.depth_range_m is not None:
        near, far = rule.depth_range_m[0] / rule.depth_margin, rule.depth_range_m[1] * rule.depth_margin
        if not near <= float(t[2]) <= far:
            return (f"the pose's depth {float(t[2]):.2f} m lies outside the depths the network was trained at "
                    f"({rule.depth_range_m[0]:.2f}-{rule.depth_range_m[1]:.2f} m, x/÷ {rule.depth_margin:g})")
    stat, n_obs = 0.0, 0
    outline_iou = {}
    used = np.flatnonzero(views_used)
    own = [v for v in used if own_detection is None or own_detection[v]]
    if len(used) and not own:
        return ("no used view's mask is the network's own detection: the detection prior made every one (the "
                "network found no object pixel)")
    largest = max(own, key=lambda v: int(masks[v].sum()), default=None)
    for v in used:
        error = view_support_error(masks[v], keypoint_valid[v], rule,
                                   None if inlier_ratio is None else inlier_ratio[v], names[v], keypoints_px[v],
                                   keypoint_cov_px2[v], None if v == largest else joint_mask_floor(rule))
        if error is not None:
            return error
        try:
            d2 = whitened_residuals(R, t, keypoints_3d, K[v], T_cam_ref[v], keypoints_px[v], keypoint_cov_px2[v],
                                    keypoint_valid[v])
        except np.linalg.LinAlgError:
            return f"view {names[v]}: a singular keypoint covariance"
        if np.isinf(d2).any():
            return f"view {names[v]}: a keypoint lies behind the camera"
        if hull_points_3d is not None and rule.min_silhouette_iou:
            outline_iou[names[v]] = silhouette_iou(R, t, hull_points_3d, K[v], T_cam_ref[v], masks[v])
        stat += float(d2.sum())
        n_obs += len(d2)
    # one view whose mask fits the outline is enough: the mask of another may be partial, its keypoints right
    if outline_iou and max(outline_iou.values()) < rule.min_silhouette_iou:
        best = max(outline_iou, key=outline_iou.get)
        return (f"view {best}: the mask and the model's outline at the pose overlap by IoU {outline_iou[best]:.2f} < "
                f"{rule.min_silhouette_iou:g}, and no used view's more (the masks are not this object at this pose)")
    if rule.chi2_quantile is not False and n_obs:
        bound = chi2_quantile(float(rule.chi2_quantile), 2 * n_obs)
        if not stat <= bound:
            return (f"reprojection test failed: sum of whitened squared residuals {stat:.3g} > {bound:.3g} (the "
                    f"{float(rule.chi2_quantile):.1%} quantile of chi^2({2 * n_obs}))")
    return None
