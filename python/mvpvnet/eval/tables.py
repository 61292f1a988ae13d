"""Result tables in the thesis's layout (§4.4), written as Markdown, CSV and JSON.

Input: one :class:`~mvpvnet.eval.scoring.Summary` per (object, model, held-out texture). Every table
is built by :func:`thesis_table` (columns, texture rows, the "Average" row of :func:`average_row`,
failed counts) and printed in one of two layouts:

- :func:`object_table` (``report.md``): per object and model, rows T0–T9 (those present) and
  "Average" (the mean of the rows, as in the thesis), columns P2D, ADD(-S), <2cm, MAE (m), 5c5d, AUC,
  APL, APR (APR left out when no right masks were scored, like the thesis's mono tables). A texture
  with failed detections gets an asterisk and the counts are listed under the table.
- :func:`system_tables` (``summary.md`` of an evaluation, as printed on the console): one table per
  evaluated system, textures in the order evaluated; a one-view system has one mask column, "AP".

Summaries beside the published rows (:mod:`mvpvnet.eval.published`):

- :func:`summary_table` / :func:`summary_rows` (thesis Tables 4.53–4.54): AUC, <2cm (percent) and MAE
  (mm) per object, our rows beside the published DF-O, DF-T, KP, Mono, Pr-18, St-18, St-34 rows, which
  are labelled "published". Our rows are the thesis's metrics (network keypoints); rows tagged
  "KeyPose metrics" use TOD's labelled keypoints (per keypoint MAE, share of keypoints < 2 cm, AUC),
  KeyPose's own definition.
- :func:`run_summary`: the same three numbers for one object and one evaluation run.
"""
from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from ..systems import SYSTEM_LABELS, SYSTEMS, image_views
from ..data.tod_objects import OBJECT_NAMES
from .published import METHODS, METRICS, PUBLISHED, SOURCE, published_value
from .scoring import Summary, summary_values

__all__ = ["COLUMNS", "ReportPaths", "ThesisTable", "thesis_table", "average_row", "collect_results", "object_table",
           "system_tables", "run_summary", "summary_markdown", "summary_rows", "summary_table", "write_report"]

# (column title, Summary field) of the per-texture tables (thesis §4.4)
COLUMNS = (("P2D", "p2d"), ("ADD(-S)", "add_s"), ("<2cm", "lt_2cm"), ("MAE", "mae_m"), ("5c5d", "cm5_deg5"),
           ("AUC", "auc"), ("APL", "mask_ap70_left"), ("APR", "mask_ap70_right"),
           ("px", "kp_px_median_left"))  # px: median voted-keypoint error, left view (a diagnostic beyond §4.4)


class ReportPaths(NamedTuple):
    markdown: Path
    results_csv: Path
    summary_csv: Path
    json: Path


def collect_results(results) -> dict:
    """Normalise ``results`` to {(object, model, texture): Summary}.

    Accepts a mapping with (object, model, texture) keys, or an iterable of ((object, model, texture),
    Summary) pairs or of (object, model, texture, Summary) tuples.
    """
    items = results.items() if isinstance(results, Mapping) else results
    out = {}
    for k, item in enumerate(items):
        if len(item) == 2:
            key, summary = item
        elif len(item) == 4:
            key, summary = tuple(item[:3]), item[3]
        else:
            raise ValueError(f"results[{k}]: expected ((object, model, texture), Summary) or a 4-tuple")
        if not isinstance(summary, Summary) or len(key) != 3:
            raise ValueError(f"results[{k}]: expected a Summary keyed by (object, model, texture), got {item!r}")
        obj, model, tex = key
        out[(str(obj), str(model), int(tex))] = summary
    if not out:
        raise ValueError("results: empty")
    return out


def _fmt(x, digits=3):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


