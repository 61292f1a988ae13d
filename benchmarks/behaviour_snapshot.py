"""Snapshot of everything deterministic the package computes, for checking that a restructuring keeps
behaviour byte for byte.

    python benchmarks/behaviour_snapshot.py OUT        # then, after the change, OUT2; then
    diff -r OUT OUT2                                    # only wall-clock fields may differ

Synthesises a tiny set (bottle_0, three textures, trinocular rig), trains three tiny networks through the
CLIs (mono; stereo at scale 0.75; parallel ResNet34 at scale 1.3), evaluates each as every system it
supports with both voting backends, predicts a folder of pairs, and writes the solver's and the voting's
results on fixed inputs. Timings are removed from the files it keeps, so ``diff -r`` is the check.
Runs in about five minutes on two cores.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

TIME_KEYS = re.compile(r'"(timings_ms|seconds|[a-z_]*_s|[a-z_]*_ms|ms_[a-z_]*|time[a-z_]*|elapsed[a-z_]*|wall[a-z_]*|'
                       r'started|finished|date|hostname|cpu|machine|python|torch_version|version)"')


def cli(module: str, *args: str) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, "-m", f"mvpvnet.cli.{module}", *args], check=True, env=env,
                   stdout=subprocess.DEVNULL)


def scrub(folder: Path) -> None:
    """Drop the files and fields that hold wall-clock time, and the binary checkpoints (their weights are
    compared through the state hash written beside them)."""
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        if p.suffix in (".pt", ".png", ".ts", ".onnx"):
            if p.suffix == ".pt":
                import torch
                ck = torch.load(p, weights_only=False)
                state = ck["model_state"]
                digest = {k: float(v.double().sum()) for k, v in state.items()}
                p.with_suffix(".pt.json").write_text(json.dumps(
                    {"state": digest, "keys": sorted(k for k in ck if k not in ("optimizer_state",)),
                     "global_step": ck.get("global_step"), "keypoint_cov_scale": ck.get("keypoint_cov_scale"),
                     "min_mask_pixels": ck.get("min_mask_pixels")}, indent=1, sort_keys=True, default=str))
            elif p.suffix == ".png" and "overlays" not in p.parts:
                continue
            p.unlink()
            continue
        text = p.read_text().replace(str(folder), "<out>")
        p.write_text(text)
        if p.suffix == ".csv":  # wall-clock columns
            import csv
            import io
            rows = list(csv.reader(io.StringIO(text)))
            if rows:
                drop = {i for i, h in enumerate(rows[0]) if TIME_KEYS.fullmatch(f'"{h}"')}
                buf = io.StringIO()
                csv.writer(buf, lineterminator="\n").writerows([c for i, c in enumerate(r) if i not in drop] for r in rows)
                p.write_text(buf.getvalue())
        elif p.suffix in (".json", ".jsonl"):
            lines = p.read_text().splitlines()
            kept = []
            for line in (lines if p.suffix == ".jsonl" else ["\n".join(lines)]):
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError:
                    kept.append(line)
                    continue
                kept.append(json.dumps(_drop_times(obj), indent=None if p.suffix == ".jsonl" else 1, sort_keys=True))
            p.write_text("\n".join(kept) + "\n")


def _drop_times(obj):
    if isinstance(obj, dict):
        return {k: _drop_times(v) for k, v in obj.items() if not TIME_KEYS.fullmatch(f'"{k}"')}
    if isinstance(obj, list):
        return [_drop_times(v) for v in obj]
    if isinstance(obj, str) and ("/tmp" in obj or obj.startswith("/")):
        return "<path>"
    return obj


def solver_and_voting(out: Path) -> None:
    import torch
    import mvpvnet
    from mvpvnet.geometry import project
    from mvpvnet.voting import ransac_voting
    rng = np.random.default_rng(7)
    K = np.array([[675.6, 0, 640], [0, 675.6, 360], [0, 0, 1.0]])
    X = rng.uniform(-0.05, 0.05, (9, 3))
    R, t = np.eye(3), np.array([0.02, -0.01, 0.7])
    uvl = project(X, K, R, t) + rng.normal(0, 1.0, (9, 2))
    uvr = project(X, K, R, t + [-0.12, 0, 0]) + rng.normal(0, 1.0, (9, 2))
    cov = np.tile(np.diag([1.5, 0.8]), (9, 1, 1))
    res = {}

    def fields(r):
        return {k: np.asarray(v).tolist() if isinstance(v, (np.ndarray, list, tuple, float, bool, int)) else str(v)
                for k, v in r._asdict().items()}

    res["stereo"] = fields(mvpvnet.solve_stereo_pnp(X, uvl, uvr, K, 0.12, cov, cov))
    res["mono"] = fields(mvpvnet.solve_pnp(X, uvl, K, cov))
    uvs = [uvl, uvr, project(X, K, R, t + [0, 0.08, 0]) + 50.0]
    Ts = [np.eye(4), np.eye(4), np.eye(4)]
    Ts[1][0, 3], Ts[2][1, 3] = -0.12, 0.08
    res["multi"] = fields(mvpvnet.solve_multiview_pnp(X, uvs, [K] * 3, Ts, [cov] * 3))
    res["batch"] = fields(mvpvnet.solve_stereo_pnp_batch(np.stack([X] * 3), np.stack([uvl] * 3), np.stack([uvr] * 3),
                                                         K, 0.12, np.stack([cov] * 3), np.stack([cov] * 3)))
    # voting on an ellipse of noisy unit vectors towards 9 keypoints, both backends
    H, W = 60, 80
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    mask = (((uu - 40) / 25.0) ** 2 + ((vv - 30) / 15.0) ** 2 < 1)[None]
    kps = torch.tensor(rng.uniform([10, 10], [70, 50], (9, 2)), dtype=torch.float32)
    d = kps[:, :, None, None] - torch.stack([uu, vv]).float()[None]
    d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-6)
    g = torch.Generator().manual_seed(3)
    a = torch.randn(9, H, W, generator=g) * 0.05
    c, s = torch.cos(a), torch.sin(a)
    field = torch.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], 1)[None]
    for backend in ("torch", "cpp"):
        v = ransac_voting(mask, field, backend=backend, seed=0)
        res[f"voting_{backend}"] = {k: np.asarray(getattr(v, k)).tolist() for k in v._fields
                                    if isinstance(getattr(v, k), (torch.Tensor, np.ndarray))}
    (out / "solver_voting.json").write_text(json.dumps(res, indent=1, sort_keys=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    args = ap.parse_args()
    out = Path(args.out).resolve()
    if out.exists():
        shutil.rmtree(out)
    data, runs = out / "data", out / "runs"
    cli("synth", str(data), "--objects", "bottle_0", "--textures", "0", "1", "2", "--poses", "2", "--frames", "2",
        "--scale", "0.2", "--seed", "3", "--rig", "trinocular", "--quiet", "--texture-per-pose")
    configs = Path(__file__).resolve().parents[1] / "configs"
    common = [f"data.root={data}", "data.object=bottle_0", f"train.out_dir={runs}", "data.test_texture=0",
              "train.max_steps=6", "train.batch_size=2", "train.val_every=3", "train.threads=1",
              "augment.crop_px=[48, 64]", "data.max_val_samples=2", "train.log_every=1", "data.cache=false"]
    jobs = {"mono": ["--config", str(configs / "demo.yaml"), "name=mono"],
            "stereo": ["--config", str(configs / "demo.yaml"), "name=stereo", "system=stereo",
                       "data.image_scale=0.75"],
            "parallel34": ["--config", str(configs / "demo.yaml"), "name=parallel34", "system=parallel",
                           "model.backbone=resnet34", "data.image_scale=1.3"]}
    for name, args_ in jobs.items():
        cli("train", *args_, *common)
        ck = runs / name / "best.pt"
        modes = ["stereo"] if name == "stereo" else ["mono", "parallel"]
        for backend in ("torch", "cpp"):
            cli("evaluate", "--checkpoint", str(ck), "--out", str(out / f"eval_{name}_{backend}"), "--overlays", "1",
                "--voting-backend", backend, "--device", "cpu", *sum((["--mode", m] for m in modes), []))
        if name == "mono":
            cli("evaluate", "--checkpoint", str(ck), "--out", str(out / "eval_mono_all_cameras"), "--overlays", "0",
                "--mode", "parallel", "--cameras", "all", "--textures", "all", "--no-priors", "--device", "cpu")
            pairs = out / "pairs"
            pairs.mkdir()
            for i, f in enumerate(sorted((data / "bottle_0").glob("texture_0_pose_*/*_L.png"))[:3]):
                shutil.copy(f, pairs / f"{i:02d}_L.png")
                shutil.copy(f.with_name(f.name.replace("_L.png", "_R.png")), pairs / f"{i:02d}_R.png")
            cli("predict", "--checkpoint", str(ck), "--mode", "parallel", "--pairs", str(pairs),
                "--out", str(out / "predict_parallel"), "--device", "cpu")
    solver_and_voting(out)
    shutil.rmtree(data)
    shutil.rmtree(out / "pairs")
    scrub(out)
    print(f"snapshot written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
