"""What a third camera does to Parallel: the same weights on the pair and on a trinocular rig.

Renders (once, cached under ``--data``) the held-out texture with ``rig="trinocular"`` -- the demo's
pair plus a camera 0.08 m above the left one -- then evaluates the checkpoint's mono network as Mono,
as Parallel on the pair and as Parallel on all three cameras (``evaluate_checkpoint(cameras="all")``),
over the same frames, and prints one row per system. Metrics are on the left camera; Mask AP70 per camera.

    python benchmarks/third_camera.py runs/demo/best.pt --data data/demo_trinocular
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", default="data/demo_trinocular", help="trinocular test set (rendered when missing)")
    p.add_argument("--texture", type=int, default=None, help="texture (default: the checkpoint's held-out one)")
    p.add_argument("--poses", type=int, default=2, help="pose sequences to render")
    p.add_argument("--frames", type=int, default=15, help="frames per sequence")
    p.add_argument("--scale", type=float, default=None, help="image scale (default: the checkpoint's synth.scale)")
    p.add_argument("--seed", type=int, default=None, help="synthesis seed (default: the checkpoint's)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=None, help="evaluation folder (default: <data>/eval_<checkpoint stem>)")
    return p.parse_args(argv)


def _fmt(x, scale=1.0, digits=1):
    return "-" if x is None else f"{scale * x:.{digits}f}"


def main(argv=None) -> int:
    args = parse_args(argv)
    from mvpvnet.checkpoint import load
    from mvpvnet.data.synth import generate
    from mvpvnet.eval.run import evaluate_checkpoint
    ck = load(args.checkpoint)
    cfg = ck.get("config", {})
    obj = ck.get("object_name") or cfg.get("data", {}).get("object")
    texture = args.texture if args.texture is not None else int(ck["test_texture"])
    scale = args.scale if args.scale is not None else float(cfg.get("synth", {}).get("scale", 0.5))
    seed = args.seed if args.seed is not None else int(cfg.get("seed", 0))
    t0 = time.time()
    generate(args.data, objects=[obj], textures=[texture], poses=args.poses, frames=args.frames, scale=scale,
             seed=seed, rig="trinocular", workers=args.workers,
             texture_per_pose=bool(cfg.get("synth", {}).get("texture_per_pose", False)))
    synth_s = time.time() - t0
    out = Path(args.out or Path(args.data) / f"eval_{Path(args.checkpoint).stem}")
    rows = []
    for cameras, modes in (("pair", ["mono", "parallel"]), ("all", ["parallel"])):
        rep = evaluate_checkpoint(args.checkpoint, args.data, object_name=obj, textures=[texture], modes=modes,
                                  out_dir=out / cameras, overlays=0, cameras=cameras)
        for m in modes:
            a = rep.summaries[m]["average"]
            aps = [a.get("mask_ap70_left")] + ([a.get("mask_ap70_right")] if m == "parallel" else [])
            aps += list(a.get("mask_ap70_extra") or [])
            rows.append((rep.labels[m], len(aps), a, aps))
    print(machine_line())
    print(f"# {obj}, texture {texture}, {args.poses} x {args.frames} frames at scale {scale}; "
          f"synthesis {synth_s:.0f} s; weights {args.checkpoint}")
    print("| system | cameras | AUC % | <2cm % | MAE mm (kept frames) | failed | Mask AP70 per camera | "
          "kp px L med |")
    print("|---|---:|---:|---:|---:|---:|---|---:|")
    for label, n_cam, a, aps in rows:
        print(f"| {label} | {n_cam} | {_fmt(a['auc'], 100)} | {_fmt(a['lt_2cm'], 100)} | {_fmt(a['mae_m'], 1000)} | "
              f"{a['n_failed']} of {a['n']} | {' / '.join(_fmt(v, 1, 2) for v in aps)} | "
              f"{_fmt(a.get('kp_px_median_left'))} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
