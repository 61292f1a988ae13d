"""RANSAC voting for PVNet keypoints with their covariance (thesis Eqs. 2.2-2.4), batched plain PyTorch.

Pixel convention (shared with ``mvpvnet.losses``): pixel (row i, column j) has its centre at (u, v) = (j, i).

Algorithm, per image b and keypoint k (all of them at once):
1. keep the object pixels of ``mask`` (a random subset of ``max_pixels`` when there are more) and their
   unit vectors; a hypothesis is the intersection of the lines of two random object pixels (pairs whose
   directions are nearly parallel, or a pixel with itself, give no hypothesis);
2. weight w_i of hypothesis h_i (Eq. 2.2) = the number of pixels whose vector has cosine >= ``inlier_cos``
   with the direction from the pixel to h_i;
3. of ``n_hypotheses`` hypotheses, the ``topk`` with most inliers (as in PVNet's uncertainty code; a few
   ill-conditioned intersections with fair support otherwise dominate the spread) form the distribution:
   Eq. 2.3 weighted mean mu and Eq. 2.4 covariance ``cov`` = sum_i w_i (h_i - mu)(h_i - mu)^T / sum_i w_i;
4. RANSAC: the hypothesis with most inliers wins; further rounds of ``round_hypotheses`` run (up to
   ``max_rounds`` rounds in all) only while 1 - (1 - r^2)^n < ``confidence`` (r the winner's inlier ratio,
   n the hypotheses drawn so far), as in the original PVNet;
5. least-squares refinement over the winner's inlier pixels: ``mean`` minimises the squared sines of
   the angles between the votes and the directions to it (one linear step, then Gauss-Newton; inliers
   re-selected each step). This is unbiased under angular vote noise, unlike perpendicular distances.

Keypoints may lie outside the image. Fewer than ``min_pixels`` object pixels, or no usable hypothesis,
gives ``valid=False`` with zero mean and covariance, never NaN.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["VotingResult", "ransac_voting", "ransac_voting_naive"]

# |sin| between two unit directions below this: the lines are treated as parallel (no hypothesis).
_PARALLEL_SIN = 1e-3
# Hypotheses farther than this from the object pixels (px) are treated as points at infinity.
_FAR_PX = 1e5
_GN_ITERS = 3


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


def _generator(device, seed):
    gen = torch.Generator(device=device)
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    return gen


class _Pixels(NamedTuple):
    uv: torch.Tensor  # (B, P, 2) centred pixel coordinates
    direction: torch.Tensor  # (B, K, P, 2) unit vectors (zero where unusable)
    usable: torch.Tensor  # (B, K, P) bool: real object pixel with a non-zero vector
    count: torch.Tensor  # (B,) number of object pixels kept (<= P)
    centre: torch.Tensor  # (B, 2) offset removed from uv (px)


def _gather_pixels(mask, vector_field, max_pixels, gen) -> _Pixels:
    B, K, _, H, W = vector_field.shape
    dev = vector_field.device
    flat = mask.reshape(B, H * W)
    n_fg = flat.sum(dim=1)
    P = max(int(min(int(n_fg.max()), max_pixels)), 1)
    # random keys: object pixels in [0, 1), background 2 -> the P smallest are a random object subset
    keys = torch.rand((B, H * W), generator=gen, device=dev)
    keys = torch.where(flat, keys, torch.full_like(keys, 2.0))
    idx = torch.topk(keys, P, dim=1, largest=False, sorted=False).indices  # (B, P)
    count = n_fg.clamp(max=P)
    is_obj = torch.arange(P, device=dev)[None] < count[:, None]
    # topk does not order ties; make the first `count` entries the object ones
    is_obj_sel = torch.gather(flat, 1, idx)
    order = torch.argsort((~is_obj_sel).to(torch.int8), dim=1, stable=True)
    idx = torch.gather(idx, 1, order)
    uv = torch.stack([(idx % W).float(), (idx // W).float()], dim=-1)  # (B,P,2)
    w_obj = is_obj.float()
    centre = (uv * w_obj[..., None]).sum(1) / w_obj.sum(1).clamp_min(1)[:, None]
    uv = uv - centre[:, None]
    vf = vector_field.reshape(B, K, 2, H * W).float()
    vec = torch.gather(vf, 3, idx[:, None, None, :].expand(B, K, 2, P)).permute(0, 1, 3, 2)  # (B,K,P,2)
    norm = vec.norm(dim=-1)
    ok = torch.isfinite(norm) & (norm > 1e-6)
    usable = ok & is_obj[:, None, :]
    direction = torch.where(usable[..., None], vec / norm.clamp_min(1e-6)[..., None], torch.zeros_like(vec))
    return _Pixels(uv, direction, usable, count, centre)


def _draw_hypotheses(px: _Pixels, n: int, gen):
    """n hypotheses per (b, k): (B, K, n, 2) centred px and (B, K, n) bool ok."""
    B, K, P, _ = px.direction.shape
    dev = px.uv.device
    c = px.count.clamp_min(1).float()[:, None, None]
    r = torch.rand((B, K, n, 2), generator=gen, device=dev)
    i = torch.minimum((r[..., 0] * c).long(), (c - 1).long())
    j = torch.minimum((r[..., 1] * c).long(), (c - 1).long())
    uv = px.uv[:, None].expand(B, K, P, 2)
    p1 = torch.gather(uv, 2, i[..., None].expand(B, K, n, 2))
    p2 = torch.gather(uv, 2, j[..., None].expand(B, K, n, 2))
    d1 = torch.gather(px.direction, 2, i[..., None].expand(B, K, n, 2))
    d2 = torch.gather(px.direction, 2, j[..., None].expand(B, K, n, 2))
    ok = torch.gather(px.usable, 2, i) & torch.gather(px.usable, 2, j) & (i != j)
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    q = p2 - p1
    s = (q[..., 0] * d2[..., 1] - q[..., 1] * d2[..., 0]) / torch.where(cross.abs() > 0, cross, torch.ones_like(cross))
    h = p1 + s[..., None] * d1
    ok = ok & (cross.abs() > _PARALLEL_SIN) & torch.isfinite(h).all(-1) & (h.abs().amax(-1) < _FAR_PX)
    h = torch.where(ok[..., None], h, torch.zeros_like(h))
    return h, ok


def _inliers(px: _Pixels, h: torch.Tensor, cos2: float) -> torch.Tensor:
    """(B, K, N, P) float 0/1: pixel p's vector has cosine > inlier_cos with the direction p -> h."""
    d = px.direction  # (B,K,P,2), zero for unusable pixels -> never inliers
    p = px.uv[:, None]  # (B,1,P,2)
    # dot = d . (h - p) and cos^2 |h - p|^2 as small matmuls, then in-place float ops: several times
    # faster on CPU than broadcasting the differences and combining bool tensors.
    one_n = torch.ones_like(h[..., :1])
    H3 = torch.cat([h, one_n], -1)  # (B,K,N,3)
    D3 = torch.cat([d, -(d * p).sum(-1, keepdim=True)], -1)  # (B,K,P,3)
    dot2 = (H3 @ D3.transpose(-1, -2)).clamp_min_(0).square_()
    H4 = torch.cat([(h * h).sum(-1, keepdim=True), h, one_n], -1) * cos2  # (B,K,N,4)
    P4 = torch.cat([torch.ones_like(p[..., :1]), -2 * p, (p * p).sum(-1, keepdim=True)], -1)  # (B,1,P,4)
    return dot2.sub_(H4 @ P4.transpose(-1, -2)).clamp_(min=0).sign_()


