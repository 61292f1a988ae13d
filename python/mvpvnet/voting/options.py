"""The voting options, checked in one place: each is a Python int or float in its documented range, else a
ValueError whose message starts with the option's name (``int(inf)``'s OverflowError, ``int(2.5)``
truncating, ``True`` taken as 1 or ``"512"`` reaching a loop are what the checks replace).

Ranges (``OPTIONS``): n_hypotheses and round_hypotheses 1 .. 10^6, max_rounds 1 .. 10^4, inlier_cos and
confidence in (0, 1), topk 1 .. 2^31 - 1 or None, max_pixels 2 .. 2^31 - 1, min_pixels 2 .. 2^31 - 1, seed
0 .. 2^64 - 1 or None. Integers may be given as integral floats (512.0); bools, strings, complex numbers,
NaN and infinities are refused.
"""
from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = ["OPTIONS", "check_options", "integer", "real"]

_INT32 = 2 ** 31 - 1


def _number(x, name: str, what: str):
    """x as a Python int or float, if it is a real number (bool and numpy bool are not)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (numbers.Real, np.integer, np.floating)):
        raise ValueError(f"{name}: expected {what}, got {x!r}")
    return int(x) if isinstance(x, (numbers.Integral, np.integer)) else float(x)


def integer(x, name: str, lo: int, hi: int) -> int:
    """x as an int in [lo, hi]: an integer or an integral float; ValueError naming ``name`` otherwise."""
    v = _number(x, name, f"an integer in {lo}..{hi}")
    if isinstance(v, float):
        if not (math.isfinite(v) and v == int(v)):
            raise ValueError(f"{name}: expected an integer in {lo}..{hi}, got {x!r}")
        v = int(v)
    if not lo <= v <= hi:
        raise ValueError(f"{name}: expected an integer in {lo}..{hi}, got {x!r}")
    return v


def real(x, name: str, lo: float, hi: float, *, open_lo: bool = False, open_hi: bool = False) -> float:
    """x as a finite float in [lo, hi] (ends excluded where open); ValueError naming ``name`` otherwise."""
    span = f"{'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
    v = float(_number(x, name, f"a number in {span}"))
    if not (math.isfinite(v) and (v > lo if open_lo else v >= lo) and (v < hi if open_hi else v <= hi)):
        raise ValueError(f"{name}: expected a number in {span}, got {x!r}")
    return v


# option -> its check; None passes for the options that take it
OPTIONS = {
    "n_hypotheses": lambda x: integer(x, "n_hypotheses", 1, 10 ** 6),
    "round_hypotheses": lambda x: integer(x, "round_hypotheses", 1, 10 ** 6),
    "max_rounds": lambda x: integer(x, "max_rounds", 1, 10 ** 4),
    "inlier_cos": lambda x: real(x, "inlier_cos", 0.0, 1.0, open_lo=True, open_hi=True),
    "confidence": lambda x: real(x, "confidence", 0.0, 1.0, open_lo=True, open_hi=True),
    "topk": lambda x: None if x is None else integer(x, "topk", 1, _INT32),
    "max_pixels": lambda x: integer(x, "max_pixels", 2, _INT32),
    "min_pixels": lambda x: integer(x, "min_pixels", 2, _INT32),
    "seed": lambda x: None if x is None else integer(x, "seed", 0, 2 ** 64 - 1),
}


def check_options(**options) -> dict:
    """The given voting options (names of ``OPTIONS``), checked and as Python ints / floats."""
    return {name: OPTIONS[name](value) for name, value in options.items()}
