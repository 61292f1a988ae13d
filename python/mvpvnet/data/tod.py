"""Reader of the raw TOD (KeyPose transparent object) dataset layout.

Layout (docs/tod-format.md)::

    <root>/<object>/texture_<T>_pose_<P>/NNNNNN_{L,R}.png, NNNNNN_{L,R}.pbtxt, NNNNNN_mask.png, ...
    <root>/objects/<object>.obj

Ground-truth pose: TOD stores no object pose, only labelled keypoints (u, v, z) per image. They are
back-projected into the left camera and the model's labelled keypoints are fitted to them
(Kabsch/Umeyama). With 1 keypoint (ball) the rotation is free: R = I (model axes parallel to the left
camera's). With 2 keypoints (bottles, cups: both on the symmetry axis) the rotation about the axis is
free: the one that brings the model's x axis closest to the camera's x axis is chosen, a function of
the view, so off-axis network keypoints land where a network can learn them from the image.

Damaged data policy: construction scans the folders (cheap: file existence and label parsing). A
frame lacking ``_L.png``, ``_R.png`` or ``_L.pbtxt``, with an unparsable label, or with too few
labelled keypoints to fix the pose, is left out with a warning and recorded in ``dataset.skipped``.
Images are read lazily; an unreadable image or mask found at load time raises :class:`SampleError`
(also recorded in ``dataset.skipped``); :func:`iter_valid` and training loops catch it and go on.
"""
from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import cv2
import numpy as np

from ..geometry import kabsch, project, stereo_right_transform, transform
from ..keypoints import fps_keypoints
from ..io.images import imread
from ..metrics import is_symmetric
from .tod_proto import LabelError, Target, parse_data_params, parse_key_targets

__all__ = [
    "TODModel",
    "read_tod_model",
    "max_pairwise_distance",
    "labelled_keypoints_cam",
    "pose_from_keypoints",
    "canonical_axis_rotation",
    "project_mask",
    "read_depth_exr",
    "SampleError",
    "TODWarning",
    "FrameLabel",
    "StereoSample",
    "TODDataset",
    "iter_valid",
    "TextureSplit",
    "leave_one_texture_out",
    "THESIS_TABLE_4_1",
    "LABELLED_KEYPOINT_PERMUTATIONS",
]

_FOLDER_RE = re.compile(r"^texture_(\d+)_pose_(\d+)$")
_FRAME_RE = re.compile(r"^(\d{6})_(L\.png|R\.png|L\.pbtxt)$")

# Thesis Table 4.1: model m trains on every texture but m and is tested on texture m.
THESIS_TABLE_4_1 = {m: (tuple(t for t in range(10) if t != m), m) for m in range(10)}

# Equivalent orders of TOD's labelled keypoints (docs/tod-format.md: tree_0's 2 and 3 may swap).
LABELLED_KEYPOINT_PERMUTATIONS = {"tree_0": ((0, 1, 2, 3), (0, 1, 3, 2))}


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


def _check_label_values(path, target: Target) -> None:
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
def _read_rgb(path: Path):
    """-> (H,W,3) uint8 RGB and the alpha channel (or None). Raises SampleError."""
    try:
        img = imread(path, cv2.IMREAD_UNCHANGED)
    except OSError as exc:
        raise SampleError(path, f"cannot read the file ({exc.strerror or exc})") from None
    if img is None:
        raise SampleError(path, "unreadable image")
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


def _read_mask(path: Path, shape) -> np.ndarray:
    try:
        m = imread(path, cv2.IMREAD_GRAYSCALE)
    except OSError as exc:
        raise SampleError(path, f"cannot read the file ({exc.strerror or exc})") from None
    if m is None:
        raise SampleError(path, "unreadable mask")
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


# ----------------------------------------------------------------------------------------- sample
class FrameLabel(NamedTuple):
    """A frame's label, ready without reading images: K (3,3), baseline (m), pose (R, t) model ->
    left camera, labelled keypoints in the left camera (M,3, NaN = unlabelled), image size (W, H)."""
    K: np.ndarray
    baseline: float
    R: np.ndarray
    t: np.ndarray
    labelled_keypoints_cam: np.ndarray
    size: tuple[int, int]


