"""Small, pure numpy geometry shared by every part (float64, metres and pixels).

Conventions (docs/conventions.md): a pose (R, t) maps model points into a camera, ``x_cam = R @ X + t``.
A rig view v has intrinsics K_v and extrinsic T_v = camera_v <- reference (4x4); for a rectified
horizontal stereo rig with baseline b, T_right = [I | (-b, 0, 0)], so u_R = u_L - f*b/Z.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "as_points",
    "project",
    "transform",
    "stereo_right_transform",
    "check_rigid_transform",
    "kabsch",
    "pose_to_matrix",
    "scale_intrinsics",
]


def as_points(x, dim: int, name: str) -> np.ndarray:
    """Return ``x`` as a float64 (N, dim) array, or raise ValueError naming ``name``."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (N, {dim}), got {a.shape}")
    return a


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply a pose: (N,3) model points -> (N,3) camera points, ``R @ X + t``."""
    return np.asarray(points, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)


def project(points: np.ndarray, K: np.ndarray, R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Pinhole projection of (N,3) points (model frame when R, t are given, else camera frame) -> (N,2) px."""
    X = np.asarray(points, np.float64)
    if R is not None:
        X = transform(X, R, np.zeros(3) if t is None else t)
    uvw = X @ np.asarray(K, np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def stereo_right_transform(baseline_m: float) -> np.ndarray:
    """T_right = camera_right <- left for a rectified horizontal rig: [I | (-b, 0, 0)] (4x4)."""
    T = np.eye(4)
    T[0, 3] = -float(baseline_m)
    return T


def check_rigid_transform(T, where: str, tol: float = 1e-6) -> np.ndarray:
    """``T`` as a float64 (4, 4) rigid transform (rotation orthonormal to ``tol`` with determinant +1, last
    row [0, 0, 0, 1]), else ValueError naming ``where``."""
    try:
        raw = np.asarray(T)
    except (TypeError, ValueError):
        raw = np.zeros(0, object)
    if raw.dtype.kind not in "iuf":  # bools read as 0 / 1 and complex numbers lose their imaginary part
        raise ValueError(f"{where}: expected a finite (4, 4) matrix of real numbers, got {raw.dtype} entries")
    M = raw.astype(np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"{where}: expected a finite (4, 4) matrix, got shape {M.shape}")
    R = M[:3, :3]
    if (np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0
            or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9):
        raise ValueError(f"{where}: not a rigid transform (rotation not orthonormal with det +1, "
                         f"or last row not [0, 0, 0, 1])")
    return M


def pose_to_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,3), (3,) -> 4x4 homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising sum w_i |R src_i + t - dst_i|^2 (Kabsch/Umeyama without scale).

    src, dst: (N,3), N >= 3 non-collinear points for a unique rotation (with fewer the rotation
    returned is the minimal-norm one and the caller must fix the free axis). Returns R (3,3), t (3,).
    """
    src = as_points(src, 3, "src")
    dst = as_points(dst, 3, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must match, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    H = (src - mu_s).T @ ((dst - mu_d) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, mu_d - R @ mu_s


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K (3,3) of an image resized by (sx, sy), pixel centres at integer coordinates -> new K (3,3)."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[0, 2] = sx * (K2[0, 2] + 0.5) - 0.5
    K2[1, 1] *= sy
    K2[1, 2] = sy * (K2[1, 2] + 0.5) - 0.5
    return K2
