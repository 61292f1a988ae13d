"""``mvpvnet-eval``: every metric of thesis §4.2 for a trained checkpoint, per held-out texture and averaged.

    mvpvnet-eval --checkpoint runs/parallel18/best.pt --data /data/tod
    mvpvnet-eval --checkpoint runs/mono18/best.pt --mode mono --mode parallel --textures 3 4
"""
from __future__ import annotations

import argparse
import sys

from ..systems import SYSTEMS
from ._errors import run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mvpvnet-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="checkpoint written by mvpvnet-train (best.pt / last.pt)")
    p.add_argument("--data", help="dataset root (default: the one the checkpoint was trained on)")
    p.add_argument("--object", help="object name (default: the checkpoint's)")
    p.add_argument("--model-path", help="object .obj (default: <data>/objects/<object>.obj)")
    p.add_argument("--mode", action="append", choices=list(SYSTEMS),
                   help="system(s) to evaluate the weights as (repeatable; default: all the network supports)")
    p.add_argument("--textures", nargs="+", default=None,
                   help="textures to test on, or 'all' (default: the checkpoint's held-out texture)")
    p.add_argument("--out", help="output folder (default: <checkpoint dir>/eval)")
    p.add_argument("--max-samples", type=int, default=None, help="at most this many frames per texture")
    p.add_argument("--overlays", type=int, default=4, help="frames drawn as overlay PNGs")
    p.add_argument("--no-priors", action="store_true", help="switch off the single-object priors (§3.4)")
    p.add_argument("--device", default=None, help="cpu | cuda | cuda:N (default: cuda when available)")
    p.add_argument("--cameras", choices=["pair", "all"], default="pair",
                   help="all: run parallel on every camera of the data's rig (rig.json, e.g. mvpvnet-synth --rig "
                        "trinocular); metrics stay on the left camera (default: pair)")
    p.add_argument("--voting-backend", choices=["auto", "torch", "cpp"], default="auto",
                   help="RANSAC voting in plain PyTorch (any device) or by the extension's CPU kernels (cpp: "
                        "several times faster on a CPU; CPU only); auto: cpp on the CPU, torch elsewhere "
                        "(default: auto)")
    p.add_argument("--crop", nargs=2, metavar=("gt", "WxH"), default=None,
                   help="oracle protocol: crop every view to WxH stored px around its projected ground-truth object "
                        "centre first, as KeyPose (180x120 at its scale) and KVN (224x126) evaluate; labelled so")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("mvpvnet-eval", lambda: _main(args), args.debug)


def _main(args) -> int:
    from ..eval.run import evaluate_checkpoint
    textures = args.textures
    if textures is not None:
        if textures == ["all"]:
            from ..eval.run import load_checkpoint
            from ..data.tod import TODDataset
            ck = load_checkpoint(args.checkpoint)
            data_cfg = (ck.get("config") or {}).get("data") or {}
            root = args.data or data_cfg.get("root")
            obj = args.object or ck.get("object_name") or data_cfg.get("object")
            if root is None or obj is None:
                raise ValueError("--data and --object: not given and not recorded in the checkpoint")
            textures = TODDataset(root, obj, model_path=args.model_path).textures
        else:
            try:
                textures = [int(t) for t in textures]
            except ValueError:
                raise ValueError(f"--textures must be integers or 'all', got {args.textures}") from None
    if args.max_samples is not None and args.max_samples < 1:
        raise ValueError(f"--max-samples: expected >= 1, got {args.max_samples}")
    if args.overlays < 0:
        raise ValueError(f"--overlays: expected >= 0, got {args.overlays}")
    crop = None
    if args.crop is not None:
        if args.crop[0] != "gt":
            raise ValueError(f"--crop: the only crop is 'gt' (around the ground-truth centre), got {args.crop[0]!r}")
        from ..eval.crops import parse_crop
        crop = parse_crop(args.crop[1])
    if args.device is not None:
        from ..devices import check_device
        check_device(args.device, "--device")
    rep = evaluate_checkpoint(args.checkpoint, args.data, object_name=args.object, textures=textures,
                              modes=args.mode, out_dir=args.out, priors=not args.no_priors,
                              max_samples=args.max_samples, overlays=args.overlays, device=args.device,
                              model_path=args.model_path, cameras=args.cameras, voting_backend=args.voting_backend,
                              crop=crop)
    print(rep.files["summary_md"].read_text())
    print(f"outputs in {rep.out_dir}: summary.json, summary.md, report.md, summary.csv, per_sample.csv, bop/, "
          f"accuracy_curve.png, overlays/ ({len(rep.files.get('overlays', []))} PNGs)")
    return 0

if __name__ == "__main__":
    sys.exit(main())
