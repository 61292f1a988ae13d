"""TOD's per-frame pieces, read without the dataset: the object model (``.obj`` with ``kp.NNN``
keypoint cubes), the label limits and checks, the ground-truth pose from labelled keypoints, the
projected-vertex masks, and the image / mask / depth readers (:class:`SampleError` on damaged files).

The ground-truth pose rules (1, 2 or >= 3 labelled keypoints) are described in :mod:`mvpvnet.data.tod`.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from ..geometry import kabsch, project, transform
from ..io.images import imread
from .tod_proto import LabelError, Target

__all__ = [
    "SampleError",
    "TODWarning",
    "TODModel",
    "max_pairwise_distance",
    "read_tod_model",
    "LABEL_LIMITS",
    "check_label_values",
    "labelled_keypoints_cam",
    "canonical_axis_rotation",
    "pose_from_keypoints",
    "project_mask",
    "read_rgb",
    "read_mask",
    "read_depth_exr",
]


class SampleError(RuntimeError):
    """A frame that cannot be loaded (damaged or inconsistent file); ``path`` and ``reason`` say why."""

    def __init__(self, path, reason):
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = str(reason)


class TODWarning(UserWarning):
    """A TOD file was skipped or replaced by a fallback."""


# ------------------------------------------------------------------------------------------ model
class TODModel(NamedTuple):
    """A TOD object model: vertices (N,3) m, labelled keypoints (M,3) m (kp.000 first), diameter_m
    (largest distance between two vertices)."""
    vertices: np.ndarray
    keypoints: np.ndarray
    diameter_m: float

    @property
    def bbox_diagonal_m(self) -> float:
        """Diagonal of the vertices' axis-aligned bounding box (the other diameter convention)."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def max_pairwise_distance(points: np.ndarray) -> float:
    """Largest distance between two of the (N,3) points (on the convex hull when N is large)."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points: expected shape (N, 3) with N >= 1, got {p.shape}")
    if len(p) > 200:
        from scipy.spatial import ConvexHull, QhullError

        try:
            p = p[ConvexHull(p).vertices]
        except QhullError:  # flat or degenerate sets: use every point
            pass
    from scipy.spatial.distance import pdist

    return float(pdist(p).max()) if len(p) > 1 else 0.0


def read_tod_model(path) -> TODModel:
    """Read a TOD ``.obj``: ``v`` lines only; ``o kp.NNN`` sections are 8-vertex cubes whose centres
    are the keypoints (sorted by NNN, whatever the file order); every other section is the mesh.

    Raises FileNotFoundError / ValueError naming the path (and line) on bad input.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: object model not found")
    sections: dict[str, list] = {}
    current = "mesh"
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            if parts[0] == "o":
                current = parts[1] if len(parts) > 1 else "mesh"
            elif parts[0] == "v":
                try:
                    xyz = [float(x) for x in parts[1:4]]
                except ValueError:
                    raise ValueError(f"{path}:{lineno}: bad vertex line {line.strip()!r}") from None
                if len(xyz) != 3:
                    raise ValueError(f"{path}:{lineno}: vertex needs 3 coordinates, got {line.strip()!r}")
                sections.setdefault(current, []).append(xyz)
    kp_names = sorted((n for n in sections if re.fullmatch(r"kp\.\d+", n)), key=lambda n: int(n[3:]))
    mesh = [v for n, vs in sections.items() if n not in kp_names for v in vs]
    if not mesh:
        raise ValueError(f"{path}: no mesh vertices")
    vertices = np.asarray(mesh, np.float64)
    keypoints = np.asarray([np.mean(sections[n], axis=0) for n in kp_names], np.float64).reshape(-1, 3)
    return TODModel(vertices, keypoints, max_pairwise_distance(vertices))


# ------------------------------------------------------------------------------------ pose labels
# What a label may hold; beyond these a value is a damaged file, not a camera or an object on a table.
LABEL_LIMITS = {"focal_px": 1e6, "pixel_px": 1e6, "baseline_m": 10.0, "depth_m": 1e3, "resolution_px": 1e5}


