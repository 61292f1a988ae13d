"""The 15 TOD objects, defined once: their names in the thesis's order (Tables 4.53/4.54, BOP obj_id =
index + 1), which are symmetric, their labelled keypoints and diameters as measured on the real models."""
from __future__ import annotations

__all__ = ["OBJECT_NAMES", "KEYPOINTS_M", "REAL_DIAMETER_M", "SYMMETRIC_PREFIXES", "SYMMETRIC", "is_symmetric"]

# Labelled keypoints of the real models (model frame, metres), kp.000, kp.001, ... in order.
KEYPOINTS_M: dict[str, tuple] = {
    "ball_0": ((0.0, 0.0, 0.0),),
    "bottle_0": ((0.0, 0.0, 0.048), (0.0, 0.0, -0.040)),
    "bottle_1": ((0.0, 0.080, 0.0), (0.0, -0.073, 0.0)),
    "bottle_2": ((0.0, 0.094, 0.0), (0.0, -0.078, 0.0)),
    "cup_0": ((0.0, 0.0, 0.031), (0.0, 0.0, -0.038)),
    "cup_1": ((0.0, 0.0, 0.062), (0.0, 0.0, -0.084)),
    "mug_0": ((0.0, 0.0, 0.052), (0.0, 0.0, -0.030), (-0.0020, 0.0580, 0.0400)),
    "mug_1": ((0.0, 0.0, 0.064), (0.0, 0.0, -0.025), (-0.0010, 0.0560, 0.0570)),
    "mug_2": ((-0.0040, 0.0400, -0.0020), (-0.0020, -0.0450, -0.0020), (0.0570, 0.0250, 0.0020)),
    "mug_3": ((-0.0050, -0.0010, 0.0550), (-0.0050, -0.0010, -0.0480), (0.0559, 0.0291, 0.0439)),
    "mug_4": ((0.0, -0.0020, 0.0680), (-0.0015, -0.0036, -0.0560), (0.0170, 0.0713, 0.0443)),
    "mug_5": ((-0.0019, -0.0026, 0.0920), (-0.0027, -0.0001, -0.0494), (0.0604, -0.0108, 0.0724)),
    "mug_6": ((-0.0002, -0.0017, 0.0960), (0.0005, -0.0027, -0.0566), (-0.0030, 0.0586, 0.0733)),
    "heart_0": ((0.0042, 0.0216, -0.0010), (-0.0077, -0.0324, -0.0007), (0.0343, -0.0007, 0.0008),
                (-0.0317, 0.0129, -0.0009)),
    "tree_0": ((-0.0029, 0.0119, -0.0667), (0.0022, -0.0067, 0.0426), (0.0116, -0.0470, 0.0162),
               (-0.0066, 0.0407, 0.0283)),
}

# Largest distance between two points of the real model's `o mesh` samples (metres).
REAL_DIAMETER_M: dict[str, float] = {
    "ball_0": 0.0594, "bottle_0": 0.0915, "bottle_1": 0.1592, "bottle_2": 0.1767, "cup_0": 0.0999,
    "cup_1": 0.1515, "heart_0": 0.0698, "mug_0": 0.1131, "mug_1": 0.1164, "mug_2": 0.1196,
    "mug_3": 0.1423, "mug_4": 0.1543, "mug_5": 0.1630, "mug_6": 0.1686, "tree_0": 0.1105,
}

OBJECT_NAMES: tuple[str, ...] = tuple(KEYPOINTS_M)  # the thesis's order
SYMMETRIC_PREFIXES = ("ball", "bottle", "cup")


def is_symmetric(object_name: str) -> bool:
    """TOD's symmetric objects (thesis §4.2), by name: the ball, the cups and the bottles."""
    return str(object_name).startswith(SYMMETRIC_PREFIXES)


SYMMETRIC: frozenset[str] = frozenset(n for n in OBJECT_NAMES if is_symmetric(n))
