"""Stereo calibration files -> checked K1 D1 K2 D2 R T and image size (:func:`read_calibration`).

- One OpenCV ``FileStorage`` YAML or JSON file (what ``cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)``
  writes) with ``K1 D1 K2 D2 R T image_width image_height``; matrices as ``!!opencv-matrix`` nodes,
  or plain nested / flat lists. Aliases: ``M1``/``M2`` or ``cameraMatrix1``/``cameraMatrix2`` for
  K, ``distCoeffs1``/``distCoeffs2`` for D, ``image_size: [w, h]`` for the size. R may be a 3-vector
  (Rodrigues). T is in metres, or millimetres with ``units="mm"``. R, T take points from camera 1 to
  camera 2 (``X2 = R X1 + T``), as ``cv2.stereoCalibrate`` gives them.
- A pair of ROS ``camera_info`` YAML files (left, right) of a calibrated stereo pair
  (``camera_matrix``, ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``,
  ``image_width``, ``image_height``): R, T follow from the rectification matrices and the right
  projection matrix (metres).

Bad calibrations raise :class:`CalibrationError` (a ValueError) with one line naming the file and key.
Ranges: ``image_width`` and ``image_height`` 1 to ``MAX_IMAGE_SIDE`` (32768) px; fx and fy 0.1 to 100
times the image's larger side (a pinhole camera of about 157 degrees down to 0.6 degrees of view); the
principal point within the image widened by its size on each side; the baseline ``|T|`` up to
``MAX_BASELINE_M`` (10 m).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["CalibrationError", "read_calibration", "check_camera", "check_intrinsics", "check_image_side",
           "check_rotation", "MAX_BASELINE_M", "MAX_IMAGE_SIDE", "FOCAL_RANGE"]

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
MAX_IMAGE_SIDE = 32768  # px; a larger image side is a typo, and its rectification maps would not fit in memory
FOCAL_RANGE = (0.1, 100.0)  # fx, fy in multiples of the image's larger side; outside it the images would be
# rectified to absurd sizes (a 1-px focal length asks for a network image hundreds of times the raw one)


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


def _leaves(value):
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _leaves(v)
    else:
        yield value


def _numbers(value, where: str) -> np.ndarray:
    """Nested lists of numbers -> float64 array. Strings (OpenCV writes NaN as ``.Nan``, which YAML reads
    as a string), bools and nulls are refused naming ``where``."""
    for v in _leaves(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CalibrationError(f"{where}: expected finite numbers, got {v!r:.60}")
    try:
        return np.asarray(value, dtype=np.float64)
    except ValueError:  # ragged rows
        raise CalibrationError(f"{where}: expected a matrix of numbers (rows of equal length)") from None


def _count(value, where: str) -> int:
    """A matrix node's ``rows`` / ``cols`` / ``sizes`` entry: a positive integer."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise CalibrationError(f"{where}: expected a positive integer, got {value!r:.60}")
    return value


def _matrix_value(value, path: Path, key: str) -> np.ndarray:
    """A FileStorage matrix node, nested or flat list, or number -> float64 array (shape kept)."""
    if not isinstance(value, dict):
        return _numbers(value, f"{path}: {key}")
    if "data" not in value:
        raise CalibrationError(f"{path}: {key}: a matrix needs 'data' (and 'rows', 'cols')")
    data = _numbers(value["data"], f"{path}: {key}: data").reshape(-1)
    rows, cols = value.get("rows"), value.get("cols")
    sizes = value.get("sizes")
    if sizes is not None and rows is None:
        sizes = [_count(v, f"{path}: {key}: sizes") for v in (sizes if isinstance(sizes, list) else [sizes])]
        if int(np.prod(sizes)) != data.size:
            raise CalibrationError(f"{path}: {key}: sizes {sizes} but {data.size} numbers")
        return data.reshape(sizes)
    if rows is not None or cols is not None:
        rows, cols = _count(rows, f"{path}: {key}: rows"), _count(cols, f"{path}: {key}: cols")
        if rows * cols != data.size:
            raise CalibrationError(f"{path}: {key}: rows x cols = {rows} x {cols} but {data.size} numbers")
        data = data.reshape(rows, cols)
    return data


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
    return check_image_side(w, f"{path}: {names[0]}"), check_image_side(h, f"{path}: {names[1]}")


