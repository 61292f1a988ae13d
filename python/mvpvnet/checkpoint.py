"""The checkpoint format: what a training run writes and what prediction, evaluation and resume read.

A checkpoint is a dict saved with ``torch.save`` (unpickled on load: load only checkpoints you trust):

- the network: ``model_config`` (PVNet keyword arguments), ``model_state``;
- what prediction needs: ``keypoints_3d`` (K,3) m, ``K`` (3,3) of the network's images (the stored images resized
  by ``image_scale``), ``baseline`` m, ``min_mask_pixels`` (the smallest training mask, N_min of the detection
  prior; 0 = unknown), and what makes it faster and surer (``META_KEYS``: e.g. ``locator``, ``calibration``);
- the run: ``system``, ``object_name``, ``test_texture``, ``symmetric``, ``diameter_m``, ``config``;
- the training state: ``optimizer_state``, ``scheduler_state``, ``scaler_state``, ``rng_state``, ``epoch``,
  ``batch_in_epoch``, ``global_step``, ``best_score``, ``best_epoch``, ``history``, ``train_seconds``.

:func:`training_checkpoint` writes these keys, :func:`save` writes the file atomically, :func:`load`
reads it and checks its fields (:func:`check_fields`: kinds and ranges, e.g. ``baseline`` 0..10 m, ``K``
a camera matrix with positive focal lengths), :func:`build_net` rebuilds the network and
:func:`restore_training` puts a run back where it stopped. The rules that tie a checkpoint to images live here too:
:class:`ImageRescale` (stored image -> network image under ``image_scale``, and back) and :func:`min_mask_pixels`.
"""
from __future__ import annotations

import contextlib
import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

from .data.splits import leave_one_texture_out
from .geometry import scale_intrinsics
from .io.calibration import MAX_BASELINE_M, check_intrinsics
from .io.files import free_space

__all__ = ["PREDICTION_KEYS", "EVALUATION_KEYS", "TRAINING_KEYS", "META_KEYS", "save", "load", "check_fields",
           "build_net", "min_mask_pixels", "predictor_kwargs", "image_scale",
           "training_split", "ImageRescale", "load_state", "training_checkpoint", "restore_training", "ResumePoint", "rng_state", "set_rng_state"]

PREDICTION_KEYS = ("model_config", "model_state")  # the least a Predictor can be built from
# what a prediction needs beside the network: a checkpoint's, or an exported network's JSON metadata
META_KEYS = ("keypoints_3d", "K", "image_size", "baseline", "min_mask_pixels", "image_scale", "object_name", "system",
             "keypoint_cov_scale", "depth_range_m", "hull_points_3d", "calibration", "two_stage", "locator")
EVALUATION_KEYS = ("model_config", "model_state", "keypoints_3d", "K", "baseline")
TRAINING_KEYS = ("model_state", "optimizer_state", "scheduler_state", "rng_state", "epoch", "batch_in_epoch",
                 "global_step", "best_score", "best_epoch", "history", "min_mask_pixels")


