"""The ``make demo`` job: the thesis's central claim on a CPU in minutes.

``python -m mvpvnet.demo [--system SYSTEM] [--object OBJECT] [key=value ...]`` (overrides of ``configs/demo.yaml``,
e.g. ``train.max_steps=400``; ``make demo SYSTEM=stereo18 OBJECT=mug_0``). SYSTEM: ``parallel`` (the default: the
single-view network trained on both cameras' images, reported as Mono-18 and Parallel-18), ``mono`` (the same on
the left images only), ``stereo18`` / ``stereo34`` (the network on the stacked pair, ResNet18 / ResNet34 layers:
first the single-view network of that backbone, then the stereo network initialised from it and trained on the
pairs; reported as Stereo-18 / Stereo-34). OBJECT: ``bottle_0`` (the default) or ``mug_0``.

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

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .config import ConfigError, load_config, parse_override

__all__ = ["DemoResult", "run_demo", "demo_stages", "main", "DEFAULT_CONFIG", "DEMO_SYSTEMS", "DEMO_OBJECTS"]

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "demo.yaml"


DEMO_SYSTEMS = ("parallel", "mono", "stereo18", "stereo34")
DEMO_OBJECTS = ("bottle_0", "mug_0")
# the mug's azimuth shows only in its handle: keypoints on its axis and handle (docs/conventions.md; on fresh mug
# scenes Parallel's AUC 18 -> 49 %, its keypoints 17 -> 7 px off, against the 8 FPS points of the bottle)
OBJECT_KEYPOINTS = {"mug_0": "axis9"}
# the stereo network's second stage: initialised from the single-view network, trained on pair windows wide
# enough for the rig's disparity at the demo's scale (51-89 px on bottle_0's test pairs; benchmarks/RESULTS.md)
STEREO_STAGE = ["train.max_steps=1600", "train.lr=1e-3", "augment.crop_px=[96,160]"]


@dataclass
class DemoResult:
    table: str
    mae_m: dict  # mode -> MAE of the frames it did not fail, m (nan: every frame failed)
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
                  texture_per_pose=bool(s["texture_per_pose"]), workers=int(s["workers"]), scene=s["scene"])
    train_textures = [int(t) for t in s["textures"] if t != test]
    if train_textures:  # many short sequences: every pose is a new table, placement and light
        generate(root, textures=train_textures, poses=int(s["poses"]), frames=int(s["frames"]), **common)
    if isinstance(test, int) and test in [int(t) for t in s["textures"]]:
        generate(root, textures=[test], poses=int(s["test_poses"] if s["test_poses"] is not None else s["poses"]),
                 frames=int(s["test_frames"] if s["test_frames"] is not None else s["frames"]), **common)
    return root


def calibrate(cfg: dict, result, modes=("mono", "parallel"), progress: bool = True) -> Path:
    """Render (once, cached) the calibration scenes -- fresh sequences of the held-out texture, another seed --
    and write ``calibrated.pt`` (the best weights with the calibration of ``modes``) into the run folder."""
    from .data.synth import generate
    from .eval.calibrate import calibrate_checkpoint
    s = cfg["synth"]
    if int(s["calibration_seed"]) == int(cfg["seed"]):
        raise ValueError(f"synth.calibration_seed: {s['calibration_seed']} is the training seed; the calibration "
                         "scenes need another one")
    root = Path(f"{cfg['data']['root']}_calibration")
    generate(root, objects=[cfg["data"]["object"]], textures=[int(result.test_texture)],
             poses=int(s["calibration_poses"]), frames=int(s["calibration_frames"]), scale=float(s["scale"]),
             seed=int(s["calibration_seed"]), texture_per_pose=True, workers=int(s["workers"]), progress=progress,
             scene=s["scene"])
    out = Path(result.run_dir) / "calibrated.pt"
    calibrate_checkpoint(result.best_checkpoint, root, out=out, modes=list(modes), overwrite=True,
                         progress=progress)
    return out


def _check_system(cfg: dict) -> None:
    """A stage trains the single-view network (on the left images, or on both cameras' as Parallel's) or the stereo
    one initialised from it; ``system=`` as an override is refused (it is ``--system``'s)."""
    if cfg["system"] not in ("mono", "parallel", "stereo"):
        raise ConfigError(f"config key 'system': the demo trains mono, parallel or stereo networks; got "
                          f"{cfg['system']!r}")


def demo_stages(argv, system: str = "parallel", object_name: str = "bottle_0") -> list[list[str]]:
    """The override lists (of ``configs/demo.yaml``) of the runs the demo of ``system`` on ``object_name`` trains,
    in order: one for mono / parallel; two for stereo18 / stereo34, the single-view network of that backbone and
    then the stereo network initialised from its ``best.pt``. ``argv``: the user's key=value overrides, applied
    to every stage; ``system`` and ``model.pretrained`` are the recipe's (ConfigError)."""
    if system not in DEMO_SYSTEMS:
        raise ConfigError(f"--system: expected one of {', '.join(DEMO_SYSTEMS)}, got {system!r}")
    if object_name not in DEMO_OBJECTS:
        raise ConfigError(f"--object: expected one of {', '.join(DEMO_OBJECTS)}, got {object_name!r}")
    given, kept = {}, []  # the user's last value of each key; the overrides every stage takes
    for arg in argv:
        key, value = parse_override(str(arg))
        if key in ("system", "model.pretrained"):
            raise ConfigError(f"config key {key!r}: the demo's recipe sets it; pick the system with --system "
                              f"{{{','.join(DEMO_SYSTEMS)}}} (got the override {arg!r})")
        given[key] = value
        if key != "name":  # each stage gets its own run folder
            kept.append(arg)
    name = given.get("name") or ("demo" if (system, object_name) == ("parallel", "bottle_0")
                                 else f"demo_{system}_{object_name}")
    root = "data/demo" if object_name == "bottle_0" else f"data/demo_{object_name}"
    if given.get("synth.scene") not in (None, "plain"):  # its own folder: the generator keeps frames that exist
        root += f"_{given['synth.scene']}"
    base = [f"data.root={root}", f"data.object={object_name}", f"synth.objects=[{object_name}]"]
    if object_name in OBJECT_KEYPOINTS:
        base.append(f"data.keypoints={OBJECT_KEYPOINTS[object_name]}")
    if not system.startswith("stereo"):
        return [base + [f"name={name}"] + (["system=mono"] if system == "mono" else []) + kept]
    backbone = f"model.backbone={'resnet34' if system == 'stereo34' else 'resnet18'}"
    return [base + [f"name={name}_views", backbone] + kept,
            base + [f"name={name}", "system=stereo", backbone] + STEREO_STAGE + kept]


def _stage_config(overrides: list[str], pretrained: Path | None = None) -> dict:
    extra = [] if pretrained is None else [f"model.pretrained={pretrained}"]
    cfg = load_config(_demo_config_path(), overrides + extra)
    _check_system(cfg)
    return cfg


def run_demo(stages: list[list[str]], *, progress: bool = True) -> DemoResult:
    """Synthesise, train the stages of :func:`demo_stages` (each from the one before's ``best.pt``), calibrate and
    evaluate the last one on the held-out texture (Mono-18 and Parallel-18, or Stereo); returns the numbers."""
    from .eval.run import evaluate_checkpoint
    from .train.trainer import train
    times = {"synthesis_s": 0.0, "training_s": 0.0}
    best = None
    for overrides in stages:
        cfg = _stage_config(overrides, best)
        t0 = time.time()
        synthesize(cfg)
        times["synthesis_s"] += time.time() - t0
        t0 = time.time()
        result = train(cfg, resume=False)[0]
        times["training_s"] += time.time() - t0
        best = result.best_checkpoint
    modes = ["stereo"] if cfg["system"] == "stereo" else ["mono", "parallel"]
    checkpoint = result.best_checkpoint
    if int(cfg["synth"]["calibration_poses"]) > 0:
        t0 = time.time()
        try:
            checkpoint = calibrate(cfg, result, modes, progress)
        except ValueError as exc:  # e.g. a network that poses (almost) no calibration frame right
            print(f"mvpvnet.demo: no calibration ({exc}); evaluating {checkpoint} with the validity rule alone",
                  file=sys.stderr)
        times["calibration_s"] = time.time() - t0
    t0 = time.time()
    eval_dir = Path(result.run_dir) / "eval"
    rep = evaluate_checkpoint(checkpoint, cfg["data"]["root"], object_name=cfg["data"]["object"],
                              textures=[result.test_texture], modes=modes, out_dir=eval_dir,
                              priors=cfg["eval"]["priors"], max_samples=cfg["data"]["max_test_samples"],
                              overlays=cfg["eval"]["overlays"], progress=progress)
    times["evaluation_s"] = time.time() - t0
    table = rep.files["summary_md"].read_text()
    mae = {m: rep.summaries[m]["average"]["mae_m"] for m in modes}  # None: every frame failed
    return DemoResult(table, {m: float("nan") if v is None else float(v) for m, v in mae.items()}, rep.out_dir,
                      times, dict(rep.labels))


def _parse(argv: list[str]):
    import argparse
    ap = argparse.ArgumentParser(prog="python -m mvpvnet.demo", add_help=False)
    ap.add_argument("--system", default="parallel")
    ap.add_argument("--object", default="bottle_0")
    args, rest = ap.parse_known_args(argv)
    flags = [a for a in rest if a.startswith("-")]
    if flags:
        raise ConfigError(f"unknown option {flags[0]!r}: the demo takes --system, --object and key=value overrides")
    return args.system, args.object, rest


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    try:
        system, object_name, overrides = _parse(argv)
        stages = demo_stages(overrides, system, object_name)
        for overrides in stages:  # every stage's keys checked before anything runs
            _stage_config(overrides)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"mvpvnet.demo: {exc}", file=sys.stderr)
        return 2
    start = time.time()
    res = run_demo(stages)
    print()
    print(res.table)
    mae = {m: f"{res.labels[m]} " + ("-: every frame failed" if math.isnan(v) else f"{1000 * v:.1f} mm")
           for m, v in res.mae_m.items()}
    mono, par = res.mae_m.get("mono"), res.mae_m.get("parallel")
    if mono is not None and par is not None and not (math.isnan(mono) or math.isnan(par)):
        claim = "holds" if par < mono else "does not hold"
        print(f"MAE {mae['mono']} -> {mae['parallel']} ({mono / par:.1f}x): the thesis's claim (both views beat one) "
              f"{claim} on this run; MAE averages only the frames each system did not fail (see the failed counts)")
    else:
        failed = any(math.isnan(v) for v in res.mae_m.values())
        print("MAE " + ", ".join(mae.values()) + ("" if failed else ", over the frames it did not fail (see the failed count)"))
    print(f"pictures: {res.eval_dir / 'overlays'} (green ground truth, estimates in colour; mask yellow) "
          f"and {res.eval_dir / 'accuracy_curve.png'}")
    print(f"numbers: {res.eval_dir / 'summary.json'}, {res.eval_dir / 'per_sample.csv'}")
    print("time: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in res.seconds.items()) +
          f", total {time.time() - start:.0f} s")
    return 0  # the job ran; the verdict above is a measurement, not an error


if __name__ == "__main__":
    sys.exit(main())