@dataclass
class StereoSample:
    """One TOD stereo frame. Images RGB uint8 (H,W,3); masks bool (H,W); K (3,3) shared by both
    rectified views; baseline m; (R, t) float64 model -> left camera; keypoints_3d (K,3) model frame
    (the network's keypoints); keypoints_left / _right (K,2) px their projections;
    labelled_keypoints_cam (M,3) m TOD's keypoints in the left camera (NaN = unlabelled); texture,
    pose (sequence index P of texture_T_pose_P), frame (NNNNNN); path: the left image. Depth maps
    (H,W float32, m) only when loaded with ``depth=True`` and present on disk, else None."""
    left: np.ndarray
    right: np.ndarray
    mask_left: np.ndarray
    mask_right: np.ndarray
    K: np.ndarray
    baseline: float
    R: np.ndarray
    t: np.ndarray
    keypoints_3d: np.ndarray
    keypoints_left: np.ndarray
    keypoints_right: np.ndarray
    labelled_keypoints_cam: np.ndarray
    object_name: str
    texture: int
    pose: int
    frame: int
    path: str
    depth_transparent: np.ndarray | None = None
    depth_opaque: np.ndarray | None = None


def _find_model(root: Path, object_name: str) -> Path:
    for cand in (root / "objects" / f"{object_name}.obj", root / object_name / f"{object_name}.obj",
                 root / f"{object_name}.obj"):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"{root / 'objects' / (object_name + '.obj')}: object model not found "
                            f"(pass model_path=...)")


def _sidecar_symmetric(model_path: Path, object_name: str) -> bool:
    """Symmetry for ADD-S: ``"symmetric"`` of the model's ``<name>.json`` sidecar (written by
    ``mvpvnet-synth --model``) when there is one, else TOD's rule by name (ball, bottles, cups)."""
    side = Path(model_path).with_suffix(".json")
    if not side.is_file():
        return is_symmetric(object_name)
    import json

    try:
        flag = json.loads(side.read_text(encoding="utf-8")).get("symmetric")
    except (OSError, ValueError, AttributeError) as exc:
        raise ValueError(f"{side}: unreadable object sidecar ({exc})") from None
    if not isinstance(flag, bool):
        raise ValueError(f"{side}: 'symmetric' must be true or false, got {flag!r}")
    return flag


