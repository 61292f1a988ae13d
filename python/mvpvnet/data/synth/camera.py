"""The camera of the renderer: pixel rays of a pinhole view, and the sensor (exposure, blur, tone curve,
shot and read noise)."""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["pixel_rays", "add_sensor_noise"]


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
