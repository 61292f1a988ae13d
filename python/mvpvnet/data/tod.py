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

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import numpy as np

from ..geometry import project, stereo_right_transform, transform
from ..keypoints import axis_keypoints, fps_keypoints
from .tod_objects import is_symmetric
from .tod_labels import (
    LABEL_LIMITS,
    SampleError,
    TODWarning,
    check_label_values,
    labelled_keypoints_cam,
    pose_from_keypoints,
    project_mask,
    read_depth_exr,
    read_mask,
    read_rgb,
    read_tod_model,
)
from .tod_rig import load_camera_views, read_rig_json
from .tod_proto import LabelError, parse_data_params, parse_key_targets

__all__ = ["FrameLabel", "StereoSample", "TODDataset", "iter_valid", "THESIS_TABLE_4_1", "LABELLED_KEYPOINT_PERMUTATIONS"]

_FOLDER_RE = re.compile(r"^texture_(\d+)_pose_(\d+)$")
_FRAME_RE = re.compile(r"^(\d{6})_(L\.png|R\.png|L\.pbtxt)$")

# Thesis Table 4.1: model m trains on every texture but m and is tested on texture m.
THESIS_TABLE_4_1 = {m: (tuple(t for t in range(10) if t != m), m) for m in range(10)}

# Equivalent orders of TOD's labelled keypoints (docs/tod-format.md: tree_0's 2 and 3 may swap).
LABELLED_KEYPOINT_PERMUTATIONS = {"tree_0": ((0, 1, 2, 3), (0, 1, 3, 2))}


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
    (H,W float32, m) only when loaded with ``depth=True`` and present on disk, else None. extra_views:
    the frame in the sequence's cameras beyond the pair (``rig.json``, :mod:`mvpvnet.data.tod_rig`), as
    ``CameraView`` tuples, when loaded with ``extra_views=True``; () otherwise and for TOD's own pairs."""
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
    extra_views: tuple = ()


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
    keypoints), "axis9" (:func:`mvpvnet.keypoints.axis_keypoints`: a mug's axis and handle) or a (K,3) array in
    the model frame.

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
            elif keypoints == "axis9":
                self.keypoints_3d = axis_keypoints(self.model.vertices, self.model.keypoints, 9)
            else:
                raise ValueError(f"keypoints: expected 'fps9', 'tod', 'axis9' or a (K,3) array, got {keypoints!r}")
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
        self._rigs: dict = {}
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
            params_path = folder / "data_params.pbtxt"
            try:
                has_params = params_path.is_file()
            except OSError as exc:  # a folder without search permission: its files cannot even be looked at
                self._skip(folder, f"cannot read the folder ({exc.strerror or exc})")
                continue
            if has_params:
                try:
                    params = parse_data_params(params_path)
                except LabelError as exc:
                    self._skip(params_path, f"{exc.args[0].split(': ', 1)[-1]} (using per-frame labels)")
                except OSError as exc:
                    self._skip(params_path, f"cannot read the file ({exc.strerror or exc}; using per-frame labels)")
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
        check_label_values(path, target)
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

    def rig_cameras(self, index: int) -> tuple:
        """The cameras beyond the pair of entry ``index``'s sequence (``rig.json``; () without one), as
        ``RigCamera`` tuples. ValueError names the file and field of a malformed ``rig.json``."""
        folder = self.entries[self._index(index)][3]
        if folder not in self._rigs:
            path = folder / "rig.json"
            self._rigs[folder] = read_rig_json(path) if path.is_file() else ()
        return self._rigs[folder]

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

    def load(self, index: int, depth: bool = False, extra_views: bool = False) -> StereoSample:
        """Read entry ``index``; depth=True also reads ``_Dt.exr`` / ``_Do.exr`` where present;
        extra_views=True also the frame in the cameras of the sequence's ``rig.json`` beyond the pair
        (``StereoSample.extra_views``; training and the pair's evaluation do without them).

        Raises SampleError (and records it in ``skipped``) when a file of the frame is damaged.
        """
        i = self._index(index)
        try:
            return self._load(i, depth, extra_views)
        except SampleError as exc:
            self._skip(exc.path, exc.reason)
            raise

    def _load(self, i, depth, extra_views):
        tex, pose, frame, folder = self.entries[i]
        lab = self._labels[i]
        stem = folder / f"{frame:06d}"
        left_path = Path(f"{stem}_L.png")
        left, alpha = read_rgb(left_path)
        right, _ = read_rgb(Path(f"{stem}_R.png"))
        H, W = left.shape[:2]
        if right.shape != left.shape:
            raise SampleError(f"{stem}_R.png", f"right image is {right.shape[1]}x{right.shape[0]}, left is {W}x{H}")
        if lab.size != (0, 0) and lab.size != (W, H):
            raise SampleError(left_path, f"image is {W}x{H} but the label's camera says {lab.size[0]}x{lab.size[1]}")
        T_right = stereo_right_transform(lab.baseline)

        mask_path = Path(f"{stem}_mask.png")
        if mask_path.is_file():
            mask_left = read_mask(mask_path, (H, W))
        elif alpha is not None and alpha.min() < 255:
            mask_left = alpha > 127
        else:
            if self._ships_masks:
                warnings.warn(f"{mask_path}: missing; left mask made by projecting the model", TODWarning,
                              stacklevel=3)
            mask_left = project_mask(self.model.vertices, lab.K, lab.R, lab.t, (H, W))
        mask_r_path = Path(f"{stem}_mask_R.png")
        if mask_r_path.is_file():
            mask_right = read_mask(mask_r_path, (H, W))
        else:
            mask_right = project_mask(self.model.vertices, lab.K, lab.R, lab.t, (H, W), T_right)

        d_t = d_o = None
        if depth:
            if Path(f"{stem}_Dt.exr").is_file():
                d_t = read_depth_exr(f"{stem}_Dt.exr")
            if Path(f"{stem}_Do.exr").is_file():
                d_o = read_depth_exr(f"{stem}_Do.exr")

        kp3 = self.keypoints_3d
        extra = ()
        if extra_views:
            try:
                cameras = self.rig_cameras(i)
            except ValueError as exc:
                raise SampleError(folder / "rig.json", str(exc).split(": ", 1)[-1]) from None
            extra = load_camera_views(folder, frame, cameras, left.shape, self.model.vertices, lab.R, lab.t, kp3)
        cam_kp = transform(kp3, lab.R, lab.t)
        return StereoSample(
            left=left, right=right, mask_left=mask_left, mask_right=mask_right,
            K=lab.K.copy(), baseline=lab.baseline, R=lab.R.copy(), t=lab.t.copy(),
            keypoints_3d=kp3.copy(),
            keypoints_left=project(cam_kp, lab.K),
            keypoints_right=project(cam_kp + T_right[:3, 3], lab.K),
            labelled_keypoints_cam=lab.labelled_keypoints_cam.copy(),
            object_name=self.object_name, texture=tex, pose=pose, frame=frame, path=str(left_path),
            depth_transparent=d_t, depth_opaque=d_o, extra_views=extra,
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
