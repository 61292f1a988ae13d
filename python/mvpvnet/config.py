"""Run configuration: YAML files plus ``key=value`` overrides, checked against one schema.

A configuration is a nested dict whose every leaf is declared in :data:`SCHEMA` with its allowed
types and default. :func:`load_config` merges, in order, the defaults, the YAML file and the
command-line overrides (dotted keys, values parsed as YAML scalars: ``train.lr=1e-4``,
``data.test_texture=all``, ``augment.background_dir=null``). An unknown key anywhere raises
:class:`ConfigError` naming it and listing the valid keys; a value of the wrong type, or a number
outside the key's documented range (:data:`RANGES`), raises naming the key, what it must be and the value.
"""
from __future__ import annotations

import copy
import math
import numbers
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from .systems import SYSTEMS

__all__ = ["ConfigError", "SCHEMA", "RANGES", "Range", "check_range", "default_config", "load_config",
           "apply_overrides", "validate", "get", "flatten", "dump_config"]


class ConfigError(ValueError):
    """A configuration file or override is wrong; the message names the key."""


_NUM = (int, float)
_NONE = type(None)

# dotted key -> (allowed types, default, help). bool is checked before int (bool is an int subclass).
SCHEMA: dict[str, tuple[tuple[type, ...], Any, str]] = {
    "name": ((str,), "run", "run name: output goes to <train.out_dir>/<name>/"),
    "seed": ((int,), 0, "seed of every random generator"),
    "system": ((str,), "mono", " | ".join(SYSTEMS) + ": which of the thesis's systems is trained"),
    # network
    "model.backbone": ((str,), "resnet18", "resnet18 | resnet34"),
    "model.num_keypoints": ((int,), 9, "keypoints voted for (8 FPS + centre)"),
    "model.pretrained": ((str, _NONE), None, "imagenet (torchvision's weights, downloaded once), a torchvision-layout "
                                             "ResNet state_dict, an mvpvnet checkpoint, or null (from scratch)"),
    "model.width": (_NUM, 1.0, "channel multiplier (1 = the thesis network; < 1 = the CPU-sized variant)"),
    "model.output_stride": ((int,), 8, "8 (the thesis network) | 16 (the CPU-sized variant)"),
    "model.head_stride": ((int,), 1, "1 (the thesis network: the last 3x3 convolution at full resolution) | 2 "
                                     "(the CPU-sized variant: at 1/2, outputs upsampled)"),
    # data
    "data.root": ((str,), "data/demo", "dataset root in the TOD layout"),
    "data.object": ((str,), "mug_0", "object name (folder under data.root)"),
    "data.model_path": ((str, _NONE), None, "object .obj path; null = <root>/objects/<object>.obj"),
    "data.keypoints": ((str,), "fps9", "keypoint set: fps9 (8 FPS + centre) | tod (the model's labelled keypoints) | axis9 (a mug's axis and handle)"),
    "data.test_texture": ((int, str), 0, "held-out texture 0..9, or 'all' for the ten splits in turn"),
    "data.val_fraction": (_NUM, 0.15, "seeded share of the training samples kept for validation"),
    "data.image_scale": (_NUM, 1.0, "resize factor applied to every loaded image (1 = as stored)"),
    "data.max_train_samples": ((int, _NONE), None, "cap on training samples (null = all)"),
    "data.max_val_samples": ((int, _NONE), None, "cap on validation samples (null = all)"),
    "data.max_test_samples": ((int, _NONE), None, "cap on test samples in evaluation (null = all)"),
    "data.num_workers": ((int,), 0, "DataLoader worker processes"),
    "data.cache": ((bool,), True, "keep decoded samples in memory (small sets only)"),
    # optimisation
    "train.epochs": ((int,), 150, "epochs"),
    "train.max_steps": ((int, _NONE), None, "stop after this many optimiser steps (null = no cap)"),
    "train.overwrite": ((bool,), False, "replace the checkpoints of an earlier run of the same name (else an error; --resume continues it)"),
    "train.max_minutes": (_NUM + (_NONE,), None, "stop at the end of the epoch past this wall time"),
    "train.batch_size": ((int,), 8, "samples per optimiser step (per process under DDP)"),
    "train.optimizer": ((str,), "adam", "adam | adamw | sgd"),
    "train.lr": (_NUM, 1e-3, "initial learning rate"),
    "train.weight_decay": (_NUM, 0.0, "weight decay"),
    "train.lr_milestones": ((list,), [20, 40, 60, 80, 100, 120], "epochs at which the lr is multiplied by lr_gamma"),
    "train.lr_gamma": (_NUM, 0.5, "lr decay factor at each milestone"),
    "train.lr_schedule": ((str,), "step", "step (lr_milestones, per epoch) | onecycle (warm-up then cosine "
                                          "decay over train.max_steps, per optimiser step)"),
    "train.warmup_fraction": (_NUM, 0.15, "onecycle: share of the steps spent warming up"),
    "train.grad_clip": (_NUM + (_NONE,), None, "max gradient norm (null = no clipping)"),
    "train.channels_last": ((bool,), True, "channels-last memory layout for the network (faster convolutions on "
                                           "CPU and CUDA; the same arithmetic)"),
    "train.precision": ((str,), "auto", "auto (bf16 on capable CPUs, fp16 AMP on CUDA) | fp32 | bf16 | fp16"),
    "train.device": ((str,), "auto", "auto | cpu | cuda | cuda:N"),
    "train.val_every": ((int,), 5, "validate every N epochs (and after the last)"),
    "train.checkpoint_every": ((int,), 1, "write last.pt every N epochs"),
    "train.log_every": ((int,), 10, "log the loss every N steps"),
    "train.out_dir": ((str,), "runs", "parent folder of run folders"),
    "train.tensorboard": ((bool,), True, "write TensorBoard events when the tensorboard package is installed"),
    "train.threads": ((int, _NONE), None, "torch CPU threads (null = torch's default)"),
    # augmentation (design.md, thesis §4.3)
    "augment.enabled": ((bool,), True, "switch every augmentation off at once"),
    "augment.brightness": (_NUM, 0.25, "colour jitter: brightness factor range 1 +- x"),
    "augment.contrast": (_NUM, 0.25, "colour jitter: contrast factor range 1 +- x"),
    "augment.saturation": (_NUM, 0.25, "colour jitter: saturation factor range 1 +- x"),
    "augment.hue": (_NUM, 0.04, "colour jitter: hue shift range +- x (fraction of the circle)"),
    "augment.blur_p": (_NUM, 0.3, "probability of a Gaussian blur"),
    "augment.blur_sigma_px": ((list,), [0.5, 1.5], "blur sigma range in pixels"),
    "augment.scale_range": ((list,), [0.8, 1.2], "random scale range about the image centre"),
    "augment.coarse_p": (_NUM, 0.0, "share of samples shown at coarse_scale x their scale (two-stage inference)"),
    "augment.coarse_scale": (_NUM, 0.5, "the coarse pass's image scale"),
    "augment.rotation_deg": (_NUM, 30.0, "max rotation about the optical axis (mono/parallel only)"),
    "augment.background_p": (_NUM, 0.5, "probability of replacing the background"),
    "augment.background_dir": ((str, _NONE), None, "folder of background images; null = procedural + skimage.data"),
    "augment.crop_px": ((list, _NONE), None, "train on random [height, width] crops that hold the object "
                                               "(null = whole images, the thesis's protocol)"),
    # evaluation
    "eval.priors": ((bool,), True, "single-object priors of thesis §3.4"),
    "eval.overlays": ((int,), 4, "samples drawn as overlay PNGs"),
    # synthetic data (demo / benchmark)
    "synth.objects": ((list,), ["mug_0"], "objects to synthesise"),
    "synth.textures": ((list,), [0, 1], "textures to synthesise"),
    "synth.poses": ((int,), 2, "poses per texture"),
    "synth.frames": ((int,), 40, "frames per pose"),
    "synth.scale": (_NUM, 0.25, "image scale relative to TOD's 1280x720"),
    "synth.texture_per_pose": ((bool,), False, "a new instance of each texture family for every pose sequence"),
    "synth.test_poses": ((int, _NONE), None, "pose sequences of the held-out texture (null = synth.poses)"),
    "synth.test_frames": ((int, _NONE), None, "frames per pose of the held-out texture (null = synth.frames)"),
    "synth.workers": ((int,), 2, "rendering processes"), "synth.scene": ((str,), "plain", "plain | tod (docs/synthetic.md)"),
    "synth.calibration_poses": ((int,), 0, "fresh held-out-texture sequences to calibrate on (0: none)"),
    "synth.calibration_frames": ((int,), 2, "frames per sequence"), "synth.calibration_seed": ((int,), 7, "their seed"),
}

