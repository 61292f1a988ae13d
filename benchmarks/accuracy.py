"""Accuracy benchmark: the synthetic leave-one-texture-out protocol for the four systems, one recipe.

For each object and held-out texture it synthesises a set like the demo's (configs/demo.yaml: every
training frame its own table, placement and light; the held-out texture in two 15-frame sequences, never
trained on), trains Mono-18 (whose network Parallel-18 runs on left and right views; ``--parallel-weights own``
trains Parallel-18 its own on both views instead), Stereo-18 and
Stereo-34 with the demo's recipe -- the CPU-sized variants (width 0.25, output stride 16; ResNet34 layers
for St-34), the same optimiser steps, crops and augmentation for all four, so the comparison is fair; the stereo
networks start from a single-view network of their backbone trained on both cameras' images and then train
``mvpvnet.demo.STEREO_STAGE`` on the pairs, as ``python -m mvpvnet.demo --system stereo18`` does --
evaluates each on the held-out texture and prints the thesis's summary layout beside the published rows.
The full tables go to ``<out>/report.md`` and the raw numbers to ``<out>/accuracy.json``.

    python benchmarks/accuracy.py --objects mug_0 bottle_0 --textures 0 4 --steps 800
    python benchmarks/accuracy.py --gpu-timing     # s/epoch of the thesis networks at 1280x720
    python benchmarks/accuracy.py --collect runs/bench_a runs/bench_b   # one table from runs made in pieces

Budgets are in optimiser steps, so the numbers do not depend on the machine's speed (``--steps N``: N for each
single-view network, N / 2 for a stereo network's second stage, the demo's 3200 : 1600).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SYSTEMS = {  # label -> (config file for --gpu-timing, system, backbone, modes to evaluate)
    "Mono": ("mono18.yaml", "mono", "resnet18", ["mono"]),
    "Pr-18": ("parallel18.yaml", "parallel", "resnet18", ["parallel"]),
    "St-18": ("stereo18.yaml", "stereo", "resnet18", ["stereo"]),
    "St-34": ("stereo34.yaml", "stereo", "resnet34", ["stereo"]),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", nargs="+", default=["mug_0", "bottle_0"])
    p.add_argument("--textures", nargs="+", type=int, default=[0, 4], help="held-out textures (one model each)")
    p.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per model (default: the demo's)")
    p.add_argument("--train-poses", type=int, default=None,
                   help="one-frame sequences per training texture (default: the demo's)")
    p.add_argument("--parallel-weights", choices=["mono", "own"], default="mono",
                   help="Pr-18 runs Mono's network on both views (mono, the thesis's Parallel) or trains its "
                        "own on left and right views (own)")
    p.add_argument("--test-samples", type=int, default=30, help="frames evaluated per held-out texture")
    p.add_argument("--data", default=str(ROOT / "data" / "bench"))
    p.add_argument("--out", default=str(ROOT / "runs" / "bench"))
    p.add_argument("--gpu-timing", action="store_true", help="only time one epoch at full resolution")
    p.add_argument("--collect", nargs="+", metavar="OUT",
                   help="only print the table of earlier runs' <OUT>/accuracy.json files (later files win)")
    p.add_argument("--batch-size", type=int, default=8, help="--gpu-timing only")
    return p.parse_args(argv)


def gpu_timing(args) -> int:
    """s/epoch at TOD's full resolution for each system (meant for a machine with a GPU)."""
    import torch
    from mvpvnet.config import load_config
    from mvpvnet.data.synth import generate
    from mvpvnet.train.trainer import train
    root = Path(args.data) / "full"
    generate(root, objects=["mug_0"], textures=[0, 1], poses=1, frames=24, scale=1.0, seed=0, progress=False)
    print(f"device: {torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'cpu'}")
    for label in args.systems:
        cfg_file = SYSTEMS[label][0]
        cfg = load_config(ROOT / "configs" / cfg_file, [f"data.root={root}", "data.object=mug_0", "data.test_texture=1",
                                                       "train.epochs=2", "model.pretrained=null", "data.val_fraction=0", "train.val_every=100",
                                                       f"train.out_dir={args.out}/timing", f"name={label}",
                                                       f"train.batch_size={args.batch_size}"])
        t0 = time.time()
        res = train(cfg)[0]
        total = time.time() - t0
        ck = torch.load(res.last_checkpoint, weights_only=False)
        print(f"{label}: {total / 2:.1f} s/epoch over {ck['global_step'] // 2} steps of {args.batch_size} "
              f"at 1280x720 (first epoch includes warm-up)")
    return 0


