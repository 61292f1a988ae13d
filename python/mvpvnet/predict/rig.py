"""Your own stereo camera: a calibration -> rectified images, the rectified K and the baseline.

:class:`StereoRig` holds an OpenCV-style stereo calibration (``K1 D1 K2 D2 R T`` and the image size,
as ``cv2.stereoCalibrate`` gives them: R, T take points from camera 1 to camera 2,
``X2 = R X1 + T``) and rectifies with ``cv2.stereoRectify`` (``CALIB_ZERO_DISPARITY``: both rectified
views share one K) and ``cv2.initUndistortRectifyMap`` (maps built once per output scale). The file
formats it reads (:meth:`StereoRig.from_file`) are those of :mod:`mvpvnet.io.calibration`.

Rectified rigs: horizontal (camera 2 to the right of camera 1, the layout the networks are trained
on) or otherwise (vertical, or camera 2 on the left): :attr:`StereoRig.layout` says which and
:attr:`StereoRig.T_right` is always the rectified camera-2-from-camera-1 transform for the solver.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.calibration import (MAX_IMAGE_SIDE, CalibrationError, check_camera, check_image_side, check_rotation,
                              read_calibration)

__all__ = ["StereoRig"]


def _rescale(image_size, scale: float, name: str):
    """The ImageRescale of raw images of ``image_size`` (w, h) to ``scale``; ValueError naming ``name`` when
    the rectified images would be larger than MAX_IMAGE_SIDE a side (their maps would not fit in memory)."""
    from ..checkpoint import ImageRescale
    w, h = image_size
    rescale = ImageRescale(h, w, scale)
    rh, rw = rescale.size
    if max(rw, rh) > MAX_IMAGE_SIDE:
        raise ValueError(f"{name}: gives rectified images of {rw}x{rh} px from {w}x{h} (scale {scale:g}; at most "
                         f"{MAX_IMAGE_SIDE} px a side)")
    return rescale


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
        if len(image_size) != 2:
            raise CalibrationError(f"image_size: expected (width, height), got {image_size!r:.60}")
        w, h = (check_image_side(v, "image_size") for v in image_size)
        K1, D1 = check_camera(K1, D1, "K1", "D1", (w, h))
        K2, D2 = check_camera(K2, D2, "K2", "D2", (w, h))
        R = check_rotation(np.asarray(R, np.float64).reshape(3, 3), "R")
        T = np.asarray(T, np.float64).reshape(3)
        if not np.all(np.isfinite(T)) or not np.linalg.norm(T) > 0:
            raise CalibrationError(f"T: expected a finite non-zero translation, got {T.tolist()}")
        if not (float(scale) > 0 and math.isfinite(scale)):
            raise ValueError(f"scale: expected a finite number > 0, got {scale}")
        self.K1, self.D1, self.K2, self.D2, self.R, self.T = K1, D1, K2, D2, R, T
        self.image_size = (w, h)
        self.alpha = float(alpha)
        self.scale = float(scale)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, (w, h), R, T.reshape(3, 1),
                                                    flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha)
        if not (np.all(np.isfinite(P1)) and P1[0, 0] > 0):
            raise CalibrationError(f"{self.source}: cv2.stereoRectify failed (check K1, K2, R, T)")
        self.R1, self.R2, self.P1, self.P2, self.Q = R1, R2, P1, P2, Q
        self._rescale = _rescale((w, h), self.scale, "scale")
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
        if not (f_net > 0 and math.isfinite(f_net)):
            raise ValueError(f"K_net: focal length must be a finite number > 0, got {f_net}")
        scale = f_net / float(self.P1[0, 0])
        _rescale(self.image_size, scale, f"K_net (fx = {f_net:g} px)")
        return self.scaled(scale)

    def save(self, path) -> Path:
        """Write the calibration as an OpenCV FileStorage file (.yaml / .yml / .json), T in metres."""
        import cv2

        from ..io.files import atomic_write_bytes
        path = Path(path)
        # written in memory, then atomically through bytes: a kill leaves no partial file, and
        # FileStorage cannot open a non-UTF-8 name
        fs = cv2.FileStorage(".json" if path.suffix.lower() == ".json" else ".yaml",
                             cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
        fs.write("image_width", self.image_size[0])
        fs.write("image_height", self.image_size[1])
        for key in ("K1", "D1", "K2", "D2", "R"):
            fs.write(key, np.asarray(getattr(self, key), np.float64).reshape((3, 3) if key[0] in "KR" else (1, -1)))
        fs.write("T", self.T.reshape(3, 1))
        atomic_write_bytes(path, fs.releaseAndGetString().encode())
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
