"""Evaluation of a trained checkpoint with every metric of thesis §4.2, per held-out texture and averaged.

``evaluate_checkpoint(checkpoint, data_root, ...)`` runs the checkpoint's network as one or more of the
systems (``mono``: left view + uncertainty PnP; ``parallel``: the same mono weights on each view + the
joint stereo PnP; ``stereo``: a two-view network + the joint PnP) over the test frames and writes, into
``out_dir``:

- ``summary.json``: per system, per texture and averaged :class:`mvpvnet.metrics.Summary` numbers,
  failed-detection counts, timings;
- ``per_sample.csv``: one row per (system, frame) with every per-sample error;
- ``bop/<system>_tod-test.csv`` (system = mono | parallel | stereo): estimated poses in the BOP challenge CSV layout (obj_id: 1-based
  index in the thesis's object order; scene_id = 100 * texture + pose; im_id = frame);
- ``summary.md``: the thesis-layout tables (a row per texture T0..T9 + average) and the AUC / <2 cm /
  MAE summary beside the published rows, as printed on the console;
- ``report.md``, ``results.csv``, ``summary.csv``, ``report.json``: the same through
  :func:`mvpvnet.report.write_report` (the layout shared with the benchmark);
- ``overlays/*.png``: left | right with 3D boxes (ground truth green, Mono blue, multi-view magenta),
  keypoint crosses and the predicted mask in yellow; ``accuracy_curve.png``: ADD(-S) accuracy vs
  threshold for each system.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .geometry import scale_intrinsics
from .metrics import is_failed

__all__ = ["SampleOutcome", "IndexEvaluation", "EvaluationReport", "evaluate_indices", "evaluate_checkpoint",
           "load_checkpoint", "systems_for", "SYSTEM_LABELS", "system_label", "format_summary_table"]

SYSTEM_LABELS = {"mono": "Mono", "parallel": "Pr-18", "stereo": "St-18"}  # the thesis's names, ResNet18


def system_label(mode: str, backbone: str = "resnet18") -> str:
    """Thesis name of a system: Mono, Pr-18, St-18, St-34 (Mono-34 / Pr-34 for a ResNet34 mono net)."""
    depth = backbone.replace("resnet", "")
    if mode == "mono":
        return "Mono" if depth == "18" else f"Mono-{depth}"
    return {"parallel": "Pr", "stereo": "St"}.get(mode, mode) + f"-{depth}"
_METRIC_COLUMNS = ("p2d", "add_s", "lt_2cm", "mae_m", "cm5_deg5", "auc", "mask_ap70_left", "mask_ap70_right")
_METRIC_HEAD = {"p2d": "P2D", "add_s": "ADD(-S)", "lt_2cm": "<2cm", "mae_m": "MAE", "cm5_deg5": "5c5d",
                "auc": "AUC", "mask_ap70_left": "APL", "mask_ap70_right": "APR"}


@dataclass
class SampleOutcome:
    """One evaluated frame: where it came from, the record of every metric, and what was predicted."""
    index: int
    texture: int
    pose: int
    frame: int
    record: Any                      # mvpvnet.metrics.PoseRecord
    R: np.ndarray | None             # (3,3) estimate, None = failed detection
    t: np.ndarray | None             # (3,) m
    keypoints_px: np.ndarray | None  # (V,K,2) voted keypoints in the ORIGINAL image pixels
    masks: np.ndarray | None         # (V,H,W) predicted masks at the original size
    time_ms: float


@dataclass
class IndexEvaluation:
    records: list
    samples: list
    skipped: int = 0


@dataclass
class EvaluationReport:
    """Numbers per system: ``summaries[system][texture or "average"]`` -> Summary; files written."""
    summaries: dict
    samples: dict
    out_dir: Path | None
    files: dict = field(default_factory=dict)
    checkpoint: str = ""
    summary_objects: dict = field(default_factory=dict)  # (object, system label, texture) -> Summary
    labels: dict = field(default_factory=dict)  # system -> thesis name (depends on the backbone)


def systems_for(views: int) -> tuple[str, ...]:
    """Systems a network of ``views`` inputs can run as."""
    return ("mono", "parallel") if views == 1 else ("stereo",)


def load_checkpoint(path: str | Path) -> dict:
    """Read a training checkpoint and check the keys the evaluation needs; ValueError names the missing one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict):
        raise ValueError(f"{path}: not a checkpoint dict")
    for key in ("model_config", "model_state", "keypoints_3d", "K", "baseline"):
        if key not in ck:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    return ck


