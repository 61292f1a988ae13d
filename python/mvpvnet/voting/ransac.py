"""RANSAC voting for PVNet keypoints with their covariance (thesis Eqs. 2.2-2.4), batched plain PyTorch.

Pixel convention (shared with ``mvpvnet.nets.losses``): pixel (row i, column j) has its centre at (u, v) = (j, i).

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
against all pixels are one small matrix product per keypoint and a sign-bit AND (``voting_stages.cone_planes``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from .stages import (
    BACKENDS,
    FAR_PX,
    GN_ITERS,
    PARALLEL_SIN,
    VotePixels,
    check_backend,
    chunk_size,
    cone_planes,
    count_inliers,
    count_with_planes,
    draw_hypotheses,
    hypothesis_distribution,
    inlier_mask,
    refine_keypoints,
    refine_with_planes,
    sample_pixels,
    _kernels,
    _pixel_arrays,
)

__all__ = [
    "BACKENDS",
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
    backend: str = "torch",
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
        backend: "torch" (plain PyTorch, any device) or "cpp" (CPU tensors: every stage in the
            extension's kernels, glued in numpy; the same pixels and hypotheses for the same seed,
            counts equal but for pixels within float32 rounding of a cone's edge).

    Returns ``VotingResult`` float32 tensors on ``vector_field``'s device.
    """
    _check_inputs(mask, vector_field, n_hypotheses, inlier_cos, max_rounds, confidence, round_hypotheses, min_pixels)
    if int(max_pixels) < 2:
        raise ValueError(f"max_pixels: expected >= 2, got {max_pixels}")
    if topk is not None and int(topk) < 1:
        raise ValueError(f"topk: expected >= 1 or None, got {topk}")
    B, K = vector_field.shape[:2]
    dev = vector_field.device
    use_cpp = check_backend(backend, dev) == "cpp"
    if B == 0 or mask.shape[1] == 0 or mask.shape[2] == 0:  # nothing to vote on: empty or invalid results
        return _empty_result(B, K, dev)
    gen = _generator(dev, seed)
    cos = float(inlier_cos)
    chunk = int(round_hypotheses)
    if use_cpp:
        return _ransac_voting_cpp(mask, vector_field, gen, int(n_hypotheses), cos, int(max_rounds), float(confidence),
                                  chunk, topk, int(max_pixels), int(min_pixels))

    with torch.no_grad():
        px = sample_pixels(mask, vector_field, int(max_pixels), gen)
        planes = cone_planes(px, cos)
        count_chunk = chunk_size(px, max(int(n_hypotheses), chunk))

        def draw_and_count(n):
            h, ok = draw_hypotheses(px, n, gen)
            return h, count_with_planes(planes, h, count_chunk).long() * ok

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

        mean = refine_with_planes(px, planes, best_h.double(), GN_ITERS)
        _, cov, wsum = hypothesis_distribution(h, w, topk)

        valid = enough & (best_w >= 2) & (wsum > 0) & torch.isfinite(mean).all(-1) & torch.isfinite(cov).flatten(2).all(-1)
        mean = mean + px.centre.double()[:, None]
        mean = torch.where(valid[..., None], mean, 0.0).float()
        cov = torch.where(valid[..., None, None], cov, 0.0).float()
        ratio = torch.where(valid, best_w.float() / n_pix.clamp_min(1), 0.0)
    return VotingResult(mean, cov, ratio, valid)


def _ransac_voting_cpp(mask, vector_field, gen, n_hypotheses, cos, max_rounds, confidence, chunk, topk, max_pixels,
                       min_pixels) -> VotingResult:
    """``ransac_voting``'s flow over the extension's kernels, glued in numpy (tiny arrays: a numpy
    operation costs a microsecond, a PyTorch one tens). The same draws from ``gen`` as the PyTorch flow,
    in the same order, so the same seed gives the same pixels and hypotheses."""
    kern = _kernels()
    B, K = vector_field.shape[:2]
    Q = B * K
    threads = max(torch.get_num_threads(), 1)
    with torch.no_grad():
        px = sample_pixels(mask, vector_field, max_pixels, gen, "cpp")
        uv, direction, usable, count = _pixel_arrays(px)
        planes = cone_planes(px, cos, "cpp").numpy()
        rows = np.arange(Q)

        def draw_and_count(n):
            r = torch.rand((B, K, n, 2), generator=gen, device=vector_field.device).reshape(Q, n, 2).numpy()
            h, ok = kern.draw_hypotheses(uv, direction, usable, count, r, PARALLEL_SIN, FAR_PX)
            return h, kern.count_inliers(planes, h, threads) * ok  # (Q,2,n) float32, (Q,n) int32

        h, w = draw_and_count(n_hypotheses)
        best_i = w.argmax(1)
        best_w = w[rows, best_i]
        best_h = h[rows, :, best_i]  # (Q,2)
        n_pix = np.repeat(count, K).astype(np.float32)  # (Q,)
        enough = np.repeat(count, K) >= min_pixels
        drawn = n_hypotheses
        rounds = math.ceil(drawn / chunk)
        log_fail = np.float32(math.log1p(-confidence))

        def done_mask():  # as the PyTorch flow's, in float32
            r = np.clip(best_w.astype(np.float32) / np.maximum(n_pix, np.float32(1)), 0, 1).astype(np.float32)
            return ~enough | (np.float32(drawn) * np.log1p(-np.minimum(r * r, np.float32(1 - 1e-7))) <= log_fail)

        done = done_mask()
        while rounds < max_rounds and not done.all():
            h_r, w_r = draw_and_count(chunk)
            bi = w_r.argmax(1)
            bw = w_r[rows, bi]
            better = (bw > best_w) & ~done
            best_w = np.where(better, bw, best_w)
            best_h = np.where(better[:, None], h_r[rows, :, bi], best_h)
            drawn += chunk
            rounds += 1
            done = done_mask()

        mean = kern.refine_keypoints(uv, direction, planes, best_h.astype(np.float64), GN_ITERS, threads)
        _, cov, wsum = kern.hypothesis_distribution(h, w, -1 if topk is None else int(topk))
        valid = enough & (best_w >= 2) & (wsum > 0) & np.isfinite(mean).all(-1) & np.isfinite(cov).reshape(Q, 4).all(-1)
        mean = np.where(valid[:, None], mean + np.repeat(px.centre.double().numpy(), K, axis=0), 0.0)
        cov = np.where(valid[:, None, None], cov, 0.0)
        ratio = np.where(valid, best_w.astype(np.float32) / np.maximum(n_pix, np.float32(1)), np.float32(0))
    return VotingResult(torch.from_numpy(mean.astype(np.float32)).reshape(B, K, 2),
                        torch.from_numpy(cov.astype(np.float32)).reshape(B, K, 2, 2),
                        torch.from_numpy(ratio.astype(np.float32)).reshape(B, K),
                        torch.from_numpy(valid).reshape(B, K))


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
        if abs(cross) <= PARALLEL_SIN:
            return None
        s = ((p2 - p1)[0] * d2[1] - (p2 - p1)[1] * d2[0]) / cross
        h = p1 + s * d1
        return h if np.all(np.isfinite(h)) and np.max(np.abs(h - centre)) < FAR_PX else None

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
            for it in range(1 + GN_ITERS):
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
