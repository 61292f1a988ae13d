"""A checkpoint trained on renders, on real photographs: the held-out table on real TOD-layout frames, plus overlays.

Real frames are not part of this repository. Two sources work as they are:

- the full TOD dataset (``--data /data/tod``, every texture with ``--textures all``);
- the three bottle_0 frames that ship with the KeyPose code (``keypose/data/bottle_0/texture_5_pose_0`` of a copy
  of the google-research repository): put that folder under ``ROOT/bottle_0/`` and the TOD model under
  ``ROOT/objects/bottle_0.obj`` (or pass ``--model-path``), then ``--data ROOT --textures 5``.

Frames are resized to the checkpoint's scale (a 1280x720 TOD frame to 640x360 for the demo's). Prints, per
system: frames with a pose, AUC, < 2 cm, MAE, Mask AP70 and mean mask IoU per view, the voted keypoints' error
and the valid poses that are far off; the overlays land in ``--out`` (default ``<data>/eval_<checkpoint stem>``).

    python benchmarks/sim_to_real.py runs/demo/calibrated.pt --data /data/keypose_frames --textures 5
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fresh_scenes import print_rows, report_rows  # noqa: E402
from machine import machine_line  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True, help="TOD-layout root of the real frames")
    p.add_argument("--textures", nargs="+", default=["all"], help="textures to score, or all (default)")
    p.add_argument("--object", default=None, help="object (default: the checkpoint's)")
    p.add_argument("--model-path", default=None, help="the object's TOD .obj (default <data>/objects/<object>.obj)")
    p.add_argument("--mode", action="append", default=None, help="systems (default: all the network supports)")
    p.add_argument("--overlays", type=int, default=8)
    p.add_argument("--out", default=None)
    return p.parse_args(argv)


def main(argv=None) -> int:
    from mvpvnet.checkpoint import load
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.eval.run import evaluate_checkpoint
    args = parse_args(argv)
    try:
        obj = args.object or load(args.checkpoint).get("object_name")
        textures = (TODDataset(args.data, obj, model_path=args.model_path).textures if args.textures == ["all"]
                    else [int(t) for t in args.textures])
        out = Path(args.out or Path(args.data) / f"eval_{Path(args.checkpoint).stem}")
        rep = evaluate_checkpoint(args.checkpoint, args.data, object_name=obj, model_path=args.model_path,
                                  textures=textures, modes=args.mode, overlays=args.overlays, out_dir=out)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sim_to_real: {exc}", file=sys.stderr)
        return 2
    print(machine_line())
    print(f"# real frames of {args.data} (textures {' '.join(args.textures)}); {args.checkpoint}")
    print_rows(report_rows(rep))
    print(f"files: {rep.out_dir} (overlays/, per_sample.csv)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
