"""Former home of the thesis-layout result tables, kept for one release: use :mod:`mvpvnet.eval.tables`."""
from __future__ import annotations

from .eval.tables import ReportPaths, collect_results, object_table, summary_rows, summary_table, write_report

__all__ = ["ReportPaths", "collect_results", "object_table", "summary_rows", "summary_table", "write_report"]
