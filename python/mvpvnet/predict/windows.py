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

from ..nets.locator import CELL_PX, locator_prob

__all__ = ["Window", "CONTEXT", "ALIGN_PX", "MARGIN_PX", "check_two_stage", "object_box", "object_windows",
           "epipolar_windows", "crop_windows", "network_groups", "located_groups"]

CONTEXT = 2.0   # a window is at least this many times the object's box, on each axis
ALIGN_PX = 16   # window corners and sizes on the network's output stride: the whole image's feature grid
MARGIN_PX = 16  # a decoder region's outputs are the whole image's 8 px in from its sides: twice that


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


def object_box(prob: np.ndarray, same_rows: bool = False) -> tuple[float, float, float, float] | None:
    """(x0, y0, x1, y1), px of ``prob``'s grid (x1, y1 exclusive): the box of the connected region of
    object probability > 0.5 with the most probability mass -- the object, not a stray false positive.
    ``same_rows``: the box of that region and of every region on its rows, for the largest probability over
    the views of a rectified pair, where the other view's object lies on the same rows, one disparity away.
    prob: (h, w) float object probability. None when no pixel passes."""
    fg = (prob > 0.5).astype(np.uint8)
    if not fg.any():
        return None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    mass = np.bincount(labels.ravel(), weights=prob.ravel(), minlength=n)
    best = 1 + int(np.argmax(mass[1:]))
    top, bottom = stats[best, 1], stats[best, 1] + stats[best, 3]
    rows = stats[1:, 1], stats[1:, 1] + stats[1:, 3]
    boxes = stats[1:][(rows[0] < bottom) & (top < rows[1])] if same_rows else stats[best:best + 1]
    x0, y0 = boxes[:, 0].min(), boxes[:, 1].min()
    return float(x0), float(y0), float((boxes[:, 0] + boxes[:, 2]).max()), float((boxes[:, 1] + boxes[:, 3]).max())


def object_windows(coarse_prob: np.ndarray, coarse_scale: float, image_hw: tuple[int, int],
                   window_px: tuple[int, int], stacked: bool = False) -> list[Window | None]:
    """One window per network input, all of one size: at least ``window_px`` and ``CONTEXT`` x the largest
    object box, on the ``ALIGN_PX`` grid, inside the image, centred on each input's box.

    coarse_prob: (N, h, w) object probability of the coarse pass; ``stacked``: the inputs are stereo pairs and
    coarse_prob the largest over their views, whose box then holds both views' objects (``object_box``'s
    ``same_rows``). An input whose coarse pass found nothing gets None (the whole image). Returns N entries.
    """
    H, W = image_hw
    boxes = []
    for p in coarse_prob:
        b = object_box(p, same_rows=stacked)
        boxes.append(None if b is None else tuple(v / coarse_scale for v in b))
    found = [b for b in boxes if b is not None]
    if not found:
        return [None] * len(boxes)
    need_h = max(window_px[0], CONTEXT * max(b[3] - b[1] for b in found))
    need_w = max(window_px[1], CONTEXT * max(b[2] - b[0] for b in found))
    return _placed([None if b is None else ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for b in boxes], need_h, need_w, H, W)


def _placed(centres, need_h: float, need_w: float, H: int, W: int) -> list[Window | None]:
    """Windows of one size (need_h x need_w rounded up to the grid, at most the image) centred on ``centres``
    (None: no window), their corners on the grid, inside the image."""
    h = min(H, ALIGN_PX * math.ceil(need_h / ALIGN_PX))
    w = min(W, ALIGN_PX * math.ceil(need_w / ALIGN_PX))
    windows = []
    for c in centres:
        if c is None:
            windows.append(None)
            continue
        x0 = ALIGN_PX * round((c[0] - w / 2) / ALIGN_PX)
        y0 = ALIGN_PX * round((c[1] - h / 2) / ALIGN_PX)
        windows.append(Window(int(min(max(x0, 0), W - w)), int(min(max(y0, 0), H - h)), h, w))
    return windows


