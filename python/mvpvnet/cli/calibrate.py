"""``mvpvnet-calibrate``: fit how far to trust a checkpoint's poses on frames it was never shown.

    mvpvnet-synth data/calib --objects bottle_0 --textures 0 --poses 30 --frames 2 --seed 7 --texture-per-pose
    mvpvnet-calibrate --checkpoint runs/demo/best.pt --data data/calib --out runs/demo/calibrated.pt

Per system, on frames with known poses that are neither training nor test frames, it fits the frame
confidence (``PosePrediction.confidence``: the probability that the pose is within 2 cm), the plausibility
(that it is within 5 cm) a valid pose needs (so that valid poses more than 5 cm off stay rare, none 10 cm off) and the factor on the pose
covariance, and writes the checkpoint with them to ``--out`` (docs/inference.md, "Confidence").
"""
from __future__ import annotations

import argparse
import sys

from ..systems import SYSTEMS
from ._errors import run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mvpvnet-calibrate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="checkpoint written by mvpvnet-train")
    p.add_argument("--data", required=True, help="TOD-layout root of calibration frames (not the training data)")
    p.add_argument("--out", required=True, help="the calibrated checkpoint to write")
    p.add_argument("--object", help="object name (default: the checkpoint's)")
    p.add_argument("--model-path", help="object .obj (default: <data>/objects/<object>.obj)")
    p.add_argument("--textures", nargs="+", type=int, default=None, help="textures to use (default: all)")
    p.add_argument("--mode", action="append", choices=list(SYSTEMS),
                   help="system(s) to calibrate (repeatable; default: all the network supports)")
    p.add_argument("--max-samples", type=int, default=None, help="at most this many frames")
    p.add_argument("--overwrite", action="store_true", help="replace --out when it exists")
    p.add_argument("--device", default=None, help="cpu | cuda | cuda:N (default: cpu)")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("mvpvnet-calibrate", lambda: _main(args), args.debug,
               {"data_root": "--data", "out": "--out", "textures": "--textures", "modes": "--mode"})


def _main(args) -> int:
    from ..eval.calibrate import calibrate_checkpoint
    from ..eval.calibration import coverage
    if args.max_samples is not None and args.max_samples < 1:
        raise ValueError(f"--max-samples: expected an integer >= 1, got {args.max_samples}")
    fitted = calibrate_checkpoint(args.checkpoint, args.data, out=args.out, textures=args.textures, modes=args.mode,
                                  object_name=args.object, model_path=args.model_path, max_samples=args.max_samples,
                                  overwrite=args.overwrite, device=args.device)
    print("| system | frames | valid | valid < 2 cm | least plausibility | pose_cov factor (views used: factor) "
          "| 95 % ellipsoid before |")
    print("|---|---:|---:|---:|---:|---|---:|")
    for mode, (cal, o) in fitted.items():
        v = o.valid
        scales = ", ".join(f"{k}: {s:.3g}" for k, s in sorted(cal.pose_cov_scale.items()))
        cov = coverage(o.d2[v])
        print(f"| {mode} | {len(v)} | {int(v.sum())} | {int((o.error_m[v] < cal.right_m).sum())} | "
              f"{cal.min_plausibility:.2f} | {scales} | {100 * cov['in95']:.0f} % |")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
