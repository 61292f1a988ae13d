"""Argument checks and conversions of the PnP face (:mod:`mvpvnet.pnp.api`): Python numbers and ints
for the solver's options, real-valued arrays, rigid-motion poses and non-collinear keypoints, each
refused with a ValueError naming the argument before the C++ solver sees it."""
from __future__ import annotations

import numbers

import numpy as np

from ..geometry import pose_to_matrix

__all__ = ["MAX_ITERATIONS_LIMIT", "as_number", "as_iterations", "check_real", "check_real_list", "pose_matrix",
           "check_rigid", "check_not_collinear"]

MAX_ITERATIONS_LIMIT = 10 ** 6  # max_iterations is refused outside [1, MAX_ITERATIONS_LIMIT]
_INT_LIMIT = 2 ** 31 - 1  # what the C++ side's int holds


def as_number(x, name: str, kind=float):
    """A Python float / int from ``x``; ValueError naming ``name`` for a bool, a complex, a string or bytes
    (``float("0.12")`` would parse it), any other non-number, or (for ints) a value that is not integral
    or does not fit the solver's 32-bit int."""
    if type(x) is kind:  # the common case, without the checks below (bool is not int here)
        if kind is int and not -_INT_LIMIT <= x <= _INT_LIMIT:
            raise ValueError(f"{name}: {x} does not fit a 32-bit integer")
        return x
    if isinstance(x, (bool, np.bool_)) or np.iscomplexobj(x):
        raise ValueError(f"{name}: expected a real {kind.__name__}, got {x!r} ({type(x).__name__})")
    try:
        if np.ndim(x) != 0 or not (isinstance(x, numbers.Real) or np.asarray(x).dtype.kind in "iuf"):
            raise TypeError
        if kind is int:
            if int(x) != x:
                raise TypeError
            v = int(x)
            if not -_INT_LIMIT <= v <= _INT_LIMIT:
                raise ValueError(f"{name}: {x} does not fit a 32-bit integer")
            return v
        return float(x)
    except (TypeError, OverflowError):
        raise ValueError(f"{name}: expected a {kind.__name__}, got {x!r}") from None
    except ValueError as exc:
        if str(exc).startswith(name):
            raise
        raise ValueError(f"{name}: expected a {kind.__name__}, got {x!r}") from None


def as_iterations(x) -> int:
    n = as_number(x, "max_iterations", int)
    if not 1 <= n <= MAX_ITERATIONS_LIMIT:
        raise ValueError(f"max_iterations: expected 1..{MAX_ITERATIONS_LIMIT}, got {n}")
    return n


def check_real(x, name: str, allow_none: bool = False):
    """Refuse complex, bool, object and string arrays (numpy would cast them silently: the imaginary
    part dropped, True = 1); returns ``x`` unchanged otherwise."""
    if x is None:
        if allow_none:
            return x
        raise ValueError(f"{name}: expected a numeric array, got None")
    try:
        dtype = np.asarray(x).dtype
    except (ValueError, TypeError):  # ragged nesting: let the solver say what shape it expected
        return x
    if dtype.kind not in "iuf":
        what = {"c": "complex", "b": "bool", "O": "object", "U": "string", "S": "bytes"}.get(dtype.kind, str(dtype))
        raise ValueError(f"{name}: expected real numbers, got a {what} array")
    return x


def check_real_list(xs, name: str, allow_none: bool = False):
    if xs is None or not isinstance(xs, (list, tuple)):
        return check_real(xs, name, allow_none)
    return [check_real(x, f"{name}[{i}]", allow_none) for i, x in enumerate(xs)]


def pose_matrix(initial_pose):
    """None, a (R, t) pair or a 4x4 matrix -> None or (4, 4) float64, checked to be a rigid motion."""
    if initial_pose is None:
        return None
    if isinstance(initial_pose, (tuple, list)) and len(initial_pose) == 2:
        check_real(initial_pose[0], "initial_pose")
        check_real(initial_pose[1], "initial_pose")
        R = np.asarray(initial_pose[0], np.float64)
        t = np.asarray(initial_pose[1], np.float64).reshape(-1)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"initial_pose: expected (R (3,3), t (3,)), got shapes {R.shape} and {t.shape}")
        T = pose_to_matrix(R, t)
    else:
        check_real(initial_pose, "initial_pose")
        try:
            T = np.asarray(initial_pose, np.float64)
        except (TypeError, ValueError):
            raise ValueError("initial_pose: expected (R, t) or a (4, 4) matrix") from None
        if T.shape != (4, 4):
            raise ValueError(f"initial_pose: expected (R, t) or a (4, 4) matrix, got shape {T.shape}")
    check_rigid(T, "initial_pose")
    return T


def check_rigid(T: np.ndarray, name: str, tol: float = 1e-6) -> None:
    """ValueError naming ``name`` unless the (..., 4, 4) ``T`` are finite rigid motions: last row
    [0, 0, 0, 1], R orthonormal with det +1 (to ``tol``). NaN passes here (the solver names it)."""
    if not np.all(np.isfinite(T)):
        return
    if np.any(np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) > tol):
        raise ValueError(f"{name}: not a rigid motion, the last row must be [0, 0, 0, 1]")
    R = T[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if R.size else 0.0
    if err > tol or np.any(np.linalg.det(R) < 0):
        raise ValueError(f"{name}: not a rigid motion, R must be orthonormal with det +1 "
                         f"(|R^T R - I| = {err:.2g})")


def check_not_collinear(object_points, points, name="object_points") -> None:
    """ValueError when the object points (or the image points) lie on one line: no pose follows."""
    for arr, nm, dim in ((object_points, name, 3), (points, "points", 2)):
        a = np.asarray(arr, np.float64)
        if a.ndim != 2 or a.shape[1] != dim or len(a) < 3 or not np.all(np.isfinite(a)):
            continue  # the solver names shape and finiteness problems
        c = a - a.mean(0)
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[0] == 0 or sv[1] <= 1e-9 * sv[0]:
            raise ValueError(f"{nm}: the points are collinear (or coincide); no pose follows from them")
