"""Speed of RANSAC voting and the single-object priors on CPU, both backends.

    PYTHONPATH=python python benchmarks/bench_voting.py            # 2 threads, 15 runs per figure
    PYTHONPATH=python python benchmarks/bench_voting.py --threads 1 --runs 30 --quick

Cases: one view, a disc-shaped object mask (3800 px at 320x180, 20 000 px at 640x360), 9 keypoints (7 on
or near the object, one 3 radii away, the centre), every vote rotated by N(0, 3 deg), default parameters,
seed 0. ``ransac_voting`` and the priors run with ``backend="torch"`` (the default) and ``backend="cpp"``
(the extension's kernels; the 2-view row is per view of one call on a pair); ``ransac_voting_naive``
(numpy loops, every object pixel) is the peer. Each figure is the median over the runs of the wall-clock
time and of the process CPU time (all threads; on a shared machine the steadier of the two);
/proc/loadavg is printed beside each row. The "err" column is the keypoint error (px) against the truth,
averaged over the 9 keypoints and seeds 0-29 (the far keypoint's error is heavy-tailed: one seed says
little; the naive twin: seed 0 only). "same" compares the cpp rows' results for seed 0 with the torch
rows' (the same pixels and hypotheses: equal but for rounding). The figures of the PyTorch voting of
commit 72b858d, measured by an earlier version of this script, are kept in benchmarks/RESULTS.md.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
import statistics
import time

import numpy as np
import torch

from mvpvnet.nets.losses import vector_field_target
from mvpvnet.voting.naive import ransac_voting_naive
from mvpvnet.voting.priors import enforce_detection, unimodal_mask
from mvpvnet.voting.ransac import ransac_voting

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
    """'yes' where b is exactly a, else the largest differences."""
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

        wa, ca, after = timed(lambda: ransac_voting(mask, field, seed=0), args.runs)
        row("ransac_voting", size, npx, "torch", wa, ca, f"{goal} ({'met' if wa <= GOAL_MS else 'not met'})",
            err(lambda s: ransac_voting(mask, field, seed=s)))
        wc, cc, fast = timed(lambda: ransac_voting(mask, field, seed=0, backend="cpp"), args.runs)
        row("ransac_voting", size, npx, f"cpp kernels ({wa / wc:.1f}x)", wc, cc,
            f"{goal} ({'met' if wc <= GOAL_MS else 'not met'})",
            err(lambda s: ransac_voting(mask, field, seed=s, backend="cpp")), same(after, fast))
        m2, f2 = mask.expand(2, H, W), field.expand(2, -1, -1, -1, -1)
        w2, c2, _ = timed(lambda: ransac_voting(m2, f2, seed=0, backend="cpp"), args.runs)
        row("ransac_voting, 2 views in one call", size, npx, "cpp kernels", w2 / 2, c2 / 2,
            f"{goal} per view ({'met' if w2 / 2 <= GOAL_MS else 'not met'})")
        if (H, W) == (180, 320) or not args.quick:
            n = 1 if args.quick or (H, W) != (180, 320) else 3
            wn, cn, naive = timed(lambda: ransac_voting_naive(mask, field, seed=0), n, warmup=0)
            row("ransac_voting_naive", size, npx, f"peer, {n} run{'s' * (n > 1)}", wn, cn, "",
                f"{float((naive.mean[0] - kp).norm(dim=-1).mean()):.3f}")

        wa, ca, ma = timed(lambda: unimodal_mask(mask, field, seed=0), args.runs)
        row("unimodal_mask", size, npx, "torch", wa, ca)
        wc, cc, mc = timed(lambda: unimodal_mask(mask, field, seed=0, backend="cpp"), args.runs)
        row("unimodal_mask", size, npx, f"cpp kernels ({wa / wc:.1f}x)", wc, cc, eq=same(ma, mc))

        seg = torch.stack([-(mask.float() * 12 - 6), mask.float() * 12 - 6], 1)  # (1,2,H,W) logits
        noise = torch.randn(1, H, W, generator=torch.Generator().manual_seed(2))
        empty = torch.stack([torch.full((1, H, W), 6.0), noise], 1)  # no pixel passes: the prior must act
        for label, s in (("enforce_detection", seg), ("enforce_detection, empty mask", empty)):
            wa, ca, _ = timed(lambda: enforce_detection(s, 50), args.runs)
            row(label, size, npx, "torch", wa, ca)

        wa, ca, ma = timed(lambda: unimodal_mask(enforce_detection(seg, 50), field, seed=0), args.runs)
        row("priors (both)", size, npx, "torch", wa, ca)
        wc, cc, mc = timed(lambda: unimodal_mask(enforce_detection(seg, 50), field, seed=0, backend="cpp"), args.runs)
        row("priors (both)", size, npx, f"cpp kernels ({wa / wc:.1f}x)", wc, cc, eq=same(ma, mc))
    print()


if __name__ == "__main__":
    main()
