"""The object pixels of a batch and their votes, as every voting stage and kernel passes them on."""
from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["VotePixels"]


class VotePixels(NamedTuple):
    """The object pixels of B images with their votes for K keypoints (``sample_pixels``).

    uv: (B, P, 2) pixel centres (u, v) minus ``centre`` (all stages work in these centred coordinates).
    direction: (B, K, P, 2) unit vote directions, zero where ``usable`` is False.
    usable: (B, K, P) bool: an object pixel with a finite, non-zero vote.
    count: (B,) object pixels kept; they are the first ``count`` of the P entries (the rest is padding).
    centre: (B, 2) px, the mean of the kept object pixels.

    ``uv`` and ``direction`` are stored component-major (their last dimension has the largest stride):
    ``uv[..., 0]`` and ``direction[..., 0]`` are contiguous, which the stages rely on for speed.
    """

    uv: torch.Tensor
    direction: torch.Tensor
    usable: torch.Tensor
    count: torch.Tensor
    centre: torch.Tensor
