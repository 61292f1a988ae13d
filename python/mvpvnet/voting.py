"""RANSAC voting for PVNet keypoints with their covariance (thesis Eqs. 2.2-2.4), batched plain PyTorch.

Pixel convention (shared with ``mvpvnet.losses``): pixel (row i, column j) has its centre at (u, v) = (j, i).

Algorithm, per image b and keypoint k (all of them at once), each step a public stage:
1. ``sample_pixels``: keep the object pixels of ``mask`` (a random subset of ``max_pixels`` when there are
   more) and their unit vectors; ``draw_hypotheses``: a hypothesis is the intersection of the lines of two
   random object pixels (pairs whose directions are nearly parallel, or a pixel with itself, give none);
2. ``count_inliers``: weight w_i of hypothesis h_i (Eq. 2.2) = the number of pixels whose vector has
   cosine > ``inlier_cos`` with the direction from the pixel to h_i (``inlier_mask``: which pixels);
3. ``hypothesis_distribution``: of ``n_hypotheses`` hypotheses, the ``topk`` with most inliers (as in PVNet's uncertainty code; a few
   ill-conditioned intersections with fair support otherwise dominate the spread) form the distribution:
   Eq. 2.3 weighted mean mu and Eq. 2.4 covariance ``cov`` = sum_i w_i (h_i - mu)(h_i - mu)^T / sum_i w_i;
4. RANSAC: the hypothesis with most inliers wins; further rounds of ``round_hypotheses`` run (up to
   ``max_rounds`` rounds in all) only while 1 - (1 - r^2)^n < ``confidence`` (r the winner's inlier ratio,
   n the hypotheses drawn so far), as in the original PVNet;
5. ``refine_keypoints``: least-squares refinement over the winner's inlier pixels: ``mean`` minimises the squared sines of
   the angles between the votes and the directions to it (one linear step, then Gauss-Newton; inliers
   re-selected each step). This is unbiased under angular vote noise, unlike perpendicular distances.

Keypoints may lie outside the image. Fewer than ``min_pixels`` object pixels, or no usable hypothesis,
gives ``valid=False`` with zero mean and covariance, never NaN.

The stages work in the centred coordinates of ``VotePixels`` (pixel minus the object's mean), float32
except where noted, on whatever device the inputs are on. The inlier test needs no square root: each
pixel's inlier cone is the intersection of two half-planes, so the tests of a chunk of hypotheses
against all pixels are one small matrix product per keypoint and a sign-bit AND (``_cone_planes``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

__all__ = [
    "VotePixels",
    "VotingResult",
    "check_mask_and_field",
    "count_inliers",
    "draw_hypotheses",
    "hypothesis_distribution",
    "inlier_mask",
    "ransac_voting",
    "ransac_voting_naive",
    "refine_keypoints",
    "sample_pixels",
]

# |sin| between two unit directions below this: the lines are treated as parallel (no hypothesis).
_PARALLEL_SIN = 1e-3
# Hypotheses farther than this from the object pixels (px) are treated as points at infinity.
_FAR_PX = 1e5
_GN_ITERS = 3
# pixel-hypothesis pairs per chunk and CPU thread of the inlier counting (2 floats each: 1 MiB)
_CHUNK_PAIRS = 1 << 17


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
        raise ValueError(
            f"vector_field: expected a (B, K, 2, H, W) tensor, got {getattr(vector_field, 'shape', type(vector_field).__name__)}"
        )
    B, H, W = mask.shape
    if vector_field.shape[0] != B or vector_field.shape[3:] != (H, W):
        raise ValueError(f"vector_field: shape {tuple(vector_field.shape)} does not match mask {tuple(mask.shape)}")


def _check_inputs(mask, vector_field, n_hypotheses, inlier_cos, max_rounds, confidence, round_hypotheses, min_pixels):
    check_mask_and_field(mask, vector_field)
    if not vector_field.is_floating_point():
        raise ValueError(f"vector_field: expected floating point values, got {vector_field.dtype}")
    if int(n_hypotheses) < 1:
        raise ValueError(f"n_hypotheses: expected >= 1, got {n_hypotheses}")
    if not 0.0 < float(inlier_cos) < 1.0:
        raise ValueError(f"inlier_cos: expected in (0, 1), got {inlier_cos}")
    if int(max_rounds) < 1:
        raise ValueError(f"max_rounds: expected >= 1, got {max_rounds}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence: expected in (0, 1), got {confidence}")
    if int(round_hypotheses) < 1:
        raise ValueError(f"round_hypotheses: expected >= 1, got {round_hypotheses}")
    if int(min_pixels) < 2:
        raise ValueError(f"min_pixels: expected >= 2, got {min_pixels}")


def _empty_result(B: int, K: int, device) -> VotingResult:
    """The result for a batch of B images without pixels (B may be 0): every keypoint invalid."""
    z = torch.zeros((B, K), dtype=torch.float32, device=device)
    return VotingResult(torch.zeros((B, K, 2), device=device), torch.zeros((B, K, 2, 2), device=device), z,
                        torch.zeros((B, K), dtype=torch.bool, device=device))


def _generator(device, seed):
    gen = torch.Generator(device=device)
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    return gen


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


def sample_pixels(
    mask: torch.Tensor, vector_field: torch.Tensor, max_pixels: int = 1024, generator: torch.Generator | None = None
) -> VotePixels:
    """Object pixels of each image (a random subset of ``max_pixels`` where there are more) and their votes.

    Args:
        mask: (B, H, W) bool object mask.
        vector_field: (B, K, 2, H, W) votes (dx, dy) of every pixel for K keypoints, any length.
        max_pixels: most pixels kept per image.
        generator: random source of the subset (on ``vector_field``'s device).

    Returns ``VotePixels`` with P = min(max object pixels over the batch, ``max_pixels``) (at least 1).
    """
    B, K, _, H, W = vector_field.shape
    dev = vector_field.device
    flat = mask.to(device=dev, dtype=torch.bool).reshape(B, H * W)
    n_fg = flat.sum(dim=1)
    P = max(int(min(int(n_fg.max()), int(max_pixels))), 1)
    # random keys: object pixels in [0, 1), background 2 -> the P smallest are a random object subset
    keys = torch.rand((B, H * W), generator=generator, device=dev).masked_fill_(~flat, 2.0)
    idx = torch.topk(keys, P, dim=1, largest=False, sorted=False).indices  # (B, P)
    count = n_fg.clamp(max=P)
    is_obj = torch.arange(P, device=dev)[None] < count[:, None]
    if bool((count < P).any()):
        # background pixels were drawn too; topk does not order ties: make the first `count` the object ones
        order = torch.argsort((~torch.gather(flat, 1, idx)).to(torch.int8), dim=1, stable=True)
        idx = torch.gather(idx, 1, order)
    uv = torch.stack([idx % W, idx // W], dim=1).float()  # (B,2,P)
    w_obj = is_obj.float()
    centre = (uv * w_obj[:, None]).sum(-1) / w_obj.sum(1).clamp_min(1)[:, None]  # integer sums: exact
    uv = uv - centre[..., None]
    vec = torch.gather(vector_field.reshape(B, K, 2, H * W), 3, idx[:, None, None, :].expand(B, K, 2, P)).float()
    norm = (vec[:, :, 0] * vec[:, :, 0] + vec[:, :, 1] * vec[:, :, 1]).sqrt_()  # (B,K,P)
    usable = torch.isfinite(norm) & (norm > 1e-6) & is_obj[:, None, :]
    direction = torch.where(usable[:, :, None], vec / norm.clamp_min(1e-6)[:, :, None], 0.0)  # (B,K,2,P)
    return VotePixels(uv.transpose(1, 2), direction.transpose(2, 3), usable, count, centre)


def draw_hypotheses(pixels: VotePixels, n: int, generator: torch.Generator | None = None):
    """``n`` keypoint hypotheses per image and keypoint: intersections of the vote lines of random pixel pairs.

    Returns (points, ok): points (B, K, n, 2) in ``pixels``' centred coordinates (component-major like
    ``VotePixels.uv``), zero where ok (B, K, n) is False (a pixel paired with itself, an unusable vote,
    nearly parallel lines or a point farther than 1e5 px).
    """
    B, K, P, _ = pixels.direction.shape
    dev = pixels.uv.device
    c = pixels.count.clamp_min(1).float()[:, None, None, None]
    r = torch.rand((B, K, n, 2), generator=generator, device=dev)
    ij = torch.minimum((r * c).long(), (c - 1).long()).transpose(2, 3).reshape(B, K, 1, 2 * n)  # i's, then j's
    uv = pixels.uv.transpose(1, 2)[:, None].expand(B, K, 2, P)
    table = torch.cat([uv, pixels.direction.transpose(2, 3), pixels.usable[:, :, None].to(uv.dtype)], 2)  # (B,K,5,P)
    t = torch.gather(table, 3, ij.expand(B, K, 5, 2 * n))  # (B,K,5,2n)
    p1x, p1y, d1x, d1y, u1 = t[..., :n].unbind(2)
    p2x, p2y, d2x, d2y, u2 = t[..., n:].unbind(2)
    cross = d1x * d2y - d1y * d2x
    s = ((p2x - p1x) * d2y - (p2y - p1y) * d2x) / torch.where(cross.abs() > 0, cross, 1.0)
    h = torch.stack([p1x + s * d1x, p1y + s * d1y], 2)  # (B,K,2,n)
    ok = (u1 * u2 > 0) & (ij[:, :, 0, :n] != ij[:, :, 0, n:]) & (cross.abs() > _PARALLEL_SIN)
    ok &= h.abs().amax(2) < _FAR_PX  # NaN fails the test
    h = torch.where(ok[:, :, None], h, 0.0)
    return h.transpose(2, 3), ok


def _cone_planes(pixels: VotePixels, inlier_cos: float) -> torch.Tensor:
    """(B*K, 3, 2P): the two half-planes whose intersection is pixel p's inlier cone.

    cos(vote v, h - p) > c  <=>  |v x (h - p)| < t v . (h - p) with t = tan(arccos c)  <=>
    b1 = (w - t v) . (h - p) < 0 and b2 = (-w - t v) . (h - p) < 0, w = v rotated by +90 degrees. Column
    p (p + P) holds (m, -m . p) of b1 (b2), so [h, 1] @ planes gives both. Negative, not positive: an
    exact zero (h on the cone's edge or at p) sums to +0 in IEEE arithmetic, whose sign bit is clear,
    so "both sign bits set" is the strict test. Unusable pixels get b1 = 1.
    """
    B, K, P, _ = pixels.direction.shape
    c = float(inlier_cos)
    t = math.sqrt(max(1.0 - c * c, 0.0)) / c
    v = pixels.direction.transpose(2, 3)  # (B,K,2,P)
    tv = t * v
    w = torch.stack([-v[:, :, 1], v[:, :, 0]], 2)
    n = torch.cat([w - tv, -w - tv], 3)  # (B,K,2,2P)
    uv = pixels.uv.transpose(1, 2).repeat(1, 1, 2)[:, None]  # (B,1,2,2P)
    off = -(n[:, :, 0] * uv[:, :, 0] + n[:, :, 1] * uv[:, :, 1])  # (B,K,2P)
    off[..., :P].masked_fill_(~pixels.usable, 1.0)
    return torch.cat([n, off[:, :, None]], 2).reshape(B * K, 3, 2 * P)


def _chunk_size(pixels: VotePixels, n: int) -> int:
    B, K, P, _ = pixels.direction.shape
    # CPU: keep each thread's share of a chunk's (hypotheses x 2P) floats in its cache; other devices: large chunks
    cpu = pixels.uv.device.type == "cpu"
    pairs = _CHUNK_PAIRS * min(max(torch.get_num_threads(), 1), 8) if cpu else 64 * _CHUNK_PAIRS
    return max(1, min(n, pairs // max(B * K * P, 1)))


def _homogeneous(points: torch.Tensor) -> torch.Tensor:
    """(B, K, N, 2) -> (B*K, N, 3) rows [x, y, 1] (float32; a transposed view of a (B*K, 3, N) tensor)."""
    B, K, N, _ = points.shape
    xy = points.transpose(2, 3).float()
    return torch.cat([xy, torch.ones_like(xy[:, :, :1])], 2).reshape(B * K, 3, N).transpose(1, 2)


def _count_with_planes(planes: torch.Tensor, points: torch.Tensor, chunk: int) -> torch.Tensor:
    """(B, K, N) int32 inlier counts of points (B, K, N, 2) against planes from ``_cone_planes``."""
    B, K, N, _ = points.shape
    P = planes.shape[-1] // 2
    hom = _homogeneous(points)
    counts = torch.empty(B * K, N, dtype=torch.int32, device=points.device)
    c = min(chunk, N)
    buf = torch.empty(B * K * c * 2 * P, dtype=planes.dtype, device=points.device)
    full = buf.view(B * K, c, 2 * P)
    for h, out in zip(hom.split(c, 1), counts.split(c, 1)):
        a = full if h.shape[1] == c else buf[: B * K * h.shape[1] * 2 * P].view(B * K, -1, 2 * P)
        torch.bmm(h, planes, out=a)
        ai = a.view(torch.int32)
        # the sign bit of b1 & b2 (as int32) is set iff b1 < 0 and b2 < 0; >> 31 turns it into -1
        torch.sum(ai[..., :P].bitwise_and_(ai[..., P:]).bitwise_right_shift_(31), -1, dtype=torch.int32, out=out)
    return counts.neg_().reshape(B, K, N)


def count_inliers(
    pixels: VotePixels, points: torch.Tensor, inlier_cos: float = 0.99, ok: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 2.2 support of each point: the number of pixels whose vote has cosine > ``inlier_cos`` with
    the direction from the pixel to the point.

    Args:
        pixels: ``VotePixels`` of B images, K keypoints and P pixels.
        points: (B, K, N, 2) finite points in ``pixels``' centred coordinates.
        inlier_cos: cosine threshold in (0, 1).
        ok: optional (B, K, N) bool; points where it is False get 0.

    Returns (B, K, N) int64. No square roots and no (N, P, 2) differences: the test is one small matrix
    product per keypoint (see ``_cone_planes``), evaluated in chunks of hypotheses (float32: a point
    within rounding of a cone's edge may count either way).
    """
    N = points.shape[2]
    counts = _count_with_planes(_cone_planes(pixels, inlier_cos), points, _chunk_size(pixels, N)).long()
    return counts if ok is None else counts * ok


def inlier_mask(pixels: VotePixels, points: torch.Tensor, inlier_cos: float = 0.99) -> torch.Tensor:
    """(B, K, N, P) bool: pixel p supports point n (the test of ``count_inliers``); points (B, K, N, 2)."""
    return _inliers_with_planes(_cone_planes(pixels, inlier_cos), points)


def _inliers_with_planes(planes: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    B, K, N, _ = points.shape
    P = planes.shape[-1] // 2
    a = torch.bmm(_homogeneous(points), planes).view(B, K, N, 2 * P).view(torch.int32)
    return torch.bitwise_and(a[..., :P], a[..., P:]) < 0  # both < 0, as in _count_with_planes


def _solve2(S: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """x = A^-1 g for S (..., 5) = (A00, A11, A01, g0, g1) of a symmetric 2x2 A; ``fallback`` where A is
    (near) singular."""
    a, c, b, g0, g1 = S.unbind(-1)
    det = a * c - b * b
    tr = a + c
    good = (tr > 0) & (det > 1e-9 * tr * tr)
    sdet = torch.where(good, det, 1.0)
    x = torch.stack([c * g0 - b * g1, a * g1 - b * g0], -1) / sdet[..., None]
    return torch.where(good[..., None], x, fallback)


def refine_keypoints(
    pixels: VotePixels, points: torch.Tensor, inlier_cos: float = 0.99, iterations: int = _GN_ITERS
) -> torch.Tensor:
    """Least-squares refinement of one point per image and keypoint over its inlier votes.

    points: (B, K, 2) starting points (the RANSAC winners) in ``pixels``' centred coordinates. One linear
    step (the point nearest the inlier lines, each weighted by 1 / distance^2), then ``iterations``
    Gauss-Newton steps on the angular residuals sin(angle(vote, p -> x)); the inliers (cosine >
    ``inlier_cos``) are re-selected before every step. Minimising plain perpendicular distances, as the
    original PVNet does, pulls keypoints far from the object towards it by a bias that grows with the
    vote noise. Per-pixel sums in float32, the point and the 2x2 solves in float64; returns (B, K, 2) in
    ``points``' dtype.
    """
    return _refine(pixels, _cone_planes(pixels, inlier_cos), points, int(iterations)).to(points.dtype)


def _refine(pixels: VotePixels, planes: torch.Tensor, x: torch.Tensor, iterations: int) -> torch.Tensor:
    # per-pixel terms and their sums in float32 (Gauss-Newton corrects their rounding), x and solves in float64
    x = x.double()
    v = pixels.direction.transpose(2, 3)  # (B,K,2,P) unit votes
    nrm = torch.stack([-v[:, :, 1], v[:, :, 0]], 2)  # line normals
    p = pixels.uv.transpose(1, 2)[:, None]  # (B,1,2,P)
    n_p = (nrm * p).sum(2, keepdim=True)  # (B,K,1,P)
    lin = torch.cat([nrm * nrm, nrm[:, :, :1] * nrm[:, :, 1:], nrm * n_p], 2)  # (B,K,5,P): n n^T, n (n . p)
    for it in range(1 + iterations):
        inl = _inliers_with_planes(planes, x[:, :, None])[:, :, 0, None].float()  # (B,K,1,P)
        r = (x[..., None] - p).float()  # (B,K,2,P)
        rr = r * r
        dist2 = (rr[:, :, :1] + rr[:, :, 1:]).clamp_min_(1.0)  # (B,K,1,P)
        if it == 0:
            S = (lin @ (inl / dist2).transpose(2, 3))[..., 0]  # (B,K,5) = (A00, A11, A01, g0, g1)
            x = _solve2(S.double(), x)
        else:
            dist = dist2.sqrt()
            s = (nrm * r).sum(2, keepdim=True)  # signed distance to the vote's line
            res = s / dist  # sin of the angle between the vote and p -> x
            J = nrm / dist - (s / (dist2 * dist)) * r  # (B,K,2,P) d res / d x
            F = torch.cat([J * J, J[:, :, :1] * J[:, :, 1:], J * res], 2)  # (B,K,5,P)
            S = (F @ inl.transpose(2, 3))[..., 0]
            x = x - _solve2(S.double(), torch.zeros_like(x))
    return x


def hypothesis_distribution(points: torch.Tensor, weights: torch.Tensor, topk: int | None = None):
    """Eq. 2.3 weighted mean and Eq. 2.4 covariance of weighted hypotheses.

    points: (B, K, N, 2); weights: (B, K, N) (e.g. ``count_inliers``); ``topk``: use only the ``topk``
    largest weights (None: all). Returns (mean (B, K, 2), cov (B, K, 2, 2), weight sum (B, K)), float64.
    """
    hc = points.transpose(2, 3)  # (B,K,2,N)
    if topk is not None and int(topk) < weights.shape[2]:
        weights, top = torch.topk(weights, int(topk), dim=2)
        hc = torch.gather(hc, 3, top[:, :, None].expand(*top.shape[:2], 2, top.shape[2]))
    wd = weights.double()[..., None]  # (B,K,n,1)
    wsum = wd.sum((2, 3))
    scale = 1.0 / wsum.clamp_min(1e-12)
    hd = hc.double()
    mu = (hd @ wd)[..., 0] * scale[..., None]  # (B,K,2)
    diff = hd - mu[..., None]
    cov = (diff * wd.transpose(2, 3)) @ diff.transpose(2, 3) * scale[..., None, None]
    return mu, cov, wsum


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
) -> VotingResult:
    """Vote K keypoints with covariance from an object mask and a vector field (see module docstring).

    Args:
        mask: (B, H, W) bool object mask.
        vector_field: (B, K, 2, H, W) per-pixel (dx, dy) towards each keypoint (any length; normalised here).
        n_hypotheses: hypotheses per keypoint for the Eq. 2.2-2.4 distribution.
        inlier_cos: cosine threshold theta of Eq. 2.2.
        max_rounds: most rounds of ``round_hypotheses`` in all (the distribution's rounds included).
        confidence: RANSAC early-stop confidence.
        round_hypotheses: hypotheses per RANSAC round.
        topk: the distribution uses the ``topk`` best-supported of the ``n_hypotheses`` (None: all).
        max_pixels: object pixels kept per image (a random subset when there are more).
        min_pixels: fewer object pixels than this gives ``valid=False``.
        seed: seeds the random draws (same seed, device and input -> same result); None draws fresh.

    Returns ``VotingResult`` float32 tensors on ``vector_field``'s device.
    """
    _check_inputs(mask, vector_field, n_hypotheses, inlier_cos, max_rounds, confidence, round_hypotheses, min_pixels)
    if int(max_pixels) < 2:
        raise ValueError(f"max_pixels: expected >= 2, got {max_pixels}")
    if topk is not None and int(topk) < 1:
        raise ValueError(f"topk: expected >= 1 or None, got {topk}")
    B, K = vector_field.shape[:2]
    dev = vector_field.device
    if B == 0 or mask.shape[1] == 0 or mask.shape[2] == 0:  # nothing to vote on: empty or invalid results
        return _empty_result(B, K, dev)
    gen = _generator(dev, seed)
    cos = float(inlier_cos)
    chunk = int(round_hypotheses)

    with torch.no_grad():
        px = sample_pixels(mask, vector_field, int(max_pixels), gen)
        planes = _cone_planes(px, cos)
        count_chunk = _chunk_size(px, max(int(n_hypotheses), chunk))

        def draw_and_count(n):
            h, ok = draw_hypotheses(px, n, gen)
            return h, _count_with_planes(planes, h, count_chunk).long() * ok

        h, w = draw_and_count(int(n_hypotheses))  # (B,K,N) Eq. 2.2 weights
        best_w, best_i = w.max(dim=2)
        best_h = torch.gather(h, 2, best_i[..., None, None].expand(B, K, 1, 2))[:, :, 0]

        n_pix = px.count.float()[:, None].expand(B, K)
        enough = px.count[:, None].expand(B, K) >= int(min_pixels)
        drawn = int(n_hypotheses)
        rounds = math.ceil(drawn / chunk)
        log_fail = math.log1p(-float(confidence))

        def done_mask():
            r = (best_w.float() / n_pix.clamp_min(1)).clamp(0, 1)
            # 1 - (1 - r^2)^n >= confidence  <=>  n * log(1 - r^2) <= log(1 - confidence)
            return (~enough) | (drawn * torch.log1p(-(r * r).clamp(max=1 - 1e-7)) <= log_fail)

        done = done_mask()
        while rounds < int(max_rounds) and not bool(done.all()):
            h_r, w_r = draw_and_count(chunk)
            bw, bi = w_r.max(dim=2)
            bh = torch.gather(h_r, 2, bi[..., None, None].expand(B, K, 1, 2))[:, :, 0]
            better = (bw > best_w) & ~done
            best_w = torch.where(better, bw, best_w)
            best_h = torch.where(better[..., None], bh, best_h)
            drawn += chunk
            rounds += 1
            done = done_mask()

        mean = _refine(px, planes, best_h.double(), _GN_ITERS)
        _, cov, wsum = hypothesis_distribution(h, w, topk)

        valid = enough & (best_w >= 2) & (wsum > 0) & torch.isfinite(mean).all(-1) & torch.isfinite(cov).flatten(2).all(-1)
        mean = mean + px.centre.double()[:, None]
        mean = torch.where(valid[..., None], mean, 0.0).float()
        cov = torch.where(valid[..., None, None], cov, 0.0).float()
        ratio = torch.where(valid, best_w.float() / n_pix.clamp_min(1), 0.0)
    return VotingResult(mean, cov, ratio, valid)


def ransac_voting_naive(
    mask,
    vector_field,
    *,
    n_hypotheses: int = 512,
    inlier_cos: float = 0.99,
    max_rounds: int = 20,
    confidence: float = 0.99,
    round_hypotheses: int = 128,
    topk: int | None = 128,
    min_pixels: int = 5,
    seed: int | None = None,
) -> VotingResult:
    """Slow, obvious reference of ``ransac_voting`` (numpy, loops over images, keypoints and hypotheses).

    Uses every object pixel (no subsampling) and its own random stream, so it agrees with the fast
    version statistically, not bit for bit. Same arguments and result (CPU tensors).
    """
    mask_t = torch.as_tensor(mask)
    vf_t = torch.as_tensor(vector_field)
    _check_inputs(mask_t, vf_t, n_hypotheses, inlier_cos, max_rounds, confidence, round_hypotheses, min_pixels)
    m = mask_t.detach().cpu().numpy().astype(bool)
    vf = vf_t.detach().cpu().double().numpy()
    B, K = vf.shape[:2]
    rng = np.random.default_rng(seed)
    mean = np.zeros((B, K, 2))
    cov = np.zeros((B, K, 2, 2))
    ratio = np.zeros((B, K))
    valid = np.zeros((B, K), bool)

    def line_intersection(p1, d1, p2, d2):
        cross = d1[0] * d2[1] - d1[1] * d2[0]
        if abs(cross) <= _PARALLEL_SIN:
            return None
        s = ((p2 - p1)[0] * d2[1] - (p2 - p1)[1] * d2[0]) / cross
        h = p1 + s * d1
        return h if np.all(np.isfinite(h)) and np.max(np.abs(h - centre)) < _FAR_PX else None

    def supporters(h, pts, dirs):
        to_h = h[None, :] - pts
        dist = np.linalg.norm(to_h, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cosine = np.sum(dirs * to_h, axis=1) / dist
        return usable & (dist > 0) & (cosine > inlier_cos)

    for b in range(B):
        rows, cols = np.nonzero(m[b])
        pts = np.stack([cols, rows], 1).astype(np.float64)
        n = len(pts)
        if n < min_pixels:
            continue
        centre = pts.mean(0)
        for k in range(K):
            vec = vf[b, k][:, rows, cols].T
            norm = np.linalg.norm(vec, axis=1)
            usable = np.isfinite(norm) & (norm > 1e-6)
            dirs = np.where(usable[:, None], vec / np.maximum(norm, 1e-6)[:, None], 0.0)

            def draw():
                i, j = rng.integers(0, n, size=2)
                if i == j or not (usable[i] and usable[j]):
                    return None
                return line_intersection(pts[i], dirs[i], pts[j], dirs[j])

            hyps, weights = [], []
            for _ in range(n_hypotheses):
                h = draw()
                hyps.append(np.zeros(2) if h is None else h)
                weights.append(0 if h is None else int(supporters(h, pts, dirs).sum()))
            hyps, weights = np.array(hyps), np.array(weights, np.float64)
            best = int(np.argmax(weights))
            best_h, best_w = hyps[best], weights[best]
            drawn, rounds = n_hypotheses, math.ceil(n_hypotheses / round_hypotheses)
            while rounds < max_rounds and 1 - (1 - min(best_w / n, 1.0) ** 2) ** drawn < confidence:
                for _ in range(round_hypotheses):
                    h = draw()
                    if h is not None:
                        c = int(supporters(h, pts, dirs).sum())
                        if c > best_w:
                            best_h, best_w = h, c
                drawn += round_hypotheses
                rounds += 1
            if best_w < 2 or weights.sum() <= 0:
                continue
            x = np.array(best_h, np.float64)
            for it in range(1 + _GN_ITERS):
                sel = supporters(x, pts, dirs)
                A, g = np.zeros((2, 2)), np.zeros(2)
                for p, d in zip(pts[sel], dirs[sel]):
                    nv = np.array([-d[1], d[0]])  # line normal: n . (x - p) = 0 on the vote's line
                    r = x - p
                    dist2 = max(float(r @ r), 1.0)
                    if it == 0:  # nearest point to the lines, weighted by 1 / distance^2
                        A += np.outer(nv, nv) / dist2
                        g += nv * (nv @ p) / dist2
                    else:  # Gauss-Newton on sin(angle) = n . r / |r|
                        res = (nv @ r) / np.sqrt(dist2)
                        J = nv / np.sqrt(dist2) - (nv @ r) / dist2**1.5 * r
                        A += np.outer(J, J)
                        g += J * res
                if np.trace(A) > 0 and np.linalg.det(A) > 1e-9 * np.trace(A) ** 2:
                    x = np.linalg.solve(A, g) if it == 0 else x - np.linalg.solve(A, g)
            if topk is not None and topk < len(weights):
                top = np.argsort(-weights, kind="stable")[:topk]
                hyps, weights = hyps[top], weights[top]
            mu = (weights[:, None] * hyps).sum(0) / weights.sum()
            cov[b, k] = sum(w * np.outer(h - mu, h - mu) for w, h in zip(weights, hyps)) / weights.sum()
            mean[b, k] = x
            ratio[b, k] = best_w / n
            valid[b, k] = True
    return VotingResult(
        torch.from_numpy(mean).float(),
        torch.from_numpy(cov).float(),
        torch.from_numpy(ratio).float(),
        torch.from_numpy(valid),
    )
