"""Optics of a glass/air boundary: the exact Fresnel reflectance of unpolarised light and Snell's law with
total internal reflection, for batches of rays."""
from __future__ import annotations

import numpy as np

__all__ = ["fresnel_dielectric", "refract"]


def fresnel_dielectric(cos_i: np.ndarray, n1, n2) -> np.ndarray:
    """Unpolarised Fresnel reflectance (N,) for incidence cosines cos_i (N,) from index n1 into n2 (1 at TIR)."""
    cos_i = np.clip(np.asarray(cos_i, np.float64), 0.0, 1.0)
    eta = np.asarray(n1, np.float64) / np.asarray(n2, np.float64)
    k = 1 - eta ** 2 * (1 - cos_i ** 2)
    cos_t = np.sqrt(np.maximum(k, 0))
    rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
    rp = (n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)
    return np.where(k < 0, 1.0, 0.5 * (rs ** 2 + rp ** 2))


def refract(d: np.ndarray, n: np.ndarray, n1, n2):
    """Reflection and refraction of unit rays d (N,3) at unit normals n (N,3) facing the ray (n . d < 0).

    n1, n2: refractive indices (scalars or (N,)) before and after the surface. Returns reflected (N,3),
    refracted (N,3) unit directions (Snell's law; the reflected one where totally reflected),
    Fresnel reflectance (N,) and the total-internal-reflection flags (N,).
    """
    d, n = np.asarray(d, np.float64), np.asarray(n, np.float64)
    n1 = np.broadcast_to(np.asarray(n1, np.float64), d.shape[:1])
    n2 = np.broadcast_to(np.asarray(n2, np.float64), d.shape[:1])
    cos_i = np.clip(-np.einsum("ij,ij->i", n, d), 0.0, 1.0)
    eta = n1 / n2
    k = 1 - eta ** 2 * (1 - cos_i ** 2)
    tir = k < 0
    refl = d + 2 * cos_i[:, None] * n
    refr = eta[:, None] * d + (eta * cos_i - np.sqrt(np.maximum(k, 0)))[:, None] * n
    refr /= np.maximum(np.linalg.norm(refr, axis=1, keepdims=True), 1e-12)
    refr = np.where(tir[:, None], refl, refr)
    return refl, refr, fresnel_dielectric(cos_i, n1, n2), tir