def epipolar_windows(boxes, K_ref: np.ndarray, K_views, T_views_ref, depth_range_m, image_hw: tuple[int, int],
                     window_px: tuple[int, int]) -> list[Window | None]:
    """Windows of the other cameras of a calibrated rig where the reference camera saw the object: the object's
    centre lies on the ray through its box's centre, between the depths it can be at, so in camera v on the
    projection of that stretch of ray; the window holds it and ``CONTEXT`` x the object's box around it.

    boxes: one (x0, y0, x1, y1) box (px of the reference image) or None per input; K_ref (3, 3); K_views and
    T_views_ref: per input, its camera's (3, 3) intrinsics and (4, 4) transform camera <- reference;
    depth_range_m: (near, far). All windows have one size. An input without a box, or whose stretch of ray
    is not in front of its camera, gets None (the whole image).
    """
    H, W = image_hw
    near, far = depth_range_m
    centres, need_h, need_w = [], float(window_px[0]), float(window_px[1])
    K_inv = np.linalg.inv(K_ref)
    for box, K_v, T in zip(boxes, K_views, T_views_ref):
        if box is None:
            centres.append(None)
            continue
        ray = K_inv @ np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 1.0])
        ends = np.array([z * ray for z in (near, far)]) @ T[:3, :3].T + T[:3, 3]
        if not np.all(ends[:, 2] > 1e-6):
            centres.append(None)
            continue
        uv = (ends / ends[:, 2:]) @ K_v.T
        grow = float(np.max(K_v[0, 0] / K_ref[0, 0] * np.array([near, far]) / ends[:, 2]))  # the object's size there
        span = np.ptp(uv[:, :2], axis=0)
        need_w = max(need_w, span[0] + CONTEXT * grow * (box[2] - box[0]))
        need_h = max(need_h, span[1] + CONTEXT * grow * (box[3] - box[1]))
        centres.append(tuple(uv[:, :2].mean(0)))
    return _placed(centres, need_h, need_w, H, W)


def crop_windows(x: torch.Tensor, windows: list[Window]) -> torch.Tensor:
    """(n, C, h, w): the windows of ``x`` (n, C, H, W), one per input, all of one size."""
    return torch.stack([x[i, :, win.y0:win.y0 + win.h, win.x0:win.x0 + win.w] for i, win in enumerate(windows)])


def network_groups(forward, x: torch.Tensor, coarse_scale, window_px, rig=None) -> list:
    """The network ``forward`` ((n, C, h, w) -> PVNetOutput) on the inputs ``x`` (N, C, H, W), in groups of one
    size: a list of (input indices, their windows or None for whole images, PVNetOutput).

    One stage (``coarse_scale`` None): every input whole. Two stages: the coarse pass, then each input's window
    where it found the object, the whole image where it did not. ``rig`` = (views, K (V, 3, 3), T_cam_ref,
    (near, far) m) for inputs ordered camera-major (input i: camera i // B, frame i % B): the reference
    camera's inputs first (one or two stages), then each other camera's :func:`epipolar_windows`.
    """
    return _with_rig(lambda items: _stage(forward, x, items, coarse_scale, window_px),
                     lambda items, wins: _windowed(forward, x, items, wins), x.shape[0], rig, tuple(x.shape[2:]),
                     window_px)