def check_image_side(value, where: str) -> int:
    """An image width or height: an integer 1..MAX_IMAGE_SIDE (an integral float passes), else
    CalibrationError naming ``where``."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not (ok and np.isfinite(value) and value == int(value) and 1 <= value <= MAX_IMAGE_SIDE):
        raise CalibrationError(f"{where}: expected an integer 1..{MAX_IMAGE_SIDE} (pixels), got {value!r:.60}")
    return int(value)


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
        check_rotation(Ri, f"{path}: rectification_matrix")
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


def check_rotation(R: np.ndarray, where: str) -> np.ndarray:
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CalibrationError(f"{where}: expected a finite 3x3 rotation matrix, got shape {R.shape}")
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if dev > 1e-4 or det <= 0:
        raise CalibrationError(f"{where}: not a rotation matrix (|R^T R - I| = {dev:.2g}, det = {det:.4g})")
    U, _, Vt = np.linalg.svd(R)  # re-orthonormalise what a text file rounded
    return U @ Vt


def check_intrinsics(K, where: str, image_size=None) -> np.ndarray:
    """``K`` as a (3, 3) float64 camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` of finite real
    numbers with positive focal lengths (9 numbers in any shape pass); with ``image_size`` (w, h) also fx,
    fy within ``FOCAL_RANGE`` times the larger side and the principal point within the image widened by its
    size on each side. CalibrationError naming ``where`` otherwise."""
    K = np.asarray(K)
    if K.dtype.kind not in "iuf":
        what = {"b": "bool", "c": "complex", "U": "string", "S": "bytes", "O": "object"}.get(K.dtype.kind, K.dtype)
        raise CalibrationError(f"{where}: expected a 3x3 camera matrix of real numbers, got a {what} array")
    K = K.astype(np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise CalibrationError(f"{where}: expected a finite 3x3 camera matrix, got {K.size} numbers"
                               + (" (not all finite)" if K.size == 9 else ""))
    K = K.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"{where}: focal length must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise CalibrationError(f"{where}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got last rows "
                               f"{K[1].tolist()}, {K[2].tolist()}")
    if image_size is not None:
        w, h = image_size
        lo, hi = FOCAL_RANGE
        side = max(w, h)
        if not (lo * side <= K[0, 0] <= hi * side and lo * side <= K[1, 1] <= hi * side):
            raise CalibrationError(f"{where}: focal length fx={K[0, 0]:g}, fy={K[1, 1]:g} px is implausible for "
                                   f"{w}x{h} images (expected {lo:g} to {hi:g} times {side} px)")
        if not (-w <= K[0, 2] <= 2 * w and -h <= K[1, 2] <= 2 * h):
            raise CalibrationError(f"{where}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies far outside the "
                                   f"{w}x{h} image")
    return K


def check_camera(K: np.ndarray, D: np.ndarray, whereK: str, whereD: str,
                 image_size=None) -> tuple[np.ndarray, np.ndarray]:
    """(K, D) checked: K by :func:`check_intrinsics` (against ``image_size`` (w, h) when given), D 0, 4, 5,
    8, 12 or 14 finite numbers."""
    K = check_intrinsics(K, whereK, image_size)
    D = np.asarray(D, np.float64).reshape(-1)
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
                                   "right camera's file")
        raw = _read_opencv(path, units)
    size = tuple(raw["image_size"])
    K1, D1 = check_camera(raw["K1"][0], raw["D1"][0], raw["K1"][1], raw["D1"][1], size)
    K2, D2 = check_camera(raw["K2"][0], raw["D2"][0], raw["K2"][1], raw["D2"][1], size)
    R, whereR = raw["R"]
    if R.size == 3:
        import cv2
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    R = check_rotation(R.reshape(3, 3) if R.size == 9 else R, whereR)
    T, whereT = raw["T"]
    if T.size != 3 or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{whereT}: expected 3 finite numbers, got {T.size}")
    T = T.reshape(3)
    norm = float(np.linalg.norm(T))
    if norm <= 0:
        raise CalibrationError(f"{whereT}: the baseline is zero")
    if norm > MAX_BASELINE_M:
        raise CalibrationError(f"{whereT}: baseline {norm:g} m; is T in millimetres? (units='mm')")
    return {"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R, "T": T, "image_size": size}
