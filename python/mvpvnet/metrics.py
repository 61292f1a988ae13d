"""Former home of the pose metrics, kept for one release: use :mod:`mvpvnet.eval` (errors in
:mod:`mvpvnet.eval.errors`, records and summaries in :mod:`mvpvnet.eval.scoring`)."""
from __future__ import annotations

from .eval.errors import (add_error_m, adds_error_m, auc, keypoint_errors_m, mask_correct, mask_iou,
                          projection_error_px, rotation_error_deg, translation_error_m)
from .eval.scoring import (FAILURE_MAE_M, SYMMETRIC_PREFIXES, PoseRecord, Summary, evaluate_pose, is_failed,
                           is_symmetric, summarize)

__all__ = ["keypoint_errors_m", "add_error_m", "adds_error_m", "projection_error_px", "rotation_error_deg",
           "translation_error_m", "mask_iou", "mask_correct", "auc", "PoseRecord", "Summary", "evaluate_pose",
           "summarize", "is_failed", "FAILURE_MAE_M", "SYMMETRIC_PREFIXES", "is_symmetric"]