@dataclass(frozen=True)
class Range:
    """The documented values of a numeric setting: ``low`` to ``high``, each end closed unless marked
    open; an infinite ``high`` admits every finite number (inf and NaN are never in a range)."""
    low: float
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False

    def __contains__(self, x) -> bool:
        if not _is_number(x) or (not isinstance(x, numbers.Integral) and not math.isfinite(x)):
            return False
        above = x > self.low if self.low_open else x >= self.low
        below = x < self.high if self.high_open else x <= self.high
        return above and below

    def __str__(self) -> str:
        if self.high == math.inf:
            return f"{'>' if self.low_open else '>='} {_fmt(self.low)}"
        return f"{'(' if self.low_open else '['}{_fmt(self.low)}, {_fmt(self.high)}{')' if self.high_open else ']'}"


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


_POSITIVE, _NON_NEGATIVE, _COUNT, _SIZE = Range(0, low_open=True), Range(0), Range(1), Range(0)
_UNIT = Range(0, 1)

# dotted key -> its documented range (docs/training.md, "Ranges"), checked by validate(). The upper ends
# keep a run's sizes and counts within what the machine and torch can hold: 2**32 - 1 is numpy's
# largest seed, 4 x TOD's 1280x720 the largest image, 4096 the largest crop.
RANGES: dict[str, Range] = {
    "seed": Range(0, 2 ** 32 - 1),
    "model.num_keypoints": Range(4, 256),
    "model.width": Range(0.125, 1.0),
    "data.test_texture": Range(0, 99),
    "data.val_fraction": Range(0, 1, high_open=True),
    "data.image_scale": Range(0.05, 4.0),
    "data.max_train_samples": _COUNT,
    "data.max_val_samples": _COUNT,
    "data.max_test_samples": _COUNT,
    "data.num_workers": Range(0, 256),
    "train.epochs": _COUNT,
    "train.max_steps": _COUNT,
    "train.max_minutes": _NON_NEGATIVE,
    "train.batch_size": Range(1, 65536),
    "train.lr": Range(0, 1, low_open=True),
    "train.weight_decay": _UNIT,
    "train.lr_gamma": Range(0, 1, low_open=True),
    "train.warmup_fraction": Range(0, 1, high_open=True),
    "train.grad_clip": _POSITIVE,
    "train.val_every": _COUNT,
    "train.checkpoint_every": _COUNT,
    "train.log_every": _COUNT,
    "train.threads": Range(1, 1024),
    "augment.brightness": _UNIT, "augment.contrast": _UNIT, "augment.saturation": _UNIT,
    "augment.hue": Range(0, 0.5),
    "augment.blur_p": _UNIT,
    "augment.blur_sigma_px": Range(0, 20, low_open=True),
    "augment.scale_range": Range(0.1, 10),
    "augment.coarse_p": _UNIT, "augment.coarse_scale": Range(0.1, 1, high_open=True),
    "augment.rotation_deg": Range(0, 180),
    "augment.background_p": _UNIT,
    "augment.crop_px": Range(16, 4096),
    "eval.overlays": _SIZE,
    "synth.poses": _SIZE, "synth.frames": _SIZE,
    "synth.scale": Range(0.05, 4.0),
    "synth.test_poses": _SIZE,
    "synth.test_frames": _SIZE,
    "synth.workers": Range(1, 256),
    "synth.calibration_poses": Range(0, 100000), "synth.calibration_frames": _SIZE,
    "synth.calibration_seed": Range(0, 2 ** 32 - 1),
}
# list settings: each item in the key's range; what the list is
_PAIRS = {"augment.blur_sigma_px": "[low, high] with low <= high, each",
          "augment.scale_range": "[low, high] with low <= high, each",
          "augment.crop_px": "null or [height, width], ints"}
