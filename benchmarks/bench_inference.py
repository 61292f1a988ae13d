"""Inference speed of the systems through ``Predictor``, per stage and per image size; prints markdown tables.

    python benchmarks/bench_inference.py                 # CPU, 2 threads: idle, then beside a busy neighbour
    python benchmarks/bench_inference.py --quick         # fewer repeats, the /cpu networks and Parallel-18 only
    python benchmarks/bench_inference.py --no-neighbour  # the idle rows only
    python benchmarks/bench_inference.py --device cuda   # on a GPU (idle rows; benchmarks/gpu_check.sh runs it)
    python benchmarks/bench_inference.py --checkpoint runs/demo/calibrated.pt --pair L.png R.png
                                                         # + a trained checkpoint on a real pair, public defaults

The networks are untrained (speed does not depend on the weights): each runs on the image it is given, for
its cost, and then hands on the ideal outputs of a synthetic object (a disc of ~0.4 % of the image, as
TOD's bottle at 640x360, 9 keypoints) at the place of that image -- the whole image, the coarse pass's
image or a window -- so the priors, voting, windows and PnP do their real work. Variants, back to back in
one run on one machine:

- "before": the network as trained (eager), whole image, PyTorch voting: the defaults before two-stage inference;
- "one stage": the inference copy (batch norms folded, channels-last), whole image, C++ voting (``backend="auto"``);
- "two stages": the coarse pass at 1/2 scale, then a 96x128 (or larger) window per view at full scale: what a
  checkpoint trained for the coarse pass (``augment.coarse_p``, the demo's) runs by default;
- "two stages, onnxruntime": the same with ``Predictor(runtime="onnxruntime")`` where onnxruntime is installed;
- "located": the network to its 1/4-resolution features over the whole image, the rest of the decoder in a window
  around the object its locator finds (``Predictor(locator=...)``, what a checkpoint of ``mvpvnet-train`` runs by
  default); here a stand-in locator reads the ideal object from planted features.

The neighbour is another process running small PyTorch operations on 2 threads with OpenMP's default
(spinning) waits, as a test run does; this process waits passively (``OMP_WAIT_POLICY=PASSIVE``, which
``import mvpvnet`` sets before torch loads unless the environment already says otherwise). Beside it, idle and
loaded calls alternate (the neighbour stopped with SIGSTOP for the idle ones), so that a machine whose speed
drifts moves both alike. Each figure is the median of the repeats.
"""
from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import time

import mvpvnet  # noqa: F401  (before torch: the wait policy)
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import has_bf16, machine_line  # noqa: E402

from mvpvnet.geometry import project  # noqa: E402
from mvpvnet.nets.losses import vector_field_target  # noqa: E402
from mvpvnet.nets.pvnet import IMAGENET_MEAN, IMAGENET_STD, PVNet, PVNetOutput, count_parameters  # noqa: E402
from mvpvnet.predict.predictor import Predictor  # noqa: E402
from mvpvnet.voting import ransac_voting, ransac_voting_naive  # noqa: E402

CPU_NET = {"backbone": "resnet18", "width": 0.25, "output_stride": 16, "head_stride": 2}
SYSTEMS = [("Mono-18/cpu", "mono", CPU_NET, 1), ("Parallel-18/cpu", "parallel", CPU_NET, 1),
           ("Parallel-18", "parallel", {"backbone": "resnet18"}, 1), ("Stereo-18", "stereo", {"backbone": "resnet18"}, 2),
           ("Stereo-34", "stereo", {"backbone": "resnet34"}, 2)]
QUICK = ("Mono-18/cpu", "Parallel-18/cpu", "Parallel-18")
BASELINE = 0.06
COARSE = 0.5
# goals on 2 CPU cores in fp32, no bf16 (frames or pairs per second through the public defaults)
GOALS = {("Parallel-18/cpu", 640): ">= 10 pairs/s", ("Mono-18/cpu", 640): ">= 20 frames/s",
         ("Parallel-18/cpu", 1280): ">= 4 pairs/s", ("Parallel-18", 640): ">= 2 pairs/s"}
NEIGHBOUR = """
import time, torch
torch.set_num_threads(2)
x = torch.rand(1, 16, 16, 64); conv = torch.nn.Conv2d(16, 16, 3, padding=1)
with torch.inference_mode():
    while True:
        conv(x)
"""


