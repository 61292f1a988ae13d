"""The slow, obvious reference of :func:`mvpvnet.voting.ransac.ransac_voting`: numpy loops over images,
keypoints and hypotheses, every object pixel, float64 cosines. The tests compare the fast backends with it."""
from __future__ import annotations

import math

import numpy as np
import torch

from .ransac import VotingResult, _check_inputs
from .stages import FAR_PX, GN_ITERS, PARALLEL_SIN

__all__ = ["ransac_voting_naive"]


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
    o = _check_inputs(mask_t, vf_t, n_hypotheses=n_hypotheses, inlier_cos=inlier_cos, max_rounds=max_rounds,
                      confidence=confidence, round_hypotheses=round_hypotheses, topk=topk, min_pixels=min_pixels,
                      seed=seed)
    n_hypotheses, inlier_cos, max_rounds, confidence, round_hypotheses, topk, min_pixels, seed = (
        o["n_hypotheses"], o["inlier_cos"], o["max_rounds"], o["confidence"], o["round_hypotheses"], o["topk"],
        o["min_pixels"], o["seed"])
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