def _with_rig(reference, on_windows, N: int, rig, image_hw, window_px) -> list:
    """The groups of all N inputs: ``reference(items)`` gives those of the reference camera's inputs (all of them
    without a ``rig``), ``on_windows(items, windows)`` those of each other camera's inputs on the
    :func:`epipolar_windows` of the object the reference camera's outputs show."""
    if rig is None:
        return reference(list(range(N)))
    views, K, T_cam_ref, depths = rig
    B = N // views
    groups = reference(list(range(B)))
    boxes = _output_boxes(groups, B)
    others = list(range(B, N))
    wins = epipolar_windows([boxes[i % B] for i in others], K[0], [K[i // B] for i in others],
                            [T_cam_ref[i // B] for i in others], depths, image_hw, window_px)
    return groups + on_windows(others, wins)


def _stage(forward, x, items: list, coarse_scale, window_px) -> list:
    """The groups of ``x``'s inputs ``items``, whole (``coarse_scale`` None) or in two stages."""
    if coarse_scale is None:
        return [(items, None, forward(x if len(items) == len(x) else x[items]))]
    coarse = torch.nn.functional.interpolate(x[items], scale_factor=coarse_scale, mode="bilinear", antialias=True,
                                             align_corners=False)
    prob = torch.softmax(forward(coarse).seg, 2)[:, :, 1].amax(1).cpu().numpy()  # a stereo input: either view
    return _windowed(forward, x, items, object_windows(prob, coarse_scale, tuple(x.shape[2:]), window_px,
                                                       x.shape[1] > 3))


def _windowed(forward, x, items: list, wins: list) -> list:
    """The groups of ``x``'s inputs ``items`` on their windows ``wins`` (None: the whole image)."""
    found = [n for n, win in enumerate(wins) if win is not None]
    whole = [items[n] for n, win in enumerate(wins) if win is None]
    groups = []
    if found:
        found_wins = [wins[n] for n in found]
        groups.append(([items[n] for n in found], found_wins,
                       forward(crop_windows(x[[items[n] for n in found]], found_wins))))
    if whole:
        groups.append((whole, None, forward(x[whole])))
    return groups


def located_groups(encode, decode, locator, x: torch.Tensor, window_px, rig=None) -> list:
    """Groups as :func:`network_groups` gives them, the object found by the network's own locator: ``encode`` (n, C,
    H, W) -> (x2s, f4s, xp) runs the network up to its 1/4-resolution features over each whole image, the
    ``locator`` (:class:`mvpvnet.nets.locator.Locator`) reads the object's box off f4s, and ``decode`` (x2s, f4s,
    xp regions) -> PVNetOutput runs the rest of the decoder only on the window around it (``window_px`` and
    ``CONTEXT``, as :func:`object_windows`), grown by ``MARGIN_PX``: inside the window its outputs are those of
    the whole image. An input whose locator finds nothing is decoded whole. With a ``rig`` (as
    :func:`network_groups`) only the reference camera's inputs are located; each other camera's are decoded on
    the :func:`epipolar_windows` of the object the reference camera's outputs show.
    """
    H, W = x.shape[2:]
    feats = encode(x)
    prob = locator_prob(locator, feats[1].float())[:, :math.ceil(H / CELL_PX), :math.ceil(W / CELL_PX)].cpu().numpy()
    stacked = x.shape[1] > 3  # a stereo pair's channels: the window holds both views' objects
    return _with_rig(lambda items: _decoded(decode, feats, items, object_windows(prob[items], 1.0 / CELL_PX, (H, W),
                                                                                 window_px, stacked), (H, W)),
                     lambda items, wins: _decoded(decode, feats, items, wins, (H, W)), x.shape[0], rig, (H, W),
                     window_px)


def _output_boxes(groups, n: int) -> list:
    """The object's box (px of the whole image) or None in the outputs of each of the inputs 0 .. n-1 of ``groups``."""
    boxes = [None] * n
    for items, wins, out in groups:
        prob = torch.softmax(out.seg[:, 0], 1)[:, 1].cpu().numpy()
        for k, i in enumerate(items):
            box = object_box(prob[k])
            if box is not None and wins is not None:
                box = (box[0] + wins[k].x0, box[1] + wins[k].y0, box[2] + wins[k].x0, box[3] + wins[k].y0)
            boxes[i] = box
    return boxes


def _decoded(decode, feats, items: list, wins: list, image_hw) -> list:
    """The groups of the inputs ``items`` of the encoding ``feats`` (x2s, f4s, xp), decoded on their windows ``wins``
    (one size; None: the whole image) each grown by ``MARGIN_PX`` inside the padded image."""
    x2s, f4s, xp = feats
    (H, W), (Hp, Wp) = image_hw, xp.shape[2:]
    found = [(i, win) for i, win in zip(items, wins) if win is not None]
    whole = [i for i, win in zip(items, wins) if win is None]
    groups = []
    if found:
        h, w = found[0][1].h, found[0][1].w
        rh, rw = min(h + 2 * MARGIN_PX, Hp), min(w + 2 * MARGIN_PX, Wp)
        rh, rw = rh - rh % CELL_PX, rw - rw % CELL_PX
        parts, cuts = ([], [], []), []
        for i, win in found:
            ry = CELL_PX * (min(max(win.y0 - MARGIN_PX, 0), Hp - rh) // CELL_PX)
            rx = CELL_PX * (min(max(win.x0 - MARGIN_PX, 0), Wp - rw) // CELL_PX)
            for part, a, s in zip(parts, (x2s, f4s, xp), (2, CELL_PX, 1)):
                part.append(a[i, :, ry // s:(ry + rh) // s, rx // s:(rx + rw) // s])
            cuts.append((win.y0 - ry, win.x0 - rx))
        out = decode(*(torch.stack(p) for p in parts))
        seg = torch.stack([out.seg[n, ..., y:y + h, x_:x_ + w] for n, (y, x_) in enumerate(cuts)])
        vf = torch.stack([out.vector_field[n, ..., y:y + h, x_:x_ + w] for n, (y, x_) in enumerate(cuts)])
        groups.append(([i for i, _ in found], [win for _, win in found], type(out)(seg, vf)))
    if whole:
        out = decode(x2s[whole], f4s[whole], xp[whole])
        groups.append((whole, None, type(out)(out.seg[..., :H, :W], out.vector_field[..., :H, :W])))
    return groups