# ------------------------------------------------------------------------------- per-texture tables
def average_row(by_texture: Mapping[int, Summary]) -> dict:
    """The thesis's "Average" row: per Summary field, the mean over the texture rows that have a number
    (None and NaN left out; None when no row has one); the counts ``n`` and ``n_failed`` are summed."""
    rows = [summary_values(s) for s in by_texture.values()]
    out = {}
    for key in rows[0]:
        vals = [r[key] for r in rows if r[key] is not None]
        if key in ("n", "n_failed"):
            out[key] = int(sum(vals))
        elif vals and isinstance(vals[0], (tuple, list)):  # per-camera numbers: mean per camera
            out[key] = [float(v) for v in np.mean(vals, axis=0)] if len({len(v) for v in vals}) == 1 else None
        else:
            out[key] = float(np.mean(vals)) if vals else None
    return out


@dataclass(frozen=True)
class ThesisTable:
    """One object and model: columns (title, Summary field), texture rows in display order, the
    Average row (:func:`average_row`) and the failed counts (texture, n_failed, n)."""
    object_name: str
    columns: tuple
    rows: tuple
    average: dict

    @property
    def failures(self) -> list:
        return [(tex, s.n_failed, s.n) for tex, s in self.rows if s.n_failed]

    def cells(self, summary: Summary) -> list[str]:
        return [_fmt(getattr(summary, f)) for _, f in self.columns]

    def average_cells(self) -> list[str]:
        return [_fmt(self.average[f]) for _, f in self.columns]


def thesis_table(object_name: str, by_texture: Mapping[int, Summary], *, single_view: bool | None = None,
                 sort: bool = True) -> ThesisTable:
    """The table of one object and model from its Summary per texture.

    single_view: True for a one-view system (no APR column; APL titled "AP"), False for two views (every
    column), None to leave APR out when no row scored right masks. sort: rows by texture (else in the
    mapping's order).
    """
    if not by_texture:
        raise ValueError("by_texture: no texture rows")
    cols = list(COLUMNS)
    if all(s.kp_px_median_left is None for s in by_texture.values()):
        cols = [c for c in cols if c[1] != "kp_px_median_left"]
    if single_view or (single_view is None and all(s.mask_ap70_right is None for s in by_texture.values())):
        cols = [c for c in cols if c[1] != "mask_ap70_right"]
    if single_view:
        cols = [("AP", f) if f == "mask_ap70_left" else (t, f) for t, f in cols]
    keys = sorted(by_texture) if sort else list(by_texture)
    return ThesisTable(object_name, tuple(cols), tuple((t, by_texture[t]) for t in keys), average_row(by_texture))


def object_table(object_name: str, model: str, by_texture: Mapping[int, Summary]) -> str:
    """Markdown table of one object and model, thesis layout, with the failure note under it."""
    table = thesis_table(object_name, by_texture)
    cols = table.columns
    lines = [f"Table: {model} results on {object_name} (test set)", "",
             "| " + " | ".join([object_name] + [c[0] for c in cols]) + " |",
             "| " + " | ".join([":---:"] * (len(cols) + 1)) + " |"]
    for tex, s in table.rows:
        star = "*" if s.n_failed else ""
        lines.append("| " + " | ".join([f"T{tex}{star}"] + table.cells(s)) + " |")
    lines.append("| " + " | ".join(["Average"] + table.average_cells()) + " |")
    lines.append("")
    notes = [f"texture {tex} had {nf}/{n} failed samples ({100.0 * nf / n:.1f}%)" for tex, nf, n in table.failures]
    if notes:
        lines.append("Failed test samples (MAE > 1 m or no pose; excluded from the row): " + "; ".join(notes) + ".")
        lines.append("")
    return "\n".join(lines)


