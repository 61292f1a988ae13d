"""``mvpvnet-export``: a checkpoint's network as TorchScript or ONNX (the network only: voting and PnP
stay in the package; ``mvpvnet-predict --checkpoint net.ts`` or ``Predictor`` run it).

    mvpvnet-export --checkpoint runs/stereo18/best.pt --format torchscript --out net.ts
    mvpvnet-export --checkpoint runs/stereo18/best.pt --format onnx --out net.onnx     # needs the onnx package
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._errors import printable, run


# the library's parameter names -> this tool's flags, for its error messages
FLAGS = {"checkpoint": "--checkpoint", "fmt": "--format", "out": "--out", "path": "--out", "overwrite": "--overwrite"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mvpvnet-export", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--checkpoint", required=True, help="checkpoint written by mvpvnet-train")
    p.add_argument("--format", choices=["torchscript", "onnx"], default="torchscript", help="default torchscript")
    p.add_argument("--out", required=True, help="output file (net.ts / net.onnx)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("mvpvnet-export", lambda: _main(args), args.debug, FLAGS)


def _main(args) -> int:
    from ..predict.export import export_checkpoint
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ValueError(f"--out: {out} exists; pass --overwrite to replace it")
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder; give a file name (net.ts / net.onnx)")
    path = export_checkpoint(args.checkpoint, out, args.format, opset=args.opset)
    print(f"wrote {printable(path)} ({args.format}, network only: priors, voting and PnP run in mvpvnet.Predictor)")
    return 0

if __name__ == "__main__":
    sys.exit(main())
