"""RANSAC voting for PVNet keypoints with their covariance (thesis Eqs. 2.2-2.4), batched.

Pixel convention (shared with ``mvpvnet.nets.losses``): pixel (row i, column j) has its centre at (u, v) = (j, i).

Algorithm, per image b and keypoint k (all of them at once), each step a stage of :mod:`mvpvnet.voting.stages`:
1. ``sample_pixels``: keep the object pixels of ``mask`` (a random subset of ``max_pixels`` when there are
   more) and their unit vectors; ``draw_hypotheses``: a hypothesis is the intersection of the lines of two
   random object pixels (pairs whose directions are nearly parallel, or a pixel with itself, give none);
2. ``count_inliers``: weight w_i of hypothesis h_i (Eq. 2.2) = the number of pixels whose vector has
   cosine > ``inlier_cos`` with the direction from the pixel to h_i (``inlier_mask``: which pixels);
3. ``hypothesis_distribution``: of ``n_hypotheses`` hypotheses, the ``topk`` with most inliers (as in
   PVNet's uncertainty code; a few ill-conditioned intersections with fair support otherwise dominate the
   spread) form the distribution: Eq. 2.3 weighted mean mu and Eq. 2.4 covariance ``cov`` =
   sum_i w_i (h_i - mu)(h_i - mu)^T / sum_i w_i;
4. RANSAC: the hypothesis with most inliers wins; further rounds of ``round_hypotheses`` run (up to
   ``max_rounds`` rounds in all) only while 1 - (1 - r^2)^n < ``confidence`` (r the winner's inlier ratio,
   n the hypotheses drawn so far), as in the original PVNet;
5. ``refine_keypoints``: least-squares refinement over the winner's inlier pixels: ``mean`` minimises the
   squared sines of the angles between the votes and the directions to it (one linear step, then
   Gauss-Newton; inliers re-selected each step). This is unbiased under angular vote noise, unlike
   perpendicular distances.

Keypoints may lie outside the image. Fewer than ``min_pixels`` object pixels, or no usable hypothesis,
gives ``valid=False`` with zero mean and covariance, never NaN.

The rounds, the stopping rule, the winner's update and the validity rule are written once (``_ransac``),
over the few operations of a backend (``_VotingOps``: draw and weigh hypotheses, pick the best, refine,
spread, wrap the result) and in its array namespace: ``_TorchOps`` (the PyTorch stages, any device) or
``_KernelOps`` (the extension's CPU kernels glued in numpy: on arrays this small a numpy operation costs
a microsecond, a PyTorch one tens).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np
import torch

from . import kernels
from .options import check_options
from .stages import (
    FAR_PX,
    GN_ITERS,
    PARALLEL_SIN,
    check_backend,
    chunk_size,
    cone_planes,
    count_with_planes,
    draw_hypotheses,
    hypothesis_distribution,
    refine_with_planes,
    sample_pixels,
)

__all__ = ["VotingResult", "check_mask_and_field", "ransac_voting"]


class VotingResult(NamedTuple):
    """Voted keypoints of B images with K keypoints each.

    mean: (B, K, 2) px (u, v), the least-squares refined RANSAC winner.
    cov: (B, K, 2, 2) px^2, Eq. 2.4 covariance of the weighted hypotheses (may be singular for ideal fields).
    inlier_ratio: (B, K) fraction of object pixels supporting the winner.
    valid: (B, K) bool; False where there were too few object pixels or no usable hypothesis.
    """

    mean: torch.Tensor
    cov: torch.Tensor
    inlier_ratio: torch.Tensor
    valid: torch.Tensor


def check_mask_and_field(mask, vector_field) -> None:
    """Raise ValueError unless mask is a (B, H, W) tensor and vector_field a matching (B, K, 2, H, W) one."""
    if not isinstance(mask, torch.Tensor) or mask.ndim != 3:
        raise ValueError(f"mask: expected a (B, H, W) bool tensor, got {getattr(mask, 'shape', type(mask).__name__)}")
    if not isinstance(vector_field, torch.Tensor) or vector_field.ndim != 5 or vector_field.shape[2] != 2:
        got = getattr(vector_field, "shape", type(vector_field).__name__)
        raise ValueError(f"vector_field: expected a (B, K, 2, H, W) tensor, got {got}")
    B, H, W = mask.shape
    if vector_field.shape[0] != B or vector_field.shape[3:] != (H, W):
        raise ValueError(f"vector_field: shape {tuple(vector_field.shape)} does not match mask {tuple(mask.shape)}")


def _check_inputs(mask, vector_field, **options) -> dict:
    """The voting options checked (:func:`mvpvnet.voting.options.check_options`), after the arrays."""
    check_mask_and_field(mask, vector_field)
    if not vector_field.is_floating_point():
        raise ValueError(f"vector_field: expected floating point values, got {vector_field.dtype}")
    return check_options(**options)


def _empty_result(B: int, K: int, device) -> VotingResult:
    """The result for a batch of B images without pixels (B may be 0): every keypoint invalid."""
    z = torch.zeros((B, K), dtype=torch.float32, device=device)
    return VotingResult(torch.zeros((B, K, 2), device=device), torch.zeros((B, K, 2, 2), device=device), z,
                        torch.zeros((B, K), dtype=torch.bool, device=device))


def _generator(device, seed):
    """The random source of one vote: a generator on ``device`` seeded with ``seed`` (None: a fresh seed;
    else an int checked by ``check_options``)."""
    gen = torch.Generator(device=device)
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(seed)
    return gen


def ransac_voting(
    mask: torch.Tensor,
    vector_field: torch.Tensor,
    *,
    n_hypotheses: int = 512,
    inlier_cos: float = 0.99,
    max_rounds: int = 20,
    confidence: float = 0.99,
    round_hypotheses: int = 128,
    topk: int | None = 128,
    max_pixels: int = 1024,
    min_pixels: int = 5,
    seed: int | None = None,
    backend: str = "auto",
) -> VotingResult:
    """Vote K keypoints with covariance from an object mask and a vector field (see module docstring).

    Args:
        mask: (B, H, W) bool object mask.
        vector_field: (B, K, 2, H, W) per-pixel (dx, dy) towards each keypoint (any length; normalised here).
        n_hypotheses: hypotheses per keypoint for the Eq. 2.2-2.4 distribution, 1 .. 10^6.
        inlier_cos: cosine threshold theta of Eq. 2.2, in (0, 1).
        max_rounds: most rounds of ``round_hypotheses`` in all (the distribution's rounds included),
            1 .. 10^4.
        confidence: RANSAC early-stop confidence, in (0, 1).
        round_hypotheses: hypotheses per RANSAC round, 1 .. 10^6.
        topk: the distribution uses the ``topk`` best-supported of the ``n_hypotheses`` (None: all),
            1 .. 2^31 - 1.
        max_pixels: object pixels kept per image (a random subset when there are more), 2 .. 2^31 - 1.
        min_pixels: fewer object pixels than this gives ``valid=False``, 2 .. 2^31 - 1.
        seed: seeds the random draws (same seed, device and input -> same result), 0 .. 2^64 - 1; None
            draws fresh.
        backend: "auto" ("cpp" for CPU tensors, else "torch"), "torch" (plain PyTorch, any device) or "cpp"
            (CPU tensors: every stage in the extension's kernels, glued in numpy; the same pixels and
            hypotheses for the same seed, counts equal but for pixels within float32 rounding of a cone's
            edge).

    Returns ``VotingResult`` float32 tensors on ``vector_field``'s device. Raises ValueError naming the
    option for an option out of its range, a bool, a string, NaN or a non-integer where an integer is needed.
    """
    o = _check_inputs(mask, vector_field, n_hypotheses=n_hypotheses, inlier_cos=inlier_cos, max_rounds=max_rounds,
                      confidence=confidence, round_hypotheses=round_hypotheses, topk=topk, max_pixels=max_pixels,
                      min_pixels=min_pixels, seed=seed)
    B, K = vector_field.shape[:2]
    dev = vector_field.device
    use_cpp = check_backend(backend, dev) == "cpp"
    if B == 0 or mask.shape[1] == 0 or mask.shape[2] == 0:  # nothing to vote on: empty or invalid results
        return _empty_result(B, K, dev)
    gen = _generator(dev, o["seed"])
    with torch.no_grad():
        if use_cpp:
            ops = _KernelOps(mask, vector_field, gen, o["max_pixels"], o["inlier_cos"])
        else:
            ops = _TorchOps(mask, vector_field, gen, o["max_pixels"], o["inlier_cos"],
                            max(o["n_hypotheses"], o["round_hypotheses"]))
        return _ransac(ops, o["n_hypotheses"], o["max_rounds"], o["confidence"], o["round_hypotheses"], o["topk"],
                       o["min_pixels"])


class _VotingOps(Protocol):
    """What ``_ransac`` needs of a backend. Arrays belong to the namespace ``xp`` (``torch`` or ``numpy``:
    ``where``, ``clip``, ``log1p``, ``isfinite`` and ``asarray`` mean the same in both, and Python scalars
    keep float32 arrays float32), with the queries (one per image and keypoint) first in the backend's
    layout. The hypotheses' layout is the backend's own; one point per query (the winner, the refined
    keypoint) is (*queries, 2), (x, y) in the centred coordinates of ``VotePixels``."""

    xp: object
    count: object  # (queries) object pixels kept, integers
    centre: object  # float64, broadcasts against the points: what turns centred points into image px

    def hypotheses(self, n: int):
        """n fresh hypotheses per query and their Eq. 2.2 weights (0 for no hypothesis): (points, weights)."""

    def most_supported(self, points, weights):
        """(weight, point) per query of its best-supported hypothesis."""

    def refine(self, points):
        """``refine_with_planes`` of one point per query over its inliers: float64 points."""

    def spread(self, points, weights, topk):
        """Eq. 2.4 covariance (queries, 2, 2) float64 and weight sum of ``hypothesis_distribution``."""

    def result(self, mean, cov, ratio, valid) -> VotingResult:
        """The ``VotingResult`` tensors of (B, K) queries."""


def _ransac(ops: _VotingOps, n_hypotheses: int, max_rounds: int, confidence: float, round_hypotheses: int,
            topk: int | None, min_pixels: int) -> VotingResult:
    """``ransac_voting``'s RANSAC rounds, winner, refinement and validity over a backend's operations."""
    xp = ops.xp
    h, w = ops.hypotheses(n_hypotheses)  # the distribution's hypotheses are the first rounds' too
    best_w, best_h = ops.most_supported(h, w)
    enough = ops.count >= min_pixels
    n_pix = xp.clip(xp.asarray(ops.count, dtype=xp.float32), 1, None)
    drawn = n_hypotheses
    rounds = math.ceil(drawn / round_hypotheses)
    log_fail = math.log1p(-confidence)

    def inlier_ratio():
        return xp.asarray(best_w, dtype=xp.float32) / n_pix

    def converged():  # float32 either way
        r = xp.clip(inlier_ratio(), 0, 1)
        # 1 - (1 - r^2)^n >= confidence  <=>  n * log(1 - r^2) <= log(1 - confidence)
        return ~enough | (drawn * xp.log1p(-xp.clip(r * r, None, 1 - 1e-7)) <= log_fail)

    done = converged()
    while rounds < max_rounds and not bool(done.all()):
        bw, bh = ops.most_supported(*ops.hypotheses(round_hypotheses))
        better = (bw > best_w) & ~done  # a converged query keeps its winner
        best_w = xp.where(better, bw, best_w)
        best_h = xp.where(better[..., None], bh, best_h)
        drawn += round_hypotheses
        rounds += 1
        done = converged()

    mean = ops.refine(best_h)
    cov, wsum = ops.spread(h, w, topk)
    valid = enough & (best_w >= 2) & (wsum > 0) & xp.isfinite(mean).all(-1) & xp.isfinite(cov).all(-1).all(-1)
    mean = xp.where(valid[..., None], mean + ops.centre, 0.0)
    cov = xp.where(valid[..., None, None], cov, 0.0)
    ratio = xp.where(valid, inlier_ratio(), 0.0)
    return ops.result(mean, cov, ratio, valid)


class _TorchOps:
    """``_VotingOps`` by the PyTorch stages, on ``vector_field``'s device: queries (B, K), points (B, K, N, 2)."""

    xp = torch

    def __init__(self, mask, vector_field, generator, max_pixels: int, inlier_cos: float, most_hypotheses: int):
        B, K = vector_field.shape[:2]
        self.generator = generator
        self.pixels = sample_pixels(mask, vector_field, max_pixels, generator)
        self.planes = cone_planes(self.pixels, inlier_cos)
        self.chunk = chunk_size(self.pixels, most_hypotheses)
        self.count = self.pixels.count[:, None].expand(B, K)
        self.centre = self.pixels.centre.double()[:, None]

    def hypotheses(self, n):
        h, ok = draw_hypotheses(self.pixels, n, self.generator)
        return h, count_with_planes(self.planes, h, self.chunk).long() * ok

    def most_supported(self, points, weights):
        w, i = weights.max(dim=2)
        return w, torch.gather(points, 2, i[..., None, None].expand(*i.shape, 1, 2))[:, :, 0]

    def refine(self, points):
        return refine_with_planes(self.pixels, self.planes, points.double(), GN_ITERS)

    def spread(self, points, weights, topk):
        _, cov, wsum = hypothesis_distribution(points, weights, topk)
        return cov, wsum

    def result(self, mean, cov, ratio, valid):
        return VotingResult(mean.float(), cov.float(), ratio, valid)


class _KernelOps:
    """``_VotingOps`` by the extension's CPU kernels, in numpy: queries (B*K,), points (B*K, 2, N) (the
    kernels' layout). The random numbers are drawn from ``generator`` as by ``_TorchOps``, in the same
    order, so the same seed gives the same pixels and hypotheses."""

    xp = np

    def __init__(self, mask, vector_field, generator, max_pixels: int, inlier_cos: float):
        B, K = vector_field.shape[:2]
        self.kern = kernels.extension()
        self.threads = kernels.threads()
        self.generator, self.device, self.shape = generator, vector_field.device, (B, K)
        pixels = sample_pixels(mask, vector_field, max_pixels, generator, "cpp")
        self.arrays = kernels.pixel_arrays(pixels)  # uv, direction, usable, count
        self.planes = cone_planes(pixels, inlier_cos, "cpp").numpy()
        self.rows = np.arange(B * K)
        self.count = np.repeat(self.arrays[3], K)
        self.centre = np.repeat(pixels.centre.double().numpy(), K, axis=0)

    def hypotheses(self, n):
        B, K = self.shape
        r = torch.rand((B, K, n, 2), generator=self.generator, device=self.device).reshape(B * K, n, 2).numpy()
        h, ok = self.kern.draw_hypotheses(*self.arrays, r, parallel_sin=PARALLEL_SIN, far_px=FAR_PX)
        return h, self.kern.count_inliers(self.planes, h, threads=self.threads) * ok

    def most_supported(self, points, weights):
        i = weights.argmax(1)
        return weights[self.rows, i], points[self.rows, :, i]

    def refine(self, points):
        uv, direction = self.arrays[:2]
        return self.kern.refine_keypoints(uv, direction, self.planes, points.astype(np.float64),
                                          iterations=GN_ITERS, threads=self.threads)

    def spread(self, points, weights, topk):
        _, cov, wsum = self.kern.hypothesis_distribution(points, weights, topk=-1 if topk is None else int(topk))
        return cov, wsum

    def result(self, mean, cov, ratio, valid):
        B, K = self.shape
        return VotingResult(torch.from_numpy(mean.astype(np.float32)).reshape(B, K, 2),
                            torch.from_numpy(cov.astype(np.float32)).reshape(B, K, 2, 2),
                            torch.from_numpy(ratio.astype(np.float32)).reshape(B, K),
                            torch.from_numpy(valid).reshape(B, K))
