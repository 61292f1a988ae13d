"""Result tables in the thesis's layout (§4.4), written as Markdown, CSV and JSON.

Input: one :class:`~mvpvnet.metrics.Summary` per (object, model, held-out texture).

- Per object and model: rows T0–T9 (those present) and "Average" (the mean of the rows, as in the
  thesis), columns P2D, ADD(-S), <2cm, MAE (m), 5c5d, AUC, APL, APR (APR left out when no right masks
  were scored, like the thesis's mono tables). A texture with failed detections gets an asterisk and
  the counts are listed under the table.
- Summary (thesis Tables 4.53–4.54): AUC, <2cm (percent) and MAE (mm) per object, our rows beside the
  published DF-O, DF-T, KP, Mono, Pr-18, St-18, St-34 rows, which are labelled "published". Our rows
  are the thesis's metrics (network keypoints); rows tagged "KeyPose metrics" use TOD's labelled
  keypoints (per keypoint MAE, share of keypoints < 2 cm, AUC), KeyPose's own definition.
"""
from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Mapping, NamedTuple

import numpy as np

from .metrics import Summary
from .published import METHODS, OBJECTS, PUBLISHED, SOURCE

__all__ = ["ReportPaths", "collect_results", "object_table", "summary_rows", "summary_table", "write_report"]

# (column title, Summary field)
_COLUMNS = [("P2D", "p2d"), ("ADD(-S)", "add_s"), ("<2cm", "lt_2cm"), ("MAE", "mae_m"), ("5c5d", "cm5_deg5"),
            ("AUC", "auc"), ("APL", "mask_ap70_left"), ("APR", "mask_ap70_right")]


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


def _mean(values):
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(v)) if v else None


def _fmt(x, digits=3):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def object_table(object_name: str, model: str, by_texture: Mapping[int, Summary]) -> str:
    """Markdown table of one object and model, thesis layout, with the failure note under it."""
    cols = [c for c in _COLUMNS if c[1] != "mask_ap70_right"
            or any(s.mask_ap70_right is not None for s in by_texture.values())]
    lines = [f"Table: {model} results on {object_name} (test set)", "",
             "| " + " | ".join([object_name] + [c[0] for c in cols]) + " |",
             "| " + " | ".join([":---:"] * (len(cols) + 1)) + " |"]
    notes = []
    for tex in sorted(by_texture):
        s = by_texture[tex]
        star = "*" if s.n_failed else ""
        lines.append("| " + " | ".join([f"T{tex}{star}"] + [_fmt(getattr(s, f)) for _, f in cols]) + " |")
        if s.n_failed:
            notes.append(f"texture {tex} had {s.n_failed}/{s.n} failed samples ({100.0 * s.n_failed / s.n:.1f}%)")
    avg = [_mean([getattr(s, f) for s in by_texture.values()]) for _, f in cols]
    lines.append("| " + " | ".join(["Average"] + [_fmt(a) for a in avg]) + " |")
    lines.append("")
    if notes:
        lines.append("Failed test samples (MAE > 1 m or no pose; excluded from the row): " + "; ".join(notes) + ".")
        lines.append("")
    return "\n".join(lines)


def _object_average(by_texture, field):
    return _mean([getattr(s, field) for s in by_texture.values()])


def summary_rows(results) -> list[dict]:
    """Rows of the summary: {"source", "method", "metric", <object>: value, "mean": value}.

    AUC and <2cm in percent, MAE in mm; objects are those in ``results`` (OBJECTS order first).
    """
    res = collect_results(results)
    objects = sorted({k[0] for k in res}, key=lambda o: (OBJECTS.index(o) if o in OBJECTS else len(OBJECTS), o))
    all_published = tuple(objects) == OBJECTS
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
            vals = {o: (None if o not in per_obj else _object_average(per_obj[o], field)) for o in objects}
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
    mean_title = "mean" if tuple(objects) == OBJECTS else "mean (shown objects)"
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
    order = sorted(tables, key=lambda k: (k[1], OBJECTS.index(k[0]) if k[0] in OBJECTS else len(OBJECTS), k[0]))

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
