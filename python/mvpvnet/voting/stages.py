"""The stages of :func:`mvpvnet.voting.ransac.ransac_voting` (see its module docstring for the algorithm):
object pixels and their votes (``sample_pixels``), hypotheses from pixel pairs (``draw_hypotheses``),
Eq. 2.2 inlier counts (``count_inliers``, ``inlier_mask``), the least-squares refinement
(``refine_keypoints``) and the Eq. 2.3-2.4 distribution (``hypothesis_distribution``).

They work in the centred coordinates of ``VotePixels`` (pixel minus the object's mean), float32 except
where noted, on whatever device the inputs are on. The inlier test needs no square root: each pixel's
inlier cone is the intersection of two half-planes (``cone_planes``), so the tests of a chunk of
hypotheses against all pixels are one small matrix product per keypoint and a sign-bit AND
(``count_with_planes``). With ``backend="cpp"`` a stage runs in the extension's kernels
(:mod:`mvpvnet.voting.kernels`) on the same random numbers.
"""
from __future__ import annotations

import math

import torch

from . import kernels
from .pixels import VotePixels

__all__ = [
    "sample_pixels",
    "draw_hypotheses",
    "cone_planes",
    "chunk_size",
    "count_with_planes",
    "count_inliers",
    "inlier_mask",
    "refine_keypoints",
    "refine_with_planes",
    "hypothesis_distribution",
    "BACKENDS",
    "check_backend",
    "PARALLEL_SIN",
    "FAR_PX",
    "GN_ITERS",
]

# |sin| between two unit directions below this: the lines are treated as parallel (no hypothesis).
PARALLEL_SIN = 1e-3
# Hypotheses farther than this from the object pixels (px) are treated as points at infinity.
FAR_PX = 1e5
# Gauss-Newton steps of the refinement after its linear step
GN_ITERS = 3
# "torch": plain PyTorch on any device; "cpp": the CPU kernels of the extension (cpp/voting/voting.h), with
# the random numbers still drawn by PyTorch, so the same seed keeps the same pixels and hypotheses. The
# kernels evaluate the same float32 half-plane test; a pixel within rounding of a cone's edge may count
# either way, and the refinement and distribution sum in float64 instead of float32. "auto" (the default
# everywhere): "cpp" for CPU tensors, "torch" on other devices.
BACKENDS = ("auto", "torch", "cpp")
# pixel-hypothesis pairs per chunk and CPU thread of the inlier counting (2 floats each: 1 MiB)
_CHUNK_PAIRS = 1 << 17


