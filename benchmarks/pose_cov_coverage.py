"""How well the predicted pose covariance covers the real pose errors of a trained network.

For each held-out frame it runs ``Predictor`` (as Mono and as Parallel), takes ``PosePrediction.pose_cov``
(the solver's Gauss-Newton covariance of e = (rotvec(R_est R_true^T), t_est - t_true), docs/solver.md)
and the true pose's error e, and reports the squared Mahalanobis error d2 = e^T cov^-1 e against
chi-square(6): the share of frames inside the 50 % and 95 % ellipsoids (calibrated: 50 % and 95 %) and
the factor k = sqrt(median d2 / median chi2(6)) by which the standard deviations would have to grow
for the median to fit (1 = calibrated, > 1 over-confident). A checkpoint calibrated by ``mvpvnet-calibrate``
has its ``pose_cov`` scaled by the calibration (and its gate applied to ``valid``). The same solver on synthetic problems whose
keypoint noise follows the given covariances is calibrated (tests/test_pose_cov.py), so what is off
here is the voting covariances of the network.

    python benchmarks/pose_cov_coverage.py runs/demo/best.pt --data data/demo
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line  # noqa: E402

def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", default=None, help="TOD-layout root (default: the checkpoint's)")
    p.add_argument("--texture", type=int, default=None, help="texture (default: the checkpoint's held-out one)")
    p.add_argument("--modes", nargs="+", default=["mono", "parallel"])
    p.add_argument("--max-samples", type=int, default=30)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    import torch
    from tqdm.auto import tqdm
    from mvpvnet import checkpoint as ckpt
    from mvpvnet.checkpoint import ImageRescale
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.eval.calibration import coverage, pose_error_vector
    from mvpvnet.eval.run import build_net, dataset_predictor
    from mvpvnet.systems import image_views, network_variant, system_label
    ck = ckpt.load(args.checkpoint)
    cfg = ck.get("config", {})
    obj = ck.get("object_name") or cfg.get("data", {}).get("object")
    root = args.data or cfg.get("data", {}).get("root")
    texture = args.texture if args.texture is not None else int(ck["test_texture"])
    ds = TODDataset(root, obj, keypoints=np.asarray(ck["keypoints_3d"]), textures=[texture])
    idx = list(range(len(ds)))
    if len(idx) > args.max_samples:
        idx = [idx[int(round(k))] for k in np.linspace(0, len(idx) - 1, args.max_samples)]
    net = build_net(ck, torch.device("cpu"))
    scale = ckpt.image_scale(ck, None)
    variant = network_variant(ck["model_config"])
    rows = []
    for mode in args.modes:
        d2_all, d2_valid, sig_rot, sig_t, err_rot, err_t = [], [], [], [], [], []
        pred = None
        for i in tqdm(idx, desc=mode, leave=False):
            s = ds[i]
            rescale = ImageRescale.of(s.left.shape, scale)
            if pred is None:
                pred = dataset_predictor(net, dict(ck, baseline=float(s.baseline)), rescale.intrinsics(s.K), mode, True,
                                      torch.device("cpu"))
            images = [rescale.image(s.left)] + ([rescale.image(s.right)] if image_views(mode) == 2 else [])
            p = pred.predict(*images)
            C = p.pose_cov
            if p.pnp is None or C is None or not np.all(np.isfinite(C)) or not np.all(np.isfinite(p.R)):
                continue
            e = pose_error_vector(p.R, p.t, s.R, s.t)
            d2 = float(e @ np.linalg.solve(C, e))
            d2_all.append(d2)
            if p.valid:
                d2_valid.append(d2)
            sig_rot.append(np.degrees(np.sqrt(np.trace(C[:3, :3]))))
            sig_t.append(1000 * np.sqrt(np.trace(C[3:, 3:])))
            err_rot.append(np.degrees(np.linalg.norm(e[:3])))
            err_t.append(1000 * np.linalg.norm(e[3:]))
        label = system_label(mode, ck["model_config"].get("backbone", "resnet18")) + variant
        rows.append((label, len(idx), coverage(d2_all), coverage(d2_valid), sig_rot, sig_t, err_rot, err_t))
    print(machine_line())
    print(f"# {obj}, texture {texture}, {len(idx)} frames of {root}; weights {args.checkpoint}")
    print("| system | frames | with cov | in 50 % ellipsoid | in 95 % ellipsoid | k (all) | valid poses | in 95 % (valid) "
          "| k (valid) | median predicted sigma rot deg / t mm | median real error rot deg / t mm |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for label, n, c, cv, sr, st, er, et in rows:
        med = lambda v: f"{np.median(v):.2f}" if v else "-"  # noqa: E731
        print(f"| {label} | {n} | {c['n']} | {100 * c['in50']:.0f} % | {100 * c['in95']:.0f} % | {c['k']:.1f} | "
              f"{cv['n']} | {100 * cv['in95']:.0f} % | {cv['k']:.1f} | {med(sr)} / {med(st)} | {med(er)} / {med(et)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
