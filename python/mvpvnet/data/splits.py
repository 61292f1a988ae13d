"""The thesis's split (Table 4.1, §4.3): leave one texture out for testing, a seeded share of the other
textures' frames for validation. Training, evaluation and the scripts that find a run's frames again
all draw it here."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["TextureSplit", "leave_one_texture_out"]


class TextureSplit(NamedTuple):
    """Disjoint sorted index lists into a dataset."""
    train: list
    val: list
    test: list


def leave_one_texture_out(dataset, test_texture: int, val_fraction: float = 0.15, seed: int = 0) -> TextureSplit:
    """Thesis Table 4.1 / §4.3: test = every frame of ``test_texture``; the other textures' frames are
    shuffled (numpy default_rng(seed)) and round(val_fraction · n) of them form the validation set.

    dataset: a TODDataset, or a sequence of per-sample texture ids.
    """
    if hasattr(dataset, "entries"):
        textures = [int(e[0]) for e in dataset.entries]
    else:
        textures = [int(t) for t in dataset]
    test_texture = int(test_texture)
    if test_texture not in set(textures):
        raise ValueError(f"test_texture: {test_texture} not among the textures present {sorted(set(textures))}")
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ValueError(f"val_fraction: must be in [0, 1), got {val_fraction}")
    test = [i for i, t in enumerate(textures) if t == test_texture]
    rest = np.array([i for i, t in enumerate(textures) if t != test_texture], dtype=np.int64)
    rest = rest[np.random.default_rng(seed).permutation(len(rest))]
    n_val = int(round(float(val_fraction) * len(rest)))
    return TextureSplit(sorted(rest[n_val:].tolist()), sorted(rest[:n_val].tolist()), test)