_INT_ITEMS = ("augment.crop_px",)


def check_range(key: str, value, name: str) -> None:
    """Raise ConfigError ``"<name>: must be in <range>, got <value>"`` when ``value`` lies outside the
    documented range of config key ``key`` (:data:`RANGES`): the one rule for a library parameter or
    command-line flag that sets what the key sets (``name`` names it)."""
    if value not in RANGES[key] or (_integer(key) and not isinstance(value, numbers.Integral)):
        raise ConfigError(f"{name}: must be {_range_text(key)}, got {value!r}")


def _range_text(key: str) -> str:
    r = RANGES[key]
    if r.high != math.inf:
        return f"in {r}"
    return str(r) if _integer(key) else f"a finite number {r}"


def _integer(key: str) -> bool:
    return int in SCHEMA[key][0] and float not in SCHEMA[key][0]


def _run_name_ok(name: str) -> bool:
    """One path component: the run folder stays inside train.out_dir."""
    return name not in ("", ".", "..") and not any(c in name for c in ("/", "\\", "\0"))


_CHOICES = {
    "system": SYSTEMS,
    "model.backbone": ("resnet18", "resnet34"),
    "train.optimizer": ("adam", "adamw", "sgd"),
    "train.precision": ("auto", "fp32", "bf16", "fp16"),
    "train.lr_schedule": ("step", "onecycle"),
    "model.output_stride": (8, 16),
    "model.head_stride": (1, 2),
    "data.keypoints": ("fps9", "tod", "axis9"), "synth.scene": ("plain", "tod"),
}

