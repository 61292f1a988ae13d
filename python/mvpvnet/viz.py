"""Pictures of results, drawn with OpenCV only: pose overlays (thesis Figs. 4.14-4.20) and curves.

Colours (RGB) follow the thesis: ground truth green, Mono blue, multi-view (parallel / stereo) magenta,
predicted mask yellow; keypoints are crosses (ground truth green, predicted in the system's colour).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from .geometry import project
from .io.images import imwrite
from .systems import MULTI_VIEW_SYSTEMS, overlay_label

__all__ = ["GT_RGB", "MONO_RGB", "MULTI_RGB", "MASK_RGB", "box_corners", "draw_box", "draw_crosses", "overlay_mask",
           "pose_overlay", "write_overlays", "accuracy_curve", "accuracy_curve_png", "line_plot_png"]

GT_RGB = (0, 200, 0)
MONO_RGB = (40, 90, 255)
MULTI_RGB = (230, 0, 230)
MASK_RGB = (255, 230, 0)
_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def box_corners(vertices: np.ndarray) -> np.ndarray:
    """(8,3) corners of the axis-aligned box of model vertices (N,3), corner i = bits (x, y, z) of i."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    return np.array([[(hi if (i >> 2) & 1 else lo)[0], (hi if (i >> 1) & 1 else lo)[1], (hi if i & 1 else lo)[2]]
                     for i in range(8)])


def _visible(X_cam: np.ndarray) -> bool:
    return bool(np.all(X_cam[:, 2] > 1e-3))


def draw_box(image: np.ndarray, corners_model: np.ndarray, K, R, t, color, thickness: int = 2) -> np.ndarray:
    """Draw the projected 3D box (in place) of the pose (R, t) -- model -> this camera."""
    Xc = corners_model @ np.asarray(R).T + np.asarray(t).reshape(3)
    if not _visible(Xc):
        return image
    uv = project(Xc, np.asarray(K, np.float64))
    if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
        return image
    pts = np.round(uv).astype(np.int64)
    for a, b in _EDGES:
        cv2.line(image, tuple(int(x) for x in pts[a]), tuple(int(x) for x in pts[b]), color, thickness, cv2.LINE_AA)
    return image


def draw_crosses(image: np.ndarray, points_px: np.ndarray, color, size: int = 5, thickness: int = 1) -> np.ndarray:
    """Draw an x-shaped cross (in place) at each (u, v) of points_px (N,2)."""
    for u, v in np.asarray(points_px, np.float64).reshape(-1, 2):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        p = (int(round(u)), int(round(v)))
        cv2.line(image, (p[0] - size, p[1] - size), (p[0] + size, p[1] + size), color, thickness, cv2.LINE_AA)
        cv2.line(image, (p[0] - size, p[1] + size), (p[0] + size, p[1] - size), color, thickness, cv2.LINE_AA)
    return image


def overlay_mask(image: np.ndarray, mask: np.ndarray, color=MASK_RGB, alpha: float = 0.4) -> np.ndarray:
    """Blend ``color`` into the pixels of ``mask`` (returns a new image)."""
    out = image.copy()
    m = np.asarray(mask, bool)
    out[m] = ((1 - alpha) * out[m].astype(np.float32) + alpha * np.array(color, np.float32)).astype(np.uint8)
    return out


