"""The ``make demo`` job: the thesis's central claim on a CPU in minutes.

``python -m mvpvnet.demo [key=value ...]`` (overrides of ``configs/demo.yaml``, e.g. ``train.epochs=4``):

1. synthesises (and caches) a small TOD-layout stereo set with :func:`mvpvnet.data.synth.generate`;
2. trains the single-view PVNet on both cameras' images of the training textures, each alone (leave-one-texture-out;
   ``system=mono``: the left images only);
3. calibrates the confidence, the validity gate and the pose covariance of both systems on fresh scenes of
   the held-out texture rendered with another seed (``synth.calibration_*``; ``mvpvnet-calibrate``), written
   to ``calibrated.pt`` beside ``best.pt``;
4. evaluates those weights on the held-out texture's test frames as Mono-18 and as Parallel-18 (each view
   alone through the network, then the joint stereo PnP);
5. prints the summary table and where the pictures are.

Fusing the views helps because mono depth comes from apparent size -- a keypoint error of δ px over a
keypoint spread of s px moves the depth by about Z·δ/s -- while stereo depth comes from disparity
f·b/Z, and the rig's baseline (0.12 m) is wider than the keypoint spread of the object (~0.05 m RMS),
and a bias shared by both views (e.g. keypoints pulled towards the object centre) cancels in the
disparity but not in the apparent size.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .config import ConfigError, load_config

__all__ = ["DemoResult", "run_demo", "main", "DEFAULT_CONFIG"]

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "demo.yaml"


@dataclass
class DemoResult:
    table: str
    mae_mono_m: float
    mae_parallel_m: float
    eval_dir: Path
    seconds: dict
    labels: dict  # system -> the label every table uses (e.g. "Pr-18/cpu")


def _demo_config_path() -> Path:
    for path in (DEFAULT_CONFIG, Path.cwd() / "configs" / "demo.yaml"):
        if path.is_file():
            return path
    raise FileNotFoundError(f"configs/demo.yaml: not found beside the package ({DEFAULT_CONFIG}) nor in "
                            f"{Path.cwd()}; run the demo from the repository root (make demo)")


def synthesize(cfg: dict) -> Path:
    """Generate the configured synthetic set under ``data.root`` (a no-op when it is already complete)."""
    from .data.synth import generate
    s = cfg["synth"]
    root = Path(cfg["data"]["root"])
    test = cfg["data"]["test_texture"]
    common = dict(objects=list(s["objects"]), scale=float(s["scale"]), seed=int(cfg["seed"]),
                  texture_per_pose=bool(s["texture_per_pose"]), workers=int(s["workers"]))
    train_textures = [int(t) for t in s["textures"] if t != test]
    if train_textures:  # many short sequences: every pose is a new table, placement and light
        generate(root, textures=train_textures, poses=int(s["poses"]), frames=int(s["frames"]), **common)
    if isinstance(test, int) and test in [int(t) for t in s["textures"]]:
        generate(root, textures=[test], poses=int(s["test_poses"] if s["test_poses"] is not None else s["poses"]),
                 frames=int(s["test_frames"] if s["test_frames"] is not None else s["frames"]), **common)
    return root


def calibrate(cfg: dict, result, progress: bool = True) -> Path:
    """Render (once, cached) the calibration scenes -- fresh sequences of the held-out texture, another seed --
    and write ``calibrated.pt`` (the best weights with the calibration of Mono and Parallel) into the run folder."""
    from .data.synth import generate
    from .eval.calibrate import calibrate_checkpoint
    s = cfg["synth"]
    if int(s["calibration_seed"]) == int(cfg["seed"]):
        raise ValueError(f"synth.calibration_seed: {s['calibration_seed']} is the training seed; the calibration "
                         "scenes need another one")
    root = Path(f"{cfg['data']['root']}_calibration")
    generate(root, objects=[cfg["data"]["object"]], textures=[int(result.test_texture)],
             poses=int(s["calibration_poses"]), frames=int(s["calibration_frames"]), scale=float(s["scale"]),
             seed=int(s["calibration_seed"]), texture_per_pose=True, workers=int(s["workers"]), progress=progress)
    out = Path(result.run_dir) / "calibrated.pt"
    calibrate_checkpoint(result.best_checkpoint, root, out=out, modes=["mono", "parallel"], overwrite=True,
                         progress=progress)
    return out


def _check_system(cfg: dict) -> None:
    """The demo trains a single-view network (on the left images, or on both cameras' as Parallel's) and reports it
    as Mono-18 and Parallel-18: another system is an override it cannot honour, refused."""
    if cfg["system"] not in ("mono", "parallel"):
        raise ConfigError(f"config key 'system': the demo trains the single-view network (mono or parallel) and "
                          f"reports it as Mono-18 and Parallel-18; got {cfg['system']!r} (train it with mvpvnet-train "
                          f"--config configs/stereo18.yaml or configs/stereo34.yaml)")


def run_demo(cfg: dict, *, progress: bool = True) -> DemoResult:
    """Synthesise, train the single-view net, evaluate it as Mono-18 and Parallel-18; returns the numbers."""
    from .eval.run import evaluate_checkpoint
    from .train.trainer import train
    times = {}
    t0 = time.time()
    synthesize(cfg)
    times["synthesis_s"] = time.time() - t0
    _check_system(cfg)
    t0 = time.time()
    result = train(cfg, resume=False)[0]
    times["training_s"] = time.time() - t0
    checkpoint = result.best_checkpoint
    if int(cfg["synth"]["calibration_poses"]) > 0:
        t0 = time.time()
        checkpoint = calibrate(cfg, result, progress)
        times["calibration_s"] = time.time() - t0
    t0 = time.time()
    eval_dir = Path(result.run_dir) / "eval"
    rep = evaluate_checkpoint(checkpoint, cfg["data"]["root"], object_name=cfg["data"]["object"],
                              textures=[result.test_texture], modes=["mono", "parallel"], out_dir=eval_dir,
                              priors=cfg["eval"]["priors"], max_samples=cfg["data"]["max_test_samples"],
                              overlays=cfg["eval"]["overlays"], progress=progress)
    times["evaluation_s"] = time.time() - t0
    table = rep.files["summary_md"].read_text()
    mae = {m: rep.summaries[m]["average"]["mae_m"] for m in ("mono", "parallel")}  # None: every frame failed
    return DemoResult(table, *(float("nan") if mae[m] is None else float(mae[m]) for m in ("mono", "parallel")),
                      rep.out_dir, times, dict(rep.labels))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    try:
        cfg = load_config(_demo_config_path(), argv)
        _check_system(cfg)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"mvpvnet.demo: {exc}", file=sys.stderr)
        return 2
    start = time.time()
    res = run_demo(cfg)
    print()
    print(res.table)
    ratio = res.mae_mono_m / res.mae_parallel_m if res.mae_parallel_m else float("nan")
    claim = "holds" if res.mae_parallel_m < res.mae_mono_m else "does not hold"
    print(f"MAE {res.labels['mono']} {1000 * res.mae_mono_m:.1f} mm -> {res.labels['parallel']} "
          f"{1000 * res.mae_parallel_m:.1f} mm ({ratio:.1f}x): the thesis's claim (both views beat one) {claim} "
          f"on this run; MAE averages only the frames each system did not fail (see the failed counts)")
    print(f"pictures: {res.eval_dir / 'overlays'} (green ground truth, blue Mono, magenta Parallel; mask yellow) "
          f"and {res.eval_dir / 'accuracy_curve.png'}")
    print(f"numbers: {res.eval_dir / 'summary.json'}, {res.eval_dir / 'per_sample.csv'}")
    print("time: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in res.seconds.items()) +
          f", total {time.time() - start:.0f} s")
    return 0  # the job ran; the verdict above is a measurement, not an error


if __name__ == "__main__":
    sys.exit(main())