class TODDataset:
    """Stereo samples of one TOD object: ``TODDataset(root, "mug_0")[i] -> StereoSample``.

    root: folder holding ``<object_name>/texture_T_pose_P/`` (or the object folder itself).
    textures: keep only these textures (default all). model_path: the ``.obj`` (default
    ``<root>/objects/<object>.obj``, then ``<root>/<object>/<object>.obj``, ``<root>/<object>.obj``).
    keypoints: "fps9" (8 FPS vertices + bbox centre, the network's keypoints), "tod" (TOD's labelled
    keypoints) or a (K,3) array in the model frame.

    Attributes: model (TODModel), model_path, keypoints_3d (K,3), symmetric (from the model's
    ``<object>.json`` sidecar when present, else TOD's objects by name), diameter_m, entries (list of
    (texture, pose, frame, folder)), textures (sorted ints present), skipped (list of (path, reason)),
    labelled_keypoint_permutations. Masks: left from ``_mask.png``, else the left PNG's alpha, else
    projected vertices (objects shipped without masks, e.g. ball_0); right from ``_mask_R.png`` when
    present, else projected vertices with the right camera. See the module docstring for damaged files.
    """

    def __init__(self, root, object_name: str, textures: Sequence[int] | None = None, model_path=None,
                 keypoints="fps9"):
        self.root = Path(root)
        self.object_name = str(object_name)
        obj_dir = self.root / self.object_name
        if not obj_dir.is_dir():
            if self.root.name == self.object_name and self.root.is_dir():
                obj_dir = self.root
            else:
                raise FileNotFoundError(f"{obj_dir}: object folder not found")
        self.object_dir = obj_dir
        self.model_path = Path(model_path) if model_path is not None else _find_model(
            self.root if obj_dir != self.root else self.root.parent, self.object_name)
        self.model = read_tod_model(self.model_path)
        if len(self.model.keypoints) == 0:
            raise ValueError(f"model_path: {self.object_name} model has no 'o kp.NNN' keypoints")
        if isinstance(keypoints, str):
            if keypoints == "fps9":
                self.keypoints_3d = fps_keypoints(self.model.vertices, 8)
            elif keypoints == "tod":
                self.keypoints_3d = self.model.keypoints.copy()
            else:
                raise ValueError(f"keypoints: expected 'fps9', 'tod' or a (K,3) array, got {keypoints!r}")
        else:
            kp = np.asarray(keypoints, np.float64)
            if kp.ndim != 2 or kp.shape[1] != 3 or len(kp) == 0:
                raise ValueError(f"keypoints: expected a (K,3) array, got shape {kp.shape}")
            self.keypoints_3d = kp
        self.symmetric = _sidecar_symmetric(self.model_path, self.object_name)
        self.diameter_m = self.model.diameter_m
        self.labelled_keypoint_permutations = LABELLED_KEYPOINT_PERMUTATIONS.get(
            self.object_name, (tuple(range(len(self.model.keypoints))),))
        self.skipped: list[tuple[str, str]] = []
        self.entries: list[tuple[int, int, int, Path]] = []
        self._labels: list[FrameLabel] = []
        self._warned_fallback = False
        want = None if textures is None else {int(t) for t in textures}
        self._scan(want)
        self.textures = sorted({e[0] for e in self.entries})
        self._ships_masks = any(True for _ in self.object_dir.glob("texture_*_pose_*/*_mask.png"))

    # -------------------------------------------------------------------------------- scanning
    def _skip(self, path, reason):
        item = (str(path), str(reason))
        if item not in self.skipped:
            self.skipped.append(item)
            warnings.warn(f"{path}: {reason}; skipped", TODWarning, stacklevel=3)

    def _scan(self, want):
        folders = []
        for d in self.object_dir.iterdir():
            m = _FOLDER_RE.match(d.name)
            if m and d.is_dir():
                folders.append((int(m.group(1)), int(m.group(2)), d))
        folders.sort()
        for tex, pose, folder in folders:
            if want is not None and tex not in want:
                continue
            params = None
            if (folder / "data_params.pbtxt").is_file():
                try:
                    params = parse_data_params(folder / "data_params.pbtxt")
                except LabelError as exc:
                    self._skip(folder / "data_params.pbtxt", f"{exc.args[0].split(': ', 1)[-1]} (using per-frame labels)")
                except OSError as exc:
                    self._skip(folder / "data_params.pbtxt", f"cannot read the file ({exc.strerror or exc}; "
                                                             f"using per-frame labels)")
            files: dict[int, set] = {}
            try:
                for f in folder.iterdir():
                    m = _FRAME_RE.match(f.name)
                    if m:
                        files.setdefault(int(m.group(1)), set()).add(m.group(2))
            except OSError as exc:  # a folder that cannot be listed (permissions, I/O): skipped like a damaged file
                self._skip(folder, f"cannot read the folder ({exc.strerror or exc})")
                continue
            for frame in sorted(files):
                missing = [s for s in ("L.png", "R.png", "L.pbtxt") if s not in files[frame]]
                if missing:
                    self._skip(folder / f"{frame:06d}_{missing[0]}", "missing file")
                    continue
                label_path = folder / f"{frame:06d}_L.pbtxt"
                try:
                    label = self._label(label_path, params)
                except OSError as exc:
                    self._skip(label_path, f"cannot read the file ({exc.strerror or exc})")
                    continue
                except (LabelError, ValueError) as exc:
                    msg = str(exc)
                    self._skip(label_path, msg.split(": ", 1)[1] if msg.startswith(str(label_path)) else msg)
                    continue
                self.entries.append((tex, pose, frame, folder))
                self._labels.append(label)

    def _label(self, path: Path, params) -> FrameLabel:
        target = parse_key_targets(path)
        cam = target.camera
        _check_label_values(path, target)
        baseline = float(cam.baseline) or (float(params.camera.baseline) if params is not None else 0.0)
        if not baseline > 0:
            raise LabelError(f"{path}: camera.baseline missing or not positive")
        if not (cam.fx > 0 and cam.fy > 0):
            raise LabelError(f"{path}: camera.fx/fy not positive")
        M = len(self.model.keypoints)
        if len(target.keypoints) != M:
            raise LabelError(f"{path}: {len(target.keypoints)} keypoints, the {self.object_name} model has {M}")
        kp_cam = labelled_keypoints_cam(target)
        R, t = pose_from_keypoints(self.model.keypoints, kp_cam)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.linalg.norm(t) <= LABEL_LIMITS["depth_m"]):
            raise LabelError(f"{path}: the keypoints give no plausible pose (t = {np.round(t, 3).tolist()} m)")
        size = (int(cam.resx), int(cam.resy)) if cam.resx > 0 and cam.resy > 0 else (
            (int(params.resx), int(params.resy)) if params is not None else (0, 0))
        return FrameLabel(cam.K, baseline, R, t, kp_cam, size)

    # --------------------------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self.entries)

    def label(self, index: int) -> FrameLabel:
        """The parsed label and ground-truth pose of entry ``index`` (no image is read)."""
        return self._labels[self._index(index)]

    def _index(self, index):
        i = int(index)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        return i

    def __getitem__(self, index: int) -> StereoSample:
        return self.load(index)

    def __iter__(self) -> Iterator[StereoSample]:
        for i in range(len(self)):
            yield self.load(i)

    def load(self, index: int, depth: bool = False) -> StereoSample:
        """Read entry ``index``; depth=True also reads ``_Dt.exr`` / ``_Do.exr`` where present.

        Raises SampleError (and records it in ``skipped``) when a file of the frame is damaged.
        """
        i = self._index(index)
        try:
            return self._load(i, depth)
        except SampleError as exc:
            self._skip(exc.path, exc.reason)
            raise

    def _load(self, i, depth):
        tex, pose, frame, folder = self.entries[i]
        lab = self._labels[i]
        stem = folder / f"{frame:06d}"
        left_path = Path(f"{stem}_L.png")
        left, alpha = _read_rgb(left_path)
        right, _ = _read_rgb(Path(f"{stem}_R.png"))
        H, W = left.shape[:2]
        if right.shape != left.shape:
            raise SampleError(f"{stem}_R.png", f"right image is {right.shape[1]}x{right.shape[0]}, left is {W}x{H}")
        if lab.size != (0, 0) and lab.size != (W, H):
            raise SampleError(left_path, f"image is {W}x{H} but the label's camera says {lab.size[0]}x{lab.size[1]}")
        T_right = stereo_right_transform(lab.baseline)

        mask_path = Path(f"{stem}_mask.png")
        if mask_path.is_file():
            mask_left = _read_mask(mask_path, (H, W))
        elif alpha is not None and alpha.min() < 255:
            mask_left = alpha > 127
        else:
            if self._ships_masks:
                warnings.warn(f"{mask_path}: missing; left mask made by projecting the model", TODWarning,
                              stacklevel=3)
            mask_left = project_mask(self.model.vertices, lab.K, lab.R, lab.t, (H, W))
        mask_r_path = Path(f"{stem}_mask_R.png")
        if mask_r_path.is_file():
            mask_right = _read_mask(mask_r_path, (H, W))
        else:
            mask_right = project_mask(self.model.vertices, lab.K, lab.R, lab.t, (H, W), T_right)

        d_t = d_o = None
        if depth:
            if Path(f"{stem}_Dt.exr").is_file():
                d_t = read_depth_exr(f"{stem}_Dt.exr")
            if Path(f"{stem}_Do.exr").is_file():
                d_o = read_depth_exr(f"{stem}_Do.exr")

        kp3 = self.keypoints_3d
        cam_kp = transform(kp3, lab.R, lab.t)
        return StereoSample(
            left=left, right=right, mask_left=mask_left, mask_right=mask_right,
            K=lab.K.copy(), baseline=lab.baseline, R=lab.R.copy(), t=lab.t.copy(),
            keypoints_3d=kp3.copy(),
            keypoints_left=project(cam_kp, lab.K),
            keypoints_right=project(cam_kp + T_right[:3, 3], lab.K),
            labelled_keypoints_cam=lab.labelled_keypoints_cam.copy(),
            object_name=self.object_name, texture=tex, pose=pose, frame=frame, path=str(left_path),
            depth_transparent=d_t, depth_opaque=d_o,
        )

    def __repr__(self) -> str:
        return (f"TODDataset({str(self.root)!r}, {self.object_name!r}: {len(self)} frames, "
                f"textures {self.textures}, {len(self.skipped)} skipped)")