def pose_overlay(left: np.ndarray, right: np.ndarray, K, baseline_m: float, corners_model: np.ndarray,
                 R_gt, t_gt, *, keypoints_3d: np.ndarray, mono=None, multi=None, masks=None,
                 keypoints_px=None, multi_label: str = "multi-view") -> np.ndarray:
    """Side-by-side left | right RGB picture of one frame.

    mono / multi: (R, t) estimates (model -> left camera) or None; masks: (V,H,W) predicted masks;
    keypoints_px: (V,K,2) voted keypoints. The right view uses t + (-b, 0, 0).
    """
    shift = np.array([-float(baseline_m), 0.0, 0.0])
    views = []
    for v, img in enumerate((left, right)):
        pic = np.ascontiguousarray(img.copy())
        if masks is not None and v < len(masks):
            pic = overlay_mask(pic, masks[v])
        off = shift if v == 1 else 0.0
        draw_box(pic, corners_model, K, R_gt, np.asarray(t_gt) + off, GT_RGB)
        if mono is not None:
            draw_box(pic, corners_model, K, mono[0], np.asarray(mono[1]) + off, MONO_RGB)
        if multi is not None:
            draw_box(pic, corners_model, K, multi[0], np.asarray(multi[1]) + off, MULTI_RGB)
        draw_crosses(pic, project(np.asarray(keypoints_3d) @ np.asarray(R_gt).T + np.asarray(t_gt) + off,
                                  np.asarray(K, np.float64)), GT_RGB)
        if keypoints_px is not None and v < len(keypoints_px):
            draw_crosses(pic, keypoints_px[v], MULTI_RGB if multi is not None else MONO_RGB)
        views.append(pic)
    canvas = np.concatenate([views[0], np.full((left.shape[0], 4, 3), 255, np.uint8), views[1]], axis=1)
    legend = [("ground truth", GT_RGB)] + ([("Mono", MONO_RGB)] if mono is not None else []) + \
             ([(multi_label, MULTI_RGB)] if multi is not None else [])
    x = 6
    scale = max(0.35, left.shape[0] / 720)
    for text, col in legend:
        cv2.putText(canvas, text, (x, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, col, 1, cv2.LINE_AA)
        x += int(len(text) * 10 * scale) + 12
    return canvas


def write_overlays(out_dir: str | Path, dataset, samples: Mapping[str, Sequence], indices: Sequence[int],
                   ck: dict) -> list[Path]:
    """One PNG per frame in ``indices``: Mono (blue) and the multi-view system (magenta) when evaluated.

    samples: {system: [SampleOutcome]}. Keypoint crosses and masks come from the multi-view system when
    present, else from Mono.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    by_mode = {m: {s.index: s for s in ss} for m, ss in samples.items()}
    corners = box_corners(dataset.model.vertices)
    kp3d = np.asarray(ck["keypoints_3d"], np.float64)
    written = []
    for i in indices:
        mono = by_mode.get("mono", {}).get(i)
        multi_mode = next((m for m in MULTI_VIEW_SYSTEMS if i in by_mode.get(m, {})), None)
        multi = by_mode[multi_mode][i] if multi_mode else None
        if mono is None and multi is None:
            continue
        s = dataset[i]
        src = multi if multi is not None and multi.masks is not None else mono
        label = overlay_label(multi_mode)
        pic = pose_overlay(s.left, s.right, s.K, s.baseline, corners, s.R, s.t, keypoints_3d=kp3d,
                           mono=None if mono is None or mono.R is None else (mono.R, mono.t),
                           multi=None if multi is None or multi.R is None else (multi.R, multi.t),
                           masks=src.masks, keypoints_px=src.keypoints_px, multi_label=label)
        path = out_dir / f"T{s.texture}_pose{s.pose}_{s.frame:06d}.png"
        imwrite(path, cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
        written.append(path)
    return written


def accuracy_curve(errors_m: Sequence[float], max_threshold_m: float = 0.10, steps: int = 101):
    """(thresholds_m (steps,), accuracy (steps,)): share of errors below each threshold in [0, max]."""
    e = np.asarray(list(errors_m), np.float64)
    th = np.linspace(0.0, max_threshold_m, steps)
    acc = np.array([np.mean(e < x) if e.size else np.nan for x in th])
    return th, acc


def line_plot_png(path: str | Path, series: Mapping[str, tuple], *, xlabel: str, ylabel: str, title: str,
                  x_scale: float = 1.0, y_range=(0.0, 1.0), size=(640, 420)) -> Path:
    """Minimal line plot written with OpenCV: series {label: (x, y)}; x values multiplied by x_scale on ticks."""
    W, H = size
    ml, mr, mt, mb = 60, 20, 36, 50
    img = np.full((H, W, 3), 255, np.uint8)
    xs = np.concatenate([np.asarray(v[0], float) for v in series.values()]) if series else np.array([0.0, 1.0])
    x0, x1 = float(np.nanmin(xs)), float(np.nanmax(xs))
    x1 = x1 if x1 > x0 else x0 + 1
    y0, y1 = y_range
    px = lambda x: int(ml + (x - x0) / (x1 - x0) * (W - ml - mr))  # noqa: E731
    py = lambda y: int(H - mb - (y - y0) / (y1 - y0) * (H - mt - mb))  # noqa: E731
    for k in range(6):
        yv = y0 + (y1 - y0) * k / 5
        cv2.line(img, (ml, py(yv)), (W - mr, py(yv)), (225, 225, 225), 1)
        cv2.putText(img, f"{yv:.1f}", (8, py(yv) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xv = x0 + (x1 - x0) * k / 5
        cv2.line(img, (px(xv), mt), (px(xv), H - mb), (225, 225, 225), 1)
        cv2.putText(img, f"{xv * x_scale:g}", (px(xv) - 10, H - mb + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.rectangle(img, (ml, mt), (W - mr, H - mb), (0, 0, 0), 1)
    palette = [MONO_RGB, MULTI_RGB, (230, 120, 0), (0, 160, 160), (120, 120, 120)]
    for n, (label, (x, y)) in enumerate(series.items()):
        col = palette[n % len(palette)][::-1]  # drawn in BGR, saved as BGR
        pts = np.array([(px(a), py(b)) for a, b in zip(x, y) if np.isfinite(b)], np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, col, 2, cv2.LINE_AA)
        cv2.putText(img, label, (W - mr - 150, mt + 20 + 18 * n), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
    cv2.putText(img, title, (ml, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (W // 2 - 60, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (4, mt - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imwrite(path, img)
    return path


def accuracy_curve_png(path: str | Path, errors_by_system: Mapping[str, Sequence[float]], *, title: str,
                       max_threshold_m: float = 0.10) -> Path:
    """ADD(-S) accuracy vs threshold (0-10 cm, the AUC curve of §4.2) for each system."""
    series = {k: accuracy_curve(v, max_threshold_m) for k, v in errors_by_system.items()}
    return line_plot_png(path, series, xlabel="threshold [cm]", ylabel="accuracy", title=title, x_scale=100.0)
