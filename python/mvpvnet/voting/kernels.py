"""The voting stages by the extension's CPU kernels (``mvpvnet._mvpnp.voting``, cpp/voting/voting.h): the
tensor <-> numpy glue behind ``backend="cpp"`` of :mod:`mvpvnet.voting.stages`.

The stand-ins of the stages take and return CPU tensors in the layout of the PyTorch stage (see
``VotePixels``); the random numbers are drawn by the caller, so both backends consume the same draws.
``pixel_arrays`` gives the kernels' numpy view of the pixels, for callers that stay in numpy (the RANSAC
rounds of ``backend="cpp"``). The extension is imported on first use: the PyTorch backend works without it.
"""
from __future__ import annotations


import torch

from .pixels import VotePixels

__all__ = [
    "extension",
    "threads",
    "pixel_arrays",
    "count_object_pixels",
    "sample_pixels",
    "draw_hypotheses",
    "cone_planes",
    "count_with_planes",
    "refine_with_planes",
]


def extension():
    """The extension's voting kernels, ``mvpvnet._mvpnp.voting``."""
    from .. import _mvpnp
    return _mvpnp.voting


def threads() -> int:
    """CPU threads the kernels may use: PyTorch's setting."""
    return max(torch.get_num_threads(), 1)


def pixel_arrays(pixels: VotePixels):
    """(uv (B, 2, P), direction (B, K, 2, P), usable (B, K, P) uint8, count (B,) int64) numpy views for the kernels."""
    uv = pixels.uv.transpose(1, 2).float().contiguous()
    d = pixels.direction.transpose(2, 3).float().contiguous()
    return uv.numpy(), d.numpy(), pixels.usable.contiguous().view(torch.uint8).numpy(), pixels.count.long().numpy()


def _bytes(mask: torch.Tensor):
    return mask.contiguous().view(torch.uint8).numpy()


def count_object_pixels(mask: torch.Tensor):
    """(B,) int64 numpy array: the object pixels of each image; mask (B, H*W) bool."""
    return extension().count_object_pixels(_bytes(mask))


def sample_pixels(mask: torch.Tensor, keys: torch.Tensor, n_keep: int, vector_field: torch.Tensor):
    """``VotePixels`` fields (uv, direction, usable, count, centre) of the ``n_keep`` object pixels with the
    smallest ``keys`` per image (one key per object pixel, raster order, image after image); mask (B, H*W)
    bool, vector_field (B, K, 2, H, W) read through its strides (float32; other dtypes are converted)."""
    field = vector_field.detach()
    field = field if field.dtype == torch.float32 else field.float()
    uv, centre, direction, usable, count = extension().sample_pixels(_bytes(mask), keys.numpy(), max_pixels=n_keep,
                                                                 vector_field=field.numpy())
    uv, direction = torch.from_numpy(uv), torch.from_numpy(direction)
    return (uv.transpose(1, 2), direction.transpose(2, 3), torch.from_numpy(usable).view(torch.bool),
            torch.from_numpy(count), torch.from_numpy(centre))


def draw_hypotheses(pixels: VotePixels, r: torch.Tensor, parallel_sin: float, far_px: float):
    """``stages.draw_hypotheses`` from its random numbers r (B, K, n, 2): (points (B, K, n, 2), ok (B, K, n) bool)."""
    B, K, n, _ = r.shape
    pts, ok = extension().draw_hypotheses(*pixel_arrays(pixels), r.reshape(B * K, n, 2).numpy(),
                                       parallel_sin=parallel_sin, far_px=far_px)
    points = torch.from_numpy(pts).reshape(B, K, 2, n).transpose(2, 3)
    return points, torch.from_numpy(ok).view(torch.bool).reshape(B, K, n)


def cone_planes(pixels: VotePixels, tan_half: float) -> torch.Tensor:
    """``stages.cone_planes`` for the cone of half-angle arctan(``tan_half``): (B*K, 3, 2P) float32."""
    return torch.from_numpy(extension().cone_planes(*pixel_arrays(pixels), tan_half=tan_half))


def count_with_planes(planes: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``stages.count_with_planes``: (B, K, N) int32 inlier counts of points (B, K, N, 2)."""
    B, K, N, _ = points.shape
    pts = points.transpose(2, 3).float().contiguous().reshape(B * K, 2, N)
    counts = extension().count_inliers(planes.contiguous().numpy(), pts.numpy(), threads=threads())
    return torch.from_numpy(counts).reshape(B, K, N)


def refine_with_planes(pixels: VotePixels, planes: torch.Tensor, x: torch.Tensor, iterations: int) -> torch.Tensor:
    """``stages.refine_with_planes`` with its sums in float64: (B, K, 2) float64 from starting points x (B, K, 2)."""
    B, K = x.shape[:2]
    uv, d = pixel_arrays(pixels)[:2]
    out = extension().refine_keypoints(uv, d, planes.contiguous().numpy(), x.double().reshape(B * K, 2).numpy(),
                                       iterations=int(iterations), threads=threads())
    return torch.from_numpy(out).reshape(B, K, 2)