def system_tables(by_system: Mapping[str, Mapping[int, Summary]], object_name: str,
                  labels: Mapping[str, str] | None = None) -> str:
    """Markdown of an evaluation run: one table per system (rows T<k> in the given order + Average;
    thesis §4.4 columns), failed counts below each. labels: system -> thesis name."""
    labels = {**SYSTEM_LABELS, **(labels or {})}
    lines = []
    for system, per in by_system.items():
        table = thesis_table(object_name, per, single_view=system in SYSTEMS and image_views(system) == 1,
                             sort=False)
        lines.append(f"{labels.get(system, system)} on {object_name}")
        lines.append("")
        lines.append("| " + " | ".join([object_name] + [c[0] for c in table.columns]) + " |")
        lines.append("|" + "---|" * (len(table.columns) + 1))
        for tex, s in table.rows:
            star = "*" if s.n_failed else ""
            lines.append("| " + " | ".join([f"T{tex}{star}"] + table.cells(s)) + " |")
        lines.append("| " + " | ".join(["Average"] + table.average_cells()) + " |")
        failed = [f"T{tex}: {nf} of {n}" for tex, nf, n in table.failures]
        if failed:
            lines.append("")
            lines.append("(*) failed detections (MAE > 1 m, excluded from the averages): " + ", ".join(failed))
        lines.append("")
    return "\n".join(lines)


def _pct(v):
    return "-" if v is None else f"{100 * v:.1f}"


def _mm(v):
    return "-" if v is None else f"{1000 * v:.1f}"


def run_summary(object_name: str, by_label) -> str:
    """AUC, <2 cm (%) and MAE (mm) of each model (the Average row of its Summary per texture) beside
    the thesis's published rows for this object. by_label: {label: {texture: Summary}} or (label,
    {texture: Summary}) pairs."""
    lines = [f"Summary for {object_name} (AUC and <2cm in %, MAE in mm; thesis Tables 4.53-4.54 layout)", "",
             "| meth. | AUC | <2cm | MAE |", "|---|---|---|---|"]
    for method in METHODS:
        vals = [published_value(method, k, object_name) for k in METRICS]
        if any(v is not None for v in vals):
            lines.append(f"| {method} (published) | " + " | ".join("-" if v is None else f"{v:g}" for v in vals) + " |")
    for label, per in (by_label.items() if isinstance(by_label, Mapping) else by_label):
        a = average_row(per)
        lines.append(f"| {label} (this run) | {_pct(a['auc'])} | {_pct(a['lt_2cm'])} | {_mm(a['mae_m'])} |")
    return "\n".join(lines) + "\n"


def summary_markdown(by_system: Mapping[str, Mapping[int, Summary]], object_name: str,
                     labels: Mapping[str, str] | None = None) -> str:
    """``summary.md`` of an evaluation run: :func:`system_tables`, then :func:`run_summary`."""
    names = {**SYSTEM_LABELS, **(labels or {})}
    by_label = [(names.get(m, m), per) for m, per in by_system.items()]
    return system_tables(by_system, object_name, labels) + "\n" + run_summary(object_name, by_label)


# ------------------------------------------------------------------------------------ summary table
def _mean(values):
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(v)) if v else None


def summary_rows(results) -> list[dict]:
    """Rows of the summary: {"source", "method", "metric", <object>: value, "mean": value}.

    AUC and <2cm in percent, MAE in mm; objects are those in ``results`` (OBJECT_NAMES order first).
    """
    res = collect_results(results)
    objects = sorted({k[0] for k in res}, key=lambda o: (OBJECT_NAMES.index(o) if o in OBJECT_NAMES else len(OBJECT_NAMES), o))
    all_published = tuple(objects) == OBJECT_NAMES
    rows = []
    for method in METHODS:
        for metric, values in PUBLISHED[method].items():
            row = {"source": "published", "method": method, "metric": metric}
            row.update({o: values.get(o) for o in objects})
            row["mean"] = values["mean"] if all_published else _mean([values.get(o) for o in objects])
            rows.append(row)
    grouped = defaultdict(dict)
    for (obj, model, tex), s in res.items():
        grouped[model].setdefault(obj, {})[tex] = s
    specs = [("ours", "AUC", "auc", 100.0), ("ours", "<2cm", "lt_2cm", 100.0), ("ours", "MAE", "mae_m", 1000.0),
             ("ours, KeyPose metrics", "AUC", "kp_auc", 100.0), ("ours, KeyPose metrics", "<2cm", "kp_lt_2cm", 100.0),
             ("ours, KeyPose metrics", "MAE", "kp_mae_m", 1000.0)]
    for model in sorted(grouped):
        per_obj = grouped[model]
        for source, metric, field, scale in specs:
            vals = {o: (None if o not in per_obj else average_row(per_obj[o])[field]) for o in objects}
            if source != "ours" and all(v is None for v in vals.values()):
                continue
            row = {"source": source, "method": model, "metric": metric}
            row.update({o: (None if v is None else v * scale) for o, v in vals.items()})
            row["mean"] = _mean([row[o] for o in objects])
            rows.append(row)
    return rows


