"""A checkpoint on scenes it was never shown: N fresh held-out sequences, synthesised with a seed no
training used, one row per system.

Renders (once, cached under ``--data``) ``--sequences`` pose sequences of ``--frames`` frames of the
checkpoint's held-out texture, each sequence a new instance of the texture family, a new placement,
light and camera path (``texture_per_pose``), at the checkpoint's image scale; evaluates the checkpoint
as every system it supports on them and prints frames with a pose, AUC, < 2 cm, MAE, Mask AP70 left /
right, the voted keypoints' median pixel error per view, poses called valid but more than 50 / 100 mm
off, and, for the multi-view systems, frames that Mono solves and they do not.

    python benchmarks/fresh_scenes.py runs/demo/best.pt --seed 978
    python benchmarks/fresh_scenes.py runs/demo/best.pt --seed 5151 --sequences 10 --frames 3
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--seed", type=int, default=978, help="synthesis seed of the fresh scenes (default 978)")
    p.add_argument("--sequences", type=int, default=10, help="pose sequences (default 10)")
    p.add_argument("--frames", type=int, default=3, help="frames per sequence (default 3)")
    p.add_argument("--data", default=None, help="where the scenes are rendered (default data/fresh_<object>_s<seed>)")
    p.add_argument("--texture", type=int, default=None, help="texture (default: the checkpoint's held-out one)")
    p.add_argument("--mode", action="append", default=None, help="systems (default: all the network supports)")
    p.add_argument("--voting-backend", default="auto", choices=["auto", "torch", "cpp"])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--scene", default="plain", choices=["plain", "tod"],
                   help="the generator's scenes (docs/synthetic.md; default plain)")
    p.add_argument("--out", default=None, help="evaluation folder (default: <data>/eval_<checkpoint stem>)")
    return p.parse_args(argv)


def _fmt(x, scale=1.0, digits=1):
    return "-" if x is None else f"{scale * x:.{digits}f}"


def render_fresh_scenes(checkpoint, *, seed: int, sequences: int, frames: int, data=None, texture=None, workers=2,
                        progress=True, scene: str = "plain") -> dict:
    """Render (once, cached) the fresh held-out scenes of ``checkpoint``: dict of object, texture, scale, data
    folder, synthesis seconds."""
    from mvpvnet.checkpoint import load
    from mvpvnet.data.synth import generate
    ck = load(checkpoint)
    cfg = ck.get("config") or {}
    if int(cfg.get("seed", 0)) == int(seed):
        raise ValueError(f"seed: {seed} is the checkpoint's training seed; fresh scenes need another one")
    obj = ck.get("object_name") or cfg.get("data", {}).get("object")
    tex = int(ck["test_texture"]) if texture is None else int(texture)
    scale = float(cfg.get("synth", {}).get("scale", 0.5))
    data = Path(data or f"data/fresh_{obj}_s{seed}" + ("" if scene == "plain" else f"_{scene}"))
    t0 = time.time()
    generate(data, objects=[obj], textures=[tex], poses=sequences, frames=frames, scale=scale, seed=seed,
             texture_per_pose=True, workers=workers, progress=progress, scene=scene)
    return dict(object=obj, texture=tex, scale=scale, data=data, synth_s=time.time() - t0)


def fresh_scenes(checkpoint, *, seed: int, sequences: int, frames: int, data=None, texture=None, modes=None,
                 voting_backend="auto", workers=2, out=None, progress=True, scene="plain") -> tuple[list, dict]:
    """Render the fresh scenes and evaluate; returns (rows, info): one dict per system."""
    from mvpvnet.eval.run import evaluate_checkpoint
    scenes = render_fresh_scenes(checkpoint, seed=seed, sequences=sequences, frames=frames, data=data,
                                 texture=texture, workers=workers, progress=progress, scene=scene)
    obj, tex, scale, data, synth_s = (scenes[k] for k in ("object", "texture", "scale", "data", "synth_s"))
    rep = evaluate_checkpoint(checkpoint, data, object_name=obj, textures=[tex], modes=modes, overlays=4,
                              out_dir=Path(out or data / f"eval_{Path(checkpoint).stem}"), progress=progress,
                              voting_backend=voting_backend)
    info = dict(object=obj, texture=tex, scale=scale, synth_s=synth_s, data=str(data), out=str(rep.out_dir))
    return report_rows(rep), info


def report_rows(rep) -> list:
    """One dict per system of an evaluation report (``evaluate_checkpoint``): frames with a pose, AUC, < 2 cm,
    MAE, Mask AP70 and mean mask IoU per view, voted keypoint error, valid poses far off, and the views used."""
    posed = {m: {(s.texture, s.pose, s.frame) for s in rep.samples[m] if s.record.detected} for m in rep.samples}
    rows = []
    for m, per in rep.summaries.items():
        a = per["average"]
        recs = [s.record for s in rep.samples[m]]
        valid_off = [r.mae_m for r in recs if r.detected]
        ious = [[getattr(r, f"mask_iou_{v}") for r in recs if getattr(r, f"mask_iou_{v}") is not None]
                for v in ("left", "right")]
        row = dict(system=m, label=rep.labels[m], n=a["n"], with_pose=len(posed[m]), auc=a["auc"], lt_2cm=a["lt_2cm"],
                   mae_m=a["mae_m"], ap70_left=a.get("mask_ap70_left"), ap70_right=a.get("mask_ap70_right"),
                   iou_left=float(np.mean(ious[0])) if ious[0] else None,
                   iou_right=float(np.mean(ious[1])) if ious[1] else None,
                   kp_left=a.get("kp_px_median_left"), kp_right=a.get("kp_px_median_right"),
                   valid_gt50=sum(e > 0.05 for e in valid_off), valid_gt100=sum(e > 0.10 for e in valid_off),
                   mono_only=len(posed["mono"] - posed[m]) if "mono" in posed and m != "mono" else None)
        by_views = {}
        for s in rep.samples[m]:
            if s.record.detected and len(s.views_used) > 1:
                by_views.setdefault(s.views_used, []).append(s.record.mae_m)
        row["by_views"] = {k: (len(v), float(np.median(v)), sum(e > 0.05 for e in v)) for k, v in by_views.items()}
        rows.append(row)
    return rows


def print_table(rows, info, args) -> None:
    print(machine_line())
    print(f"# {info['object']}, held-out texture {info['texture']}: {args.sequences} fresh sequences x {args.frames} "
          f"frames, seed {args.seed}, scale {info['scale']}; synthesis {info['synth_s']:.0f} s; {args.checkpoint}")
    print_rows(rows)
    print(f"files: {info['out']}")


def print_rows(rows) -> None:
    """The table of :func:`report_rows`, then the views each system's poses rest on."""
    print("| system | frames with a pose | AUC % | <2cm % | MAE mm | Mask AP70 L / R | mask IoU L / R (mean) | "
          "kp px median L / R | valid > 50 / > 100 mm | Mono solves, it does not |")
    print("|---|---:|---:|---:|---:|---|---|---|---:|---:|")
    for r in rows:
        print(f"| {r['label']} | {r['with_pose']} of {r['n']} | {_fmt(r['auc'], 100)} | {_fmt(r['lt_2cm'], 100)} | "
              f"{_fmt(r['mae_m'], 1000)} | {_fmt(r['ap70_left'], 1, 2)} / {_fmt(r['ap70_right'], 1, 2)} | "
              f"{_fmt(r['iou_left'], 1, 2)} / {_fmt(r['iou_right'], 1, 2)} | "
              f"{_fmt(r['kp_left'])} / {_fmt(r['kp_right'])} | {r['valid_gt50']} / {r['valid_gt100']} | "
              f"{'-' if r['mono_only'] is None else r['mono_only']} |")
    for r in rows:
        if r["by_views"]:
            print(f"\n{r['label']}: the views its poses rest on")
            print("| views used | frames | MAE median mm | > 50 mm |\n|---|---:|---:|---:|")
            for k, (n, med, far) in sorted(r["by_views"].items(), reverse=True):
                names = " + ".join(("left", "right", *(f"camera {v}" for v in range(2, len(k))))[v] for v in range(len(k)) if k[v])
                print(f"| {names} | {n} | {1000 * med:.0f} | {far} |")


def main(argv=None) -> int:
    args = parse_args(argv)
    rows, info = fresh_scenes(args.checkpoint, seed=args.seed, sequences=args.sequences, frames=args.frames,
                              data=args.data, texture=args.texture, modes=args.mode,
                              voting_backend=args.voting_backend, workers=args.workers, out=args.out,
                              scene=args.scene)
    print_table(rows, info, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