# ------------------------------------------------------------------------------------------- files
def save(state: dict, path: str | Path) -> None:
    """torch.save to a temporary file in the same folder, fsync, then os.replace: a kill mid-write
    leaves the previous checkpoint intact. A write that fails (disk full, permissions) removes the
    temporary file and raises OSError naming the path and the free space."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError) or (isinstance(exc, RuntimeError) and "write" in str(exc).lower()):
            err = getattr(exc, "strerror", None) or " ".join(str(exc).split())
            raise OSError(getattr(exc, "errno", None) or 0,
                          f"cannot write checkpoint {path}: {err} ({free_space(path.parent)})") from exc
        raise


def _describe(obj) -> str:
    if isinstance(obj, dict):
        return f"a dict with keys {sorted(map(str, obj))[:8]}"
    return f"a {type(obj).__module__}.{type(obj).__name__}"


def load(path, *, require: Sequence[str] = EVALUATION_KEYS, map_location="cpu") -> dict:
    """Read a checkpoint and check it holds the keys ``require``.

    FileNotFoundError for a missing file; ValueError naming the path and saying what the file is
    for one that is not a checkpoint (truncated or not a torch file, not a dict, a bare state_dict,
    missing keys).
    """
    if isinstance(path, (str, os.PathLike)):
        path = Path(path)
        if not path.is_file():
            if path.is_dir():
                raise ValueError(f"{path}: is a folder; expected a checkpoint file (best.pt / last.pt)")
            raise FileNotFoundError(f"checkpoint not found: {path}")
    expected = "expected a checkpoint written by mvpvnet-train"
    try:
        ck = torch.load(path, map_location=map_location, weights_only=False)
    except (FileNotFoundError, PermissionError, IsADirectoryError):
        raise
    except Exception as exc:  # torch raises RuntimeError / UnpicklingError / EOFError / ... for a bad file
        size = ""
        with contextlib.suppress(OSError):
            size = f", {Path(path).stat().st_size} bytes"
        why = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise ValueError(f"{path}: not a readable torch file (truncated or another format{size}: "
                         f"{type(exc).__name__}: {why}); {expected}") from None
    if not isinstance(ck, dict):
        raise ValueError(f"{path}: holds {_describe(ck)}, not a checkpoint dict; {expected}")
    missing = [key for key in require if key not in ck]
    if missing:
        bare = ck and all(isinstance(v, torch.Tensor) for v in ck.values())
        what = "a bare state_dict (network weights only)" if bare else _describe(ck)
        raise ValueError(f"{path}: checkpoint lacks {', '.join(map(repr, missing))} (it holds {what}); {expected}")
    check_fields(ck, str(path) if isinstance(path, Path) else "checkpoint", require)
    return ck


# ------------------------------------------------------------------------------------------ fields
def _real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _count(v) -> bool:
    return _int(v) and v >= 0


def _finite(lo: float, hi: float = float("inf"), lo_open: bool = False):
    return lambda v: _real(v) and np.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi


def _points(v) -> bool:
    try:
        a = np.asarray(v)
    except (TypeError, ValueError, RuntimeError):
        return False
    return (a.dtype.kind in "iuf" and a.ndim == 2 and a.shape[0] >= 1 and a.shape[1] == 3
            and bool(np.all(np.isfinite(a))))


def _is(*types):
    return lambda v: isinstance(v, types)


# field -> (test, what it must be); None stands for "not recorded" except in the fields a reader requires
_FIELD_RULES = {
    "model_config": (_is(dict), "a dict of PVNet keyword arguments"),
    "keypoints_3d": (_points, "finite (K, 3) model keypoints in metres"),
    "hull_points_3d": (_points, "finite (M, 3) model outline points in metres"),
    "depth_range_m": (lambda v: isinstance(v, (list, tuple)) and len(v) == 2 and all(_finite(0.0, lo_open=True)(x) for x in v)
                      and v[0] <= v[1], "[near, far] object depths in metres, 0 < near <= far"),
    "image_size": (lambda v: isinstance(v, (list, tuple)) and len(v) == 2 and all(_int(x) and 1 <= x <= 32768 for x in v),
                   "[width, height] of the training images, integers 1..32768"),
    "baseline": (_finite(0.0, MAX_BASELINE_M), f"a number 0..{MAX_BASELINE_M:g} (metres)"),
    "min_mask_pixels": (_count, "an integer >= 0"),
    "image_scale": (_finite(0.0, lo_open=True), "a finite number > 0"),
    "keypoint_cov_scale": (_finite(0.0, lo_open=True), "a finite number > 0"),
    "object_name": (_is(str), "a string"),
    "system": (_is(str), "a string"),
    "test_texture": (_count, "an integer >= 0"),
    "symmetric": (_is(bool, np.bool_), "true or false"),
    "diameter_m": (_finite(0.0, lo_open=True), "a finite number > 0 (metres)"),
    "epoch": (_count, "an integer >= 0"),
    "batch_in_epoch": (_count, "an integer >= 0"),
    "global_step": (_count, "an integer >= 0"),
    "best_epoch": (lambda v: _int(v) and v >= -1, "an integer >= -1 (-1: none yet)"),
    "best_score": (lambda v: _real(v) and not np.isnan(v), "a number"),
    "history": (_is(list, tuple), "a list"),
    "train_seconds": (_finite(0.0), "a finite number >= 0"),
    "rng_state": (_is(dict), "a dict of generator states"),
    "config": (_is(dict), "the run's config (a dict)"),
    "calibration": (_is(dict), "a mapping of systems to their calibration (mvpvnet-calibrate)"),
    "two_stage": (lambda v: isinstance(v, dict) and _finite(0.0, 1.0, lo_open=True)(v.get("coarse_scale"))
                  and v["coarse_scale"] < 1 and isinstance(v.get("window_px"), (list, tuple)) and len(v["window_px"]) == 2
                  and all(_int(x) and x >= 16 for x in v["window_px"]),
                  "{coarse_scale: a number in (0, 1), window_px: [height, width], integers >= 16}"),
    "locator": (lambda v: isinstance(v, dict) and set(v) == {"weight", "bias"}, "{weight: [numbers], bias: number}"),
}
_CONFIG_RULES = {  # the config entries evaluation and split drawing read
    "data": (_is(dict), "a mapping"),
    "data.root": (_is(str, os.PathLike), "a path"),
    "data.object": (_is(str), "a string"),
    "data.model_path": (_is(str, os.PathLike), "a path"),
    "data.val_fraction": (_finite(0.0, 1.0), "a number 0..1"),
    "seed": (_int, "an integer"),
}


def _refuse(source: str, field: str, what: str, value) -> ValueError:
    big = isinstance(value, (dict, list, tuple, np.ndarray, torch.Tensor))
    text = _describe(value) if big else f"{type(value).__name__} {value!r}"
    return ValueError(f"{source}: {field}: expected {what}, got {text[:80]}")


def check_fields(ck: dict, source: str = "checkpoint", require: Sequence[str] = ()) -> None:
    """ValueError ``"<source>: <field>: expected ..."`` for a field of ``ck`` of the wrong kind or out of
    range (a string baseline, a K with a zero focal length, a config that is not a mapping, negative
    counters). A field that is absent or None passes unless it is in ``require``."""
    for field, value in ck.items():
        if value is None:
            if field in require:
                raise ValueError(f"{source}: {field}: is None; expected a value")
            continue
        if field == "K":
            check_intrinsics(value.numpy() if isinstance(value, torch.Tensor) else value, f"{source}: K")
            continue
        rule = _FIELD_RULES.get(field)
        if rule is not None and not rule[0](value):
            raise _refuse(source, field, rule[1], value)
    cfg = ck.get("config") or {}
    for key, (test, what) in _CONFIG_RULES.items():
        node = cfg
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None and not test(node):
            raise _refuse(source, f"config.{key}", what, node)


def load_state(module, state, what: str, source="checkpoint") -> None:
    """``module.load_state_dict(state)``, a mismatch raised as ValueError saying what differs (missing
    or unexpected keys, shapes: another architecture) instead of torch's RuntimeError."""
    if not isinstance(state, dict):
        raise ValueError(f"{source}: {what} is {_describe(state)}, expected a state_dict")
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        text = " ".join(str(exc).split())
        kinds = [name for key, name in (("Missing key", "missing keys"), ("Unexpected key", "unexpected keys"),
                                        ("size mismatch", f"{text.count('size mismatch')} size mismatches"))
                 if key in text]
        summary = f" ({', '.join(kinds)})" if kinds else ""
        raise ValueError(f"{source}: {what} does not fit the network{summary} - another architecture or "
                         f"version?: {text[:300]}") from None


