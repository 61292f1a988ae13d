"""Where the pose error comes from: segmentation, voting, PnP -- on held-out and on seen textures.

For one trained checkpoint (e.g. the demo's ``runs/demo/best.pt``) it evaluates the held-out texture's
frames and the seed's validation frames of the training textures (seen textures), as Mono and as
Parallel, and prints one row per (frames, system):

- segmentation: mean mask IoU and Mask AP70 of the left view, over every frame (failed ones included:
  this is the stage's own error);
- voting: median and 90th percentile of the voted keypoints' pixel errors per view, against the
  projections of the true pose;
- PnP: the MAE the system reached, and the MAE the same solver reaches from the true keypoints plus
  Gaussian noise of the measured size (sigma = median error / 1.1774, the Rayleigh median) -- what the
  geometry makes of keypoints that good, without the network's outliers.

Seen vs held-out separates under-fitting (both bad) from failure to generalise (seen good, held-out
bad).

    python benchmarks/diagnose.py runs/demo/best.pt --data data/demo --object mug_0
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", default="data/demo", help="TOD-layout root the model was trained on")
    p.add_argument("--object", default=None, help="object (default: the checkpoint's)")
    p.add_argument("--test-texture", type=int, default=None, help="held-out texture (default: the checkpoint's)")
    p.add_argument("--frames", type=int, default=30, help="frames per set (evenly spaced)")
    p.add_argument("--noise-repeats", type=int, default=5)
    p.add_argument("--json", default=None, help="also write the rows here")
    return p.parse_args(argv)


def _spaced(idx, n):
    idx = list(idx)
    if len(idx) <= n:
        return idx
    return [idx[int(round(k))] for k in np.linspace(0, len(idx) - 1, n)]


def oracle_pnp_mae(dataset, indices, points, sigma_px: float, views: int, repeats: int, seed: int = 0) -> float:
    """Mean MAE of the PnP solve from the true keypoints + N(0, sigma^2) px noise (1 or 2 views)."""
    from mvpvnet import solve_pnp, solve_stereo_pnp
    from mvpvnet.eval.errors import add_error_m
    from mvpvnet.geometry import project
    rng = np.random.default_rng(seed)
    sigma = max(float(sigma_px), 1e-3)
    cov = np.tile(np.eye(2) * sigma ** 2, (len(points), 1, 1))
    errs = []
    for i in indices:
        s = dataset[i]
        left = project(points, s.K, s.R, s.t)
        right = project(points, s.K, s.R, np.asarray(s.t) - [s.baseline, 0.0, 0.0])
        for _ in range(repeats):
            ln = left + rng.normal(0, sigma, left.shape)
            if views == 1:
                r = solve_pnp(points, ln, s.K, cov)
            else:
                r = solve_stereo_pnp(points, ln, right + rng.normal(0, sigma, right.shape), s.K, s.baseline, cov, cov)
            errs.append(add_error_m(r.R, r.t, s.R, s.t, points))
    return float(np.mean(errs))


def diagnose(args) -> list[dict]:
    import torch
    from mvpvnet import checkpoint as ckpt
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.eval.run import build_net, evaluate_indices
    from mvpvnet.eval.scoring import summarize
    from mvpvnet.systems import network_variant, system_label
    ck = ckpt.load(args.checkpoint)
    cfg = ck.get("config") or {}
    obj = args.object or ck.get("object_name") or cfg.get("data", {}).get("object")
    test_tex = int(args.test_texture if args.test_texture is not None else ck.get("test_texture", 0))
    ds = TODDataset(args.data, obj)
    split = ckpt.training_split(ck, ds, test_tex)
    net = build_net(ck, torch.device("cpu"))
    points = np.asarray(ck["keypoints_3d"], np.float64)
    variant = network_variant(ck["model_config"])
    sets = {f"held-out T{test_tex}": _spaced(split.test, args.frames), "seen (validation)": _spaced(split.val, args.frames)}
    rows = []
    for set_name, idx in sets.items():
        if not idx:
            continue
        for mode in ("mono", "parallel"):
            ev = evaluate_indices(net, ck, ds, idx, mode=mode, priors=True, progress=False)
            s = summarize(ev.records)
            ious = [r.mask_iou_left for r in ev.records if r.mask_iou_left is not None]
            med = s.kp_px_median_left if mode == "mono" else float(np.median(
                [x for x in (s.kp_px_median_left, s.kp_px_median_right) if x is not None]))
            views = 1 if mode == "mono" else 2
            oracle = oracle_pnp_mae(ds, idx, points, (med if math.isfinite(med) else 1e3) / 1.1774, views,
                                    args.noise_repeats)
            rows.append(dict(frames=set_name, system=system_label(mode, ck["model_config"].get("backbone", "resnet18"))
                             + variant, n=s.n, failed=s.n_failed, mask_iou=float(np.mean(ious)) if ious else None,
                             ap70=float(np.mean([v >= 0.7 for v in ious])) if ious else None,
                             kp_px_median_left=s.kp_px_median_left,
                             kp_px_p90_left=s.kp_px_p90_left, kp_px_median_right=s.kp_px_median_right,
                             kp_px_p90_right=s.kp_px_p90_right, mae_mm=1000 * s.mae_m, auc=s.auc,
                             oracle_mae_mm=1000 * oracle))
    return rows


def _f(x, fmt="{:.1f}"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def table(rows) -> str:
    lines = ["| frames | system | n | failed | mask IoU | AP70 | kp px L med / p90 | kp px R med / p90 | MAE mm | "
             "AUC % | PnP from true kp + that noise, MAE mm |", "|---|---|---:|---:|---:|---:|---|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['frames']} | {r['system']} | {r['n']} | {r['failed']} | {_f(r['mask_iou'], '{:.2f}')} | "
                     f"{_f(r['ap70'], '{:.2f}')} | {_f(r['kp_px_median_left'])} / {_f(r['kp_px_p90_left'])} | "
                     f"{_f(r['kp_px_median_right'])} / {_f(r['kp_px_p90_right'])} | {_f(r['mae_mm'])} | "
                     f"{_f(100 * r['auc'] if r['auc'] is not None else None)} | {_f(r['oracle_mae_mm'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
    from machine import machine_line
    print(machine_line())
    rows = diagnose(args)
    print(table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
