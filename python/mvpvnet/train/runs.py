"""The run folder ``<train.out_dir>/<name>/`` (``.../<name>/T<k>/`` for ``data.test_texture: all``):
where a run writes, whether it can, and the temporary checkpoints a killed run left there."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..config import ConfigError
from ..io.files import process_running

__all__ = ["run_dir_for", "check_out_dir", "remove_stale_temp_files", "two_stage_settings", "training_depth_range",
           "add_locator", "pretrained_checkpoint"]

LOCATOR_FRAMES = 48  # training frames the object locator is fitted on


def run_dir_for(cfg: dict, test_texture: int) -> Path:
    """The folder of split ``test_texture`` of the run of ``cfg``."""
    base = Path(cfg["train"]["out_dir"]) / cfg["name"]
    return base / f"T{test_texture}" if cfg["data"]["test_texture"] == "all" else base


_TEMP_CHECKPOINT_RE = re.compile(r"\..+\.pt\.tmp(\d+)")  # checkpoint.save's temporary name: .<name>.tmp<pid>


def remove_stale_temp_files(run_dir) -> list[Path]:
    """Remove the temporary checkpoints in ``run_dir`` whose writer (the pid in the name) is no longer
    running: what a kill in the middle of a write leaves. Returns the removed paths."""
    removed = []
    try:
        entries = list(Path(run_dir).iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _TEMP_CHECKPOINT_RE.fullmatch(p.name)
        if m and not process_running(int(m.group(1))):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def check_out_dir(out_dir) -> None:
    """Refuse (ConfigError naming ``train.out_dir``) an output folder that is a file or cannot be
    written, before any work starts; creates it when it is new."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"config key 'train.out_dir': {out} is a file; expected a folder (new or existing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"config key 'train.out_dir': cannot write in {out} ({exc.strerror or exc})") from None


def two_stage_settings(augment_cfg: dict) -> dict | None:
    """The checkpoint's ``two_stage`` (coarse_scale, window_px) of a network trained for the coarse pass of
    two-stage inference (``augment.coarse_p`` > 0; the windows are at least its training crops), else None."""
    if not augment_cfg.get("enabled", True) or not (augment_cfg.get("coarse_p") or 0) > 0:
        return None
    return {"coarse_scale": float(augment_cfg["coarse_scale"]),
            "window_px": [int(v) for v in augment_cfg.get("crop_px") or (96, 128)]}


def training_depth_range(dataset, indices, augment_cfg: dict) -> tuple[float, float] | None:
    """(near, far) m: the depths of the object over the training frames ``indices``, widened by the scale
    augmentation (an object scaled by s looks as it does at depth z / s) -- the depths the network has seen
    the object at. None for a dataset without labels."""
    label = getattr(dataset, "label", None)
    if label is None or not len(indices):
        return None
    z = np.array([float(label(i).t[2]) for i in indices])
    z = z[np.isfinite(z) & (z > 0)]
    if not len(z):
        return None
    s_lo, s_hi = augment_cfg.get("scale_range", (1.0, 1.0)) if augment_cfg.get("enabled") else (1.0, 1.0)
    if augment_cfg.get("enabled") and augment_cfg.get("coarse_p", 0.0) > 0:
        s_lo *= augment_cfg.get("coarse_scale", 1.0)
    return float(z.min() / max(s_hi, 1.0)), float(z.max() / min(s_lo, 1.0))


def add_locator(best_path, train_set, device) -> bool:
    """Fit the network's object locator (:func:`mvpvnet.nets.locator.fit_locator`) with the weights of ``best_path``
    on up to ``LOCATOR_FRAMES`` of ``train_set``'s whole, unaugmented images and write it into that checkpoint
    (atomically) as ``locator``. Nothing to do when it holds one. Returns whether it holds one now."""
    from .. import checkpoint as ckpt
    from ..nets.locator import fit_locator
    from ..nets.pvnet import normalize_rgb
    ck = ckpt.load(best_path, require=ckpt.PREDICTION_KEYS)
    if ck.get("locator") is not None:
        return True
    net = ckpt.build_net(ck, source=str(best_path)).to(device).eval()
    picks = np.unique(np.linspace(0, len(train_set) - 1, min(LOCATOR_FRAMES, len(train_set))).round().astype(int))

    def inputs():
        for j in picks:
            images = train_set.load_views(int(j))[0]  # (V, H, W, 3): one network input
            yield normalize_rgb(images).reshape(1, -1, *images.shape[1:3]).to(device)

    try:
        locator = fit_locator(net, inputs())
    except ValueError as exc:
        print(f"[mvpvnet-train] {best_path}: no object locator ({exc}); images are decoded whole")
        return False
    ck["locator"] = locator.to_dict()
    ckpt.save(ck, best_path)
    return True


def pretrained_checkpoint(path) -> dict | None:
    """``model.pretrained`` when it names an mvpvnet checkpoint (a trained network to start from): the loaded
    checkpoint; None for ``imagenet``, None, or a torchvision-layout state_dict file (the network loads those)."""
    if path is None or path == "imagenet":
        return None
    from .. import checkpoint as ckpt
    try:
        ck = ckpt.load(path, require=())
        if not all(key in ck for key in ckpt.PREDICTION_KEYS):  # weights only (torchvision's): the network's to read
            return None
        ckpt.check_fields(ck, str(path), ckpt.PREDICTION_KEYS)
        return ck
    except ValueError as exc:
        raise ConfigError(f"config key 'model.pretrained': {exc}") from None