def build_net(ck: dict, device=None, source="checkpoint"):
    """The checkpoint's PVNet with its weights, in eval mode (on ``device`` when given). ValueError
    when ``model_config`` is not a PVNet's or ``model_state`` does not fit it."""
    from .nets.pvnet import PVNet
    cfg = ck.get("model_config")
    if not isinstance(cfg, dict):
        raise ValueError(f"{source}: model_config is {_describe(cfg)}, expected the PVNet keyword arguments")
    try:
        net = PVNet(**cfg)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: model_config {cfg} does not build a PVNet: {exc}") from None
    load_state(net, ck["model_state"], "model_state", source)
    if device is not None:
        net = net.to(device)
    return net.eval()


# ------------------------------------------------------------------------------------------- rules
def min_mask_pixels(ck: dict) -> int | None:
    """N_min of the detection prior recorded in ``ck`` (the smallest training mask); None when the
    checkpoint does not know it (absent, or 0), so the predictor's default applies."""
    value = ck.get("min_mask_pixels")
    return int(value) if value else None


def predictor_kwargs(ck: dict, mode: str | None = None) -> dict:
    """The ``Predictor`` keyword arguments a checkpoint (or an exported network's metadata) sets: the
    detection prior's N_min (:func:`min_mask_pixels`), the keypoint covariance scale and the depths the
    network was trained at and the model's outline points, where recorded, and system ``mode``'s
    calibration (``mvpvnet-calibrate``) where there is one, the two-stage inference of a network trained
    for its coarse pass (``two_stage``: coarse_scale, window_px) and the network's object ``locator``.
    The one rule of every path from a checkpoint to a Predictor; arguments a caller gives win over it."""
    kwargs = {}
    n_min = min_mask_pixels(ck)
    if n_min is not None:
        kwargs["min_mask_pixels"] = n_min
    if ck.get("keypoint_cov_scale") is not None:
        kwargs["keypoint_cov_scale"] = float(ck["keypoint_cov_scale"])
    if ck.get("depth_range_m") is not None:
        kwargs["depth_range_m"] = (float(ck["depth_range_m"][0]), float(ck["depth_range_m"][1]))
    if ck.get("hull_points_3d") is not None:
        kwargs["hull_points_3d"] = np.asarray(ck["hull_points_3d"], np.float64)
    if ck.get("two_stage") is not None:
        kwargs["coarse_scale"] = float(ck["two_stage"]["coarse_scale"])
        kwargs["window_px"] = tuple(int(v) for v in ck["two_stage"]["window_px"])
    if ck.get("locator") is not None:
        kwargs["locator"] = ck["locator"]
    if mode is not None and (ck.get("calibration") or {}).get(mode) is not None:
        kwargs["calibration"] = ck["calibration"][mode]
    return kwargs