def _scene(H, W):
    """K, model keypoints and, per view, the ideal (seg (2,H,W), field (K,2,H,W)) of a small object."""
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(0)
    kp3 = np.vstack([rng.uniform(-0.03, 0.03, (8, 3)), np.zeros((1, 3))])
    R, t = np.eye(3), np.array([0.02, 0.01, 0.6])
    outs = []
    for tv in (t, t + np.array([-BASELINE, 0, 0])):
        kp = project(kp3, K, R, tv)
        vv, uu = np.mgrid[0:H, 0:W]
        r = 0.035 * W
        m = torch.from_numpy((uu - kp[-1, 0]) ** 2 + (vv - kp[-1, 1]) ** 2 < r * r)
        field = vector_field_target(m[None, None], torch.from_numpy(kp).float()[None, None])[0, 0]
        a = torch.randn(field.shape[0], H, W, generator=torch.Generator().manual_seed(1)) * 0.03  # ~1.7 deg noise
        c, s = torch.cos(a), torch.sin(a)
        field = torch.stack([c * field[:, 0] - s * field[:, 1], s * field[:, 0] + c * field[:, 1]], 1) * m
        seg = torch.where(m, torch.tensor(6.0), torch.tensor(-6.0))
        outs.append((torch.stack([-seg, seg]), field))
    return K, kp3, outs


