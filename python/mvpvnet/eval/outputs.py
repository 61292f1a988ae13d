"""Files of an evaluation run (see :mod:`mvpvnet.eval.run`): summary.json, per_sample.csv, the BOP CSVs,
summary.md, the report files, overlays and the accuracy curve."""
from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from ..data.tod_objects import OBJECT_NAMES
from .scoring import is_failed
from .tables import summary_markdown, write_report

__all__ = ["write_outputs", "bop_object_id", "write_bop"]


def write_outputs(report, out_dir: Path, *, dataset, ck: dict, object_name: str,
                  overlay_indices: Sequence[int], skipped: int = 0) -> None:
    """Write summary.json, per_sample.csv, bop/*.csv, tables, overlays and the accuracy curve of an
    :class:`~mvpvnet.eval.run.EvaluationReport`; sets its ``out_dir`` and ``files``.

    The files are written into a temporary folder inside ``out_dir`` and moved to their names at the end: a
    write that fails (a full disk) leaves ``out_dir`` as it was (a folder it had to create is removed) and
    raises OSError naming ``out_dir``. Files of ``out_dir`` that an evaluation does not write are kept."""
    out_dir = Path(out_dir)
    created = None  # the outermost folder this call creates
    if not out_dir.exists():
        created = out_dir
        while not created.parent.exists():
            created = created.parent
    tmp = None
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".eval-partial-", dir=out_dir))
        files = _write_all(report, tmp, dataset=dataset, ck=ck, object_name=object_name,
                           overlay_indices=overlay_indices, skipped=skipped)
        for src in sorted(tmp.rglob("*")):  # a folder before what it holds
            dest = out_dir / src.relative_to(tmp)
            if src.is_dir():
                dest.mkdir(exist_ok=True)
            else:
                os.replace(src, dest)
    except BaseException as exc:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        if isinstance(exc, OSError):
            from ..io.files import free_space
            why = exc.strerror or " ".join(str(exc).split())
            free = free_space(out_dir if created is None else created.parent)
            raise OSError(exc.errno, f"cannot write the evaluation: {why} ({free})", str(out_dir)) from exc
        raise
    shutil.rmtree(tmp, ignore_errors=True)  # its folders, emptied by the moves

    def moved(path):
        return out_dir / Path(path).relative_to(tmp)

    report.out_dir = out_dir
    report.files = {k: [moved(p) for p in v] if isinstance(v, list) else moved(v) for k, v in files.items()}


def _write_all(report, out_dir: Path, *, dataset, ck: dict, object_name: str, overlay_indices: Sequence[int],
               skipped: int) -> dict:
    """Every file of an evaluation into ``out_dir``; returns name -> path (or list of paths)."""
    from .. import viz
    files = {}
    mean_ms = {m: float(np.mean([s.time_ms for s in ss])) if ss else None for m, ss in report.samples.items()}
    summary = {
        "checkpoint": report.checkpoint,
        "object": object_name,
        "system_trained": ck.get("system"),
        "diameter_m": float(getattr(dataset, "diameter_m", float("nan"))),
        "symmetric": bool(getattr(dataset, "symmetric", False)),
        "skipped_damaged_frames": int(skipped),
        "mean_time_ms": mean_ms,
        "systems": {m: {("average" if k == "average" else f"T{k}"): v for k, v in per.items()}
                    for m, per in report.summaries.items()},
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    files["summary_json"] = out_dir / "summary.json"
    files["per_sample_csv"] = _write_per_sample(report, out_dir / "per_sample.csv")
    files["bop_csv"] = write_bop(report, out_dir / "bop", object_name)
    # tables
    (out_dir / "summary.md").write_text(summary_markdown(report.by_system(), object_name, report.labels))
    files["summary_md"] = out_dir / "summary.md"
    # thesis-layout tables beside the published rows: report.md, results.csv, summary.csv, report.json
    rp = write_report(out_dir, report.summary_objects, title=f"mvpvnet evaluation of {report.checkpoint}")
    files.update(report_md=rp.markdown, results_csv=rp.results_csv, summary_csv=rp.summary_csv,
                 report_json=rp.json)
    # pictures
    ov_dir = out_dir / "overlays"
    files["overlays"] = viz.write_overlays(ov_dir, dataset, report.samples, overlay_indices, ck)
    files["accuracy_curve"] = viz.accuracy_curve_png(
        out_dir / "accuracy_curve.png",
        {report.labels.get(m, m): [s.record.add_s_m for s in ss if not is_failed(s.record)]
         for m, ss in report.samples.items()},
        title=f"{object_name}: ADD(-S) accuracy vs threshold")
    return files


def _fmt(x):
    if x is None:
        return ""
    if isinstance(x, float):
        return "inf" if math.isinf(x) else f"{x:.6g}"
    return x


def _write_per_sample(report, path: Path) -> Path:
    """One row per (system, frame) with every per-sample error."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["system", "texture", "pose", "frame", "detected", "failed", "p2d_px", "mae_m", "add_s_m",
                    "rotation_deg", "translation_m", "model_add_s_m", "labelled_mae_m", "mask_iou_left",
                    "mask_iou_right", "time_ms", "kp_px_median_left", "kp_px_median_right", "mask_iou_extra"])
        for m, ss in report.samples.items():
            for s in ss:
                r = s.record
                lab = None if r.labelled_errors_m is None else float(np.nanmean(r.labelled_errors_m))
                kp_px = [None if e is None else float(np.median(np.nan_to_num(e, nan=np.inf)))
                         for e in (r.keypoint_px_left, r.keypoint_px_right)]
                w.writerow([m, s.texture, s.pose, s.frame, int(r.detected), int(is_failed(r)),
                            *(_fmt(x) for x in (r.p2d_px, r.mae_m, r.add_s_m, r.rotation_deg, r.translation_m,
                                                r.model_add_s_m, lab, r.mask_iou_left, r.mask_iou_right, s.time_ms,
                                                *kp_px)),
                            "" if r.mask_iou_extra is None else " ".join(f"{v:.6g}" for v in r.mask_iou_extra)])
    return path


def bop_object_id(object_name: str) -> int:
    """BOP obj_id of a TOD object: its 1-based position in the thesis's object order (ball_0 = 1)."""
    return OBJECT_NAMES.index(object_name) + 1 if object_name in OBJECT_NAMES else 0


def write_bop(report, out_dir: Path, object_name: str) -> list[Path]:
    """One BOP results CSV per system, ``bop/<system>_tod-test.csv``; scene_id = 100 * texture + pose."""
    from ..io.bop import BOPResult, write_bop_results
    paths = []
    for m, ss in report.samples.items():
        rows = [BOPResult(s.texture * 100 + s.pose, s.frame, bop_object_id(object_name), 1.0, s.R, s.t,
                          s.time_ms / 1e3) for s in ss if s.R is not None]
        out_dir.mkdir(parents=True, exist_ok=True)
        paths.append(write_bop_results(out_dir / f"{m}_tod-test.csv", rows))
    return paths