COLLECT_ORDER = ("Mono", "Pr-18", "St-18", "St-34")


def collect(outs) -> int:
    """One table (thesis layout: per object, each system's mean over the held-out textures, beside the
    published rows) from the accuracy.json files of runs made in pieces."""
    from mvpvnet.eval.published import published_value
    from mvpvnet.systems import THESIS_LABELS
    records = {}
    for out in outs:
        path = Path(out) / "accuracy.json"
        try:
            rows = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"{path}: cannot be read ({e})")
        for r in rows:
            records[(r["object"], r["system"], int(r["texture"]))] = r
    objects = sorted({k[0] for k in records})
    published = dict(zip(COLLECT_ORDER, THESIS_LABELS))

    def pct(v):
        return "-" if v is None else f"{100 * v:.1f}"

    print("| object | system | held-out textures | AUC % | <2cm % | MAE mm | Mask AP70 L | kp px (median) | failed |"
          " training s | published AUC / <2cm / MAE (real TOD) |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for obj in objects:
        for system in COLLECT_ORDER:
            rs = [records[k] for k in sorted(records) if k[0] == obj and k[1] == system]
            # one row per held-out texture, then their mean where there are several
            for group in [[r] for r in rs] + ([rs] if len(rs) > 1 else []):
                def mean(key):
                    vals = [r[key] for r in group if r.get(key) is not None]
                    return sum(vals) / len(vals) if vals else None
                mae, ap, kp = mean("mae_m"), mean("mask_ap70_left"), mean("kp_px_median_left")
                pub = [published_value(published[system], m, obj) for m in ("AUC", "<2cm", "MAE")]
                textures = f"T{group[0]['texture']}" if len(group) == 1 else "mean of " + ", ".join(
                    f"T{r['texture']}" for r in group)
                cells = [obj, group[0]["label"], textures, pct(mean("auc")), pct(mean("lt_2cm")),
                         "-" if mae is None else f"{1000 * mae:.1f}", "-" if ap is None else f"{ap:.2f}",
                         "-" if kp is None else f"{kp:.1f}",
                         f"{sum(r['n_failed'] for r in group)} of {sum(r['n'] for r in group)}",
                         f"{mean('train_s'):.0f}",
                         " / ".join("-" if v is None else f"{v:g}" for v in pub) if len(group) > 1 or len(rs) == 1 else ""]
                print("| " + " | ".join(cells) + " |")
    return 0


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.gpu_timing:
        return gpu_timing(args)
    if args.collect:
        return collect(args.collect)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine import machine_line
    from mvpvnet.config import load_config
    from mvpvnet.demo import OBJECT_KEYPOINTS, STEREO_STAGE, synthesize
    from mvpvnet.eval.run import evaluate_checkpoint
    from mvpvnet.eval.tables import summary_table, write_report
    from mvpvnet.train.trainer import train
    print(machine_line())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, records = {}, []
    for obj in args.objects:
        for tex in args.textures:
            root = Path(args.data) / f"{obj}_T{tex}"
            base = [f"data.root={root}", f"data.object={obj}", f"data.test_texture={tex}", f"synth.objects=[{obj}]",
                    f"train.out_dir={out}"] + ([f"train.max_steps={args.steps}"] if args.steps else []) + \
                   ([f"synth.poses={args.train_poses}"] if args.train_poses else []) + \
                   ([f"data.keypoints={OBJECT_KEYPOINTS[obj]}"] if obj in OBJECT_KEYPOINTS else [])
            t0 = time.time()
            synthesize(load_config(ROOT / "configs" / "demo.yaml", base))
            print(f"{obj} T{tex}: data in {time.time() - t0:.0f} s", flush=True)
            trained = {}  # label -> (TrainResult, seconds): Pr-18 may reuse Mono's network

            def fit(source, overrides, start=None):
                """Train ``source``'s network once (the stereo ones from their single-view start)."""
                if source not in trained:
                    name = f"{source.replace('-', '').lower()}_{obj}_T{tex}"
                    extra = [] if start is None else [f"model.pretrained={trained[start][0].best_checkpoint}"]
                    cfg = load_config(ROOT / "configs" / "demo.yaml", base + overrides + extra + [f"name={name}"])
                    t0 = time.time()
                    res = train(cfg)[0]
                    trained[source] = (res, time.time() - t0 + (trained[start][1] if start else 0.0))
                return trained[source]

            for label in args.systems:
                _, system, backbone, modes = SYSTEMS[label]
                reuse = label == "Pr-18" and args.parallel_weights == "mono"
                source = "Mono" if reuse else label
                if system == "stereo":  # the demo's recipe: the single-view network first, then the pairs
                    start = f"views-{backbone}"
                    fit(start, ["system=parallel", f"model.backbone={backbone}"])
                    steps = [f"train.max_steps={max(1, args.steps // 2)}"] if args.steps else []  # the recipe's 2 : 1
                    res, train_s = fit(source, ["system=stereo", f"model.backbone={backbone}", *STEREO_STAGE, *steps],
                                       start)
                else:
                    res, train_s = fit(source, [f"system={'mono' if reuse else system}", f"model.backbone={backbone}"])
                rep = evaluate_checkpoint(res.best_checkpoint, root, object_name=obj, textures=[tex], modes=modes,
                                          out_dir=res.run_dir / f"eval_{modes[0]}", max_samples=args.test_samples,
                                          overlays=2, progress=False)
                for (o, _sys, t), summary in rep.summary_objects.items():
                    results[(o, label, t)] = summary
                avg = rep.summaries[modes[0]]["average"]
                records.append({"object": obj, "texture": tex, "system": label, "label": rep.labels[modes[0]],
                                "weights": source, "train_s": train_s, "steps": res.steps_done, **avg})
                mae = "-" if avg["mae_m"] is None else f"{1000 * avg['mae_m']:.1f} mm"  # None: every frame failed
                print(f"{obj} T{tex} {rep.labels[modes[0]]}: MAE {mae}, <2cm {_fmt(avg['lt_2cm'], '.2f')}, "
                      f"AUC {_fmt(avg['auc'], '.3f')}, AP70 {_fmt(avg['mask_ap70_left'], '.2f')}, kp px "
                      f"{_fmt(avg['kp_px_median_left'], '.1f')}, failed {avg['n_failed']}/{avg['n']}, "
                      f"{source}'s network trained {train_s:.0f} s ({res.steps_done} steps)", flush=True)
                (out / "accuracy.json").write_text(json.dumps(records, indent=1, default=float))
    paths = write_report(out, results, title="mvpvnet synthetic leave-one-texture-out benchmark (CPU-sized networks)")
    print()
    print(summary_table(results))
    print()
    print("| system | object | mean training time per model [s] | steps |")
    print("|---|---|---|---|")
    for label in args.systems:
        for obj in args.objects:
            rs = [r for r in records if r["system"] == label and r["object"] == obj]
            print(f"| {rs[0]['label']} | {obj} | {sum(r['train_s'] for r in rs) / len(rs):.0f} | "
                  f"{sum(r['steps'] for r in rs) / len(rs):.0f} |")
    mono = [r["mae_m"] for r in records if r["system"] == "Mono" and r["mae_m"] is not None]
    par = [r["mae_m"] for r in records if r["system"] == "Pr-18" and r["mae_m"] is not None]
    if mono and par:
        m, p = sum(mono) / len(mono), sum(par) / len(par)
        print(f"\nmean MAE Mono {1000 * m:.1f} mm, Pr-18 {1000 * p:.1f} mm: {m / p:.1f}x lower with both views "
              f"(goal: Pr-18 AUC >= 80 %, MAE <= 15 mm)")
    print(f"tables: {paths.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
