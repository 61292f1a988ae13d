"""Inference speed of the four systems, per stage, per stereo pair; prints markdown tables.

    python benchmarks/bench_inference.py            # CPU, 2 threads, 320x180 and 640x360 (+1280x720 on CUDA)
    python benchmarks/bench_inference.py --quick    # fewer repeats

The networks are untrained (speed does not depend on the weights), so the priors, voting and PnP stages
run on the ideal outputs of a synthetic object (a disc covering ~7% of the image, 9 keypoints, one
outside the image) while the real network runs in front of them: every stage does its real work.
Each system runs twice in the same run, back to back: "eager" (the network as trained, fp32) and
"fused" (``Predictor(optimize=True)``, the default: batch norms folded into the convolutions,
channels-last, fp32) with the PyTorch voting, on CPU once more with the C++ voting (what the default
``backend="auto"`` runs on a CPU), and on CPUs with AVX512-BF16 / AMX (and on CUDA) a third time with bf16
autocast.
Each figure is the best of the repeats: on a shared machine the least disturbed run is the closest to
the code's own cost. The goals column gives the per-pair targets (2 CPU cores, fp32).
"""
from __future__ import annotations

import platform
import sys
import time

import numpy as np
import torch

sys.path.insert(0, __import__("os").path.dirname(__import__("os").path.abspath(__file__)))
from machine import machine_line  # noqa: E402

from mvpvnet.nets.fuse import inference_copy
from mvpvnet.geometry import project
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.nets.pvnet import PVNet, PVNetOutput, count_parameters
from mvpvnet.predict.predictor import Predictor
from mvpvnet.voting import ransac_voting, ransac_voting_naive

SYSTEMS = [("Mono-18", "mono", "resnet18", 1), ("Parallel-18", "parallel", "resnet18", 1),
           ("Stereo-18", "stereo", "resnet18", 2), ("Stereo-34", "stereo", "resnet34", 2)]
BASELINE = 0.06
# per-pair goals on 2 CPU cores in fp32 (mvpvnet-eval's per-frame cost at 640x360 and Parallel's rate at 320x180)
GOALS = {("parallel", 320): ">= 8 pairs/s", ("parallel", 640): "<= 700 ms", ("mono", 640): "<= 350 ms"}


def _cpu_bf16() -> bool:
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


