"""Accuracy benchmark: the synthetic leave-one-texture-out protocol for the four systems.

For each object and held-out texture, trains Mono-18, Parallel-18 (the mono network trained on left and
right views), Stereo-18 and Stereo-34 on the other textures, evaluates each on the held-out texture
(Mono-18 on the left view; Pr-18 with the joint stereo PnP; St-18 / St-34 likewise) and prints the
thesis's summary layout (AUC, <2 cm, MAE per object) with the training time of every model. The full
tables go to ``<out>/report.md`` (mvpvnet.report layout) and the raw numbers to ``<out>/accuracy.json``.

    python benchmarks/accuracy.py --objects mug_0 heart_0 bottle_0 --textures 1 2 --minutes 1
    python benchmarks/accuracy.py --gpu-timing     # s/epoch at full resolution (1280x720), one epoch

Every model gets the same wall-clock budget (``--minutes``); the numbers are only comparable between
runs of equal budget on the same machine.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SYSTEMS = {  # label -> (config file, modes to evaluate)
    "Mono": ("mono18.yaml", ["mono"]),
    "Pr-18": ("parallel18.yaml", ["parallel"]),
    "St-18": ("stereo18.yaml", ["stereo"]),
    "St-34": ("stereo34.yaml", ["stereo"]),
}
SYSTEM_OF_MODE = {"mono": "Mono", "parallel": "Pr-18", "stereo": "St-18"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", nargs="+", default=["mug_0", "heart_0", "bottle_0"])
    p.add_argument("--textures", nargs="+", type=int, default=[1, 2], help="held-out textures (one model each)")
    p.add_argument("--train-textures", nargs="+", type=int, default=[0, 1, 2],
                   help="textures synthesised (the held-out ones must be among them)")
    p.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    p.add_argument("--poses", type=int, default=2)
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--scale", type=float, default=0.5, help="image scale of TOD's 1280x720 rig")
    p.add_argument("--crop", nargs=2, type=int, default=[128, 160], metavar=("H", "W"),
                   help="object-centred training crops (as configs/demo.yaml); 0 0 = whole images")
    p.add_argument("--minutes", type=float, default=1.0, help="training wall time per model")
    p.add_argument("--epochs", type=int, default=150, help="epoch cap (the time budget usually ends first)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--test-samples", type=int, default=30, help="frames evaluated per held-out texture")
    p.add_argument("--data", default=str(ROOT / "data" / "bench"))
    p.add_argument("--out", default=str(ROOT / "runs" / "bench"))
    p.add_argument("--gpu-timing", action="store_true", help="only time one epoch at full resolution")
    return p.parse_args(argv)


def gpu_timing(args) -> int:
    """s/epoch at TOD's full resolution for each system (meant for a machine with a GPU)."""
    import torch
    from mvpvnet.config import load_config
    from mvpvnet.data.synth import generate
    from mvpvnet.train import train
    root = Path(args.data) / "full"
    generate(root, objects=["mug_0"], textures=[0, 1], poses=1, frames=24, scale=1.0, seed=0, progress=False)
    print(f"device: {torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'cpu'}")
    for label in args.systems:
        cfg_file, _ = SYSTEMS[label]
        cfg = load_config(ROOT / "configs" / cfg_file, [f"data.root={root}", "data.object=mug_0", "data.test_texture=1",
                                                       "train.epochs=2", "data.val_fraction=0", "train.val_every=100",
                                                       f"train.out_dir={args.out}/timing", f"name={label}",
                                                       f"train.batch_size={args.batch_size}"])
        t0 = time.time()
        res = train(cfg)[0]
        total = time.time() - t0
        ck = torch.load(res.last_checkpoint, weights_only=False)
        print(f"{label}: {total / 2:.1f} s/epoch over {ck['global_step'] // 2} steps of {args.batch_size} "
              f"at 1280x720 (first epoch includes warm-up)")
    return 0


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.gpu_timing:
        return gpu_timing(args)
    import torch
    from mvpvnet.config import load_config
    from mvpvnet.data.synth import generate
    from mvpvnet.eval.run import evaluate_checkpoint
    from mvpvnet.eval.tables import summary_table, write_report
    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    missing = [t for t in args.textures if t not in args.train_textures]
    if missing:
        print(f"--textures {missing} must be among --train-textures", file=sys.stderr)
        return 2
    generate(args.data, objects=args.objects, textures=args.train_textures, poses=args.poses, frames=args.frames,
             scale=args.scale, seed=0)
    results, records = {}, []
    for obj in args.objects:
        for tex in args.textures:
            for label in args.systems:
                cfg_file, modes = SYSTEMS[label]
                name = f"{label.replace('-', '').lower()}_{obj}_T{tex}"
                cfg = load_config(ROOT / "configs" / cfg_file, [
                    f"data.root={args.data}", f"data.object={obj}", f"data.test_texture={tex}", f"name={name}",
                    f"train.out_dir={out}", f"train.epochs={args.epochs}", f"train.max_minutes={args.minutes}",
                    f"train.batch_size={args.batch_size}", "train.overwrite=true", "train.val_every=1000", "data.max_val_samples=12",
                    "augment.rotation_deg=15.0" if label in ("Mono", "Pr-18") else "augment.rotation_deg=0.0",
                    f"augment.crop_px={list(args.crop) if args.crop[0] > 0 else None}"])
                from mvpvnet.train import train
                t0 = time.time()
                res = train(cfg)[0]
                train_s = time.time() - t0
                rep = evaluate_checkpoint(res.best_checkpoint, args.data, object_name=obj, textures=[tex], modes=modes,
                                          out_dir=res.run_dir / "eval", max_samples=args.test_samples, overlays=2,
                                          progress=False)
                for (o, _sys, t), summary in rep.summary_objects.items():
                    results[(o, label, t)] = summary
                avg = rep.summaries[modes[0]]["average"]
                records.append({"object": obj, "texture": tex, "system": label, "train_s": train_s,
                                "steps": res.steps_done, "epochs": res.epochs_done, **avg})
                mae = "-" if avg["mae_m"] is None else f"{1000 * avg['mae_m']:.1f} mm"  # None: every frame failed
                print(f"{obj} T{tex} {label}: MAE {mae}, <2cm {_fmt(avg['lt_2cm'], '.2f')}, "
                      f"AUC {_fmt(avg['auc'], '.3f')}, failed {avg['n_failed']}/{avg['n']}, trained {train_s:.0f} s "
                      f"({res.steps_done} steps)", flush=True)
                (out / "accuracy.json").write_text(json.dumps(records, indent=1, default=float))
    paths = write_report(out, results, title="mvpvnet synthetic leave-one-texture-out benchmark")
    print()
    print(summary_table(results))
    print()
    print("| system | object | mean training time per model [s] | steps |")
    print("|---|---|---|---|")
    for label in args.systems:
        for obj in args.objects:
            rs = [r for r in records if r["system"] == label and r["object"] == obj]
            print(f"| {label} | {obj} | {sum(r['train_s'] for r in rs) / len(rs):.0f} | "
                  f"{sum(r['steps'] for r in rs) / len(rs):.0f} |")
    mono = [r["mae_m"] for r in records if r["system"] == "Mono" and r["mae_m"] is not None]
    par = [r["mae_m"] for r in records if r["system"] == "Pr-18" and r["mae_m"] is not None]
    if mono and par:
        m, p = sum(mono) / len(mono), sum(par) / len(par)
        print(f"\nmean MAE Mono {1000 * m:.1f} mm, Pr-18 {1000 * p:.1f} mm: {m / p:.1f}x lower with both views "
              f"(targets: >= 9x and < 10 mm)")
    print(f"tables: {paths.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
