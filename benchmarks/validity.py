"""Does ``valid`` mean right? A checkpoint on fresh held-out scenes and on garbage made from them.

Renders (once, cached, as ``fresh_scenes.py``) ``--sequences`` x ``--frames`` fresh frames of the
checkpoint's held-out texture with a seed no training used, and prints per system:

- on the frames: poses called valid, of them within 2 cm, within 5 cm, more than 50 / 100 mm off, and
  the frames solved but refused (right but called invalid, at 2 cm and 5 cm): the confusion of valid
  against right (errors are ADD(-S) of the network's keypoints); with a calibrated checkpoint
  (``mvpvnet-calibrate``) the confidence's AUROC for "within 2 cm" over the frames with a pose (a refused
  one has confidence 0) and its reliability table, and the share of valid poses' errors inside the 50 % and
  95 % ellipsoids of ``pose_cov``;
- on garbage made from the same scenes -- the table without its object (each frame re-rendered with the
  object taken away), the frames with a calibration whose focal length is twice the true one, and
  (Parallel) the left image paired with the right image of another frame -- the poses called valid
  (for the pairs, those that are not the left view's own pose: farther than 2 cm from Mono's pose on the
  same left image, or where Mono has none).

The validity rule is the checkpoint's, as ``Predictor.from_checkpoint`` builds it. ``--rule`` adds rows
with tests switched on or off for a checkpoint that does not record what they need: "depth" passes
``--depth-range`` (m), "outline" passes the hull points of the data's object model.

    python benchmarks/validity.py runs/demo/best.pt --seed 978
    python benchmarks/validity.py old.pt --seed 5151 --rule none --rule depth --rule depth+outline --depth-range 0.37 0.99
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fresh_scenes import render_fresh_scenes  # noqa: E402
from machine import machine_line  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--seed", type=int, default=978, help="synthesis seed of the fresh scenes (default 978)")
    p.add_argument("--sequences", type=int, default=10)
    p.add_argument("--frames", type=int, default=3)
    p.add_argument("--data", default=None, help="where the scenes are rendered (default data/fresh_<object>_s<seed>)")
    p.add_argument("--mode", action="append", default=None, help="systems (default mono and parallel)")
    p.add_argument("--rule", action="append", default=None,
                   help="'checkpoint' (default), 'none', 'depth', 'outline' or 'depth+outline'")
    p.add_argument("--depth-range", type=float, nargs=2, default=None, metavar=("NEAR", "FAR"),
                   help="training depths in m for --rule depth (default: the checkpoint's)")
    p.add_argument("--workers", type=int, default=2)
    return p.parse_args(argv)


def rule_kwargs(rule: str, ck: dict, model_vertices, depth_range) -> dict:
    """Predictor keyword arguments that set the depth and outline tests as ``rule`` says."""
    from mvpvnet.keypoints import hull_points
    if rule == "checkpoint":
        return {}
    parts = set() if rule == "none" else set(rule.split("+"))
    if not parts <= {"depth", "outline"}:
        raise ValueError(f"--rule: expected checkpoint, none, depth, outline or depth+outline, got {rule!r}")
    depth = depth_range or ck.get("depth_range_m")
    if "depth" in parts and depth is None:
        raise ValueError("--rule depth: the checkpoint records no depth_range_m; pass --depth-range NEAR FAR")
    return {"depth_range_m": tuple(depth) if "depth" in parts else None,
            "hull_points_3d": hull_points(model_vertices) if "outline" in parts else None}


def measure(checkpoint, dataset, scenes: dict, seed: int, mode: str, kwargs: dict, scale: float) -> dict:
    """``scale``: the checkpoint's image scale (stored images -> the network's)."""
    from mvpvnet.data.synth.generate import render_stereo_frame
    from mvpvnet.eval.calibration import auroc, coverage, frame_outcomes, reliability
    from mvpvnet.predict.predictor import Predictor
    pred = Predictor.from_checkpoint(checkpoint, mode=mode, **kwargs)
    K2 = pred.K.copy()
    K2[:, 0, 0] *= 2
    K2[:, 1, 1] *= 2
    long_focal = Predictor.from_checkpoint(checkpoint, mode=mode, K=K2 if mode != "mono" else K2[0], **kwargs)

    def run(p, left, right):
        return p.predict(left) if mode == "mono" else p.predict(left, right)

    n = len(dataset)
    samples = [dataset[i] for i in range(n)]
    o = frame_outcomes(pred, samples, bool(dataset.symmetric), scale)
    table_only, focal, other_pair = 0, 0, None
    for i, s in enumerate(samples):
        focal += run(long_focal, s.left, s.right).valid
        lab = dataset.label(i)
        f = render_stereo_frame(scenes["object"], scenes["texture"], int(dataset.entries[i][1]), int(s.frame),
                                scale=scenes["scale"], seed=seed, texture_per_pose=True, with_object=False)
        assert f.left.shape == s.left.shape and np.allclose(f.t, lab.t, atol=1e-3)  # the same scene
        table_only += run(pred, f.left, f.right).valid
    if mode == "parallel":  # valid poses that are not the left view's own (Mono's on the same image)
        other_pair = 0
        mono = Predictor.from_checkpoint(checkpoint, mode="mono", **kwargs)
        for i in range(n):
            s = samples[i]
            q = pred.predict(s.left, samples[(i + n // 2) % n].right)
            m = mono.predict(s.left)
            other_pair += bool(q.valid and not (m.valid and np.linalg.norm(q.t - m.t) < 0.02))
    err, refused = o.error_m[o.valid], o.error_m[~o.valid & o.posed]
    conf = np.where(o.valid, np.nan_to_num(o.confidence, nan=1.0), 0.0)  # no calibration: valid counts as 1
    right = o.error_m < 0.02
    return dict(n=n, valid=len(err), v2=int((err < 0.02).sum()), v5=int((err < 0.05).sum()),
                v50=int((err > 0.05).sum()), v100=int((err > 0.10).sum()), r2=int((refused < 0.02).sum()),
                r5=int((refused < 0.05).sum()), posed=int(o.posed.sum()), posed2=int(right[o.posed].sum()),
                table_only=table_only, focal=focal, other_pair=other_pair,
                auroc=auroc(conf[o.posed], right[o.posed]), cov=coverage(o.d2[o.valid]),
                reliability=reliability(conf[o.posed], right[o.posed]),
                calibrated=pred.calibration is not None)


def main(argv=None) -> int:
    args = parse_args(argv)
    from mvpvnet.checkpoint import image_scale, load
    from mvpvnet.data.tod import TODDataset
    scenes = render_fresh_scenes(args.checkpoint, seed=args.seed, sequences=args.sequences, frames=args.frames,
                                 data=args.data, workers=args.workers)
    ck = load(args.checkpoint)
    ds = TODDataset(scenes["data"], scenes["object"], textures=[scenes["texture"]])
    print(machine_line())
    print(f"# {scenes['object']}, held-out texture {scenes['texture']}: {args.sequences} fresh sequences x "
          f"{args.frames} frames, seed {args.seed}; {args.checkpoint}")
    print("| system | rule | valid | of them < 2 / < 5 cm | > 50 / > 100 mm | refused but < 2 / < 5 cm | "
          "kept of the posed frames < 2 cm | confidence AUROC (< 2 cm) | valid in 50 / 95 % ellipsoid | "
          "table only: valid | focal x2: valid | right of another frame: valid, not Mono's pose |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    curves = []
    for rule in args.rule or ["checkpoint"]:
        kwargs = rule_kwargs(rule, ck, ds.model.vertices, args.depth_range)
        for mode in args.mode or ["mono", "parallel"]:
            r = measure(args.checkpoint, ds, scenes, args.seed, mode, kwargs, image_scale(ck))
            n = r["n"]
            pair = "-" if r["other_pair"] is None else f"{r['other_pair']} of {n}"
            c = r["cov"]
            auc = f"{r['auroc']:.2f}" if r["calibrated"] and np.isfinite(r["auroc"]) else "-"
            print(f"| {mode} | {rule} | {r['valid']} of {n} | {r['v2']} / {r['v5']} | {r['v50']} / {r['v100']} | "
                  f"{r['r2']} / {r['r5']} | {r['v2']} of {r['posed2']} | {auc} | "
                  f"{100 * c['in50']:.0f} / {100 * c['in95']:.0f} % | {r['table_only']} of {n} | {r['focal']} of {n} | "
                  f"{pair} |", flush=True)
            if r["calibrated"]:
                curves.append((mode, rule, r["reliability"]))
    for mode, rule, bins in curves:
        print(f"\nreliability, {mode} ({rule}): frames with a pose, confidence 0 where refused")
        print("| confidence | frames | mean confidence | share < 2 cm |\n|---|---:|---:|---:|")
        for lo, hi, k, mc, share in bins:
            print(f"| {lo:.1f}-{hi:.1f} | {k} | {mc:.2f} | {share:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