class _RealNetIdealOutputs(torch.nn.Module):
    """Runs the real network (for its cost), then returns ideal outputs of the synthetic object."""

    def __init__(self, net, outputs, channels_last=False):
        super().__init__()
        self.net, self.outputs = net, outputs  # outputs[view] = (seg (2,H,W), field (K,2,H,W))
        self.views, self.num_keypoints, self.backbone_name = net.views, net.num_keypoints, net.backbone_name
        self.channels_last = channels_last

    def forward(self, x):
        out = self.net(x.contiguous(memory_format=torch.channels_last) if self.channels_last else x)
        B = x.shape[0]
        dev = out.seg.device
        if self.views == 2:
            seg = torch.stack([torch.stack([self.outputs[0][0], self.outputs[1][0]])] * B).to(dev)
            vf = torch.stack([torch.stack([self.outputs[0][1], self.outputs[1][1]])] * B).to(dev)
        else:  # parallel: first half of the batch is left, second right; mono: left only
            half = [self.outputs[0]] * B if B == 1 else [self.outputs[0]] * (B // 2) + [self.outputs[1]] * (B // 2)
            seg = torch.stack([o[0] for o in half])[:, None].to(dev)
            vf = torch.stack([o[1] for o in half])[:, None].to(dev)
        return PVNetOutput(seg + 0 * out.seg[:, :, :, :1, :1].float(), vf)


def _scene(H, W):
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(0)
    kp3 = np.vstack([rng.uniform(-0.05, 0.05, (7, 3)), [[0.25, 0.0, 0.0]], np.zeros((1, 3))])  # one far out
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    outs = []
    for tv in (t, t + np.array([-BASELINE, 0, 0])):
        kp = project(kp3, K, R, tv)
        vv, uu = np.mgrid[0:H, 0:W]
        r = 0.15 * H
        m = torch.from_numpy((uu - kp[-1, 0]) ** 2 + (vv - kp[-1, 1]) ** 2 < r * r)
        field = vector_field_target(m[None, None], torch.from_numpy(kp).float()[None, None])[0, 0]
        g = torch.Generator().manual_seed(1)
        a = torch.randn(field.shape[0], H, W, generator=g) * 0.03  # ~1.7 deg vote noise
        c, s = torch.cos(a), torch.sin(a)
        field = torch.stack([c * field[:, 0] - s * field[:, 1], s * field[:, 0] + c * field[:, 1]], 1) * m
        seg = torch.where(m, torch.tensor(6.0), torch.tensor(-6.0))
        outs.append((torch.stack([-seg, seg]), field))
    return K, kp3, outs


def _median_ms(fn, repeats, warmup=2):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return min(ts)


def run(device: str = "cpu", threads: int = 2, quick: bool = False):
    torch.set_num_threads(threads)
    dev = torch.device(device)
    bf16 = dev.type == "cuda" or _cpu_bf16()
    sizes = [(180, 320), (360, 640)] + ([(720, 1280)] if dev.type == "cuda" else [])
    repeats = 3 if quick else 7
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"{platform.processor() or 'CPU'}, {threads} threads"
    print(f"# mvpvnet inference, {name}, torch {torch.__version__}, bf16 rows {'yes' if bf16 else 'no (fp32 only)'}")
    print((machine_line(threads) if dev.type == 'cpu' else f"# machine: {name}") + "\n")

    print("| system | params | backbone | input |")
    print("| --- | ---: | --- | --- |")
    for label, mode, bb, views in SYSTEMS:
        n = PVNet(9, bb, views)
        print(f"| {label} | {count_parameters(n) / 1e6:.2f} M | {bb} | {3 * views} ch |")
    print()

    print("| system | size | network | network ms | priors ms | voting ms | PnP ms | total ms / pair | pairs/s | goal |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for H, W in sizes:
        K, kp3, outs = _scene(H, W)
        left = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
        right = np.roll(left, -8, axis=1)
        for label, mode, bb, views in SYSTEMS:
            torch.manual_seed(0)
            plain = PVNet(9, bb, views).to(dev).eval()
            fused = _RealNetIdealOutputs(inference_copy(plain), outs, True)
            variants = [("eager fp32", _RealNetIdealOutputs(plain, outs), None, "torch"),
                        ("fused fp32", fused, None, "torch")]
            if dev.type == "cpu":
                variants.append(("fused fp32, cpp voting (default)", fused, None, "cpp"))
            if bf16:
                variants.append(("fused bf16", fused, torch.bfloat16, "cpp" if dev.type == "cpu" else "torch"))
            for vname, net, dtype, backend in variants:
                pred = Predictor(net, kp3, K, BASELINE, mode=mode, device=dev, autocast_dtype=dtype,
                                 voting_kwargs={"backend": backend})
                args = (left,) if mode == "mono" else (left, right)
                stages = {k: [] for k in ("network", "priors", "voting", "pnp", "total")}
                for i in range(repeats + 2):
                    p = pred.predict(*args)
                    if i >= 2:
                        for k in stages:
                            stages[k].append(p.timings_ms[k])
                assert p.valid, p.error
                med = {k: min(v) for k, v in stages.items()}
                goal = GOALS.get((mode, W), "")
                # timings are per image; a "pair" for mono is one left image (the system sees no right)
                print(f"| {label} | {W}x{H} | {vname} | {med['network']:.1f} | {med['priors']:.1f} | {med['voting']:.1f} | "
                      f"{med['pnp']:.2f} | {med['total']:.1f} | {1e3 / med['total']:.1f} | {goal} |")
                sys.stdout.flush()
    print()

    print("| voting (one view, 9 keypoints) | size | object px | ms |")
    print("| --- | --- | ---: | ---: |")
    for H, W in sizes[:2]:
        K, kp3, outs = _scene(H, W)
        seg, field = outs[0]
        mask = (seg[1] > 0)[None].to(dev)
        field = field[None].to(dev)
        ms = _median_ms(lambda: ransac_voting(mask, field, seed=0), repeats)
        print(f"| ransac_voting (torch, {dev.type}) | {W}x{H} | {int(mask.sum())} | {ms:.1f} |")
        if dev.type == "cpu":
            ms = _median_ms(lambda: ransac_voting(mask, field, seed=0, backend="cpp"), repeats)
            print(f"| ransac_voting (cpp kernels, cpu) | {W}x{H} | {int(mask.sum())} | {ms:.1f} |")
        if H <= 180:
            t0 = time.perf_counter()
            ransac_voting_naive(mask.cpu(), field.cpu(), seed=0)
            print(f"| ransac_voting_naive (numpy loops) | {W}x{H} | {int(mask.sum())} | {(time.perf_counter() - t0) * 1e3:.0f} |")
    print()


if __name__ == "__main__":
    quick = "--quick" in sys.argv[1:]
    run("cpu", threads=2, quick=quick)
    if torch.cuda.is_available():
        run("cuda", threads=2, quick=quick)