def _coded_image(H, W, view):
    """uint8 RGB whose pixels say where they are (red, green: column and row mod 256; blue: the rest, the view)."""
    vv, uu = np.mgrid[0:H, 0:W]
    return np.stack([uu % 256, vv % 256, 4 * (uu // 256) + vv // 256 + 128 * view], -1).astype(np.uint8)


class RealNetIdealOutputs(torch.nn.Module):
    """Runs the real network on its input (for the cost), then returns the ideal outputs of the place in the
    whole image the input shows: the whole image, the coarse pass's image, or a window (read from the code
    of its top-left pixel)."""

    def __init__(self, net, outs):
        super().__init__()
        self.net, self.outs = net, outs
        self.views, self.num_keypoints, self.backbone_name = net.views, net.num_keypoints, net.backbone_name
        H, W = outs[0][0].shape[1:]
        self.full_hw = (H, W)
        self.coarse = [(F.interpolate(s[None], scale_factor=COARSE, mode="bilinear", antialias=True)[0],
                        F.interpolate(f, scale_factor=COARSE, mode="bilinear", antialias=True)) for s, f in outs]
        self.memo = {}
        self.mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        self.std = torch.tensor(IMAGENET_STD).view(3, 1, 1)

    def _place(self, img, h, w):
        """Which view and where: the top-left pixel's code."""
        r, g, b = ((img[:3, 0, 0] * self.std[:, 0, 0] + self.mean[:, 0, 0]) * 255).round().long().tolist()
        return b // 128, (b % 128 // 4) * 256 + r, (b % 4) * 256 + g

    def _ideal(self, img, h, w):
        view, u0, v0 = self._place(img, h, w)
        if (h, w) == self.full_hw:
            return self.outs[view]
        if (h, w) == tuple(self.coarse[view][0].shape[1:]):  # windows are on the 16 px grid, this is not
            return self.coarse[view]
        seg, field = self.outs[view]
        seg, field = seg[:, v0:v0 + h, u0:u0 + w], field[:, :, v0:v0 + h, u0:u0 + w]
        if seg.shape[1:] != (h, w):  # a decoder region over the padded rows or columns past the image
            pad = [0, w - seg.shape[2], 0, h - seg.shape[1]]
            seg, field = F.pad(seg[None], pad, mode="replicate")[0], F.pad(field, pad, mode="replicate")
        return seg, field

    def encode(self, x):
        """The real network's encoding (for its cost), its 1/4-resolution features replaced by planted ones: channel
        0 is the object's ideal probability there, which the stand-in locator (weight e0) reads."""
        x2s, f4s, xp = self.net.encode(x)
        H, W = x.shape[2:]
        seg = [torch.stack([self._ideal(item[3 * j:3 * j + 3], H, W)[0] for j in range(self.views)]) for item in x.cpu()]
        prob = torch.stack([torch.softmax(sv.float(), 1)[:, 1].amax(0) for sv in seg])  # either view's object
        prob = F.avg_pool2d(prob[:, None], 4, ceil_mode=True)[:, 0]
        planted = torch.zeros_like(f4s)
        planted[:, 0, :prob.shape[1], :prob.shape[2]] = 20 * (prob.to(f4s.device) - 0.5)
        return x2s, planted + 0 * f4s, xp

    def decode(self, x2s, f4s, xp):
        """The real decoder on the region (for its cost), then the ideal outputs of that region, as one tensor."""
        self.net.decode(x2s, f4s, xp)
        out = self.forward(xp, run=False)
        return torch.cat([out.seg.flatten(1, 2), out.vector_field.flatten(1, 3)], 1)

    def split_outputs(self, out):
        return self.net.split_outputs(out)

    def forward(self, x, run: bool = True):
        out = self.net(x) if run else None
        h, w = x.shape[2:]
        codes = x[:, :, 0, 0].cpu()
        key = (h, w, tuple(map(tuple, codes.tolist())))
        if key not in self.memo:  # assembled once per place: the stand-in's own work is not the network's
            segs, fields = [], []
            for item in x.cpu():
                views = [self._ideal(item[3 * j:3 * j + 3], h, w) for j in range(self.views)]
                segs.append(torch.stack([s for s, _ in views]))
                fields.append(torch.stack([f for _, f in views]))
            self.memo[key] = (torch.stack(segs).to(x.device), torch.stack(fields).to(x.device))
        seg, field = self.memo[key]
        return PVNetOutput(seg if out is None else seg + 0 * out.seg[:, :, :, :1, :1].float(), field)


def _variants(net_cfg, views, onnx: bool):
    torch.manual_seed(0)
    plain = PVNet(9, views=views, **net_cfg).eval()
    rows = [("before", plain, dict(optimize=False, voting_kwargs={"backend": "torch"})),
            ("one stage", plain, dict()),
            ("two stages", plain, dict(coarse_scale=COARSE)),
            # a locator that reads RealNetIdealOutputs.encode's channel 0
            ("located", plain, dict(locator={"weight": [1.0] + [0.0] * (plain.conv4s[0].out_channels - 1), "bias": 0.0}))]
    if onnx:
        rows.append(("two stages, onnxruntime", plain, dict(coarse_scale=COARSE, runtime="onnxruntime")))
    if has_bf16():
        rows.append(("two stages, bf16", plain, dict(coarse_scale=COARSE, autocast_dtype=torch.bfloat16)))
    return rows


def _predictors(mode, net_cfg, views, H, W, onnx, only=None, device="cpu"):
    """(variant, Predictor, its images) of each variant of ``_variants``, the network wrapped in the stand-in."""
    K, kp3, outs = _scene(H, W)
    images = [_coded_image(H, W, 0)] if mode == "mono" else [_coded_image(H, W, 0), _coded_image(H, W, 1)]
    for vname, plain, kwargs in _variants(net_cfg, views, onnx):
        if only is not None and vname not in only:
            continue
        pred = Predictor(plain, kp3, K, BASELINE, mode=mode, device=device, **kwargs)
        # the stand-in wraps the network the predictor runs (fused, exported or as given)
        pred._forward_net = RealNetIdealOutputs(pred._forward_net, outs)
        yield vname, pred, images


def _measure(label, mode, net_cfg, views, H, W, repeats, onnx, only=None, device="cpu"):
    rows = []
    for vname, pred, images in _predictors(mode, net_cfg, views, H, W, onnx, only, device):
        stages = {k: [] for k in ("network", "priors", "voting", "pnp", "total")}
        for i in range(repeats + 2):
            p = pred.predict(*images)
            if i >= 2:
                for k in stages:
                    stages[k].append(p.timings_ms[k])
        assert p.valid and np.linalg.norm(p.t - np.array([0.02, 0.01, 0.6])) < 5e-3, (label, vname, p.error, p.t)
        rows.append((label, f"{W}x{H}", vname, {k: statistics.median(v) for k, v in stages.items()}))
    return rows


def _idle_and_loaded(fn, neighbour, repeats, warmup=2):
    """Median ms of ``fn`` with the ``neighbour`` process stopped (SIGSTOP) and running (SIGCONT), the two
    interleaved in blocks of three calls (the first not timed): a machine whose speed drifts moves both alike, so
    their ratio is the neighbour's."""
    for _ in range(warmup):
        fn()
    idle, loaded = [], []
    for _ in range(repeats):
        for sig, out in ((signal.SIGSTOP, idle), (signal.SIGCONT, loaded)):
            neighbour.send_signal(sig)
            fn()  # the first call after the switch settles the caches and the thread pool: not timed
            for _ in range(2):
                t0 = time.perf_counter()
                fn()
                out.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(idle), statistics.median(loaded)


def _print_rows(rows, unit_of):
    for label, size, vname, med in rows:
        unit = unit_of(label)
        goal = GOALS.get((label, int(size.split("x")[0])), "") if vname == "located" else ""
        print(f"| {label} | {size} | {vname} | {med['network']:.1f} | {med['priors']:.1f} | {med['voting']:.1f} | "
              f"{med['pnp']:.2f} | {med['total']:.1f} | {1e3 / med['total']:.1f} {unit} | {goal} |")
        sys.stdout.flush()


def _checkpoint_predictors(checkpoint, pair):
    """(system, variant, how it looks, Predictor, its images) of ``Predictor.from_checkpoint(checkpoint)`` -- the public
    defaults -- on a real image pair as Mono and Parallel, the same on whole images (no locator, no epipolar
    windows), and "before": whole images, the network as trained, PyTorch voting."""
    import cv2
    images = []
    for path in pair:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"--pair: cannot read {path}")
        images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    for mode in ("mono", "parallel"):
        args = images[:1] if mode == "mono" else images
        for vname, kwargs in (("defaults", {}), ("whole images", {"locator": None, "epipolar_windows": False}),
                              ("before", {"locator": None, "epipolar_windows": False, "optimize": False,
                                          "voting_kwargs": {"backend": "torch"}})):
            pred = Predictor.from_checkpoint(checkpoint, mode=mode, **kwargs)
            how = "located" if pred.locator is not None else "epipolar windows" if pred._epipolar else "whole images"
            yield mode, vname, how, pred, args


def _checkpoint_rows(checkpoint, pair, repeats):
    rows = []
    for mode, vname, how, pred, args in _checkpoint_predictors(checkpoint, pair):
        ts = _times(lambda: pred.predict(*args), repeats)
        p = pred.predict(*args)
        stages = {k: round(v, 1) for k, v in p.timings_ms.items() if k != "total"}
        rows.append((mode, vname, how, statistics.median(ts), p.valid, stages))
    return rows


def _print_checkpoint_rows(rows):
    for mode, vname, how, ms, valid, stages in rows:
        unit = "frames/s" if mode == "mono" else "pairs/s"
        print(f"| {mode} | {vname} ({how}) | {ms:.1f} | {1e3 / ms:.1f} {unit} | {valid} | {stages} |")


def run(threads: int = 2, quick: bool = False, neighbour: bool = True, device: str = "cpu", checkpoint=None,
        pair=None):
    torch.set_num_threads(threads)
    try:
        import onnxruntime  # noqa: F401
        onnx = device == "cpu"
    except ImportError:
        onnx = False
    neighbour = neighbour and device == "cpu"
    repeats = 5 if quick else 9
    systems = [s for s in SYSTEMS if not quick or s[0] in QUICK]
    where = torch.cuda.get_device_name(0) if device == "cuda" else "CPU"
    print(f"# mvpvnet inference, {where}, torch {torch.__version__}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, "
          f"onnxruntime {'yes' if onnx else 'not installed'}")
    print(machine_line(threads) + "\n")

    print("| system | params | network |")
    print("| --- | ---: | --- |")
    for label, mode, cfg, views in systems:
        n = PVNet(9, views=views, **cfg)
        print(f"| {label} | {count_parameters(n) / 1e6:.2f} M | {cfg} |")
    print()

    header = ("| system | size | variant | network ms | priors ms | voting ms | PnP ms | total ms | rate | goal |\n"
              "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    unit_of = lambda label: "frames/s" if label.startswith("Mono") else "pairs/s"  # noqa: E731
    if checkpoint is not None:
        print(f"## {checkpoint} on {pair[0]} (+ {pair[1]}), Predictor.from_checkpoint defaults, idle\n")
        print("| system | variant | ms per frame / pair | rate | valid | stages ms |")
        print("| --- | --- | ---: | ---: | --- | --- |")
        _print_checkpoint_rows(_checkpoint_rows(checkpoint, pair, repeats))
        print()
    print("## Idle\n\n" + header)
    idle = {}
    for H, W in ((180, 320), (360, 640), (720, 1280)):
        for label, mode, cfg, views in systems:
            if cfg is not CPU_NET and W == 1280 and device == "cpu":
                continue  # the full-width networks at 1280x720: seconds per pair on 2 cores
            rows = _measure(label, mode, cfg, views, H, W, repeats, onnx, device=device)
            _print_rows(rows, unit_of)
            idle.update({(r[0], r[1], r[2]): r[3]["total"] for r in rows})
    print()

    if neighbour:
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        proc = subprocess.Popen([sys.executable, "-c", NEIGHBOUR], env=env)
        try:
            time.sleep(2.0)
            print("## Beside a busy neighbour (a process of small PyTorch operations on 2 threads, spinning waits)\n")
            print("Idle and loaded calls interleaved, the neighbour stopped (SIGSTOP) for the idle ones.\n")
            print(machine_line(threads) + "\n")
            rows = []
            if checkpoint is not None:
                for mode, vname, how, pred, args in _checkpoint_predictors(checkpoint, pair):
                    if vname == "before":
                        continue
                    rows.append((mode, "real pair", f"{vname} ({how})",
                                 *_idle_and_loaded(lambda: pred.predict(*args), proc, repeats)))
            for H, W in ((180, 320), (360, 640), (720, 1280)):
                for label, mode, cfg, views in systems:
                    if label not in ("Mono-18/cpu", "Parallel-18/cpu") and not (label == "Parallel-18" and W == 640):
                        continue
                    for vname, pred, images in _predictors(mode, cfg, views, H, W, onnx, ("one stage", "located"), device):
                        rows.append((label, f"{W}x{H}", vname,
                                     *_idle_and_loaded(lambda: pred.predict(*images), proc, repeats)))
            print("| system | size | variant | idle ms | loaded ms | loaded rate | share of the idle rate |")
            print("| --- | --- | --- | ---: | ---: | ---: | ---: |")
            for label, size, vname, base, loaded in rows:
                unit = "frames/s" if label.lower().startswith("mono") else "pairs/s"
                print(f"| {label} | {size} | {vname} | {base:.1f} | {loaded:.1f} | {1e3 / loaded:.1f} {unit} | "
                      f"{base / loaded:.2f} |")
        finally:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.wait()
        print()

    print("| voting (one view, 9 keypoints) | size | object px | ms |")
    print("| --- | --- | ---: | ---: |")
    for H, W in ((180, 320), (360, 640)):
        K, kp3, outs = _scene(H, W)
        seg, field = outs[0]
        mask, field = (seg[1] > 0)[None], field[None]
        for backend in ("auto", "torch"):
            ms = statistics.median(_times(lambda: ransac_voting(mask, field, seed=0, backend=backend), repeats))
            print(f"| ransac_voting (backend={backend}) | {W}x{H} | {int(mask.sum())} | {ms:.2f} |")
        if H <= 180:
            t0 = time.perf_counter()
            ransac_voting_naive(mask, field, seed=0)
            print(f"| ransac_voting_naive (numpy loops) | {W}x{H} | {int(mask.sum())} | {(time.perf_counter() - t0) * 1e3:.0f} |")
    print()


def _times(fn, repeats, warmup=2):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats; the /cpu networks and Parallel-18 only")
    ap.add_argument("--no-neighbour", action="store_true", help="the idle rows only")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--checkpoint", default=None, help="a trained checkpoint, timed on --pair through its defaults")
    ap.add_argument("--pair", nargs=2, default=None, metavar=("LEFT", "RIGHT"), help="a real image pair of its size")
    a = ap.parse_args()
    if (a.checkpoint is None) != (a.pair is None):
        ap.error("--checkpoint and --pair go together")
    run(threads=2, quick=a.quick, neighbour=not a.no_neighbour, device=a.device, checkpoint=a.checkpoint, pair=a.pair)
