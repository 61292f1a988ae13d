"""Contact sheet of the synthetic glass data: docs/synthetic.png.

One row per TOD object; per row, left/right crops around the object over several textures, plus one
full left frame. Usage: python benchmarks/make_contact_sheet.py [OUT.png] [--scale 0.5]

``--scene tod`` instead makes docs/synthetic_tod.png: a grid of full left frames of TOD-like capture scenes
(``--tiles`` of them, over the objects and textures), downscaled by ``--shrink``, each labelled.
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np
from tqdm import tqdm

from mvpvnet.data.synth import render_stereo_frame
from mvpvnet.data.tod_objects import OBJECT_NAMES


def crop(img, mask, size):
    ys, xs = np.nonzero(mask)
    cy, cx = (int(ys.mean()), int(xs.mean())) if len(ys) else (img.shape[0] // 2, img.shape[1] // 2)
    pad = cv2.copyMakeBorder(img, size, size, size, size, cv2.BORDER_CONSTANT)
    return pad[cy + size // 2: cy + size // 2 + size, cx + size // 2: cx + size // 2 + size]


def tod_sheet(out, scale, tiles, shrink, cols=4):
    """A grid of ``tiles`` full left frames with scene="tod", each shrunk by ``shrink``, written to ``out``."""
    cells = []
    for k in tqdm(range(tiles), desc="tod contact sheet"):
        name = OBJECT_NAMES[(4 * k + 1) % len(OBJECT_NAMES)]  # 4 and 15 coprime: all objects in turn
        tex, pose, frame = k % 10, k % 4, 7 * k
        f = render_stereo_frame(name, tex, pose, frame, scale=scale, scene="tod")
        img = cv2.resize(f.left, None, fx=shrink, fy=shrink, interpolation=cv2.INTER_AREA)
        cv2.putText(img, f"{name} T{tex}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cells.append(np.pad(img, ((2, 2), (2, 2), (0, 0)), constant_values=255))
    while len(cells) % cols:
        cells.append(np.full_like(cells[0], 255))
    sheet = np.vstack([np.hstack(cells[i:i + cols]) for i in range(0, len(cells), cols)])
    cv2.imwrite(out, sheet[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({sheet.shape[1]}x{sheet.shape[0]})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=None,
                    help="default docs/synthetic.png (docs/synthetic_tod.png with --scene tod)")
    ap.add_argument("--scene", choices=("plain", "tod"), default="plain",
                    help="plain: the per-object sheet; tod: a grid of TOD-like capture frames")
    ap.add_argument("--tiles", type=int, default=8, help="frames of the --scene tod grid")
    ap.add_argument("--shrink", type=float, default=0.5, help="downscale of the --scene tod frames")
    ap.add_argument("--scale", type=float, default=0.5, help="rig scale of the renders (0.5 -> 640x360)")
    ap.add_argument("--crop", type=int, default=100, help="crop side (px)")
    ap.add_argument("--textures", type=int, nargs="+", default=[0, 2, 4, 7])
    args = ap.parse_args()
    if args.scene == "tod":
        return tod_sheet(args.out or "docs/synthetic_tod.png", args.scale, args.tiles, args.shrink)
    args.out = args.out or "docs/synthetic.png"
    rows = []
    for i, name in enumerate(tqdm(OBJECT_NAMES, desc="contact sheet")):
        tiles = []
        for j, tex in enumerate(args.textures):
            tex = (tex + i) % 10  # every texture appears across the sheet
            f = render_stereo_frame(name, tex, i % 4, 5 * j + i, scale=args.scale)
            pair = np.hstack([crop(f.left, f.mask_left, args.crop), crop(f.right, f.mask_right, args.crop)])
            cv2.putText(pair, f"T{tex}", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
            tiles += [pair, np.full((args.crop, 3, 3), 255, np.uint8)]
        full = cv2.resize(f.left, (args.crop * 16 // 9, args.crop), interpolation=cv2.INTER_AREA)
        label = np.full((args.crop, 70, 3), 255, np.uint8)
        cv2.putText(label, name, (2, args.crop // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.hstack([label] + tiles + [full]))
        rows.append(np.full((3, rows[-1].shape[1], 3), 255, np.uint8))
    sheet = np.vstack(rows)
    cv2.imwrite(args.out, sheet[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


if __name__ == "__main__":
    main()
