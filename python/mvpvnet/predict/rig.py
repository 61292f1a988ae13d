"""Your own stereo camera: a calibration file -> rectified images, the rectified K and the baseline.

:class:`StereoRig` holds an OpenCV-style stereo calibration (``K1 D1 K2 D2 R T`` and the image size,
as ``cv2.stereoCalibrate`` gives them: R, T take points from camera 1 to camera 2,
``X2 = R X1 + T``) and rectifies with ``cv2.stereoRectify`` (``CALIB_ZERO_DISPARITY``: both rectified
views share one K) and ``cv2.initUndistortRectifyMap`` (maps built once per output scale).

Files (:meth:`StereoRig.from_file`):

- one OpenCV ``FileStorage`` YAML or JSON file (what ``cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)``
  writes) with ``K1 D1 K2 D2 R T image_width image_height``; matrices as ``!!opencv-matrix`` nodes,
  or plain nested / flat lists. Aliases: ``M1``/``M2`` or ``cameraMatrix1``/``cameraMatrix2`` for
  K, ``distCoeffs1``/``distCoeffs2`` for D, ``image_size: [w, h]`` for the size. R may be a 3-vector
  (Rodrigues). T is in metres, or millimetres with ``units="mm"``.
- a pair of ROS ``camera_info`` YAML files (left, right) of a calibrated stereo pair
  (``camera_matrix``, ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``,
  ``image_width``, ``image_height``): R, T follow from the rectification matrices and the right
  projection matrix (metres).

Rectified rigs: horizontal (camera 2 to the right of camera 1, the layout the networks are trained
on) or otherwise (vertical, or camera 2 on the left): :attr:`StereoRig.layout` says which and
:attr:`StereoRig.T_right` is always the rectified camera-2-from-camera-1 transform for the solver.

Bad calibrations raise :class:`CalibrationError` (a ValueError) with one line naming the key.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["CalibrationError", "StereoRig", "read_calibration"]

_ALIASES = {
    "K1": ("K1", "M1", "cameraMatrix1", "camera_matrix_1"),
    "K2": ("K2", "M2", "cameraMatrix2", "camera_matrix_2"),
    "D1": ("D1", "distCoeffs1", "dist1", "dist_coeffs_1"),
    "D2": ("D2", "distCoeffs2", "dist2", "dist_coeffs_2"),
    "R": ("R",),
    "T": ("T",),
}
_UNITS = {"m": 1.0, "mm": 1e-3}
MAX_BASELINE_M = 10.0  # a longer T is almost always a calibration in millimetres read as metres


class CalibrationError(ValueError):
    """A calibration file or its values cannot be used; the message names the file and key."""


# ------------------------------------------------------------------------------------------ parsing
def _load_mapping(path: Path) -> dict:
    """OpenCV FileStorage YAML/JSON, plain YAML or JSON -> dict (matrices still as nodes)."""
    import yaml

    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    else:
        lines = text.splitlines()
        if lines and lines[0].startswith("%YAML"):  # OpenCV writes "%YAML:1.0", which PyYAML rejects
            lines = lines[1:]

        class _Loader(yaml.SafeLoader):
            pass

        def _matrix(loader, node):
            return loader.construct_mapping(node, deep=True)

        for tag in ("opencv-matrix", "opencv-nd-matrix"):  # 1-D arrays are written as nd-matrices
            _Loader.add_constructor(f"tag:yaml.org,2002:{tag}", _matrix)
            _Loader.add_constructor(f"!{tag}", _matrix)
        try:
            data = yaml.load("\n".join(lines), Loader=_Loader)  # noqa: S506 (SafeLoader subclass)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f", line {mark.line + 1}" if mark is not None else ""
            raise CalibrationError(f"{path}: not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a mapping of calibration keys, got {type(data).__name__}")
    return data


def _matrix_value(value, path: Path, key: str) -> np.ndarray:
    """A FileStorage matrix node, nested or flat list, or number -> float64 array (shape kept)."""
    if isinstance(value, dict):
        if "data" not in value:
            raise CalibrationError(f"{path}: {key}: a matrix needs 'data' (and 'rows', 'cols')")
        data = np.asarray(value["data"], dtype=np.float64).reshape(-1)
        rows, cols = value.get("rows"), value.get("cols")
        sizes = value.get("sizes")
        if sizes is not None and rows is None:
            sizes = [int(v) for v in np.asarray(sizes).reshape(-1)]
            if int(np.prod(sizes)) != data.size:
                raise CalibrationError(f"{path}: {key}: sizes {sizes} but {data.size} numbers")
            return data.reshape(sizes)
        if rows is not None and cols is not None:
            if int(rows) * int(cols) != data.size:
                raise CalibrationError(f"{path}: {key}: rows x cols = {rows} x {cols} but {data.size} numbers")
            data = data.reshape(int(rows), int(cols))
        return data
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {key}: expected numbers, got {value!r:.60}") from None
    return arr


def _get(data: dict, path: Path, key: str, required: bool = True):
    for name in _ALIASES.get(key, (key,)):
        if name in data and data[name] is not None:
            return name, data[name]
    if required:
        raise CalibrationError(f"{path}: missing key {key!r}")
    return None, None


def _image_size(data: dict, path: Path) -> tuple[int, int]:
    if "image_width" in data or "image_height" in data:
        for key in ("image_width", "image_height"):
            if key not in data:
                raise CalibrationError(f"{path}: missing key {key!r}")
        w, h = data["image_width"], data["image_height"]
        names = ("image_width", "image_height")
    else:
        key = next((k for k in ("image_size", "imageSize") if k in data), None)
        if key is None:
            raise CalibrationError(f"{path}: missing key 'image_width' (and 'image_height')")
        size = _matrix_value(data[key], path, key).reshape(-1)
        if size.size != 2:
            raise CalibrationError(f"{path}: {key}: expected [width, height], got {size.size} numbers")
        w, h = size
        names = (key, key)
    out = []
    for name, v in zip(names, (w, h)):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise CalibrationError(f"{path}: {name}: expected a positive integer, got {v!r}") from None
        if not (f > 0 and f == int(f)):
            raise CalibrationError(f"{path}: {name}: expected a positive integer, got {v!r}")
        out.append(int(f))
    return out[0], out[1]


def _read_opencv(path: Path, units: str) -> dict:
    data = _load_mapping(path)
    out = {}
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        name, value = _get(data, path, key)
        out[key] = (_matrix_value(value, path, name), f"{path}: {name}")
    w, h = _image_size(data, path)
    T, where = out["T"]
    out["T"] = (T * _UNITS[units], where)
    out["image_size"] = (w, h)
    return out


def _read_ros_pair(left: Path, right: Path) -> dict:
    views = []
    for path in (left, right):
        data = _load_mapping(path)
        v = {}
        for key, shape in (("camera_matrix", (3, 3)), ("distortion_coefficients", None),
                           ("rectification_matrix", (3, 3)), ("projection_matrix", (3, 4))):
            if key not in data:
                raise CalibrationError(f"{path}: missing key {key!r} (a ROS camera_info file)")
            m = _matrix_value(data[key], path, key)
            if shape is not None:
                if m.size != shape[0] * shape[1]:
                    raise CalibrationError(f"{path}: {key}: expected {shape[0]}x{shape[1]}, got {m.size} numbers")
                m = m.reshape(shape)
            v[key] = m
        model = str(data.get("distortion_model", "plumb_bob"))
        if model not in ("plumb_bob", "rational_polynomial"):
            raise CalibrationError(f"{path}: distortion_model: {model!r} is not supported "
                                   "(plumb_bob or rational_polynomial; fisheye rigs need cv2.fisheye)")
        v["size"] = _image_size(data, path)
        views.append(v)
    if views[0]["size"] != views[1]["size"]:
        raise CalibrationError(f"{right}: image_width x image_height {views[1]['size']} differs from {left}'s "
                               f"{views[0]['size']}")
    P2 = views[1]["projection_matrix"]
    if not P2[0, 0] > 0 or not P2[1, 1] > 0:
        raise CalibrationError(f"{right}: projection_matrix: non-positive focal length")
    # rectified camera 2 <- rectified camera 1 is a translation (P2[0,3]/fx, P2[1,3]/fy, 0);
    # raw camera i -> rectified camera i is the rectification matrix R_i.
    t_rect = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0])
    R1, R2 = views[0]["rectification_matrix"], views[1]["rectification_matrix"]
    for path, Ri in ((left, R1), (right, R2)):
        _check_rotation(Ri, f"{path}: rectification_matrix")
    R = R2.T @ R1
    T = R2.T @ t_rect
    return {
        "K1": (views[0]["camera_matrix"], f"{left}: camera_matrix"),
        "D1": (views[0]["distortion_coefficients"], f"{left}: distortion_coefficients"),
        "K2": (views[1]["camera_matrix"], f"{right}: camera_matrix"),
        "D2": (views[1]["distortion_coefficients"], f"{right}: distortion_coefficients"),
        "R": (R, f"{right}: rectification_matrix"),
        "T": (T, f"{right}: projection_matrix"),
        "image_size": views[0]["size"],
    }


def _check_rotation(R: np.ndarray, where: str) -> np.ndarray:
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CalibrationError(f"{where}: expected a finite 3x3 rotation matrix, got shape {R.shape}")
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if dev > 1e-4 or det <= 0:
        raise CalibrationError(f"{where}: not a rotation matrix (|R^T R - I| = {dev:.2g}, det = {det:.4g})")
    U, _, Vt = np.linalg.svd(R)  # re-orthonormalise what a text file rounded
    return U @ Vt


def _check_camera(K: np.ndarray, D: np.ndarray, whereK: str, whereD: str) -> tuple[np.ndarray, np.ndarray]:
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise CalibrationError(f"{whereK}: expected a finite 3x3 camera matrix, got {K.size} numbers")
    K = K.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"{whereK}: focal length must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise CalibrationError(f"{whereK}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got last rows "
                               f"{K[1].tolist()}, {K[2].tolist()}")
    D = D.reshape(-1)
    if D.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(D)):
        raise CalibrationError(f"{whereD}: expected 4, 5, 8, 12 or 14 finite distortion coefficients, got {D.size}")
    return K, D


def read_calibration(path, right=None, units: str = "m") -> dict:
    """Read and check a calibration (see the module docstring) -> dict K1 D1 K2 D2 R T image_size.

    ``right`` given: ``path`` and ``right`` are the left and right ROS camera_info files (metres).
    """
    if units not in _UNITS:
        raise CalibrationError(f"units: expected 'm' or 'mm', got {units!r}")
    path = Path(path)
    if right is not None:
        raw = _read_ros_pair(path, Path(right))
    else:
        data_probe = _load_mapping(path)
        if "camera_matrix" in data_probe and "K1" not in data_probe:
            raise CalibrationError(f"{path}: a ROS camera_info file describes one camera; pass the left and the "
                                   "right file (--calibration left.yaml right.yaml)")
        raw = _read_opencv(path, units)
    K1, D1 = _check_camera(raw["K1"][0], raw["D1"][0], raw["K1"][1], raw["D1"][1])
    K2, D2 = _check_camera(raw["K2"][0], raw["D2"][0], raw["K2"][1], raw["D2"][1])
    R, whereR = raw["R"]
    if R.size == 3:
        import cv2
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    R = _check_rotation(R.reshape(3, 3) if R.size == 9 else R, whereR)
    T, whereT = raw["T"]
    if T.size != 3 or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{whereT}: expected 3 finite numbers, got {T.size}")
    T = T.reshape(3)
    norm = float(np.linalg.norm(T))
    if norm <= 0:
        raise CalibrationError(f"{whereT}: the baseline is zero")
    if norm > MAX_BASELINE_M:
        raise CalibrationError(f"{whereT}: baseline {norm:g} m; is T in millimetres? (--calibration-units mm)")
    return {"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R, "T": T, "image_size": tuple(raw["image_size"])}


# ------------------------------------------------------------------------------------------ the rig
class StereoRig:
    """A calibrated stereo pair and its rectification (see the module docstring).

    Args:
        K1, D1, K2, D2: intrinsics and distortion of camera 1 (left) and 2 (right).
        R, T: camera 2 <- camera 1 (``X2 = R X1 + T``), T in metres.
        image_size: (width, height) of the raw images.
        alpha: ``cv2.stereoRectify``'s free scaling: 0 keeps only valid pixels (default), 1 keeps all.
        scale: rectified images are ``scale`` times the raw size (pixel centres as
            :class:`mvpvnet.checkpoint.ImageRescale`); see :meth:`for_network`.
        source: where the calibration came from (for messages).

    Attributes: ``K`` (3,3) rectified intrinsics shared by both views at the output size,
    ``rectified_size`` (w, h), ``baseline`` m, ``T_right`` (4,4) rectified camera 2 <- camera 1,
    ``layout`` ("horizontal", "horizontal-swapped" or "vertical"), ``R1``/``R2`` the rectifying
    rotations (rectified <- raw), ``P1``/``P2``/``Q`` at the native (scale 1) size.
    """

    def __init__(self, K1, D1, K2, D2, R, T, image_size, *, alpha: float = 0.0, scale: float = 1.0,
                 source: str | None = None):
        import cv2

        self.source = source or "calibration"
        K1, D1 = _check_camera(np.asarray(K1, np.float64), np.asarray(D1, np.float64), "K1", "D1")
        K2, D2 = _check_camera(np.asarray(K2, np.float64), np.asarray(D2, np.float64), "K2", "D2")
        R = _check_rotation(np.asarray(R, np.float64).reshape(3, 3), "R")
        T = np.asarray(T, np.float64).reshape(3)
        if not np.all(np.isfinite(T)) or not np.linalg.norm(T) > 0:
            raise CalibrationError(f"T: expected a finite non-zero translation, got {T.tolist()}")
        w, h = (int(v) for v in image_size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"image_size: expected positive (width, height), got {image_size}")
        if not float(scale) > 0:
            raise ValueError(f"scale: expected > 0, got {scale}")
        self.K1, self.D1, self.K2, self.D2, self.R, self.T = K1, D1, K2, D2, R, T
        self.image_size = (w, h)
        self.alpha = float(alpha)
        self.scale = float(scale)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, (w, h), R, T.reshape(3, 1),
                                                    flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha)
        if not (np.all(np.isfinite(P1)) and P1[0, 0] > 0):
            raise CalibrationError(f"{self.source}: cv2.stereoRectify failed (check K1, K2, R, T)")
        self.R1, self.R2, self.P1, self.P2, self.Q = R1, R2, P1, P2, Q
        from ..checkpoint import ImageRescale
        self._rescale = ImageRescale(h, w, self.scale)
        self.K = self._rescale.intrinsics(P1[:3, :3])
        rh, rw = self._rescale.size
        self.rectified_size = (rw, rh)
        tx, ty = P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1]
        self.T_right = np.eye(4)
        self.T_right[0, 3], self.T_right[1, 3] = tx, ty
        self.baseline = float(math.hypot(tx, ty))
        if abs(ty) > abs(tx):
            self.layout = "vertical"
        elif tx < 0:
            self.layout = "horizontal"
        else:
            self.layout = "horizontal-swapped"
        self._maps = None

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_file(cls, path, right=None, *, units: str = "m", alpha: float = 0.0) -> "StereoRig":
        """Load an OpenCV FileStorage YAML/JSON calibration, or (``right`` given) a pair of ROS
        camera_info YAML files; ``units`` of T: "m" or "mm"."""
        c = read_calibration(path, right, units)
        src = str(path) if right is None else f"{path} + {right}"
        return cls(c["K1"], c["D1"], c["K2"], c["D2"], c["R"], c["T"], c["image_size"], alpha=alpha, source=src)

    def scaled(self, scale: float) -> "StereoRig":
        """The same rig rectifying to ``scale`` times the raw image size."""
        return StereoRig(self.K1, self.D1, self.K2, self.D2, self.R, self.T, self.image_size, alpha=self.alpha,
                         scale=scale, source=self.source)

    def for_network(self, K_net) -> "StereoRig":
        """The rig rectifying to the pixel scale of a network trained with intrinsics ``K_net``: the
        rectified focal length becomes ``K_net``'s fx (the image keeps the rig's aspect ratio; the
        network is fully convolutional, so no crop is needed)."""
        f_net = float(np.asarray(K_net, np.float64)[0, 0])
        if not f_net > 0:
            raise ValueError(f"K_net: focal length must be positive, got {f_net}")
        return self.scaled(f_net / float(self.P1[0, 0]))

    def save(self, path) -> Path:
        """Write the calibration as an OpenCV FileStorage file (.yaml / .yml / .json), T in metres."""
        import cv2
        path = Path(path)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise ValueError(f"path: cannot write {path}")
        fs.write("image_width", self.image_size[0])
        fs.write("image_height", self.image_size[1])
        for key in ("K1", "D1", "K2", "D2", "R"):
            fs.write(key, np.asarray(getattr(self, key), np.float64).reshape((3, 3) if key[0] in "KR" else (1, -1)))
        fs.write("T", self.T.reshape(3, 1))
        fs.release()
        return path

    # -- images and points ----------------------------------------------------------------------
    def check_image(self, image: np.ndarray, name: str = "image") -> None:
        """ValueError naming ``name`` unless the image has the calibration's size."""
        w, h = self.image_size
        shape = getattr(image, "shape", None)
        if shape is None or len(shape) < 2 or tuple(shape[:2]) != (h, w):
            got = f"{shape[1]}x{shape[0]}" if shape is not None and len(shape) >= 2 else repr(shape)
            raise ValueError(f"{name}: image is {got} but {self.source} has image_width x image_height {w}x{h}")

    def _direct(self) -> bool:
        # remap interpolates linearly: shrinking much below the native size would alias, so those
        # rigs rectify at the native size and then shrink with area interpolation
        return self.scale >= 0.75

    def maps(self):
        """((map1x, map1y), (map2x, map2y)) float32 rectification maps, built on first use."""
        import cv2
        if self._maps is None:
            if self._direct():
                K, (w, h) = self.K, self.rectified_size
            else:
                K, (w, h) = self.P1[:3, :3], self.image_size
            self._maps = tuple(cv2.initUndistortRectifyMap(Kc, Dc, Rc, K, (w, h), cv2.CV_32FC1)
                               for Kc, Dc, Rc in ((self.K1, self.D1, self.R1), (self.K2, self.D2, self.R2)))
        return self._maps

    def rectify(self, left: np.ndarray, right: np.ndarray | None = None):
        """Raw images (the calibration's size) -> rectified images at ``rectified_size``; returns
        (left, right), right None when not given."""
        import cv2
        out = []
        for v, (img, name) in enumerate(((left, "left"), (right, "right"))):
            if img is None:
                out.append(None)
                continue
            self.check_image(img, name)
            mx, my = self.maps()[v]
            r = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            if not self._direct():
                r = self._rescale.image(r)
            out.append(r)
        return out[0], out[1]

    def rectify_points(self, uv, view: int = 0) -> np.ndarray:
        """(N,2) raw (distorted) pixel coordinates of ``view`` (0 left, 1 right) -> rectified px."""
        import cv2
        K, D, R = (self.K1, self.D1, self.R1) if view == 0 else (self.K2, self.D2, self.R2)
        pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, K, D, R=R, P=self.K).reshape(-1, 2)

    def raw_points(self, uv, view: int = 0) -> np.ndarray:
        """(N,2) rectified px of ``view`` -> raw (distorted) pixel coordinates (the inverse of
        :meth:`rectify_points`)."""
        import cv2
        K, D, R = (self.K1, self.D1, self.R1) if view == 0 else (self.K2, self.D2, self.R2)
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(self.K).T
        rays = rays @ R  # rectified -> raw camera (R is rectified <- raw)
        out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        return out.reshape(-1, 2)

    def unrectify(self, left_rect: np.ndarray, right_rect: np.ndarray | None = None):
        """Rectified images (``rectified_size``) -> raw distorted images (the calibration's size), through
        the inverse maps; pixels that see outside the rectified images are black. For simulation and
        tests."""
        import cv2
        w, h = self.image_size
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        raw = np.stack([uu.ravel(), vv.ravel()], 1)
        out = []
        for v, img in enumerate((left_rect, right_rect)):
            if img is None:
                out.append(None)
                continue
            rw, rh = self.rectified_size
            if tuple(img.shape[:2]) != (rh, rw):
                raise ValueError(f"{'left' if v == 0 else 'right'}_rect: expected {rw}x{rh}, got "
                                 f"{img.shape[1]}x{img.shape[0]}")
            rect = self.rectify_points(raw, v).reshape(h, w, 2).astype(np.float32)
            out.append(cv2.remap(img, rect[..., 0], rect[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
        return out[0], out[1]

    def to_left_camera(self, R, t):
        """Pose (model -> rectified left camera) -> pose in the raw left camera (R1^T R, R1^T t)."""
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
        return self.R1.T @ R, self.R1.T @ t

    def summary(self) -> dict:
        """JSON-ready description (what the predictions are relative to)."""
        return {"source": self.source, "image_size": list(self.image_size), "rectified_size": list(self.rectified_size),
                "K_rectified": self.K.tolist(), "baseline_m": self.baseline, "layout": self.layout,
                "T_right": self.T_right.tolist(), "R1": self.R1.tolist(), "alpha": self.alpha}

    def __repr__(self) -> str:
        return (f"StereoRig({self.image_size[0]}x{self.image_size[1]} -> {self.rectified_size[0]}x"
                f"{self.rectified_size[1]}, f={self.K[0, 0]:.2f} px, baseline={self.baseline:.4f} m, {self.layout})")