def _fmt_summary(x):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}"


def summary_table(results) -> str:
    """Markdown summary of AUC / <2cm / MAE beside the published rows (thesis Tables 4.53–4.54)."""
    rows = summary_rows(results)
    objects = [k for k in rows[0] if k not in ("source", "method", "metric", "mean")]
    mean_title = "mean" if tuple(objects) == OBJECT_NAMES else "mean (shown objects)"
    lines = ["Table: results summary, AUC and <2cm in percent, MAE in mm", "",
             "| " + " | ".join(["source", "meth.", "metr."] + objects + [mean_title]) + " |",
             "| " + " | ".join([":---"] * 3 + [":---:"] * (len(objects) + 1)) + " |"]
    for r in rows:
        lines.append("| " + " | ".join([r["source"], r["method"], r["metric"]]
                                       + [_fmt_summary(r[o]) for o in objects + ["mean"]]) + " |")
    lines += ["", f"Published rows: {SOURCE}. Ours: the average over held-out textures of each object; "
              "failed detections excluded (see the per-object tables).", ""]
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_report(out_dir, results, title: str = "mvpvnet results on TOD",
                 diameter_convention: str = "largest distance between two model vertices") -> ReportPaths:
    """Write ``report.md``, ``results.csv`` (one row per object, model, texture), ``summary.csv`` and
    ``report.json`` into ``out_dir`` (created). Returns their paths.

    diameter_convention: how the ADD(-S) threshold's diameter was measured, printed in the report.
    """
    res = collect_results(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tables = defaultdict(dict)
    for (obj, model, tex), s in res.items():
        tables[(obj, model)][tex] = s
    order = sorted(tables, key=lambda k: (k[1], OBJECT_NAMES.index(k[0]) if k[0] in OBJECT_NAMES else len(OBJECT_NAMES), k[0]))

    md = [f"# {title}", "", "All metrics are shares in [0, 1] except MAE (metres); see mvpvnet.metrics for "
          f"the point set behind each number. ADD(-S) threshold: 10% of the diameter ({diameter_convention}).",
          ""]
    for obj, model in order:
        md.append(object_table(obj, model, tables[(obj, model)]))
    md += ["## Summary", "", summary_table(res)]
    paths = ReportPaths(out / "report.md", out / "results.csv", out / "summary.csv", out / "report.json")
    paths.markdown.write_text("\n".join(md), encoding="utf-8")

    fields = list(next(iter(res.values())).to_dict())
    with open(paths.results_csv, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["object", "model", "texture"] + fields)
        for obj, model in order:
            for tex in sorted(tables[(obj, model)]):
                d = tables[(obj, model)][tex].to_dict()
                w.writerow([obj, model, tex] + ["" if d[f] is None else d[f] for f in fields])

    rows = summary_rows(res)
    with open(paths.summary_csv, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})

    doc = {
        "title": title,
        "diameter_convention": diameter_convention,
        "units": {"shares": "[0, 1]", "mae_m": "m", "summary": "AUC and <2cm in percent, MAE in mm"},
        "results": [{"object": o, "model": m, "texture": t, **{k: _jsonable(v) for k, v in s.to_dict().items()}}
                    for (o, m, t), s in sorted(res.items())],
        "summary": [{k: _jsonable(v) for k, v in r.items()} for r in rows],
        "published_source": SOURCE,
    }
    paths.json.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return paths