def check_label_values(path, target: Target) -> None:
    """LabelError naming the field of a non-finite or absurd intrinsic, baseline or keypoint."""
    cam = target.camera
    lim = LABEL_LIMITS
    checks = [("camera.fx", cam.fx, 0, lim["focal_px"]), ("camera.fy", cam.fy, 0, lim["focal_px"]),
              ("camera.cx", cam.cx, -lim["pixel_px"], lim["pixel_px"]),
              ("camera.cy", cam.cy, -lim["pixel_px"], lim["pixel_px"]),
              ("camera.baseline", cam.baseline, 0, lim["baseline_m"]),
              ("camera.resx", cam.resx, 0, lim["resolution_px"]), ("camera.resy", cam.resy, 0, lim["resolution_px"])]
    for name, value, lo, hi in checks:
        v = float(value)
        if not (math.isfinite(v) and lo <= v <= hi):
            raise LabelError(f"{path}: {name} = {value!r} is not finite or outside [{lo:g}, {hi:g}]")
    if not np.all(np.isfinite(target.transform)):
        raise LabelError(f"{path}: transform holds non-finite elements")
    for i, k in enumerate(target.keypoints):
        for name, value, hi in (("u", k.u, lim["pixel_px"]), ("v", k.v, lim["pixel_px"]),
                                ("x", k.x, lim["depth_m"]), ("y", k.y, lim["depth_m"]), ("z", k.z, lim["depth_m"])):
            v = float(value)
            if not (math.isfinite(v) and abs(v) <= hi):
                raise LabelError(f"{path}: keypoints[{i}].{name} = {value!r} is not finite or beyond +-{hi:g}")


def labelled_keypoints_cam(target: Target) -> np.ndarray:
    """Back-project a label's keypoints (u, v, z) into its camera: (M,3) m, NaN rows where u = v = −1."""
    cam = target.camera
    out = np.full((len(target.keypoints), 3), np.nan)
    for i, k in enumerate(target.keypoints):
        if k.labelled and k.z > 0:
            out[i] = ((k.u - cam.cx) * k.z / cam.fx, (k.v - cam.cy) * k.z / cam.fy, k.z)
    return out


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _perp_basis(axis, preferred):
    """Orthonormal (a, b, c): a = axis, b = the preferred direction made orthogonal to a."""
    a = _unit(np.asarray(axis, np.float64))
    for cand in preferred:
        b = cand - (cand @ a) * a
        if np.linalg.norm(b) > 1e-6:
            b = _unit(b)
            return np.stack([a, b, np.cross(a, b)], axis=1)
    raise ValueError("axis: degenerate")


def canonical_axis_rotation(axis_model: np.ndarray, axis_cam: np.ndarray) -> np.ndarray:
    """The rotation taking ``axis_model`` to ``axis_cam`` that brings the model's x axis closest to
    the camera's x axis (if the model x axis is the axis itself, its y axis is used; if the camera x
    axis is along ``axis_cam``, the camera's y axis). Returns (3,3)."""
    ex, ey = np.eye(3)[0], np.eye(3)[1]
    if np.linalg.norm(axis_model) == 0 or np.linalg.norm(axis_cam) == 0:
        raise ValueError("axis_model, axis_cam: must be non-zero")
    M = _perp_basis(axis_model, (ex, ey))
    C = _perp_basis(axis_cam, (ex, ey))
    return C @ M.T


