"""Speed of the synthetic data generator: stereo frames per second (render + PNG/pbtxt writes).

Usage: python benchmarks/bench_synth.py [--frames 24] [--workers 1 2] [--scenes plain tod]
Times `generate` on fresh folders after a warm-up frame (textures and meshes built and cached), at
320x180 (scale 0.25) and 640x360 (scale 0.5), with and without 2x2 anti-aliasing on the object, for each
scene ("plain" tables, "tod" capture scenes).
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

from mvpvnet.data.synth import generate, render_stereo_frame
from mvpvnet.data.synth.raycast import has_embree


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24, help="frames timed per setting")
    ap.add_argument("--objects", nargs="+", default=["mug_0", "bottle_1"])
    ap.add_argument("--workers", type=int, nargs="+", default=[1])
    ap.add_argument("--scenes", nargs="+", default=["plain"], choices=("plain", "tod"))
    ap.add_argument("--scales", type=float, nargs="+", default=[0.25, 0.5])
    ap.add_argument("--antialias", type=int, nargs="+", default=[2, 1])
    args = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, embree: {has_embree()}")
    print("| scene | size | antialias | workers | stereo frames/s | ms per frame |")
    print("|---|---|---|---|---|---|")
    for scale, aa, workers, scene in ((s, a, w, sc) for s in args.scales for a in args.antialias
                                      for w in args.workers for sc in args.scenes):
        per_obj = max(1, args.frames // len(args.objects))
        for name in args.objects:  # warm-up: build textures, meshes and embree scenes
            render_stereo_frame(name, 0, 0, 0, scale=scale, antialias=aa, scene=scene)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            rep = generate(d, args.objects, [0], poses=1, frames=per_obj, scale=scale, antialias=aa,
                           progress=False, workers=workers, scene=scene)
            dt = time.perf_counter() - t0
        w, h = round(1280 * scale), round(720 * scale)
        print(f"| {scene} | {w}x{h} | {aa}x{aa} | {workers} | {rep.written / dt:.1f} | "
              f"{1000 * dt / rep.written:.0f} |", flush=True)


if __name__ == "__main__":
    main()
