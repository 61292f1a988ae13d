"""``mvpvnet-train``: train one of the four systems with the thesis protocol.

    mvpvnet-train --config configs/parallel18.yaml data.root=/data/tod data.object=mug_0 data.test_texture=3
    mvpvnet-train --config configs/mono18.yaml data.test_texture=all        # the ten splits in turn
    mvpvnet-train --config configs/demo.yaml --resume                       # continue a killed run
    torchrun --nproc_per_node 2 -m mvpvnet.cli.train --config configs/stereo18.yaml ...   # DDP
"""
from __future__ import annotations

import argparse
import os
import sys

from ..config import SCHEMA, load_config
from ._errors import run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mvpvnet-train", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="overrides: key=value with dotted keys, e.g. train.lr=1e-4 data.test_texture=all.\n"
               "valid keys: " + ", ".join(sorted(SCHEMA)))
    p.add_argument("--config", "-c", help="YAML config (configs/*.yaml); defaults are used for keys it omits")
    p.add_argument("--resume", action="store_true", help="continue from <run dir>/last.pt when it exists")
    p.add_argument("--print-config", action="store_true", help="print the merged config and exit")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("mvpvnet-train", lambda: _main(args), args.debug, {"resume": "--resume"})


def _main(args) -> int:
    cfg = load_config(args.config, args.overrides)
    if args.print_config:
        from ..config import dump_config
        print(dump_config(cfg))
        return 0
    from ..train.trainer import train
    results = train(cfg, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        for r in results:
            print(f"T{r.test_texture}: best {r.best_checkpoint} (epoch {r.best_epoch}, score {r.best_score:.3f}); "
                  f"{r.epochs_done} epochs, {r.steps_done} steps, {r.train_seconds:.0f} s")
    return 0

if __name__ == "__main__":
    sys.exit(main())