def _count(px, h, ok, cos2, chunk):
    counts = [_inliers(px, h[:, :, s : s + chunk], cos2).sum(-1) for s in range(0, h.shape[2], chunk)]
    return torch.cat(counts, 2).round_().long() * ok


def _solve2(A, g, fallback):
    """x = A^-1 g for batched 2x2 A (..., 2, 2); ``fallback`` where A is (near) singular."""
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    tr = A[..., 0, 0] + A[..., 1, 1]
    good = (tr > 0) & (det > 1e-9 * tr * tr)
    sdet = torch.where(good, det, torch.ones_like(det))
    x = (A[..., 1, 1] * g[..., 0] - A[..., 0, 1] * g[..., 1]) / sdet
    y = (A[..., 0, 0] * g[..., 1] - A[..., 1, 0] * g[..., 0]) / sdet
    return torch.where(good[..., None], torch.stack([x, y], -1), fallback)


def _refine(px: _Pixels, h0: torch.Tensor, cos2: float):
    """Refine the winner h0 (B, K, 2) over its inlier lines (float64), inliers re-selected every step.

    One linear step (point nearest the lines, each weighted by 1 / distance^2), then Gauss-Newton on the
    angular residuals sin(angle(vote, p -> x)). Minimising plain perpendicular distances, as the original
    PVNet does, pulls keypoints far from the object towards it by a bias that grows with the vote noise.
    """
    h = h0.double()
    d = px.direction.double()
    p = px.uv[:, None].double()
    nrm = torch.stack([-d[..., 1], d[..., 0]], -1)  # (B,K,P,2) line normals
    for it in range(1 + _GN_ITERS):
        inl = _inliers(px, h[:, :, None].float(), cos2)[:, :, 0].double()  # (B,K,P)
        r = h[:, :, None] - p  # (B,K,P,2)
        dist2 = (r * r).sum(-1).clamp_min(1.0)
        nr = (nrm * r).sum(-1)  # perpendicular distance (signed)
        if it == 0:
            wgt = inl / dist2
            A = torch.einsum("bkp,bkpi,bkpj->bkij", wgt, nrm, nrm)
            g = torch.einsum("bkp,bkpi,bkp->bki", wgt, nrm, (nrm * p.expand_as(nrm)).sum(-1))
            h = _solve2(A, g, h)
        else:
            dist = dist2.sqrt()
            res = nr / dist
            J = nrm / dist[..., None] - (nr / (dist2 * dist))[..., None] * r  # d res / d x
            A = torch.einsum("bkp,bkpi,bkpj->bkij", inl, J, J)
            g = torch.einsum("bkp,bkpi,bkp->bki", inl, J, res)
            h = h - _solve2(A, g, torch.zeros_like(h))
    return h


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
        round_hypotheses: hypotheses per RANSAC round (also the chunk size of the inlier counting).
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
    mask = mask.to(device=dev, dtype=torch.bool)
    gen = _generator(dev, seed)
    cos2 = float(inlier_cos) ** 2
    chunk = int(round_hypotheses)

    with torch.no_grad():
        px = _gather_pixels(mask, vector_field, int(max_pixels), gen)
        h, ok = _draw_hypotheses(px, int(n_hypotheses), gen)
        w = _count(px, h, ok, cos2, chunk)  # (B,K,N) Eq. 2.2 weights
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
            h_r, ok_r = _draw_hypotheses(px, chunk, gen)
            w_r = _count(px, h_r, ok_r, cos2, chunk)
            bw, bi = w_r.max(dim=2)
            bh = torch.gather(h_r, 2, bi[..., None, None].expand(B, K, 1, 2))[:, :, 0]
            better = (bw > best_w) & ~done
            best_w = torch.where(better, bw, best_w)
            best_h = torch.where(better[..., None], bh, best_h)
            drawn += chunk
            rounds += 1
            done = done_mask()

        mean = _refine(px, best_h, cos2)
        if topk is not None and int(topk) < w.shape[2]:
            w, top = torch.topk(w, int(topk), dim=2)
            h = torch.gather(h, 2, top[..., None].expand(*top.shape, 2))
        wd = w.double()
        wsum = wd.sum(2)
        hd = h.double()
        mu = (wd[..., None] * hd).sum(2) / wsum.clamp_min(1e-12)[..., None]
        diff = hd - mu[:, :, None]
        cov = torch.einsum("bkn,bkni,bknj->bkij", wd, diff, diff) / wsum.clamp_min(1e-12)[..., None, None]

        valid = enough & (best_w >= 2) & (wsum > 0) & torch.isfinite(mean).all(-1) & torch.isfinite(cov).flatten(2).all(-1)
        mean = mean + px.centre.double()[:, None]
        mean = torch.where(valid[..., None], mean, torch.zeros_like(mean)).float()
        cov = torch.where(valid[..., None, None], cov, torch.zeros_like(cov)).float()
        ratio = torch.where(valid, best_w.float() / n_pix.clamp_min(1), torch.zeros_like(n_pix))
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
