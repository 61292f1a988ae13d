"""Evaluation: pose errors, per-sample records and summaries, the thesis's tables, and the evaluation run.

- :mod:`.errors`: pose and mask errors (ADD, ADD-S, P2D, rotation / translation, mask IoU, AUC);
- :mod:`.scoring`: :class:`PoseRecord` of one sample, :class:`Summary` of a test set, the failure rule;
- :mod:`.published`: the thesis's published numbers;
- :mod:`.tables`: the thesis-layout tables built from Summary objects (Markdown, CSV, JSON);
- :mod:`.run`: :func:`evaluate_checkpoint` / :func:`evaluate_indices` (needs PyTorch; loaded on first use);
- :mod:`.outputs`: the files an evaluation run writes.
"""
from ..lazy import lazy_getattr

from .errors import (add_error_m, adds_error_m, auc, keypoint_errors_m, mask_correct, mask_iou, projection_error_px,
                     rotation_error_deg, translation_error_m)
from .published import METHODS, METRICS, PUBLISHED, SOURCE, published_value
from .scoring import FAILURE_MAE_M, PoseRecord, Summary, evaluate_pose, is_failed, summarize, summary_values
from .tables import (ReportPaths, ThesisTable, average_row, collect_results, object_table, run_summary,
                     summary_markdown, summary_rows, summary_table, system_tables, thesis_table, write_report)

# names of the modules that import PyTorch, loaded when first asked for
_LAZY = {
    "SampleOutcome": ".run", "IndexEvaluation": ".run", "EvaluationReport": ".run", "evaluate_indices": ".run",
    "evaluate_checkpoint": ".run", "validation_metrics": ".run", "validation_score": ".run", "keypoint_cov_scale": ".run", "load_checkpoint": ".run", "dataset_predictor": ".run",
    "build_net": ".run", "calibrate_checkpoint": ".calibrate",
    "write_outputs": ".outputs", "bop_object_id": ".outputs",
}

__all__ = [
    "keypoint_errors_m", "add_error_m", "adds_error_m", "projection_error_px", "rotation_error_deg",
    "translation_error_m", "mask_iou", "mask_correct", "auc",
    "PoseRecord", "Summary", "evaluate_pose", "summarize", "summary_values", "is_failed", "FAILURE_MAE_M",
    "METHODS", "METRICS", "SOURCE", "PUBLISHED", "published_value",
    "ReportPaths", "ThesisTable", "thesis_table", "average_row", "collect_results", "object_table", "system_tables",
    "run_summary", "summary_markdown", "summary_rows", "summary_table", "write_report",
] + sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
