"""``mvpvnet-synth``: write a synthetic TOD-layout stereo dataset of glass objects."""
from __future__ import annotations

import argparse
import sys

import warnings

from ..data.synth import MATERIALS, RIGS, SCENE_PARTS, SCENES, SYMMETRIES, TEXTURE_NAMES, generate, scene_options
from ..data.tod_objects import OBJECT_NAMES
from ._errors import run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mvpvnet-synth",
        description="Render a synthetic stereo dataset of transparent (glass) TOD objects in the TOD layout: "
                    "OUT/<object>/texture_<T>_pose_<P>/NNNNNN_{L,R}.png|pbtxt, masks, data_params.pbtxt, "
                    "and OUT/objects/<object>.obj. Re-running skips finished frames.")
    p.add_argument("out", help="output folder")
    p.add_argument("--objects", nargs="+", default=None, choices=OBJECT_NAMES, metavar="NAME",
                   help=f"TOD objects ({', '.join(OBJECT_NAMES)}); default mug_0")
    p.add_argument("--model", default=None, metavar="FILE",
                   help="instead of TOD objects, a mesh of one's own (.obj, .ply, .stl, .glb, ...), written as "
                        "OUT/objects/<name>.obj (+ <name>.json with its symmetry)")
    p.add_argument("--units", choices=("mm", "m"), default="m", help="units of the --model file (default m)")
    p.add_argument("--symmetry", choices=SYMMETRIES, default="none",
                   help="symmetry of the --model object: none (8 FPS keypoints + centre), axis (the axis ends, "
                        "as TOD's bottles), sphere (the centre, as TOD's ball); default none")
    p.add_argument("--material", choices=MATERIALS, default="glass", help="glass (default) or opaque (diffuse colour)")
    p.add_argument("--name", default=None, help="object name of the --model (default: the file's stem)")
    p.add_argument("--rig", choices=RIGS, default="stereo",
                   help="stereo (TOD's pair, default) or trinocular (adds NNNNNN_T.png/.pbtxt/_mask_T.png: a "
                        "camera 0.08 m above the left one, transforms in rig.json)")
    p.add_argument("--scene", choices=SCENES, default="plain",
                   help="plain (a textured table under an environment, default) or tod (TOD-like capture: room "
                        "corner, white board with fiducial tags, lamp, clutter, distractors, camera effects)")
    p.add_argument("--scene-off", nargs="+", default=[], choices=SCENE_PARTS, metavar="PART",
                   help="with --scene tod, parts to leave out: " + ", ".join(SCENE_PARTS))
    p.add_argument("--textures", nargs="+", type=int, default=list(range(10)), choices=range(len(TEXTURE_NAMES)),
                   metavar="T", help="table textures (" + ", ".join(f"{i} {n}" for i, n in enumerate(TEXTURE_NAMES))
                   + "); default TOD's ten, 0..9")
    p.add_argument("--poses", type=int, default=4, help="pose sequences per texture (default 4)")
    p.add_argument("--frames", type=int, default=80, help="frames per sequence (default 80)")
    p.add_argument("--scale", type=float, default=0.25,
                   help="image scale of TOD's 1280x720 rig, in [0.05, 4] (default 0.25 -> 320x180)")
    p.add_argument("--seed", type=int, default=0, help="random seed, in [0, 4294967295] (default 0)")
    p.add_argument("--depth", action="store_true", help="also write NNNNNN_Dt.exr / NNNNNN_Do.exr depth")
    p.add_argument("--antialias", type=int, default=2, help="n x n samples per object pixel (1 = off; default 2)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--texture-per-pose", action="store_true",
                   help="a new instance of each texture family for every pose sequence (training variety)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("mvpvnet-synth", lambda: _main(args), args.debug, {"name": "--name", "model": "--model", "scale": "--scale",
                                                                 "seed": "--seed", "scene": "--scene"})


def _main(args) -> int:
    if args.poses < 0 or args.frames < 0:
        raise ValueError("--poses and --frames must be >= 0")
    if args.workers < 1:
        raise ValueError(f"--workers: expected >= 1, got {args.workers}")
    if args.antialias < 1:
        raise ValueError(f"--antialias: expected >= 1, got {args.antialias}")
    if args.scene_off and args.scene != "tod":
        raise ValueError("--scene-off applies to --scene tod only")
    scene = scene_options(args.scene, args.scene_off)
    if args.model is None and (args.name is not None or args.symmetry != "none" or args.units != "m"):
        raise ValueError("--name, --symmetry and --units apply to --model only")
    with warnings.catch_warnings():  # unit and repair warnings as one line each
        warnings.showwarning = lambda msg, *a, **k: print(f"mvpvnet-synth: warning: {msg}", file=sys.stderr)
        report = generate(args.out, args.objects, args.textures, args.poses, args.frames, scale=args.scale,
                          seed=args.seed, depth=args.depth, antialias=args.antialias, progress=not args.quiet,
                          workers=args.workers, texture_per_pose=args.texture_per_pose, model=args.model,
                          units=args.units, symmetry=args.symmetry, material=args.material, name=args.name,
                          rig=args.rig, scene=scene)
    print(f"mvpvnet-synth: wrote {report.written} frames, skipped {report.skipped} existing, "
          f"{report.seconds:.1f} s ({report.frames_per_s:.1f} stereo frames/s) -> {args.out}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