def sample_pixels(
    mask: torch.Tensor, vector_field: torch.Tensor, max_pixels: int = 1024, generator: torch.Generator | None = None,
    backend: str = "auto",
) -> VotePixels:
    """Object pixels of each image (a random subset of ``max_pixels`` where there are more) and their votes.

    Args:
        mask: (B, H, W) bool object mask.
        vector_field: (B, K, 2, H, W) votes (dx, dy) of every pixel for K keypoints, any length.
        max_pixels: most pixels kept per image.
        generator: random source of the subset (on ``vector_field``'s device).
        backend: one of ``BACKENDS``; the same subset, order and values either way.

    Returns ``VotePixels`` with P = min(max object pixels over the batch, ``max_pixels``) (at least 1).
    """
    B, K, _, H, W = vector_field.shape
    dev = vector_field.device
    flat = mask.to(device=dev, dtype=torch.bool).reshape(B, H * W)
    cpp = check_backend(backend, dev) == "cpp"
    n_fg = kernels.count_object_pixels(flat) if cpp else flat.sum(dim=1)
    P = max(min(int(n_fg.max()), int(max_pixels)), 1)
    # one random key per object pixel (in raster order, image after image); each image keeps the P
    # object pixels with the smallest keys (ties: the earlier pixel), listed in raster order (reading
    # the field in raster order is what keeps the gathering cheap on large images)
    keys = torch.rand(int(n_fg.sum()), generator=generator, device=dev)
    if cpp:
        return VotePixels(*kernels.sample_pixels(flat, keys, P, vector_field))
    obj = flat.nonzero()  # (M, 2): image, pixel
    order = torch.argsort(obj[:, 0].double() + keys.double(), stable=True)  # by image, then key
    start = torch.cumsum(n_fg, 0) - n_fg
    b_sorted = obj[order, 0]
    rank = torch.arange(len(order), device=dev) - start[b_sorted]
    keep = rank < P
    idx = torch.zeros((B, P), dtype=torch.long, device=dev)  # padding: pixel 0, never usable
    idx[b_sorted[keep], rank[keep]] = obj[order[keep], 1]
    count = n_fg.clamp(max=P)
    is_obj = torch.arange(P, device=dev)[None] < count[:, None]
    idx = torch.where(is_obj, idx, H * W).sort(dim=1).values.masked_fill_(~is_obj, 0)
    uv = torch.stack([idx % W, idx // W], dim=1).float()  # (B,2,P)
    w_obj = is_obj.float()
    centre = (uv * w_obj[:, None]).sum(-1) / w_obj.sum(1).clamp_min(1)[:, None]  # integer sums: exact
    uv = uv - centre[..., None]
    vec = torch.gather(vector_field.reshape(B, K, 2, H * W), 3, idx[:, None, None, :].expand(B, K, 2, P)).float()
    norm = (vec[:, :, 0] * vec[:, :, 0] + vec[:, :, 1] * vec[:, :, 1]).sqrt_()  # (B,K,P)
    usable = torch.isfinite(norm) & (norm > 1e-6) & is_obj[:, None, :]
    direction = torch.where(usable[:, :, None], vec / norm.clamp_min(1e-6)[:, :, None], 0.0)  # (B,K,2,P)
    return VotePixels(uv.transpose(1, 2), direction.transpose(2, 3), usable, count, centre)


def draw_hypotheses(pixels: VotePixels, n: int, generator: torch.Generator | None = None, backend: str = "auto"):
    """``n`` keypoint hypotheses per image and keypoint: intersections of the vote lines of random pixel pairs.

    Returns (points, ok): points (B, K, n, 2) in ``pixels``' centred coordinates (component-major like
    ``VotePixels.uv``), zero where ok (B, K, n) is False (a pixel paired with itself, an unusable vote,
    nearly parallel lines or a point farther than 1e5 px). ``backend``: one of ``BACKENDS`` (the same
    points either way).
    """
    B, K, P, _ = pixels.direction.shape
    dev = pixels.uv.device
    r = torch.rand((B, K, n, 2), generator=generator, device=dev)
    if check_backend(backend, dev) == "cpp":
        return kernels.draw_hypotheses(pixels, r, PARALLEL_SIN, FAR_PX)
    c = pixels.count.clamp_min(1).float()[:, None, None, None]
    ij = torch.minimum((r * c).long(), (c - 1).long()).transpose(2, 3).reshape(B, K, 1, 2 * n)  # i's, then j's
    uv = pixels.uv.transpose(1, 2)[:, None].expand(B, K, 2, P)
    table = torch.cat([uv, pixels.direction.transpose(2, 3), pixels.usable[:, :, None].to(uv.dtype)], 2)  # (B,K,5,P)
    t = torch.gather(table, 3, ij.expand(B, K, 5, 2 * n))  # (B,K,5,2n)
    p1x, p1y, d1x, d1y, u1 = t[..., :n].unbind(2)
    p2x, p2y, d2x, d2y, u2 = t[..., n:].unbind(2)
    cross = d1x * d2y - d1y * d2x
    s = ((p2x - p1x) * d2y - (p2y - p1y) * d2x) / torch.where(cross.abs() > 0, cross, 1.0)
    h = torch.stack([p1x + s * d1x, p1y + s * d1y], 2)  # (B,K,2,n)
    ok = (u1 * u2 > 0) & (ij[:, :, 0, :n] != ij[:, :, 0, n:]) & (cross.abs() > PARALLEL_SIN)
    ok &= h.abs().amax(2) < FAR_PX  # NaN fails the test
    h = torch.where(ok[:, :, None], h, 0.0)
    return h.transpose(2, 3), ok


def cone_planes(pixels: VotePixels, inlier_cos: float, backend: str = "auto") -> torch.Tensor:
    """(B*K, 3, 2P): the two half-planes whose intersection is pixel p's inlier cone.

    cos(vote v, h - p) > c  <=>  |v x (h - p)| < t v . (h - p) with t = tan(arccos c)  <=>
    b1 = (w - t v) . (h - p) < 0 and b2 = (-w - t v) . (h - p) < 0, w = v rotated by +90 degrees. Column
    p (p + P) holds (m, -m . p) of b1 (b2), so [h, 1] @ planes gives both. Negative, not positive: an
    exact zero (h on the cone's edge or at p) sums to +0 in IEEE arithmetic, whose sign bit is clear,
    so "both sign bits set" is the strict test. Unusable pixels get b1 = 1. ``backend``: one of
    ``BACKENDS`` (the same values either way).
    """
    B, K, P, _ = pixels.direction.shape
    c = float(inlier_cos)
    t = math.sqrt(max(1.0 - c * c, 0.0)) / c
    if check_backend(backend, pixels.uv.device) == "cpp":
        return kernels.cone_planes(pixels, t)
    v = pixels.direction.transpose(2, 3)  # (B,K,2,P)
    tv = t * v
    w = torch.stack([-v[:, :, 1], v[:, :, 0]], 2)
    n = torch.cat([w - tv, -w - tv], 3)  # (B,K,2,2P)
    uv = pixels.uv.transpose(1, 2).repeat(1, 1, 2)[:, None]  # (B,1,2,2P)
    off = -(n[:, :, 0] * uv[:, :, 0] + n[:, :, 1] * uv[:, :, 1])  # (B,K,2P)
    off[..., :P].masked_fill_(~pixels.usable, 1.0)
    return torch.cat([n, off[:, :, None]], 2).reshape(B * K, 3, 2 * P)


def chunk_size(pixels: VotePixels, n: int) -> int:
    """Hypotheses per chunk of ``count_with_planes`` for ``n`` hypotheses against ``pixels`` (at most n)."""
    B, K, P, _ = pixels.direction.shape
    # CPU: keep each thread's share of a chunk's (hypotheses x 2P) floats in its cache; other devices: large chunks
    cpu = pixels.uv.device.type == "cpu"
    pairs = _CHUNK_PAIRS * min(max(torch.get_num_threads(), 1), 8) if cpu else 64 * _CHUNK_PAIRS
    return max(1, min(n, pairs // max(B * K * P, 1)))


def check_backend(backend, device) -> str:
    """The backend that runs on ``device``: ``backend`` if it is one of ``BACKENDS`` usable there ("auto":
    "cpp" for the CPU, "torch" elsewhere), else ValueError naming it."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "cpp" if torch.device(device).type == "cpu" else "torch"
    if backend == "cpp" and torch.device(device).type != "cpu":
        raise ValueError(f"backend: 'cpp' runs on CPU tensors, got tensors on {device}; use backend='torch'")
    return backend


def _homogeneous(points: torch.Tensor) -> torch.Tensor:
    """(B, K, N, 2) -> (B*K, N, 3) rows [x, y, 1] (float32; a transposed view of a (B*K, 3, N) tensor)."""
    B, K, N, _ = points.shape
    xy = points.transpose(2, 3).float()
    return torch.cat([xy, torch.ones_like(xy[:, :, :1])], 2).reshape(B * K, 3, N).transpose(1, 2)


def count_with_planes(planes: torch.Tensor, points: torch.Tensor, chunk: int) -> torch.Tensor:
    """(B, K, N) int32 inlier counts of points (B, K, N, 2) against planes from ``cone_planes``."""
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
    pixels: VotePixels, points: torch.Tensor, inlier_cos: float = 0.99, ok: torch.Tensor | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Eq. 2.2 support of each point: the number of pixels whose vote has cosine > ``inlier_cos`` with
    the direction from the pixel to the point.

    Args:
        pixels: ``VotePixels`` of B images, K keypoints and P pixels.
        points: (B, K, N, 2) finite points in ``pixels``' centred coordinates.
        inlier_cos: cosine threshold in (0, 1).
        ok: optional (B, K, N) bool; points where it is False get 0.

    Returns (B, K, N) int64. No square roots and no (N, P, 2) differences: the test is one small matrix
    product per keypoint (see ``cone_planes``), evaluated in chunks of hypotheses (float32: a point
    within rounding of a cone's edge may count either way). ``backend``: one of ``BACKENDS``.
    """
    N = points.shape[2]
    planes = cone_planes(pixels, inlier_cos)
    if check_backend(backend, points.device) == "cpp":
        counts = kernels.count_with_planes(planes, points).long()
    else:
        counts = count_with_planes(planes, points, chunk_size(pixels, N)).long()
    return counts if ok is None else counts * ok


def inlier_mask(pixels: VotePixels, points: torch.Tensor, inlier_cos: float = 0.99) -> torch.Tensor:
    """(B, K, N, P) bool: pixel p supports point n (the test of ``count_inliers``); points (B, K, N, 2)."""
    return _inliers_with_planes(cone_planes(pixels, inlier_cos), points)


def _inliers_with_planes(planes: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    B, K, N, _ = points.shape
    P = planes.shape[-1] // 2
    a = torch.bmm(_homogeneous(points), planes).view(B, K, N, 2 * P).view(torch.int32)
    return torch.bitwise_and(a[..., :P], a[..., P:]) < 0  # both < 0, as in count_with_planes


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
    pixels: VotePixels, points: torch.Tensor, inlier_cos: float = 0.99, iterations: int = GN_ITERS,
    backend: str = "auto",
) -> torch.Tensor:
    """Least-squares refinement of one point per image and keypoint over its inlier votes.

    points: (B, K, 2) starting points (the RANSAC winners) in ``pixels``' centred coordinates. One linear
    step (the point nearest the inlier lines, each weighted by 1 / distance^2), then ``iterations``
    Gauss-Newton steps on the angular residuals sin(angle(vote, p -> x)); the inliers (cosine >
    ``inlier_cos``) are re-selected before every step. Minimising plain perpendicular distances, as the
    original PVNet does, pulls keypoints far from the object towards it by a bias that grows with the
    vote noise. Per-pixel sums in float32, the point and the 2x2 solves in float64; returns (B, K, 2) in
    ``points``' dtype. ``backend``: one of ``BACKENDS`` ("cpp" sums in float64).
    """
    planes = cone_planes(pixels, inlier_cos)
    if check_backend(backend, points.device) == "cpp":
        return kernels.refine_with_planes(pixels, planes, points, int(iterations)).to(points.dtype)
    return refine_with_planes(pixels, planes, points, int(iterations)).to(points.dtype)


def refine_with_planes(pixels: VotePixels, planes: torch.Tensor, x: torch.Tensor, iterations: int) -> torch.Tensor:
    """``refine_keypoints`` from x (B, K, 2) with the inlier cones' ``planes`` given: (B, K, 2) float64."""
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
    largest weights (None: all; ties keep the lower index). Returns (mean (B, K, 2), cov (B, K, 2, 2),
    weight sum (B, K)), float64.
    """
    hc = points.transpose(2, 3)  # (B,K,2,N)
    if topk is not None and int(topk) < weights.shape[2]:
        # a stable sort, not topk: among equal weights the lower index is kept, deterministically
        weights, top = torch.sort(weights, dim=2, descending=True, stable=True)
        weights, top = weights[..., : int(topk)], top[..., : int(topk)]
        hc = torch.gather(hc, 3, top[:, :, None].expand(*top.shape[:2], 2, top.shape[2]))
    wd = weights.double()[..., None]  # (B,K,n,1)
    wsum = wd.sum((2, 3))
    scale = 1.0 / wsum.clamp_min(1e-12)
    hd = hc.double()
    mu = (hd @ wd)[..., 0] * scale[..., None]  # (B,K,2)
    diff = hd - mu[..., None]
    cov = (diff * wd.transpose(2, 3)) @ diff.transpose(2, 3) * scale[..., None, None]
    return mu, cov, wsum
