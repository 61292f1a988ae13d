"""Cameras beyond the rectified pair: a sequence folder's ``rig.json`` (docs/tod-format.md, "More cameras").

``rig.json`` (written by ``mvpvnet-synth --rig trinocular``, or by hand for a rig of one's own) names
every camera of the sequence: its files' suffix, its intrinsics and its transform camera <- left::

    {"reference": "L", "image_size": [W, H],
     "views": {"L": {...}, "R": {...},
               "T": {"image": "NNNNNN_T.png", "mask": "NNNNNN_mask_T.png", "K": [[...]], "T_cam_left": [[...]]}}}

The pair (L, R) is read as TOD's files always are; the reader adds the other cameras, in file order.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..geometry import check_rigid_transform, project
from ..io.calibration import check_image_side, check_intrinsics
from .tod_labels import SampleError, project_mask, read_mask, read_rgb

__all__ = ["RigCamera", "CameraView", "read_rig_json", "load_camera_views", "PAIR_NAMES"]

PAIR_NAMES = ("L", "R")


class RigCamera(NamedTuple):
    """One camera of ``rig.json`` beyond the pair: name, file patterns (NNNNNN = the frame), K (3, 3) and
    T_cam_left (4, 4) camera <- left."""
    name: str
    image: str
    mask: str | None
    K: np.ndarray
    T_cam_left: np.ndarray


class CameraView(NamedTuple):
    """One frame seen by a camera beyond the pair: name, image RGB uint8 (H, W, 3), mask bool (H, W),
    K (3, 3), T_cam_left (4, 4) camera <- left, keypoints (K, 2) px (the network's keypoints projected)."""
    name: str
    image: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_cam_left: np.ndarray
    keypoints: np.ndarray


def _matrix(value, shape, where: str) -> np.ndarray:
    """A JSON matrix: rows of numbers (true / false, strings and nulls refused: numpy would read true as 1)."""
    rows = value if isinstance(value, list) and all(isinstance(r, list) for r in value) else None
    if rows is None or [len(r) for r in rows] != [shape[1]] * shape[0]:
        raise ValueError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix (a list of rows), got {value!r:.80}")
    for v in (v for r in rows for v in r):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}: expected finite numbers, got {v!r:.40} ({type(v).__name__})")
    m = np.asarray(rows, np.float64)
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: expected finite numbers, got {m.tolist()}")
    return m


def _image_size(data: dict, path: Path):
    """``image_size`` [W, H] of rig.json, or None when absent."""
    size = data.get("image_size")
    if size is None:
        return None
    if not isinstance(size, list) or len(size) != 2:
        raise ValueError(f"{path}: image_size: expected [width, height], got {size!r:.60}")
    return tuple(check_image_side(v, f"{path}: image_size") for v in size)


def read_rig_json(path) -> tuple[RigCamera, ...]:
    """The cameras of ``path`` (a ``rig.json``) other than L and R. ValueError names the file, the camera and
    the field: K a camera matrix (positive focal lengths, last row [0, 0, 1]; against ``image_size`` when
    given, as :func:`mvpvnet.io.calibration.check_intrinsics` checks a calibration's), T_cam_left a rigid
    transform."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable JSON file ({exc})") from None
    views = data.get("views") if isinstance(data, dict) else None
    if not isinstance(views, dict):
        raise ValueError(f"{path}: field 'views' missing or not an object")
    size = _image_size(data, path)
    out = []
    for name, v in views.items():
        if name in PAIR_NAMES:
            continue
        where = f"{path}: views.{name}"
        if not isinstance(v, dict) or not isinstance(v.get("image"), str) or "NNNNNN" not in v["image"]:
            raise ValueError(f"{where}.image: expected a file pattern with NNNNNN (e.g. 'NNNNNN_{name}.png')")
        mask = v.get("mask")
        if mask is not None and (not isinstance(mask, str) or "NNNNNN" not in mask):
            raise ValueError(f"{where}.mask: expected a file pattern with NNNNNN or null")
        K = check_intrinsics(_matrix(v.get("K"), (3, 3), f"{where}.K"), f"{where}.K", size)
        T = check_rigid_transform(_matrix(v.get("T_cam_left"), (4, 4), f"{where}.T_cam_left"), f"{where}.T_cam_left")
        out.append(RigCamera(str(name), v["image"], mask, K, T))
    return tuple(out)


def load_camera_views(folder: Path, frame: int, cameras, shape, vertices, R, t,
                      keypoints_3d) -> tuple[CameraView, ...]:
    """Frame ``frame`` of ``folder`` in ``cameras`` (RigCamera); ``shape`` the left image's (H, W, 3);
    (R, t) model -> left camera. Masks missing on disk are projected from ``vertices``. SampleError for a
    missing or damaged file."""
    views = []
    stem = f"{frame:06d}"
    for cam in cameras:
        img_path = folder / cam.image.replace("NNNNNN", stem)
        if not img_path.is_file():
            raise SampleError(img_path, f"missing (rig.json lists camera {cam.name})")
        image, _ = read_rgb(img_path)
        if image.shape != shape:
            raise SampleError(img_path, f"image is {image.shape[1]}x{image.shape[0]}, left is {shape[1]}x{shape[0]}")
        mask_path = folder / cam.mask.replace("NNNNNN", stem) if cam.mask else None
        if mask_path is not None and mask_path.is_file():
            mask = read_mask(mask_path, shape[:2])
        else:
            mask = project_mask(vertices, cam.K, R, t, shape[:2], cam.T_cam_left)
        x = (cam.T_cam_left[:3, :3] @ (keypoints_3d @ R.T + t).T).T + cam.T_cam_left[:3, 3]
        views.append(CameraView(cam.name, image, mask, cam.K.copy(), cam.T_cam_left.copy(),
                                project(x, cam.K)))
    return tuple(views)