_DEVICE_RE = re.compile(r"auto|cpu|cuda(:\d+)?")


def _valid_keys_text() -> str:
    return ", ".join(sorted(SCHEMA))


def _nest(flat: Mapping[str, Any]) -> dict:
    out: dict = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = copy.deepcopy(value)
    return out


def flatten(cfg: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {dotted key: leaf value}."""
    flat: dict[str, Any] = {}
    for key, value in cfg.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


def default_config() -> dict:
    """The schema's defaults as a nested dict (a fresh copy)."""
    return _nest({k: v[1] for k, v in SCHEMA.items()})


def _check_value(key: str, value: Any, source: str) -> Any:
    if key not in SCHEMA:
        raise ConfigError(f"unknown config key {key!r} ({source}); valid keys: {_valid_keys_text()}")
    types, _, _ = SCHEMA[key]
    if isinstance(value, str) and float in types and str not in types:
        try:  # YAML 1.1 reads "1e-4" as a string
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) and bool not in types:
        ok = False
    elif isinstance(value, int) and not isinstance(value, bool) and float in types:
        try:
            value, ok = float(value), True
        except OverflowError:  # an int past the floats: no setting reaches it
            raise ConfigError(f"config key {key!r} ({source}) must be {_range_text(key)}, got {value}") from None
    else:
        ok = isinstance(value, types)
    if not ok:
        names = "/".join("null" if t is _NONE else t.__name__ for t in types)
        raise ConfigError(f"config key {key!r} ({source}) must be {names}, got {value!r}")
    if key in _CHOICES and value not in _CHOICES[key]:
        raise ConfigError(f"config key {key!r} ({source}) must be one of {list(_CHOICES[key])}, got {value!r}")
    if key in _PAIRS and key not in _INT_ITEMS and isinstance(value, list):
        value = [_yaml_float(x) for x in value]
    return value


def _yaml_float(x):
    """A list item YAML 1.1 left a string ("1e-1") as the number it spells; anything else as it is."""
    if isinstance(x, str):
        try:
            return float(x)
        except ValueError:
            pass
    return x


