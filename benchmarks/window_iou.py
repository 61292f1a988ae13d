"""Does a network trained on crops work on whole images? Mask IoU by input window, on training frames.

For one checkpoint it runs the network's raw segmentation (argmax, no priors) on training frames of its
own data set (seen textures, no augmentation) through windows around the object of growing size, and
through the crop-sized window shifted left and right, and prints the mean IoU per view against the true
masks:

- a network that only works in windows of its training crop's size has learnt something of the crop,
  not of the object (whole images are what it meets at test time);
- a network whose IoU falls when the same window is shifted has learnt a place for the object in the
  crop (e.g. stereo crops that always hold both objects put the left one right of the middle).

    python benchmarks/window_iou.py runs/demo/best.pt --data data/demo
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", default="data/demo", help="TOD-layout root the model was trained on")
    p.add_argument("--object", default=None, help="object (default: the checkpoint's)")
    p.add_argument("--frames", type=int, default=20, help="training frames (every other one of the first 2N)")
    p.add_argument("--shift", type=int, default=40, help="px the crop-sized window is moved left and right")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    import torch
    from mvpvnet import checkpoint
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.train.items import ViewSampleSet
    from mvpvnet.eval.errors import mask_iou
    from mvpvnet.systems import default_system
    ck = checkpoint.load(args.checkpoint)
    net = checkpoint.build_net(ck).eval()
    cfg = ck.get("config") or {}
    obj = args.object or ck.get("object_name") or cfg.get("data", {}).get("object")
    if obj is None:
        raise SystemExit(f"{args.checkpoint}: names no object; pass --object")
    crop = (cfg.get("augment") or {}).get("crop_px") or [96, 128]
    ch, cw = int(crop[0]), int(crop[1])
    ds = TODDataset(args.data, object_name=obj)
    frames = ViewSampleSet(ds, checkpoint.training_split(ck, ds).train[:2 * args.frames:2], default_system(net.views),
                           image_scale=float(checkpoint.image_scale(ck)), augment_cfg=None)
    windows = [("crop size, around the object(s)", ch, cw, 0), (f"crop size, {args.shift} px to the left", ch, cw, -args.shift),
               (f"crop size, {args.shift} px to the right", ch, cw, args.shift),
               ("2x crop size", 2 * ch, 2 * cw, 0), ("whole image", None, None, 0)]
    ious = {name: [] for name, *_ in windows}
    with torch.no_grad():
        for j in range(len(frames)):
            item = frames[j]
            x, gt = item["image"][None], item["mask"].numpy()
            if not gt.any(axis=(1, 2)).all():
                continue
            H, W = gt.shape[1:]
            ys, xs = np.nonzero(gt.any(0))
            cy, cx = int(ys.mean()), int(xs.mean())
            for name, h, w, shift in windows:
                h, w = h or H, w or W
                y0 = max(0, min(cy - h // 2, H - h))
                x0 = max(0, min(cx - w // 2 + shift, W - w))
                pred = np.zeros_like(gt)
                seg = net(x[:, :, y0:y0 + h, x0:x0 + w]).seg[0]
                pred[:, y0:y0 + h, x0:x0 + w] = (seg.argmax(1) == 1).numpy()
                ious[name].append([mask_iou(pred[v], gt[v]) for v in range(gt.shape[0])])
    views = ["left", "right"][:net.views]
    print(f"{args.checkpoint}: {obj}, {len(ious['whole image'])} training frames, crop {ch}x{cw}")
    print("| input window | " + " | ".join(f"mask IoU {v}" for v in views) + " |")
    print("|---|" + "---:|" * len(views))
    for name, vals in ious.items():
        m = np.mean(vals, 0) if vals else [float("nan")] * len(views)
        print(f"| {name} | " + " | ".join(f"{v:.2f}" for v in m) + " |")
    print("(a window moved left pushes the object right, possibly out of it: compare each view's own column)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
