"""Network keypoints of an object model (thesis §2.4): farthest point sampling + the centre.

PVNet's choice: 8 keypoints by farthest point sampling (FPS) over the model's vertices and, last,
the centre of the model's axis-aligned bounding box. All in the model frame, metres, float64.
"""
from __future__ import annotations

import numpy as np

from .geometry import as_points

__all__ = ["bbox_center", "farthest_point_sampling", "fps_keypoints", "axis_keypoints", "hull_points"]


def bbox_center(vertices: np.ndarray) -> np.ndarray:
    """Centre of the axis-aligned bounding box of (N,3) vertices -> (3,)."""
    v = as_points(vertices, 3, "vertices")
    if len(v) == 0:
        raise ValueError("vertices: empty")
    return 0.5 * (v.min(axis=0) + v.max(axis=0))


def farthest_point_sampling(vertices: np.ndarray, n: int) -> np.ndarray:
    """Indices (n,) of n vertices chosen by greedy farthest point sampling.

    Deterministic: the first index is the vertex farthest from the bounding-box centre; each next one
    maximises the distance to the already chosen set (ties go to the lowest index).
    vertices: (N,3) with N >= n.
    """
    v = as_points(vertices, 3, "vertices")
    n = int(n)
    if n < 1:
        raise ValueError(f"n: must be >= 1, got {n}")
    if len(v) < n:
        raise ValueError(f"vertices: need at least n={n} points, got {len(v)}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices: contains NaN or inf")
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = int(np.argmax(np.linalg.norm(v - bbox_center(v), axis=1)))
    # distance of every vertex to its nearest chosen vertex, updated incrementally
    nearest = np.linalg.norm(v - v[chosen[0]], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(nearest))
        nearest = np.minimum(nearest, np.linalg.norm(v - v[chosen[i]], axis=1))
    return chosen


def fps_keypoints(vertices: np.ndarray, n_fps: int = 8) -> np.ndarray:
    """The network keypoints: n_fps FPS vertices, then the bounding-box centre last.

    vertices: (N,3) model vertices, metres. Returns (n_fps + 1, 3) float64; row n_fps is the centre.
    """
    v = as_points(vertices, 3, "vertices")
    idx = farthest_point_sampling(v, n_fps)
    return np.concatenate([v[idx], bbox_center(v)[None]], axis=0)


def axis_keypoints(vertices: np.ndarray, labelled: np.ndarray, count: int = 9) -> np.ndarray:
    """Keypoints of an object symmetric about an axis but for one part (a mug and its handle), ``count`` of them:
    the axis's two ends (the first two ``labelled`` keypoints, TOD's order for mugs), two points between them,
    the other labelled keypoints (the part's), FPS vertices of the part -- the vertices farther from the axis than
    halfway between the body's median distance and the labelled part's -- and the axis's midpoint last (the
    centre).

    FPS keypoints on a body of revolution lie where only the part tells the azimuth, so a network must guess
    them wherever the part is faint; points on the axis are where they are at any azimuth. vertices: (N, 3),
    labelled: (M, 3) with M >= 3, metres. Returns (count, 3) float64.
    """
    v = as_points(vertices, 3, "vertices")
    kp = as_points(labelled, 3, "labelled")
    if len(kp) < 3:
        raise ValueError(f"labelled: need the axis's two ends and at least one keypoint off it, got {len(kp)}")
    n_part = int(count) - 5 - (len(kp) - 2)
    if n_part < 0:
        raise ValueError(f"count: {count} keypoints cannot hold the axis's 5 and the {len(kp) - 2} labelled off it")
    top, bottom = kp[0], kp[1]
    axis = top - bottom
    length = float(np.linalg.norm(axis))
    if not length > 1e-6:
        raise ValueError("labelled: the first two keypoints (the axis's ends) coincide")

    def from_axis(p):  # (n, 3) -> (n,) m from the axis
        rel = p - bottom
        return np.linalg.norm(rel - np.outer(rel @ axis / length, axis / length), axis=1)

    # the part: vertices nearer, in their distance from the axis, to the labelled part's than to the body's
    off_axis = from_axis(v)
    part = v[off_axis > 0.5 * (np.median(off_axis) + float(np.min(from_axis(kp[2:]))))]
    if len(part) < max(n_part, 1):
        raise ValueError(f"vertices: {len(part)} lie off the body towards the labelled part; {n_part} are needed")
    picked = part[farthest_point_sampling(part, n_part)] if n_part else np.zeros((0, 3))
    between = bottom + np.outer([1.0 / 3.0, 2.0 / 3.0], axis)
    return np.concatenate([top[None], bottom[None], between, kp[2:], picked, (0.5 * (top + bottom))[None]], axis=0)


def hull_points(vertices: np.ndarray, max_points: int = 200) -> np.ndarray:
    """The model's outline points: the vertices of its convex hull (at most ``max_points``, by farthest point
    sampling), (M, 3). Projected at a pose, their 2-D convex hull is that of the model's silhouette."""
    from scipy.spatial import ConvexHull, QhullError

    v = as_points(vertices, 3, "vertices")
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or degenerate: every vertex outlines it
        pass
    if len(v) > int(max_points):
        v = v[farthest_point_sampling(v, int(max_points))]
    return np.ascontiguousarray(v, np.float64)