def pose_from_keypoints(model_keypoints: np.ndarray, cam_keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth (R, t), model -> camera, from (M,3) model and (M,3) camera keypoints (NaN rows
    of ``cam_keypoints`` = unlabelled, ignored).

    1 model keypoint: R = I. 2 keypoints: :func:`canonical_axis_rotation` about their axis.
    >= 3 non-collinear: Kabsch. Raises ValueError when the labelled ones cannot fix the pose
    (a model with >= 3 keypoints but fewer than 3 labelled, or none labelled).
    """
    P = np.asarray(model_keypoints, np.float64)
    Q = np.asarray(cam_keypoints, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise ValueError(f"model_keypoints, cam_keypoints: expected two (M,3) arrays, got {P.shape}, {Q.shape}")
    ok = np.all(np.isfinite(Q), axis=1)
    M, n = len(P), int(ok.sum())
    if n == 0:
        raise ValueError("cam_keypoints: no labelled keypoint")
    if M == 1:
        return np.eye(3), Q[0] - P[0]
    if M == 2:
        if n < 2:
            raise ValueError("cam_keypoints: 1 of 2 keypoints labelled, axis undetermined")
        R = canonical_axis_rotation(P[0] - P[1], Q[0] - Q[1])
        return R, Q.mean(0) - R @ P.mean(0)
    if n < 3:
        raise ValueError(f"cam_keypoints: {n} of {M} keypoints labelled, rotation undetermined")
    Pv, Qv = P[ok], Q[ok]
    s = np.linalg.svd(Pv - Pv.mean(0), compute_uv=False)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        raise ValueError("model_keypoints: the labelled keypoints are collinear, rotation undetermined")
    return kabsch(Pv, Qv)


# ------------------------------------------------------------------------------------------ masks
def project_mask(vertices: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, shape: tuple[int, int],
                 extrinsic: np.ndarray | None = None) -> np.ndarray:
    """Silhouette (H,W) bool of a vertex-only model: mark the pixels of the projected vertices, then
    close the gaps (morphological closing, thesis §4.1) with a disc whose radius is the model's vertex
    spacing (90th percentile nearest-neighbour distance) at the object's median depth.

    vertices (N,3) model frame; (R, t) model -> reference camera; extrinsic: 4x4 camera <- reference
    (e.g. :func:`stereo_right_transform`), identity if None; shape = (H, W).
    """
    H, W = int(shape[0]), int(shape[1])
    V = np.asarray(vertices, np.float64)
    cam = transform(V, R, t)
    if extrinsic is not None:
        E = np.asarray(extrinsic, np.float64)
        cam = cam @ E[:3, :3].T + E[:3, 3]
    cam = cam[cam[:, 2] > 1e-6]
    mask = np.zeros((H, W), bool)
    if len(cam) == 0:
        return mask
    uv = project(cam, K)
    px = np.unique(np.rint(uv).astype(np.int64), axis=0)  # integer coordinates are pixel centres
    # closing radius: the model's vertex spacing (90th percentile of nearest-neighbour distances, so
    # randomly sampled models close too) seen at the object's median depth
    spacing = 1.0
    if len(V) > 1:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(V).query(V, k=2)
        K_ = np.asarray(K, np.float64)
        spacing = float(np.percentile(d[:, 1], 90)) * 0.5 * (K_[0, 0] + K_[1, 1]) / float(np.median(cam[:, 2]))
    r = int(np.ceil(min(max(spacing, 1.0), 64.0)))
    pad = 2 * r + 1
    canvas = np.zeros((H + 2 * pad, W + 2 * pad), np.uint8)
    keep = (px[:, 0] >= -pad) & (px[:, 0] < W + pad) & (px[:, 1] >= -pad) & (px[:, 1] < H + pad)
    canvas[px[keep, 1] + pad, px[keep, 0] + pad] = 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    canvas = cv2.morphologyEx(canvas, cv2.MORPH_CLOSE, kernel)
    return canvas[pad:pad + H, pad:pad + W].astype(bool)


# ------------------------------------------------------------------------------------------ files
def _decode(path: Path, flags: int, what: str) -> np.ndarray:
    """imread through bytes; a file that cannot be read or decoded is a SampleError naming it."""
    try:
        img = imread(path, flags)
    except OSError as exc:
        raise SampleError(path, f"cannot read the file ({exc.strerror or exc})") from None
    if img is None:
        raise SampleError(path, f"unreadable {what}")
    return img


def read_rgb(path: Path):
    """-> (H,W,3) uint8 RGB and the alpha channel (or None). Raises SampleError."""
    img = _decode(path, cv2.IMREAD_UNCHANGED, "image")
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    if img.dtype != np.uint8:
        raise SampleError(path, f"unsupported image type {img.dtype}")
    alpha = None
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        alpha = img[:, :, 3]
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise SampleError(path, f"unsupported channel count {img.shape[2]}")
    return np.ascontiguousarray(img), alpha


def read_mask(path: Path, shape) -> np.ndarray:
    m = _decode(path, cv2.IMREAD_GRAYSCALE, "mask")
    if m.shape != tuple(shape):
        raise SampleError(path, f"mask is {m.shape[1]}x{m.shape[0]}, image is {shape[1]}x{shape[0]}")
    return m > (127 if m.max() > 1 else 0)  # 0/255 as shipped; 0/1 from other writers


def read_depth_exr(path) -> np.ndarray:
    """One-channel EXR depth (m) -> (H,W) float32 (channel "D", else the first). Raises SampleError.

    Uses OpenCV when it was built with OpenEXR (and OPENCV_IO_ENABLE_OPENEXR is set), else the
    ``OpenEXR`` package.
    """
    path = Path(path)
    if os.environ.get("OPENCV_IO_ENABLE_OPENEXR", "").lower() in ("1", "on", "true", "yes"):
        try:
            d = imread(path, cv2.IMREAD_UNCHANGED)
        except OSError as exc:
            raise SampleError(path, f"cannot read the file ({exc.strerror or exc})") from None
        if d is not None:
            return (d if d.ndim == 2 else d[:, :, 0]).astype(np.float32)
    try:
        import OpenEXR
    except ImportError:
        raise SampleError(path, "cannot read EXR: install the OpenEXR package") from None
    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            key = "D" if "D" in ch else next(iter(ch))
            return np.asarray(ch[key].pixels, np.float32)
    except Exception as exc:  # OpenEXR raises bare RuntimeError/OSError kinds for damaged files
        raise SampleError(path, f"unreadable EXR ({exc})") from exc