def iter_valid(dataset: TODDataset, indices: Sequence[int] | None = None, depth: bool = False):
    """Yield (index, StereoSample) over ``indices`` (default all), skipping frames that raise
    SampleError (they are recorded in ``dataset.skipped``)."""
    for i in range(len(dataset)) if indices is None else indices:
        try:
            yield i, dataset.load(i, depth=depth)
        except SampleError:
            continue


# ----------------------------------------------------------------------------------------- splits
class TextureSplit(NamedTuple):
    """Disjoint sorted index lists into a dataset."""
    train: list
    val: list
    test: list


def leave_one_texture_out(dataset, test_texture: int, val_fraction: float = 0.15, seed: int = 0) -> TextureSplit:
    """Thesis Table 4.1 / §4.3: test = every frame of ``test_texture``; the other textures' frames are
    shuffled (numpy default_rng(seed)) and round(val_fraction · n) of them form the validation set.

    dataset: a TODDataset, or a sequence of per-sample texture ids.
    """
    if hasattr(dataset, "entries"):
        textures = [int(e[0]) for e in dataset.entries]
    else:
        textures = [int(t) for t in dataset]
    test_texture = int(test_texture)
    if test_texture not in set(textures):
        raise ValueError(f"test_texture: {test_texture} not among the textures present {sorted(set(textures))}")
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ValueError(f"val_fraction: must be in [0, 1), got {val_fraction}")
    test = [i for i, t in enumerate(textures) if t == test_texture]
    rest = np.array([i for i, t in enumerate(textures) if t != test_texture], dtype=np.int64)
    rest = rest[np.random.default_rng(seed).permutation(len(rest))]
    n_val = int(round(float(val_fraction) * len(rest)))
    return TextureSplit(sorted(rest[n_val:].tolist()), sorted(rest[:n_val].tolist()), test)