def validate(cfg: Mapping[str, Any], source: str = "config") -> dict:
    """Check every leaf of a nested config; returns a nested copy with numbers coerced.

    Also checks cross-field rules (ranges, ``data.test_texture``). Raises ConfigError naming the key.
    """
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{source}: the top level must be a mapping of keys, got {type(cfg).__name__}")
    flat = flatten(cfg)
    for key in list(flat):
        # a section name given a scalar (e.g. "train: 3") shows up as an unknown leaf
        flat[key] = _check_value(key, flat[key], source)
    tt = flat.get("data.test_texture")
    if isinstance(tt, str) and tt != "all":
        raise ConfigError(f"config key 'data.test_texture' ({source}) must be 0..9 or 'all', got {tt!r}")
    name = flat.get("name")
    if name is not None and not _run_name_ok(name):
        raise ConfigError(f"config key 'name' ({source}): must be a single folder name (not empty, '.' or '..', "
                          f"no '/' or '\\') so that the run stays inside train.out_dir, got {name!r}")
    for key, allowed in RANGES.items():
        v = flat.get(key)
        if v is None or (key == "data.test_texture" and isinstance(v, str)):
            continue
        if key in _PAIRS:
            ok = len(v) == 2 and all(x in allowed and (isinstance(x, int) or key not in _INT_ITEMS) for x in v)
            if not ok or (key not in _INT_ITEMS and v[0] > v[1]):
                raise ConfigError(f"config key {key!r} ({source}): must be {_PAIRS[key]} in {allowed}, got {v!r}")
        else:
            check_range(key, v, f"config key {key!r} ({source})")
    if flat.get("train.lr_schedule") == "onecycle" and flat.get("train.max_steps", 1) is None:
        raise ConfigError(f"config key 'train.lr_schedule' ({source}): onecycle needs train.max_steps (the "
                          f"schedule's length in optimiser steps)")
    nk, kps = flat.get("model.num_keypoints"), flat.get("data.keypoints")
    if kps in ("fps9", "axis9") and nk is not None and nk != 9:
        raise ConfigError(f"config key 'model.num_keypoints' ({source}) must be 9 with data.keypoints={kps} "
                          f"(9 keypoints, the centre last), got {nk}")
    ms = flat.get("train.lr_milestones")
    if ms is not None and not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in ms):
        raise ConfigError(f"config key 'train.lr_milestones' ({source}) must be a list of epoch numbers (ints >= 0), "
                          f"got {ms!r}")
    for key in ("synth.textures",):
        v = flat.get(key)
        if v is not None and not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v):
            raise ConfigError(f"config key {key!r} ({source}) must be a list of texture numbers (ints >= 0), got {v!r}")
    dev = flat.get("train.device")
    if dev is not None and not _DEVICE_RE.fullmatch(dev):
        raise ConfigError(f"config key 'train.device' ({source}) must be auto, cpu, cuda or cuda:N, got {dev!r}")
    if flat.get("train.precision") == "fp16" and dev == "cpu":
        raise ConfigError(f"config key 'train.precision' ({source}): fp16 needs a CUDA device, but train.device is "
                          f"cpu (use bf16 or fp32 on a CPU)")
    for key, what in (("model.pretrained", "file"), ("augment.background_dir", "folder"),
                      ("data.model_path", "file")):
        v = flat.get(key)
        if v is None or (key == "model.pretrained" and v == "imagenet"):
            continue
        p = Path(v).expanduser()
        ok = p.is_file() if what == "file" else p.is_dir()
        if not ok:
            hint = " (or the word imagenet, or null)" if key == "model.pretrained" else " (or null)"
            state = "is a folder, not a file" if what == "file" and p.is_dir() else (
                "is a file, not a folder" if what == "folder" and p.is_file() else "does not exist")
            raise ConfigError(f"config key {key!r} ({source}): {v} {state}; expected the path of a {what}{hint}")
    out = flat.get("train.out_dir")
    if out is not None and Path(out).expanduser().is_file():
        raise ConfigError(f"config key 'train.out_dir' ({source}): {out} is a file; expected a folder (new or existing)")
    return _nest(flat)


def _merge(base: dict, update: Mapping) -> dict:
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


def parse_override(text: str) -> tuple[str, Any]:
    """``"train.lr=1e-4"`` -> ("train.lr", 0.0001); the value is parsed as a YAML scalar/list."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key=value; valid keys: {_valid_keys_text()}")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        raw.encode("utf-8")
    except UnicodeEncodeError:  # a path of non-UTF-8 bytes (surrogate-escaped in argv): YAML cannot hold it
        return key, raw.strip()
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {key!r}: cannot parse value {raw!r}: {exc}") from None
    if isinstance(value, str) and value.lower() in ("none",):
        value = None
    return key, value


def apply_overrides(cfg: Mapping[str, Any], overrides: Iterable[str]) -> dict:
    """Apply ``key=value`` strings to a nested config; returns a validated copy."""
    out = copy.deepcopy(dict(cfg))
    for text in overrides:
        key, value = parse_override(text)
        value = _check_value(key, value, f"override {text!r}")
        node = out
        for p in key.split(".")[:-1]:
            node = node.setdefault(p, {})
        node[key.split(".")[-1]] = value
    return validate(out, "overrides")


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> dict:
    """Defaults <- YAML file ``path`` (optional) <- ``overrides``; returns the validated nested dict.

    Raises ConfigError naming the file and key for a bad file, and FileNotFoundError for a missing one.
    """
    cfg = default_config()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        try:
            text = path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); save the config as UTF-8") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
        try:
            loaded = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None
        if not isinstance(loaded, Mapping):
            raise ConfigError(f"{path}: the top level must be a mapping of keys")
        loaded = validate(loaded, str(path))
        _merge(cfg, loaded)
    return apply_overrides(cfg, overrides)


def get(cfg: Mapping[str, Any], key: str) -> Any:
    """Value at a dotted key; raises ConfigError listing valid keys when absent."""
    node: Any = cfg
    for p in key.split("."):
        if not isinstance(node, Mapping) or p not in node:
            raise ConfigError(f"unknown config key {key!r}; valid keys: {_valid_keys_text()}")
        node = node[p]
    return node


def dump_config(cfg: Mapping[str, Any]) -> str:
    """YAML text of a config (sorted keys), as written beside a run."""
    return yaml.safe_dump(dict(cfg), sort_keys=True)
