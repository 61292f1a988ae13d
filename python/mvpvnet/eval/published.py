"""Published TOD results that the reports print beside ours (labelled "published").

Source: thesis Tables 4.53 and 4.54 ("Results summary", §4.4.5), copied as printed. The DF-O, DF-T
(DenseFusion with opaque / transparent-object depth) and KP (KeyPose) rows are the thesis's copy of
the KeyPose paper's table (thesis reference [13], Liu et al., "KeyPose: Multi-View 3D Labeling and
Keypoint Estimation for Transparent Objects", CVPR 2020); Mono, Pr-18, St-18, St-34 are the thesis's
own PVNet models. AUC and < 2 cm in percent, MAE in millimetres; None where the thesis prints "-".
"""
from __future__ import annotations

from ..data.tod_objects import OBJECT_NAMES
from ..systems import THESIS_LABELS

__all__ = ["METHODS", "METRICS", "SOURCE", "PUBLISHED", "published_value"]

SOURCE = "thesis Tables 4.53-4.54 (DF-O, DF-T, KP rows from the KeyPose paper, thesis ref. [13])"

_MONO, _PR18, _ST18, _ST34 = THESIS_LABELS  # the thesis's own models: Mono, Pr-18, St-18, St-34
METHODS = ("DF-O", "DF-T", "KP") + THESIS_LABELS
METRICS = ("AUC", "<2cm", "MAE")  # percent, percent, millimetres

# method -> metric -> 15 object values (OBJECT_NAMES order) + the tables' "mean" column.
_ROWS = {
    "DF-O": {
        "AUC": "90.0 88.6 69.1 56.0 84.0 80.7 67.8 66.3 71.4 70.0 69.0 76.8 51.2 61.7 75.5 71.9",
        "<2cm": "94.4 97.8 9.1 28.4 79.1 65.3 12.5 10.3 28.1 20.3 4.7 41.9 3.1 17.2 50.9 37.5",
        "MAE": "9.9 11.3 57.6 77.8 16.0 37.5 32.2 33.7 28.6 30.0 31.0 23.2 75.2 38.3 24.5 35.1",
    },
    "DF-T": {
        "AUC": "84.7 81.6 72.3 47.5 59.4 77.8 54.5 51.3 60.4 67.3 48.1 70.6 64.9 61.2 55.6 63.8",
        "<2cm": "78.8 67.5 18.1 9.1 5.6 54.4 4.6 0.3 12.2 8.1 0.0 20.0 4.7 0.0 0.0 18.9",
        "MAE": "15.3 18.4 27.6 65.6 40.5 22.1 45.5 48.7 39.5 32.7 54.9 29.4 35.9 38.8 44.4 37.2",
    },
    "KP": {
        "AUC": "96.1 95.4 94.9 90.7 93.1 92.0 91.0 78.1 89.7 88.6 87.8 91.0 90.3 84.3 87.1 90.0",
        "<2cm": "100 99.8 99.7 91.4 97.8 95.3 94.6 63.6 90.1 87.2 87.1 93.1 92.2 77.2 82.5 90.1",
        "MAE": "3.8 4.6 5.1 9.3 6.8 7.1 8.9 21.9 10.1 11.3 12.1 9.0 9.7 15.6 12.8 9.9",
    },
    _MONO: {
        "AUC": "86.9 36.6 92.1 80.3 43.8 62.1 46.0 40.9 68.8 75.3 61.0 75.3 60.2 60.7 65.4 63.7",
        "<2cm": "88.2 22.5 98.7 77.9 35.1 54.5 30.7 20.1 55.6 63.4 45.8 63.4 47.5 44.4 48.5 53.1",
        "MAE": "28.1 421 8.8 86.9 470 179 324 403 142 231 230 90.0 280 23.8 171 205",
    },
    _PR18: {
        "AUC": "87.4 81.3 86.5 82.4 69.4 77.2 74.1 67.1 79.6 76.6 78.0 80.3 80.0 83.2 84.4 79.2",
        "<2cm": "91.6 78.4 90.4 79.0 53.6 69.8 58.0 48.2 75.4 71.0 73.0 83.2 79.5 80.9 87.5 74.6",
        "MAE": "11.7 18.8 11.7 16.8 44.3 25.5 25.5 41.7 20.0 25.0 21.8 21.0 20.0 16.7 15.3 22.4",
    },
    _ST18: {
        "AUC": "- - - - - - - - - 74.0 77.3 79.2 80.9 79.5 72.5 -",
        "<2cm": "- - - - - - - - - 65.4 68.2 77.9 77.4 70.2 65.5 -",
        "MAE": "- - - - - - - - - 31.3 24.4 22.6 19.6 35.1 42.4 -",
    },
    _ST34: {
        "AUC": "90.3 80.6 89.7 83.7 66.9 79.6 70.8 51.5 74.5 75.4 80.0 76.9 80.0 79.9 70.1 76.7",
        "<2cm": "95.6 75.9 95.3 80.5 51.5 73.9 48.8 29.0 61.8 67.2 74.0 74.9 75.2 72.1 57.3 68.9",
        "MAE": "9.1 22.8 8.9 15.3 54.2 24.7 32.5 111 27.5 28.5 20.0 25.6 21.6 25.6 52.2 31.9",
    },
}


def _parse(row: str):
    vals = [None if x == "-" else float(x) for x in row.split()]
    if len(vals) != len(OBJECT_NAMES) + 1:
        raise AssertionError(f"published row has {len(vals)} values: {row!r}")
    return dict(zip(OBJECT_NAMES + ("mean",), vals))


# PUBLISHED[method][metric][object or "mean"] -> float (percent / mm) or None
PUBLISHED = {m: {k: _parse(v) for k, v in rows.items()} for m, rows in _ROWS.items()}


def published_value(method: str, metric: str, object_name: str):
    """A published number (percent for AUC and <2cm, mm for MAE), None where not published."""
    if method not in PUBLISHED:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if metric not in METRICS:
        raise ValueError(f"metric: expected one of {METRICS}, got {metric!r}")
    return PUBLISHED[method][metric].get(object_name)
