"""Speed of RANSAC voting and the single-object priors on CPU, before and after the batched rewrite.

    PYTHONPATH=python python benchmarks/bench_voting.py            # 2 threads, 15 runs per figure
    PYTHONPATH=python python benchmarks/bench_voting.py --threads 1 --runs 30 --quick

Cases: one view, a disc-shaped object mask (3800 px at 320x180, 20 000 px at 640x360), 9 keypoints (7 on
or near the object, one 3 radii away, the centre), every vote rotated by N(0, 3 deg), default parameters,
seed 0. "before" is ``ransac_voting`` / the priors as of commit 72b858d, copied below verbatim;
"after" is the installed ``mvpvnet``, with ``backend="torch"`` (the default) and ``backend="cpp"`` (the
extension's kernels; the 2-view row is per view of one call on a pair); ``ransac_voting_naive`` (numpy loops, every object pixel) is the
peer. Each figure is the median over the runs of the wall-clock time and of the process CPU time (all
threads; on a shared machine the steadier of the two); /proc/loadavg is printed beside each row. The
"err" column is the keypoint error (px) against the truth, averaged over the 9 keypoints and seeds
0-29 (the far keypoint's error is heavy-tailed: one seed says little; the naive twin: seed 0 only).
"same" compares results for seed 0: "after, torch" and the priors with before (the voting keeps
another pixel subset since the pixel sampling changed: expect differences of the size of the error),
"after, cpp" with "after, torch" (the same pixels and hypotheses: equal but for rounding).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
import statistics
import time
from typing import NamedTuple

import numpy as np
import torch

from mvpvnet.nets.losses import vector_field_target
from mvpvnet.voting.priors import enforce_detection, unimodal_mask
from mvpvnet.voting.ransac import VotingResult, check_mask_and_field, ransac_voting, ransac_voting_naive

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_info, loadavg  # noqa: E402

GOAL_MS = 5.0  # ransac_voting, one view at 320x180, 3800 px, 2 CPU threads
CASES = [(180, 320, 3800), (360, 640, 20000)]


def scene(H: int, W: int, n_px: int, noise_deg: float = 3.0, seed: int = 0):
    """(mask (1,H,W), field (1,9,2,H,W), keypoints (9,2)): a disc of about n_px pixels and noisy votes."""
    r = math.sqrt(n_px / math.pi)
    cu, cv = (W - 1) / 2, (H - 1) / 2
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    mask = (uu - cu) ** 2 + (vv - cv) ** 2 < r * r
    rng = np.random.default_rng(seed)
    ang, rad = rng.uniform(0, 2 * np.pi, 8), rng.uniform(0.3, 1.2, 8) * r
    kp = np.stack([cu + rad * np.cos(ang), cv + rad * np.sin(ang)], -1)
    kp[-1] = [cu + 3 * r, cv - 0.5 * r]  # one keypoint far outside the object
    kp = torch.from_numpy(np.vstack([kp, [[cu, cv]]])).float()
    field = vector_field_target(mask[None, None], kp[None, None])[0, 0]
    a = torch.randn(9, H, W, generator=torch.Generator().manual_seed(seed + 1)) * math.radians(noise_deg)
    c, s = torch.cos(a), torch.sin(a)
    field = torch.stack([c * field[:, 0] - s * field[:, 1], s * field[:, 0] + c * field[:, 1]], 1) * mask
    return mask[None], field[None], kp


def timed(fn, runs: int, warmup: int = 2):
    """-> (median wall ms, median CPU ms, last result)."""
    out = None
    for _ in range(warmup):
        out = fn()
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return statistics.median(wall), statistics.median(cpu), out


def same(a, b) -> str:
    """'yes' where after returned exactly before's result, else the largest differences."""
    if isinstance(a, torch.Tensor):
        return "yes" if torch.equal(a, b) else f"no ({int((a != b).sum())} px differ)"
    if all(torch.equal(x, y) for x, y in zip(a, b)):
        return "yes"
    def diff(x, y, unit=""):
        d = float((x - y).abs().max())
        return "same" if d == 0 else f"{d:.0e}{unit}"

    cov = float((a.cov - b.cov).abs().max() / a.cov.abs().max().clamp_min(1e-30))
    valid = "same" if torch.equal(a.valid, b.valid) else "differs"
    return (f"mean {diff(a.mean, b.mean, ' px')}, ratio {diff(a.inlier_ratio, b.inlier_ratio)}, "
            f"cov {'same' if cov == 0 else f'{cov:.0e} rel.'}, valid {valid}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--quick", action="store_true", help="the naive twin only at 320x180, once")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, bf16 = cpu_info()
    print(f"# voting benchmark: {model}; {bf16}; torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"median of {args.runs} runs\n")
    print("| stage | size | object px | impl | wall ms | CPU ms | goal | err px | same | load |")
    print("| --- | --- | ---: | --- | ---: | ---: | --- | ---: | --- | --- |")

    def row(stage, size, npx, impl, w, c, goal="", err="", eq=""):
        cells = [stage, size, npx, impl, f"{w:.2f}", f"{c:.2f}", goal, err, eq, loadavg()]
        print("| " + " | ".join(str(x) for x in cells) + " |", flush=True)

    for H, W, n_px in CASES:
        mask, field, kp = scene(H, W, n_px)
        size, npx = f"{W}x{H}", int(mask.sum())
        goal = f"<= {GOAL_MS:g} ms"

        def err(fn):
            return f"{float(np.mean([(fn(s).mean[0] - kp).norm(dim=-1).mean() for s in range(30)])):.3f}"

        wb, cb, before = timed(lambda: before_ransac_voting(mask, field, seed=0), args.runs)
        row("ransac_voting", size, npx, "before (72b858d)", wb, cb, goal,
            err(lambda s: before_ransac_voting(mask, field, seed=s)))
        wa, ca, after = timed(lambda: ransac_voting(mask, field, seed=0), args.runs)
        ok = "met" if wa <= GOAL_MS else "not met"
        row("ransac_voting", size, npx, f"after, torch ({wb / wa:.1f}x)", wa, ca, f"{goal} ({ok})",
            err(lambda s: ransac_voting(mask, field, seed=s)),
            same(before, after))
        wc, cc, fast = timed(lambda: ransac_voting(mask, field, seed=0, backend="cpp"), args.runs)
        ok = "met" if wc <= GOAL_MS else "not met"
        row("ransac_voting", size, npx, f"after, cpp kernels ({wb / wc:.1f}x)", wc, cc, f"{goal} ({ok})",
            err(lambda s: ransac_voting(mask, field, seed=s, backend="cpp")), same(after, fast))
        m2, f2 = mask.expand(2, H, W), field.expand(2, -1, -1, -1, -1)
        w2, c2, _ = timed(lambda: ransac_voting(m2, f2, seed=0, backend="cpp"), args.runs)
        row("ransac_voting, 2 views in one call", size, npx, "after, cpp kernels", w2 / 2, c2 / 2,
            f"{goal} per view ({'met' if w2 / 2 <= GOAL_MS else 'not met'})")
        if (H, W) == (180, 320) or not args.quick:
            n = 1 if args.quick or (H, W) != (180, 320) else 3
            wn, cn, naive = timed(lambda: ransac_voting_naive(mask, field, seed=0), n, warmup=0)
            row("ransac_voting_naive", size, npx, f"peer, {n} run{'s' * (n > 1)}", wn, cn, "",
                f"{float((naive.mean[0] - kp).norm(dim=-1).mean()):.3f}")

        wb, cb, mb = timed(lambda: before_unimodal_mask(mask, field, seed=0), args.runs)
        row("unimodal_mask", size, npx, "before (72b858d)", wb, cb)
        wa, ca, ma = timed(lambda: unimodal_mask(mask, field, seed=0), args.runs)
        row("unimodal_mask", size, npx, f"after ({wb / wa:.1f}x)", wa, ca, eq=same(mb, ma))

        seg = torch.stack([-(mask.float() * 12 - 6), mask.float() * 12 - 6], 1)  # (1,2,H,W) logits
        noise = torch.randn(1, H, W, generator=torch.Generator().manual_seed(2))
        empty = torch.stack([torch.full((1, H, W), 6.0), noise], 1)  # no pixel passes: the prior must act
        for label, s in (("enforce_detection", seg), ("enforce_detection, empty mask", empty)):
            wb, cb, mb = timed(lambda: before_enforce_detection(s, 50), args.runs)
            row(label, size, npx, "before (72b858d)", wb, cb)
            wa, ca, ma = timed(lambda: enforce_detection(s, 50), args.runs)
            row(label, size, npx, f"after ({wb / wa:.1f}x)", wa, ca, eq=same(mb, ma))

        wb, cb, mb = timed(lambda: before_unimodal_mask(before_enforce_detection(seg, 50), field, seed=0), args.runs)
        row("priors (both)", size, npx, "before (72b858d)", wb, cb)
        wa, ca, ma = timed(lambda: unimodal_mask(enforce_detection(seg, 50), field, seed=0), args.runs)
        row("priors (both)", size, npx, f"after ({wb / wa:.1f}x)", wa, ca, eq=same(mb, ma))
        wc, cc, mc = timed(lambda: unimodal_mask(enforce_detection(seg, 50), field, seed=0, backend="cpp"), args.runs)
        row("priors (both)", size, npx, f"after, cpp kernels ({wb / wc:.1f}x)", wc, cc, eq=same(mb, mc))
    print()


# --------------------------------------------------------------------------------------------------
# before: mvpvnet.voting.ransac.ransac_voting and mvpvnet.voting.priors at commit 72b858d, verbatim (entry points
# renamed before_*), so that before and after are measured back to back in one process.
# --------------------------------------------------------------------------------------------------

_PARALLEL_SIN = 1e-3
# Hypotheses farther than this from the object pixels (px) are treated as points at infinity.
_FAR_PX = 1e5
_GN_ITERS = 3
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


def before_ransac_voting(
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


def before_enforce_detection(seg_logits: torch.Tensor, min_pixels: int, step: float = 0.01) -> torch.Tensor:
    """Object mask from 2-class logits, forcing a detection where the mask would be empty.

    seg_logits: (B, 2, H, W) background/object logits. The mask is object probability p > 0.5. Where an
    image's mask is completely empty, every pixel's p is raised by ``step`` repeatedly until at least
    ``min_pixels`` pixels pass (done in closed form: the smallest number of steps that lifts the
    ``min_pixels``-th most likely pixel over 0.5). Non-empty masks are returned unchanged, however small.
    Returns (B, H, W) bool.
    """
    if not isinstance(seg_logits, torch.Tensor) or seg_logits.ndim != 4 or seg_logits.shape[1] != 2:
        raise ValueError(
            f"seg_logits: expected a (B, 2, H, W) tensor, got {getattr(seg_logits, 'shape', type(seg_logits).__name__)}"
        )
    if int(min_pixels) < 1:
        raise ValueError(f"min_pixels: expected >= 1, got {min_pixels}")
    if not float(step) > 0:
        raise ValueError(f"step: expected > 0, got {step}")
    B, _, H, W = seg_logits.shape
    logits = seg_logits.detach().float()
    prob = torch.sigmoid(logits[:, 1] - logits[:, 0]).reshape(B, H * W)  # = softmax(...)[:, 1]
    mask = prob > 0.5
    empty = ~mask.any(dim=1)
    if bool(empty.any()):
        n = min(int(min_pixels), H * W)
        q = torch.topk(prob, n, dim=1).values[:, -1:]  # (B,1) the n-th largest probability
        steps = torch.floor((0.5 - q) / float(step)) + 1
        lifted = prob + steps * float(step) > 0.5
        # rounding can leave the n-th pixel exactly at the threshold: one more step then
        short = lifted.sum(1, keepdim=True) < n
        lifted = torch.where(short, prob + (steps + 1) * float(step) > 0.5, lifted)
        mask = torch.where(empty[:, None], lifted, mask)
    return mask.reshape(B, H, W)


def before_unimodal_mask(
    mask: torch.Tensor,
    vector_field: torch.Tensor,
    bin_px: float = 15,
    ratio: float = 0.01,
    *,
    centre_index: int = -1,
    n_hypotheses: int = 512,
    inlier_cos: float = 0.99,
    top_cos: float = 0.95,
    max_pixels: int = 1024,
    seed: int | None = None,
) -> torch.Tensor:
    """Silence the mask pixels that belong to a second, noisy object centre (thesis §3.4).

    mask: (B, H, W) bool; vector_field: (B, K, 2, H, W); ``centre_index`` picks the object-centre keypoint
    (the last one by the K = 8 FPS + centre convention). Per image:

    1. ``n_hypotheses`` RANSAC hypotheses for the centre, each with its Eq. 2.2 support (inliers at
       ``inlier_cos``);
    2. a histogram of ``bin_px`` x ``bin_px`` px bins (the image and one image size around it); a bin's
       votes are the best support among its hypotheses;
    3. the top bin, and the second: the best bin outside the 3x3 bins around the top one (one centre
       straddling a bin border is not two centres);
    4. a noisy centre is declared when the pixels supporting the second bin's best hypothesis but not
       the top one (within the looser ``top_cos``) outnumber ``ratio`` x the top's support. Counting only
       these pixels keeps scattered intersections of a single noisy field from passing the small 1 %
       ratio; the pixels of a second blob, pointing elsewhere, all count;
    5. then the pixels closer to the noisy centre than to the top hypothesis are removed.

    Returns the (B, H, W) bool mask (unchanged where no noisy centre was found).
    """
    check_mask_and_field(mask, vector_field)
    B, H, W = mask.shape
    K = vector_field.shape[1]
    if not -K <= int(centre_index) < K:
        raise ValueError(f"centre_index: {centre_index} out of range for K={K}")
    if not float(bin_px) > 0:
        raise ValueError(f"bin_px: expected > 0, got {bin_px}")
    if not 0 <= float(ratio) < 1:
        raise ValueError(f"ratio: expected in [0, 1), got {ratio}")
    if int(n_hypotheses) < 1:
        raise ValueError(f"n_hypotheses: expected >= 1, got {n_hypotheses}")
    if not 0 < float(top_cos) <= float(inlier_cos) < 1:
        raise ValueError(f"top_cos, inlier_cos: expected 0 < top_cos <= inlier_cos < 1, got {top_cos}, {inlier_cos}")
    dev = vector_field.device
    mask = mask.to(device=dev, dtype=torch.bool)
    gen = _generator(dev, seed)
    cf = vector_field[:, int(centre_index)][:, None]  # (B,1,2,H,W)
    with torch.no_grad():
        px = _gather_pixels(mask, cf, int(max_pixels), gen)
        h, ok = _draw_hypotheses(px, int(n_hypotheses), gen)  # centred px
        w = _count(px, h, ok, float(inlier_cos) ** 2, 128)[:, 0].float()  # (B,N)
        h = h[:, 0]
        hi = h + px.centre[:, None]  # image px
        bin_px = float(bin_px)
        nbx, nby = int(-(-3 * W // bin_px)), int(-(-3 * H // bin_px))
        bx = torch.floor((hi[..., 0] + W) / bin_px).long()
        by = torch.floor((hi[..., 1] + H) / bin_px).long()
        inside = ok[:, 0] & (bx >= 0) & (bx < nbx) & (by >= 0) & (by < nby)
        w = torch.where(inside, w, torch.zeros_like(w))
        flat = by.clamp(0, nby - 1) * nbx + bx.clamp(0, nbx - 1)
        votes = torch.zeros(B, nby * nbx, device=dev).scatter_reduce_(1, flat, w, "amax")
        top_v, top = votes.max(dim=1)
        tx, ty = top % nbx, top // nbx
        gx = torch.arange(nbx, device=dev)[None, None, :]
        gy = torch.arange(nby, device=dev)[None, :, None]
        near_top = ((gx - tx[:, None, None]).abs() <= 1) & ((gy - ty[:, None, None]).abs() <= 1)
        second_v, second = votes.masked_fill(near_top.reshape(B, -1), -1.0).max(dim=1)

        def best_in(b_idx):  # (B,2) centred px of the best-supported hypothesis in bin b_idx
            i = torch.where(flat == b_idx[:, None], w, torch.full_like(w, -1.0)).argmax(1)
            return torch.gather(h, 1, i[:, None, None].expand(B, 1, 2))[:, 0]

        c_top, c_noisy = best_in(top), best_in(second)
        in_top = _inliers(px, c_top[:, None, None], float(top_cos) ** 2)[:, 0, 0]  # (B,P)
        in_noisy = _inliers(px, c_noisy[:, None, None], float(inlier_cos) ** 2)[:, 0, 0]
        exclusive = (in_noisy * (1 - in_top)).sum(-1)
        top_support = _inliers(px, c_top[:, None, None], float(inlier_cos) ** 2)[:, 0, 0].sum(-1)
        noisy = (top_v > 0) & (second_v > 0) & (exclusive > float(ratio) * top_support)

        c_top, c_noisy = c_top + px.centre, c_noisy + px.centre
        vv, uu = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
        uv = torch.stack([uu, vv], -1).float()[None]  # (1,H,W,2)
        d_top = ((uv - c_top[:, None, None]) ** 2).sum(-1)
        d_noisy = ((uv - c_noisy[:, None, None]) ** 2).sum(-1)
        silence = noisy[:, None, None] & (d_noisy < d_top)
    return mask & ~silence


if __name__ == "__main__":
    main()
