"""``mvpvnet-predict``: 6DoF poses from your own stereo frames with a trained (or exported) network.

    mvpvnet-predict --checkpoint best.pt --left L.png --right R.png --out poses/
    mvpvnet-predict --checkpoint best.pt --pairs frames/ --calibration calib.yaml --mode parallel --overlays --out poses/
    mvpvnet-predict --checkpoint best.pt --video left.mp4 right.mp4 --calibration calib.yaml --out poses/
    mvpvnet-predict --checkpoint best.pt --video sbs.mp4 --sbs --calibration left.yaml right.yaml --out poses/

Writes poses.jsonl, poses.csv, bop_results.csv, run.json (and overlays/ with --overlays) into --out.

Before anything is written, every listed image is checked (readable, an image, left and right of one size,
a size the calibration or the network's K fits) and the first frame is read. The outputs appear in --out
only when every frame is done: a run that stops with an error (a damaged frame, a full disk, Ctrl-C)
leaves --out as it was.
"""
from __future__ import annotations

import argparse
import sys

from ..systems import SYSTEMS
from ._errors import printable, run


# the library's parameter names -> this tool's flags, for its error messages
FLAGS = {"checkpoint": "--checkpoint", "network": "--network", "mode": "--mode", "left": "--left", "right": "--right",
         "folder": "--pairs", "pairs": "--pairs", "video": "--video", "sbs": "--sbs", "calibration": "--calibration",
         "out_dir": "--out", "overwrite": "--overwrite", "model_path": "--model", "batch": "--batch",
         "obj_id": "--obj-id", "device": "--device", "units": "--calibration-units"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mvpvnet-predict", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--checkpoint", required=True, help="best.pt / last.pt of mvpvnet-train, or a network of mvpvnet-export")
    p.add_argument("--network", help="an exported network (.ts / .onnx) to run instead of the checkpoint's weights")
    p.add_argument("--mode", choices=list(SYSTEMS), help="system (default: stereo for a two-view network, else mono)")
    src = p.add_argument_group("input (one of)")
    src.add_argument("--left", help="left image of one pair")
    src.add_argument("--right", help="right image of that pair")
    src.add_argument("--pairs", help="folder of *_L.png / *_R.png pairs, or a TOD-layout folder (searched recursively)")
    src.add_argument("--video", nargs="+", metavar="VIDEO", help="left.mp4 right.mp4, or one side-by-side video with --sbs")
    src.add_argument("--sbs", action="store_true", help="--video is one side-by-side video (left half | right half)")
    cal = p.add_argument_group("camera")
    cal.add_argument("--calibration", nargs="+", metavar="FILE",
                     help="OpenCV FileStorage calib.yaml / calib.json (K1 D1 K2 D2 R T image_width image_height), or "
                          "left.yaml right.yaml ROS camera_info files; the frames are then raw (unrectified) images. "
                          "Without it the frames must be rectified, at the network's K (or a TOD folder's camera)")
    cal.add_argument("--calibration-units", choices=["m", "mm"], default="m", help="unit of T (default m)")
    cal.add_argument("--alpha", type=float, default=0.0,
                     help="cv2.stereoRectify free scaling: 0 only valid pixels (default), 1 all pixels")
    out = p.add_argument_group("output")
    out.add_argument("--out", required=True, help="output folder (must be empty or new unless --overwrite)")
    out.add_argument("--overwrite", action="store_true", help="replace the outputs of a previous run in --out")
    out.add_argument("--overlays", action="store_true", help="write overlays/<name>_L.png, _R.png")
    out.add_argument("--model", help="object .obj for the overlay box (default: the training data's, else the keypoints' box)")
    out.add_argument("--obj-id", type=int, default=1,
                     help="the object's BOP id (>= 1) in bop_results.csv (default 1)")
    run = p.add_argument_group("run")
    run.add_argument("--device", default=None, help="cpu | cuda | cuda:N (default: cuda when available)")
    run.add_argument("--batch", type=int, default=1, help="frames per network forward (default 1)")
    run.add_argument("--no-priors", action="store_true", help="switch off the single-object priors (thesis 3.4)")
    run.add_argument("--voting-backend", choices=["auto", "torch", "cpp"], default="auto",
                     help="RANSAC voting in plain PyTorch or by the extension's CPU kernels (cpp: several times "
                          "faster on a CPU; CPU only); auto: cpp on the CPU, torch elsewhere (default: auto)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--debug", action="store_true", help="show the traceback of errors")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("mvpvnet-predict", lambda: _main(args), args.debug, FLAGS)


def _main(args) -> int:
    import torch
    from ..predict.folder import predict_folder
    from ..predict.sources import open_source
    from ..devices import check_device
    if args.device:
        check_device(args.device, "--device")
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.batch < 1:
        raise ValueError(f"--batch: expected >= 1, got {args.batch}")
    cal, cal_right = None, None
    if args.calibration:
        if len(args.calibration) > 2:
            raise ValueError("--calibration: one OpenCV file, or the left and right ROS camera_info files")
        cal = args.calibration[0]
        cal_right = args.calibration[1] if len(args.calibration) == 2 else None
    mono = args.mode == "mono"
    source = open_source(left=args.left, right=args.right, pairs=args.pairs, video=args.video, sbs=args.sbs,
                         mono=mono)
    run_ = predict_folder(args.checkpoint, source, args.out, mode=args.mode, calibration=cal,
                          right_calibration=cal_right, calibration_units=args.calibration_units,
                          network=args.network, device=device, batch=args.batch, overlays=args.overlays,
                          overwrite=args.overwrite, progress=not args.quiet, priors=not args.no_priors,
                          model_path=args.model, obj_id=args.obj_id, alpha=args.alpha,
                          predictor_kwargs={"voting_kwargs": {"backend": args.voting_backend}})
    n_ov = len(run_.files.get("overlays", []))
    print(f"{run_.n_valid} of {run_.n_frames} frames with a valid pose; outputs in {printable(run_.out_dir)}: "
          f"poses.jsonl, "
          f"poses.csv, bop_results.csv, run.json" + (f", overlays/ ({n_ov} PNGs)" if args.overlays else ""))
    return 0

if __name__ == "__main__":
    sys.exit(main())
