"""The camera of the renderer: pixel rays of a pinhole view, and the sensor (exposure, blur, tone curve,
shot and read noise); for TOD-like capture scenes also the effects of a real rig (:class:`CameraEffects`:
white balance and exposure jitter, vignetting, defocus, stronger noise, JPEG compression)."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["pixel_rays", "add_sensor_noise", "CameraEffects", "draw_camera_effects", "apply_camera_effects"]


def pixel_rays(K, T_cam_world, u, v):
    """World-frame rays (origins (N,3), unit directions (N,3)) through pixels (u, v) of a camera of intrinsics K
    and pose T_cam_world (camera <- world), and each direction's camera z component (N,)."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)
    dirs_cam = dc / np.linalg.norm(dc, axis=1, keepdims=True)
    dw = dirs_cam @ R  # R^T d
    origin = -R.T @ t
    return np.broadcast_to(origin, dw.shape).copy(), dw, dirs_cam[:, 2]


def add_sensor_noise(image: np.ndarray, rng: np.random.Generator, gain: float = 1.0, sigma: float = 0.01,
                     blur_px: float = 0.4) -> np.ndarray:
    """Linear RGB (H,W,3) -> uint8 sRGB-ish image: exposure gain, slight optical blur, shot + read noise."""
    img = np.asarray(image, np.float32) * float(gain)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img = np.clip(img, 0, None)
    # filmic-ish tone curve keeps bright reflections from clipping hard
    img = img / (1 + 0.25 * img) * 1.25
    img = np.clip(img, 0, 1) ** (1 / 1.6)
    noise = rng.normal(0.0, 1.0, img.shape).astype(np.float32) * (sigma * (0.5 + np.sqrt(img)))
    return np.clip(np.round((img + noise) * 255.0), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class CameraEffects:
    """One frame's imperfections of a real rig (the same for every camera of the frame; the noise is per view).

    wb: (3,) white-balance gains; exposure: gain; vignette: relative light loss at the image corners (0 = none);
    defocus_px: extra Gaussian blur sigma (px); noise_scale: multiplies the sensor noise; jpeg_quality: 1-100.
    """
    wb: tuple
    exposure: float
    vignette: float
    defocus_px: float
    noise_scale: float
    jpeg_quality: int


def draw_camera_effects(rng: np.random.Generator, width: int) -> CameraEffects:
    """Random :class:`CameraEffects` for an image ``width`` px wide (the blur scales with the resolution)."""
    wb = np.exp(rng.normal(0.0, 0.06, 3))
    wb = wb / np.exp(np.log(wb).mean())  # gains of geometric mean 1: a colour shift, not an exposure change
    return CameraEffects(tuple(float(g) for g in wb), float(np.exp(rng.uniform(-0.35, 0.3))),
                         float(rng.uniform(0.1, 0.45)), float(rng.uniform(0.2, 1.2) * width / 640),
                         float(rng.uniform(1.0, 2.5)), int(rng.integers(70, 96)))


def apply_camera_effects(image: np.ndarray, fx: CameraEffects, rng: np.random.Generator, gain: float = 1.0,
                         sigma: float = 0.01) -> np.ndarray:
    """Linear RGB (H,W,3) -> uint8 image through a real rig: white balance, exposure, vignetting and defocus in
    linear light, then :func:`add_sensor_noise` (its noise times ``noise_scale``), then a JPEG round trip."""
    img = np.asarray(image, np.float32) * (np.asarray(fx.wb, np.float32) * np.float32(fx.exposure))[None, None]
    H, W = img.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r2 = ((xx - (W - 1) / 2) ** 2 + (yy - (H - 1) / 2) ** 2) / np.float32(((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
    img *= (1 - fx.vignette * r2)[..., None]  # smooth radial falloff, 1 - vignette at the corners
    if fx.defocus_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), fx.defocus_px)
    out = add_sensor_noise(img, rng, gain, sigma * fx.noise_scale)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(out[:, :, ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(fx.jpeg_quality)])
    if not ok:
        raise RuntimeError("apply_camera_effects: JPEG encoding failed")
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1])