def image_scale(ck: dict, override: float | None = None) -> float:
    """Resize factor from stored images to the network's: ``override`` when given, else the
    checkpoint's ``image_scale`` (1 when absent)."""
    return float(ck.get("image_scale", 1.0) if override is None else override)


def training_split(ck: dict, dataset, test_texture: int | None = None):
    """The leave-one-texture-out split (train, val, test) of ``dataset`` that the run of ``ck`` drew: its
    held-out texture (``test_texture`` overrides it), its ``data.val_fraction`` (0.15 when absent) and
    its ``seed`` -- so a script can find the run's seen validation frames again."""
    cfg = ck.get("config") or {}
    data = cfg.get("data") or {}
    tex = ck.get("test_texture") if test_texture is None else test_texture
    return leave_one_texture_out(dataset, int(tex or 0), val_fraction=float(data.get("val_fraction") or 0.15),
                                 seed=int(cfg.get("seed") or 0))


@dataclass(frozen=True)
class ImageRescale:
    """Stored (H, W) images resized by ``scale`` for the network: size ``max(8, round(H * scale))`` by
    ``max(8, round(W * scale))`` (unchanged at scale 1), area interpolation when shrinking, linear when
    enlarging, nearest for masks. Pixel centres map as u' = sx (u + 0.5) - 0.5, and K with them
    (:func:`mvpvnet.geometry.scale_intrinsics`)."""
    height: int
    width: int
    scale: float

    @classmethod
    def of(cls, shape, scale: float) -> "ImageRescale":
        """For an image (or mask) of shape ``(H, W, ...)``."""
        return cls(int(shape[0]), int(shape[1]), float(scale))

    @property
    def size(self) -> tuple[int, int]:
        """(h, w) of the network's images."""
        if self.scale == 1.0:
            return self.height, self.width
        return max(8, int(round(self.height * self.scale))), max(8, int(round(self.width * self.scale)))

    @property
    def factors(self) -> tuple[float, float]:
        """(sx, sy): network pixels per stored pixel."""
        h, w = self.size
        return w / self.width, h / self.height

    def image(self, img: np.ndarray) -> np.ndarray:
        """Stored image -> network image (the same array at scale 1)."""
        if self.scale == 1.0:
            return img
        import cv2
        h, w = self.size
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if self.scale < 1 else cv2.INTER_LINEAR)

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """Stored mask -> network mask (bool, nearest)."""
        import cv2
        h, w = self.size
        return cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0

    def stored_mask(self, mask: np.ndarray) -> np.ndarray:
        """Network mask -> stored size (nearest); returned as is when it already has that size."""
        import cv2
        if mask.shape == (self.height, self.width):
            return mask
        return cv2.resize(mask.astype(np.uint8), (self.width, self.height), interpolation=cv2.INTER_NEAREST) > 0

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K (3,3) of the stored image -> K of the network image."""
        sx, sy = self.factors
        return scale_intrinsics(K, sx, sy)

    def network_px(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) stored pixel coordinates -> network pixel coordinates (a new array)."""
        sx, sy = self.factors
        out = np.array(uv, copy=True)
        out[..., 0] = sx * (out[..., 0] + 0.5) - 0.5
        out[..., 1] = sy * (out[..., 1] + 0.5) - 0.5
        return out

    def stored_px(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) network pixel coordinates -> stored pixel coordinates (a new float64 array)."""
        sx, sy = self.factors
        out = np.asarray(uv, np.float64).copy()
        out[..., 0] = (out[..., 0] + 0.5) / sx - 0.5
        out[..., 1] = (out[..., 1] + 0.5) / sy - 0.5
        return out


# ---------------------------------------------------------------------------------------- training
def rng_state() -> dict:
    """The torch, numpy and Python (and CUDA) generator states."""
    st = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def training_checkpoint(*, net, keypoints_3d, K, image_size, depth_range_m, hull_points_3d, baseline: float,
                        min_mask: int | None, two_stage: dict | None,
                        image_scale: float,
                        system: str, object_name: str, test_texture: int, symmetric: bool, diameter_m: float,
                        optimizer, scheduler, scaler, epoch: int, batch_in_epoch: int, step: int, config: dict,
                        best_score: float, best_epoch: int, history: Sequence, seconds: float) -> dict:
    """The checkpoint dict of a training run at (epoch, batch_in_epoch); the RNG states are taken now."""
    return {
        "model_config": dict(net.config),
        "model_state": {k: v.detach().cpu().contiguous().clone() for k, v in net.state_dict().items()},
        "keypoints_3d": np.asarray(keypoints_3d, np.float64),
        "K": np.asarray(K, np.float64),
        "image_size": [int(image_size[0]), int(image_size[1])],  # (W, H) of the images K belongs to
        "depth_range_m": None if depth_range_m is None else [float(depth_range_m[0]), float(depth_range_m[1])],
        "hull_points_3d": None if hull_points_3d is None else np.asarray(hull_points_3d, np.float64),
        "two_stage": two_stage,
        "baseline": float(baseline),
        "min_mask_pixels": int(min_mask) if min_mask is not None else 0,
        "image_scale": float(image_scale),
        "system": system,
        "object_name": object_name,
        "test_texture": test_texture,
        "symmetric": bool(symmetric),
        "diameter_m": float(diameter_m),
        "optimizer_state": optimizer.state_dict(),
        "scheduler_state": scheduler.state_dict(),
        "scaler_state": scaler.state_dict() if scaler.is_enabled() else None,
        "rng_state": rng_state(),
        "epoch": int(epoch),
        "batch_in_epoch": int(batch_in_epoch),
        "global_step": int(step),
        "config": config,
        "best_score": best_score,
        "best_epoch": best_epoch,
        "history": list(history),
        "train_seconds": float(seconds),
    }


class ResumePoint(NamedTuple):
    """Where a restored run goes on: the counters and validation history of its checkpoint."""
    epoch: int
    batch_in_epoch: int
    step: int
    best_score: float
    best_epoch: int
    history: list
    min_mask: int | None
    train_seconds: float


def restore_training(ck: dict, net, optimizer, scheduler, scaler) -> ResumePoint:
    """Load the weights, optimiser, scheduler, scaler and RNG states of ``ck``; returns its counters."""
    load_state(net, ck["model_state"], "model_state", "resume checkpoint")
    load_state(optimizer, ck["optimizer_state"], "optimizer_state", "resume checkpoint")
    load_state(scheduler, ck["scheduler_state"], "scheduler_state", "resume checkpoint")
    if ck.get("scaler_state"):
        load_state(scaler, ck["scaler_state"], "scaler_state", "resume checkpoint")
    try:
        set_rng_state(ck["rng_state"])
    except (TypeError, ValueError, LookupError, AttributeError, RuntimeError) as exc:  # states a generator refuses
        raise ValueError(f"resume checkpoint: rng_state: damaged ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:120]})") from None
    return ResumePoint(ck["epoch"], ck["batch_in_epoch"], ck["global_step"], ck["best_score"], ck["best_epoch"],
                       ck["history"], min_mask_pixels(ck), ck.get("train_seconds", 0.0))

