"""Per-sample records and test-set summaries of thesis §4.2 / §4.4, pure numpy.

Which point set gives which number (see :func:`evaluate_pose`):

- ``points`` (the network keypoints, as the thesis did): P2D, ADD(-S), < 2 cm, AUC and MAE.
- ``labelled_points`` (TOD's own keypoints): KeyPose's keypoint metrics, MAE, share of keypoints
  under 2 cm and AUC, so numbers sit beside the KeyPose paper's.
- ``model_points`` (the model's vertices): the standard (LINEMOD-style) ADD(-S) accuracy.

5 cm 5° compares full rotations, so for the symmetric objects the canonical spin about the axis
(see mvpvnet.data.tod) counts, as in the thesis.

A sample is a failed detection when its pose is missing or its MAE exceeds 1 m (thesis §4.4): it is
excluded from every average of :func:`summarize` and counted in ``Summary.n_failed``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable, Sequence

import numpy as np

from .errors import (add_error_m, adds_error_m, auc, check_points, check_rotation, check_translation, mask_iou,
                     projection_error_px, rotation_error_deg, translation_error_m)

__all__ = [
    "PoseRecord",
    "Summary",
    "evaluate_pose",
    "summarize",
    "summary_values",
    "is_failed",
    "FAILURE_MAE_M",
]

# ------------------------------------------------------------------------------------ one sample
@dataclass(frozen=True)
class PoseRecord:
    """Per-sample numbers (metres, pixels, degrees); errors are inf when the pose is missing.

    p2d_px: mean 2D error of ``points`` in the image of ``K``. mae_m: ADD of ``points`` (plain mean
    3D distance, the thesis's per-sample MAE). add_s_m: ADD-S of ``points`` if ``symmetric`` else
    ADD. model_add_s_m: ADD(-S) of the model vertices. labelled_errors_m: (M,) per labelled keypoint
    (NaN where unlabelled). mask_iou_*: IoU of predicted and true masks (None when not given).
    keypoint_px_*: (K,) image distance of each voted keypoint from the true projection, px of the
    dataset's image (NaN where voting placed none; None when not given) -- the voting stage's own error.
    mask_iou_extra: IoU per camera beyond the pair (a rig's third camera on), None when not evaluated.
    """
    detected: bool
    p2d_px: float
    mae_m: float
    add_s_m: float
    rotation_deg: float
    translation_m: float
    diameter_m: float
    symmetric: bool
    model_add_s_m: float | None = None
    labelled_errors_m: np.ndarray | None = None
    mask_iou_left: float | None = None
    mask_iou_right: float | None = None
    keypoint_px_left: np.ndarray | None = None
    keypoint_px_right: np.ndarray | None = None
    mask_iou_extra: tuple | None = None


@dataclass(frozen=True)
class Summary:
    """Test-set numbers (shares in [0,1], MAE in metres); ``None`` where the input was not given.

    n: samples given; n_failed: failed detections (missing pose or MAE > 1 m), excluded from every
    average. p2d: share with P2D <= 5 px. add_s: ADD(-S) < 10% of the diameter. lt_2cm: ADD(-S) <
    2 cm. cm5_deg5: rotation <= 5° and translation <= 5 cm. mae_m: mean MAE. auc: ADD(-S) AUC over
    0–10 cm. mask_ap70_*: share of masks with IoU >= 0.7. model_add_s: ADD(-S) of the model vertices
    < 10% diameter. kp_*: KeyPose's metrics on TOD's labelled keypoints: MAE over all keypoints,
    per-image share of keypoints < 2 cm averaged over images, AUC over all keypoint errors.
    kp_px_median_* / kp_px_p90_*: median and 90th percentile of the voted keypoints' pixel errors per view,
    pooled over every sample, failed ones included (a stage diagnostic; a keypoint voting could not place
    counts as infinitely far). mask_ap70_extra: the same per camera beyond the pair (None without them).
    """
    n: int
    n_failed: int
    p2d: float
    add_s: float
    lt_2cm: float
    cm5_deg5: float
    mae_m: float
    auc: float
    mask_ap70_left: float | None = None
    mask_ap70_right: float | None = None
    model_add_s: float | None = None
    kp_mae_m: float | None = None
    kp_lt_2cm: float | None = None
    kp_auc: float | None = None
    kp_px_median_left: float | None = None
    kp_px_p90_left: float | None = None
    kp_px_median_right: float | None = None
    kp_px_p90_right: float | None = None
    mask_ap70_extra: tuple | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _best_permutation_errors(Re, te, labelled_points, gt_cam, permutations):
    est = labelled_points @ Re.T + te
    best = None
    for perm in permutations:
        e = np.linalg.norm(est - gt_cam[list(perm)], axis=1)
        if best is None or np.nanmean(e) < np.nanmean(best):
            best = e
    return best


def evaluate_pose(R_est, t_est, R_gt, t_gt, *, points, K, diameter_m: float, symmetric: bool,
                  labelled_points=None, labelled_points_cam=None,
                  labelled_permutations: Sequence[Sequence[int]] | None = None, model_points=None,
                  mask_pred_left=None, mask_gt_left=None, mask_pred_right=None,
                  mask_gt_right=None, keypoints_pred_left=None, keypoints_gt_left=None,
                  keypoints_pred_right=None, keypoints_gt_right=None) -> PoseRecord:
    """Numbers of one sample. ``R_est = t_est = None`` marks a failed detection.

    points: (K,3) network keypoints, model frame. K: (3,3) left intrinsics. diameter_m: object
    diameter. labelled_points: (M,3) TOD keypoints, model frame; their true camera positions are
    ``labelled_points_cam`` (M,3, NaN rows = unlabelled) when given, else R_gt·X + t_gt.
    labelled_permutations: orders of the labelled keypoints that are equivalent (e.g. tree_0's
    keypoints 2 and 3); the best one is used. model_points: (N,3) vertices for standard ADD(-S).
    keypoints_pred_* / keypoints_gt_*: (K,2) voted and true keypoints of a view, px (NaN rows = not voted).
    """
    if float(diameter_m) <= 0:
        raise ValueError(f"diameter_m: must be > 0, got {diameter_m}")
    X = check_points(points)
    Rg, tg = check_rotation(R_gt, "R_gt"), check_translation(t_gt, "t_gt")
    if Rg.ndim != 2 or tg.ndim != 1:
        raise ValueError("R_gt, t_gt: evaluate_pose takes one sample (3,3) and (3,)")
    iou_l = iou_r = None
    if (mask_pred_left is None) != (mask_gt_left is None):
        raise ValueError("mask_pred_left and mask_gt_left: give both or neither")
    if (mask_pred_right is None) != (mask_gt_right is None):
        raise ValueError("mask_pred_right and mask_gt_right: give both or neither")
    if mask_pred_left is not None:
        iou_l = mask_iou(mask_pred_left, mask_gt_left)
    if mask_pred_right is not None:
        iou_r = mask_iou(mask_pred_right, mask_gt_right)

    lab = gt_cam = None
    if labelled_points is not None:
        lab = check_points(labelled_points, "labelled_points")
        gt_cam = lab @ Rg.T + tg if labelled_points_cam is None else np.asarray(labelled_points_cam, np.float64)
        if gt_cam.shape != lab.shape:
            raise ValueError(f"labelled_points_cam: expected shape {lab.shape}, got {gt_cam.shape}")
    perms = [tuple(range(len(lab)))] if lab is not None else []
    if labelled_permutations is not None and lab is not None:
        perms = [tuple(int(i) for i in p) for p in labelled_permutations]
        for p in perms:
            if sorted(p) != list(range(len(lab))):
                raise ValueError(f"labelled_permutations: {p} is not a permutation of {len(lab)} indices")

    if (R_est is None) != (t_est is None):
        raise ValueError("R_est and t_est: give both or neither (None = failed detection)")
    kp_l = keypoint_px_errors(keypoints_pred_left, keypoints_gt_left, "keypoints_pred_left")
    kp_r = keypoint_px_errors(keypoints_pred_right, keypoints_gt_right, "keypoints_pred_right")
    if R_est is None:  # no pose: the stages before PnP still have their own errors
        inf = float("inf")
        return PoseRecord(False, inf, inf, inf, inf, inf, float(diameter_m), bool(symmetric),
                          None if model_points is None else inf,
                          None if lab is None else np.full(len(lab), np.inf), iou_l, iou_r, kp_l, kp_r)
    Re, te = check_rotation(R_est, "R_est"), check_translation(t_est, "t_est")
    if Re.ndim != 2 or te.ndim != 1:
        raise ValueError("R_est, t_est: evaluate_pose takes one sample (3,3) and (3,)")
    if not (np.all(np.isfinite(Re)) and np.all(np.isfinite(te))):
        raise ValueError("R_est, t_est: contain NaN or inf (pass None for a failed detection)")

    mae = float(add_error_m(Re, te, Rg, tg, X))
    add_s = float(adds_error_m(Re, te, Rg, tg, X)) if symmetric else mae
    model_add_s = None
    if model_points is not None:
        V = check_points(model_points, "model_points")
        model_add_s = float(adds_error_m(Re, te, Rg, tg, V) if symmetric else add_error_m(Re, te, Rg, tg, V))
    lab_err = None if lab is None else _best_permutation_errors(Re, te, lab, gt_cam, perms)
    return PoseRecord(
        detected=True,
        p2d_px=float(projection_error_px(Re, te, Rg, tg, X, K)),
        mae_m=mae,
        add_s_m=add_s,
        rotation_deg=float(rotation_error_deg(Re, Rg)),
        translation_m=float(translation_error_m(te, tg)),
        diameter_m=float(diameter_m),
        symmetric=bool(symmetric),
        model_add_s_m=model_add_s,
        labelled_errors_m=lab_err,
        mask_iou_left=iou_l,
        mask_iou_right=iou_r,
        keypoint_px_left=kp_l,
        keypoint_px_right=kp_r,
    )


def keypoint_px_errors(pred, gt, name: str = "keypoints") -> np.ndarray | None:
    """(K,) distances between predicted and true keypoints (K,2) px; NaN where pred is NaN; None if either is None."""
    if pred is None or gt is None:
        return None
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape != g.shape:
        raise ValueError(f"{name}: expected (K, 2) matching the true keypoints {g.shape}, got {p.shape}")
    return np.linalg.norm(p - g, axis=1)


def _share(flags):
    return float(np.mean(flags)) if len(flags) else float("nan")


FAILURE_MAE_M = 1.0  # thesis §4.4: a sample whose MAE exceeds 1 m is a failed detection


def is_failed(record: "PoseRecord", failure_mae_m: float = FAILURE_MAE_M) -> bool:
    """True for a failed detection: no pose, or MAE above ``failure_mae_m`` (excluded from averages)."""
    return not record.detected or not record.mae_m <= failure_mae_m


def summarize(records: Iterable[PoseRecord], *, failure_mae_m: float = FAILURE_MAE_M, p2d_threshold_px: float = 5.0,
              add_fraction: float = 0.10, abs_threshold_m: float = 0.02, rotation_threshold_deg: float = 5.0,
              translation_threshold_m: float = 0.05, auc_max_threshold_m: float = 0.10,
              mask_min_iou: float = 0.7) -> Summary:
    """Aggregate per-sample records into the thesis's test-set numbers (defaults: thesis §4.2).

    Failure rule (thesis §4.4): a record with no pose or MAE > ``failure_mae_m`` is excluded from
    every average (masks included) and counted in ``n_failed``. All-failed sets give NaN averages.
    A mask / model / keypoint number is None unless every kept record carries it.
    """
    recs = list(records)
    for i, r in enumerate(recs):
        if not isinstance(r, PoseRecord):
            raise ValueError(f"records[{i}]: expected PoseRecord, got {type(r).__name__}")
    kept = [r for r in recs if not is_failed(r, failure_mae_m)]
    n_failed = len(recs) - len(kept)

    def optional(getter):
        vals = [getter(r) for r in kept]
        return None if not kept or any(v is None for v in vals) else vals

    add_s = np.array([r.add_s_m for r in kept])
    out = dict(
        n=len(recs),
        n_failed=n_failed,
        p2d=_share([r.p2d_px <= p2d_threshold_px for r in kept]),
        add_s=_share([r.add_s_m < add_fraction * r.diameter_m for r in kept]),
        lt_2cm=_share(add_s < abs_threshold_m),
        cm5_deg5=_share([r.rotation_deg <= rotation_threshold_deg and r.translation_m <= translation_threshold_m
                         for r in kept]),
        mae_m=float(np.mean([r.mae_m for r in kept])) if kept else float("nan"),
        auc=auc(add_s, auc_max_threshold_m),
    )
    iou_l = optional(lambda r: r.mask_iou_left)
    iou_r = optional(lambda r: r.mask_iou_right)
    out["mask_ap70_left"] = None if iou_l is None else _share([v >= mask_min_iou for v in iou_l])
    out["mask_ap70_right"] = None if iou_r is None else _share([v >= mask_min_iou for v in iou_r])
    extra = optional(lambda r: r.mask_iou_extra)
    if extra is not None and len({len(e) for e in extra}) == 1:
        out["mask_ap70_extra"] = tuple(_share([e[c] >= mask_min_iou for e in extra]) for c in range(len(extra[0])))
    model = optional(lambda r: r.model_add_s_m)
    out["model_add_s"] = None if model is None else _share(
        [v < add_fraction * r.diameter_m for v, r in zip(model, kept)])
    for side in ("left", "right"):
        per = [getattr(r, f"keypoint_px_{side}") for r in recs]
        if recs and all(e is not None for e in per):
            pooled = np.nan_to_num(np.concatenate(per), nan=np.inf)
            # empirical quantiles: defined with infinitely far (unplaced) keypoints, unlike interpolation
            q = np.quantile(pooled, [0.5, 0.9], method="inverted_cdf") if pooled.size else [float("nan")] * 2
            out[f"kp_px_median_{side}"], out[f"kp_px_p90_{side}"] = float(q[0]), float(q[1])
    lab = optional(lambda r: r.labelled_errors_m)
    if lab is not None:
        per_image = [e[np.isfinite(e)] for e in lab]
        pooled = np.concatenate(per_image) if per_image else np.zeros(0)
        out["kp_mae_m"] = float(pooled.mean()) if pooled.size else float("nan")
        out["kp_lt_2cm"] = _share([np.mean(e < abs_threshold_m) for e in per_image if e.size])
        out["kp_auc"] = auc(pooled, auc_max_threshold_m)
    return Summary(**out)


def summary_values(summary: Summary) -> dict:
    """``summary`` as a JSON-ready dict: its fields, NaN written as None."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in summary.to_dict().items()}
