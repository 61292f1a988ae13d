"""Two-stage inference's windows: where the coarse pass found the object, and the full-scale window around it.

The network runs once over the whole image at ``coarse_scale``; each network input's coarse mask gives the
object's box, and a window of at least ``window_px`` (the network's training crops) around it, at full scale,
is what the network sees next. The vector field is a field of directions, so keypoints voted in a window are
the image's keypoints less the window's offset: the offset is added back (the window's K is K with its
principal point moved by the offset) and its masks are pasted into the whole image for the validity tests.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np
import torch

__all__ = ["Window", "CONTEXT", "ALIGN_PX", "check_two_stage", "object_box", "object_windows", "crop_windows"]

CONTEXT = 2.0   # a window is at least this many times the object's box, on each axis
ALIGN_PX = 16   # window corners and sizes on the network's output stride: the whole image's feature grid


class Window(NamedTuple):
    """A full-scale window: its top-left pixel (x0, y0) and size h x w in the whole image."""
    x0: int
    y0: int
    h: int
    w: int


def check_two_stage(coarse_scale, window_px) -> tuple[float | None, tuple[int, int]]:
    """``coarse_scale`` (None, or in (0, 1)) and ``window_px`` ((h, w) ints >= 16) of a Predictor, checked."""
    if coarse_scale is not None:
        try:
            s = float(coarse_scale)
        except (TypeError, ValueError):
            s = math.nan
        if not 0.0 < s < 1.0:
            raise ValueError(f"coarse_scale: expected None (one stage) or a number in (0, 1), got {coarse_scale!r}")
        coarse_scale = s
    try:
        h, w = (int(v) for v in window_px)
        ok = all(float(v) == int(v) for v in window_px) and h >= 16 and w >= 16
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"window_px: expected (height, width), integers >= 16, got {window_px!r}")
    return coarse_scale, (h, w)


def object_box(prob: np.ndarray) -> tuple[float, float, float, float] | None:
    """(x0, y0, x1, y1), px of ``prob``'s grid (x1, y1 exclusive): the box of the connected region of
    object probability > 0.5 with the most probability mass -- the object, not a stray false positive.
    prob: (h, w) float object probability. None when no pixel passes."""
    fg = (prob > 0.5).astype(np.uint8)
    if not fg.any():
        return None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    mass = np.bincount(labels.ravel(), weights=prob.ravel(), minlength=n)
    best = 1 + int(np.argmax(mass[1:]))
    x, y, w, h = (int(v) for v in stats[best, :4])
    return float(x), float(y), float(x + w), float(y + h)


def object_windows(coarse_prob: np.ndarray, coarse_scale: float, image_hw: tuple[int, int],
                   window_px: tuple[int, int]) -> list[Window | None]:
    """One window per network input, all of one size: at least ``window_px`` and ``CONTEXT`` x the largest
    object box, on the ``ALIGN_PX`` grid, inside the image, centred on each input's box.

    coarse_prob: (N, h, w) object probability of the coarse pass (for a stereo input, the largest over its
    views). An input whose coarse pass found nothing gets None (the whole image). Returns N entries.
    """
    H, W = image_hw
    boxes = []
    for p in coarse_prob:
        b = object_box(p)
        boxes.append(None if b is None else tuple(v / coarse_scale for v in b))
    found = [b for b in boxes if b is not None]
    if not found:
        return [None] * len(boxes)
    need_h = max(window_px[0], CONTEXT * max(b[3] - b[1] for b in found))
    need_w = max(window_px[1], CONTEXT * max(b[2] - b[0] for b in found))
    h = min(H, ALIGN_PX * math.ceil(need_h / ALIGN_PX))
    w = min(W, ALIGN_PX * math.ceil(need_w / ALIGN_PX))
    windows = []
    for b in boxes:
        if b is None:
            windows.append(None)
            continue
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        x0 = ALIGN_PX * round((cx - w / 2) / ALIGN_PX)
        y0 = ALIGN_PX * round((cy - h / 2) / ALIGN_PX)
        windows.append(Window(int(min(max(x0, 0), W - w)), int(min(max(y0, 0), H - h)), h, w))
    return windows


def crop_windows(x: torch.Tensor, windows: list[Window]) -> torch.Tensor:
    """(n, C, h, w): the windows of ``x`` (n, C, H, W), one per input, all of one size."""
    return torch.stack([x[i, :, win.y0:win.y0 + win.h, win.x0:win.x0 + win.w] for i, win in enumerate(windows)])