def _build_net(ck: dict, device):
    from .nets import PVNet
    net = PVNet(**ck["model_config"])
    net.load_state_dict(ck["model_state"])
    return net.to(device).eval()


def _resize_mask(mask: np.ndarray, shape) -> np.ndarray:
    import cv2
    if mask.shape == tuple(shape):
        return mask
    return cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0


def _scale_image(img: np.ndarray, scale: float) -> np.ndarray:
    import cv2
    if scale == 1.0:
        return img
    H, W = img.shape[:2]
    return cv2.resize(img, (max(8, int(round(W * scale))), max(8, int(round(H * scale)))),
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


def _make_predictor(net, ck: dict, K_scaled: np.ndarray, mode: str, priors: bool, device):
    from .predictor import Predictor
    kwargs = dict(mode=mode, priors=priors, device=device)
    if ck.get("min_mask_pixels"):
        kwargs["min_mask_pixels"] = int(ck["min_mask_pixels"])
    return Predictor(net, np.asarray(ck["keypoints_3d"], np.float64), K_scaled, float(ck["baseline"]), **kwargs)


def evaluate_indices(net, ck: dict, dataset, indices: Sequence[int], *, mode: str, priors: bool = True,
                     image_scale: float | None = None, device=None, progress: bool = True,
                     keep_predictions: Sequence[int] = (), desc: str | None = None) -> IndexEvaluation:
    """Run ``net`` (weights of checkpoint dict ``ck``) as system ``mode`` over dataset frames ``indices``.

    Images are resized by ``image_scale`` (default: the checkpoint's) before the network; metrics use the
    stored image's intrinsics, so P2D is in the dataset's pixels whatever the network's resolution.
    ``keep_predictions``: dataset indices whose masks and keypoints are kept in the outcomes (overlays).
    Damaged frames (SampleError) are skipped and counted.
    """
    from tqdm.auto import tqdm
    from .data.tod import SampleError
    from .metrics import evaluate_pose
    if mode not in ("mono", "parallel", "stereo"):
        raise ValueError(f"mode must be mono, parallel or stereo, got {mode!r}")
    if device is None:
        device = next(net.parameters()).device
    scale = float(ck.get("image_scale", 1.0) if image_scale is None else image_scale)
    keep = set(int(i) for i in keep_predictions)
    predictors: dict[bytes, Any] = {}
    records, samples, skipped = [], [], 0
    points = np.asarray(ck["keypoints_3d"], np.float64)
    model_points = getattr(getattr(dataset, "model", None), "vertices", None)
    lab_points = getattr(getattr(dataset, "model", None), "keypoints", None)
    perms = getattr(dataset, "labelled_keypoint_permutations", None)
    diameter = float(getattr(dataset, "diameter_m", ck.get("diameter_m")))
    symmetric = bool(getattr(dataset, "symmetric", ck.get("symmetric", False)))
    bar = tqdm(list(indices), desc=desc or f"eval {SYSTEM_LABELS[mode]}", disable=not progress, leave=False,
               dynamic_ncols=True)
    with torch.no_grad():
        for i in bar:
            try:
                s = dataset[i]
            except SampleError:
                skipped += 1
                continue
            K = np.asarray(s.K, np.float64)
            H, W = s.left.shape[:2]
            h, w = _scale_image(s.left, scale).shape[:2]
            sx, sy = w / W, h / H
            Ks = scale_intrinsics(K, sx, sy)
            key = Ks.tobytes() + np.float64(s.baseline).tobytes()
            if key not in predictors:
                ck_view = dict(ck, baseline=float(s.baseline))
                predictors[key] = _make_predictor(net, ck_view, Ks, mode, priors, device)
            pred = predictors[key]
            left = _scale_image(s.left, scale)
            right = _scale_image(s.right, scale) if mode != "mono" else None
            t0 = time.perf_counter()
            p = pred.predict(left, right) if right is not None else pred.predict(left)
            ms = (time.perf_counter() - t0) * 1e3
            ok = bool(p.valid) and p.R is not None and np.all(np.isfinite(p.R)) and np.all(np.isfinite(p.t))
            R_est, t_est = (np.asarray(p.R, np.float64), np.asarray(p.t, np.float64).reshape(3)) if ok else (None, None)
            masks = np.asarray(p.masks) if p.masks is not None else None
            m_left = _resize_mask(masks[0], (H, W)) if masks is not None else None
            m_right = _resize_mask(masks[1], (H, W)) if masks is not None and len(masks) > 1 else None
            rec = evaluate_pose(
                R_est, t_est, s.R, s.t, points=points, K=K, diameter_m=diameter, symmetric=symmetric,
                labelled_points=lab_points if lab_points is not None and len(lab_points) else None,
                labelled_points_cam=s.labelled_keypoints_cam if lab_points is not None and len(lab_points) else None,
                labelled_permutations=perms, model_points=model_points,
                mask_pred_left=m_left, mask_gt_left=s.mask_left if m_left is not None else None,
                mask_pred_right=m_right, mask_gt_right=s.mask_right if m_right is not None else None)
            records.append(rec)
            kp = None
            if i in keep and p.keypoints_px is not None:
                kp = np.asarray(p.keypoints_px, np.float64).copy()
                kp[..., 0] = (kp[..., 0] + 0.5) / sx - 0.5
                kp[..., 1] = (kp[..., 1] + 0.5) / sy - 0.5
            kept_masks = None
            if i in keep and masks is not None:
                kept_masks = np.stack([_resize_mask(m, (H, W)) for m in masks])
            samples.append(SampleOutcome(int(i), int(s.texture), int(s.pose), int(s.frame), rec, R_est, t_est,
                                         kp, kept_masks, ms))
    bar.close()
    return IndexEvaluation(records, samples, skipped)


def _summary_dict(summary) -> dict:
    d = summary.to_dict() if hasattr(summary, "to_dict") else dict(summary)
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


def _average_summaries(per_texture: dict) -> dict:
    """Thesis 'Average' row: the mean over texture rows of each metric (counts are summed)."""
    rows = list(per_texture.values())
    out = {}
    for key in rows[0]:
        vals = [r[key] for r in rows if r.get(key) is not None]
        if key in ("n", "n_failed"):
            out[key] = int(sum(vals))
        else:
            out[key] = float(np.mean(vals)) if vals else None
    return out


def format_summary_table(summaries: dict, object_name: str, labels: dict | None = None) -> str:
    """Markdown: one table per system (rows T<k> + Average; thesis §4.4 columns), failed counts below."""
    labels = {**SYSTEM_LABELS, **(labels or {})}
    lines = []
    for system, per in summaries.items():
        cols = [c for c in _METRIC_COLUMNS if not (system == "mono" and c == "mask_ap70_right")]
        head = [c if not (system == "mono" and c == "mask_ap70_left") else "AP" for c in cols]
        lines.append(f"{labels.get(system, system)} on {object_name}")
        lines.append("")
        lines.append("| " + " | ".join([object_name] + [_METRIC_HEAD.get(h, h) for h in head]) + " |")
        lines.append("|" + "---|" * (len(cols) + 1))
        failed = []
        for tex, s in per.items():
            name = "Average" if tex == "average" else f"T{tex}"
            star = "*" if tex != "average" and s.get("n_failed") else ""
            vals = []
            for c in cols:
                v = s.get(c)
                vals.append("-" if v is None else f"{v:.3f}")
            lines.append("| " + " | ".join([name + star] + vals) + " |")
            if tex != "average" and s.get("n_failed"):
                failed.append(f"T{tex}: {s['n_failed']} of {s['n']}")
        if failed:
            lines.append("")
            lines.append("(*) failed detections (MAE > 1 m, excluded from the averages): " + ", ".join(failed))
        lines.append("")
    return "\n".join(lines)


def evaluate_checkpoint(checkpoint: str | Path, data_root: str | Path | None = None, *, object_name: str | None = None,
                        textures: Sequence[int] | None = None, modes: Sequence[str] | None = None,
                        out_dir: str | Path | None = None, priors: bool = True, max_samples: int | None = None,
                        overlays: int = 4, device=None, model_path=None, progress: bool = True,
                        dataset=None) -> EvaluationReport:
    """Evaluate ``checkpoint`` on ``textures`` (default: the checkpoint's held-out texture) of
    ``object_name`` (default: the checkpoint's) under ``data_root`` (default: the training root).

    modes: systems to run (default: all the network supports: mono+parallel for a mono net, stereo for
    a stereo net). max_samples: cap per texture (evenly spaced frames). Returns the numbers and writes
    the files listed in the module docstring into ``out_dir`` (default ``<checkpoint dir>/eval``).
    """
    ck = load_checkpoint(checkpoint)
    cfg = ck.get("config", {})
    object_name = object_name or ck.get("object_name") or cfg.get("data", {}).get("object")
    data_root = data_root or cfg.get("data", {}).get("root")
    if object_name is None or data_root is None:
        raise ValueError("object_name and data_root: not given and not recorded in the checkpoint")
    views = int(ck["model_config"].get("views", 1))
    allowed = systems_for(views)
    modes = list(modes) if modes else list(allowed)
    for m in modes:
        if m not in allowed:
            raise ValueError(f"modes: a {views}-view network runs as {list(allowed)}, not {m!r}")
    if device is None:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if dataset is None:
        from .data.tod import TODDataset
        mp = model_path or cfg.get("data", {}).get("model_path")
        dataset = TODDataset(data_root, object_name, model_path=mp, keypoints=np.asarray(ck["keypoints_3d"]))
    if textures is None:
        tt = ck.get("test_texture")
        textures = [int(tt)] if tt is not None else list(dataset.textures)
    textures = [int(t) for t in textures]
    missing = [t for t in textures if t not in dataset.textures]
    if missing:
        raise ValueError(f"textures: {missing} not in {data_root}/{object_name} (has {dataset.textures})")
    net = _build_net(ck, device)
    per_tex_idx = {}
    for t in textures:
        idx = [i for i, e in enumerate(dataset.entries) if int(e[0]) == t]
        if max_samples is not None and len(idx) > max_samples:
            idx = [idx[int(j)] for j in np.linspace(0, len(idx) - 1, max_samples).round().astype(int)]
        per_tex_idx[t] = idx
    overlay_idx = []
    if overlays > 0:
        for t in textures:
            idx = per_tex_idx[t]
            take = max(1, overlays // len(textures))
            overlay_idx += [idx[int(j)] for j in np.linspace(0, len(idx) - 1, min(take, len(idx))).round().astype(int)]
        overlay_idx = overlay_idx[:max(overlays, len(textures))]
    from .metrics import summarize
    summaries: dict = {}
    summary_objs: dict = {}
    samples: dict = {}
    skipped = 0
    labels = {m: system_label(m, ck["model_config"].get("backbone", "resnet18")) for m in modes}
    for mode in modes:
        summaries[mode] = {}
        samples[mode] = []
        for t in textures:
            res = evaluate_indices(net, ck, dataset, per_tex_idx[t], mode=mode, priors=priors, device=device,
                                   progress=progress, keep_predictions=overlay_idx,
                                   desc=f"{labels[mode]} T{t}")
            summary_objs[(object_name, labels[mode], t)] = summarize(res.records)
            summaries[mode][t] = _summary_dict(summary_objs[(object_name, labels[mode], t)])
            samples[mode] += res.samples
            skipped += res.skipped
        summaries[mode]["average"] = _average_summaries({t: summaries[mode][t] for t in textures})
    report = EvaluationReport(summaries, samples, None, checkpoint=str(checkpoint), summary_objects=summary_objs,
                              labels=labels)
    if out_dir is None:
        out_dir = Path(checkpoint).resolve().parent / "eval"
    write_outputs(report, Path(out_dir), dataset=dataset, ck=ck, object_name=object_name,
                  overlay_indices=overlay_idx, skipped=skipped)
    return report


def write_outputs(report: EvaluationReport, out_dir: Path, *, dataset, ck: dict, object_name: str,
                  overlay_indices: Sequence[int], skipped: int = 0) -> None:
    """Write summary.json, per_sample.csv, bop/*.csv, tables, overlays and the accuracy curve."""
    from . import viz
    out_dir.mkdir(parents=True, exist_ok=True)
    report.out_dir = out_dir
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
    # per sample
    with open(out_dir / "per_sample.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["system", "texture", "pose", "frame", "detected", "failed", "p2d_px", "mae_m", "add_s_m",
                    "rotation_deg", "translation_m", "model_add_s_m", "labelled_mae_m", "mask_iou_left",
                    "mask_iou_right", "time_ms"])
        for m, ss in report.samples.items():
            for s in ss:
                r = s.record
                lab = None if r.labelled_errors_m is None else float(np.nanmean(r.labelled_errors_m))
                w.writerow([m, s.texture, s.pose, s.frame, int(r.detected), int(is_failed(r)),
                            *(_fmt(x) for x in (r.p2d_px, r.mae_m, r.add_s_m, r.rotation_deg, r.translation_m,
                                                r.model_add_s_m, lab, r.mask_iou_left, r.mask_iou_right, s.time_ms))])
    files["per_sample_csv"] = out_dir / "per_sample.csv"
    # BOP CSV
    files["bop_csv"] = _write_bop(report, out_dir / "bop", object_name)
    # tables
    md = format_summary_table(report.summaries, object_name, report.labels)
    published = _published_rows(object_name, report)
    (out_dir / "summary.md").write_text(md + "\n" + published)
    files["summary_md"] = out_dir / "summary.md"
    # thesis-layout tables beside the published rows: report.md, results.csv, summary.csv, report.json
    from .report import write_report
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
    report.files = files


def _fmt(x):
    if x is None:
        return ""
    if isinstance(x, float):
        return "inf" if math.isinf(x) else f"{x:.6g}"
    return x


def bop_object_id(object_name: str) -> int:
    """BOP obj_id of a TOD object: its 1-based position in the thesis's object order (ball_0 = 1)."""
    from .published import OBJECTS
    return OBJECTS.index(object_name) + 1 if object_name in OBJECTS else 0


def _write_bop(report: EvaluationReport, out_dir: Path, object_name: str) -> list[Path]:
    """One BOP results CSV per system, ``bop/<system>_tod-test.csv``; scene_id = 100 * texture + pose."""
    from .io.bop import BOPResult, write_bop_results
    paths = []
    for m, ss in report.samples.items():
        rows = [BOPResult(s.texture * 100 + s.pose, s.frame, bop_object_id(object_name), 1.0, s.R, s.t,
                          s.time_ms / 1e3) for s in ss if s.R is not None]
        out_dir.mkdir(parents=True, exist_ok=True)
        paths.append(write_bop_results(out_dir / f"{m}_tod-test.csv", rows))
    return paths


def _published_rows(object_name: str, report: EvaluationReport) -> str:
    """Summary (AUC, <2 cm in %, MAE in mm) beside the thesis's published rows for this object."""
    lines = [f"Summary for {object_name} (AUC and <2cm in %, MAE in mm; thesis Tables 4.53-4.54 layout)", "",
             "| meth. | AUC | <2cm | MAE |", "|---|---|---|---|"]
    from .published import METHODS, published_value
    for method in METHODS:
        vals = [published_value(method, k, object_name) for k in ("AUC", "<2cm", "MAE")]
        if any(v is not None for v in vals):
            lines.append(f"| {method} (published) | " + " | ".join("-" if v is None else f"{v:g}" for v in vals) + " |")
    for m, per in report.summaries.items():
        a = per["average"]
        lines.append(f"| {report.labels.get(m, SYSTEM_LABELS.get(m, m))} (this run) | {_pct(a.get('auc'))} | {_pct(a.get('lt_2cm'))} | {_mm(a.get('mae_m'))} |")
    return "\n".join(lines) + "\n"


def _pct(v):
    return "-" if v is None else f"{100 * v:.1f}"


def _mm(v):
    return "-" if v is None else f"{1000 * v:.1f}"
