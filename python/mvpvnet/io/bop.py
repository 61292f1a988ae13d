"""BOP challenge results CSV: ``scene_id,im_id,obj_id,score,R,t,time``.

R: 9 numbers, row-major, space-separated; t: 3 numbers in millimetres; time: seconds per image
(-1 when unknown). In memory, :class:`BOPResult` holds t in metres (``t_m``) like the rest of the
package; the conversion happens on write and read.
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np

__all__ = ["BOPResult", "write_bop_results", "read_bop_results"]

_HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


class BOPResult(NamedTuple):
    """One estimate: ids, score, R (3,3), t_m (3,) metres (model -> camera), time_s (-1 unknown)."""
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_m: np.ndarray
    time_s: float = -1.0


def write_bop_results(path, results: Iterable[BOPResult]) -> Path:
    """Write ``results`` to a BOP CSV at ``path`` (t converted to mm). Returns the path. Every result is
    checked before the file is opened (ids integers >= 0, R and t finite): a bad one leaves no file."""
    path = Path(path)
    rows = []
    for k, r in enumerate(results):
        R = np.asarray(r.R, np.float64)
        t = np.asarray(r.t_m, np.float64).reshape(-1)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"results[{k}]: R must be (3,3) and t_m (3,), got {R.shape} and {t.shape}")
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise ValueError(f"results[{k}]: R or t_m has NaN or inf")
        for name in ("scene_id", "im_id", "obj_id"):  # BOP's ids are counts; int() would truncate 2.5 silently
            v = getattr(r, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"results[{k}].{name}: expected an integer >= 0, got {v!r}")
        rows.append([int(r.scene_id), int(r.im_id), int(r.obj_id), repr(float(r.score)),
                     " ".join(repr(float(x)) for x in R.reshape(9)),
                     " ".join(repr(float(x)) for x in t * 1000.0), repr(float(r.time_s))])
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(_HEADER)
        w.writerows(rows)
    return path


def read_bop_results(path) -> list[BOPResult]:
    """Read a BOP results CSV (t in mm on disk, returned in metres). Raises ValueError naming the line."""
    path = Path(path)
    out = []
    with open(path, "r", newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != _HEADER:
            raise ValueError(f"{path}: header must be {','.join(_HEADER)}, got {header}")
        for lineno, row in enumerate(reader, 2):
            if not row:
                continue
            try:
                if len(row) != 7:
                    raise ValueError(f"{len(row)} fields, expected 7")
                R = np.array([float(x) for x in row[4].split()], np.float64)
                t = np.array([float(x) for x in row[5].split()], np.float64)
                if R.size != 9 or t.size != 3:
                    raise ValueError(f"R has {R.size} numbers and t {t.size}, expected 9 and 3")
                out.append(BOPResult(int(row[0]), int(row[1]), int(row[2]), float(row[3]), R.reshape(3, 3),
                                     t / 1000.0, float(row[6])))
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: {exc}") from None
    return out
