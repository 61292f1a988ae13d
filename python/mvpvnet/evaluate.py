"""Former home of the checkpoint evaluation, kept for one release: use :mod:`mvpvnet.eval`
(:mod:`mvpvnet.eval.run` runs it, :mod:`mvpvnet.eval.outputs` writes its files)."""
from __future__ import annotations

from .eval.outputs import bop_object_id, write_outputs
from .eval.run import (EvaluationReport, IndexEvaluation, SampleOutcome, evaluate_checkpoint, evaluate_indices,
                       load_checkpoint)
from .eval.scoring import Summary
from .eval.tables import system_tables
from .systems import SYSTEM_LABELS, system_label, systems_for

__all__ = ["SampleOutcome", "IndexEvaluation", "EvaluationReport", "evaluate_indices", "evaluate_checkpoint",
           "load_checkpoint", "systems_for", "SYSTEM_LABELS", "system_label", "format_summary_table",
           "write_outputs", "bop_object_id"]


def format_summary_table(summaries: dict, object_name: str, labels: dict | None = None) -> str:
    """Per-system tables from ``EvaluationReport.summaries`` (dicts per texture; the "average" entry is
    recomputed from them): :func:`mvpvnet.eval.tables.system_tables` on Summary objects."""
    by_system = {m: {t: Summary(**d) for t, d in per.items() if t != "average"} for m, per in summaries.items()}
    return system_tables(by_system, object_name, labels)
