"""``mvpvnet-calibrate``'s library half: fit a checkpoint's ``FrameCalibration`` per system on frames it was
never shown and write the calibrated checkpoint (the numbers: :mod:`mvpvnet.eval.calibration`)."""
from __future__ import annotations

import numpy as np

from .calibration import calibrate_system

__all__ = ["calibrate_checkpoint"]


def calibrate_checkpoint(checkpoint, data_root, *, out, textures=None, modes=None, object_name=None, model_path=None,
                         max_samples: int | None = None, overwrite: bool = False, device=None, progress: bool = True):
    """Fit the ``FrameCalibration`` of every system in ``modes`` (default: all the network runs as) on the
    frames of ``textures`` (default: all) under ``data_root`` -- frames with known poses that the network was
    neither trained nor tested on (a root other than its training data's: fresh ``mvpvnet-synth`` scenes, or
    labelled frames of one's own) -- and write the checkpoint with them (field ``calibration``, one entry per
    system) to ``out``, atomically. ``out`` must not exist unless ``overwrite``. Returns {mode: (calibration,
    FrameOutcomes)}."""
    from pathlib import Path

    import torch

    from .. import checkpoint as ckpt
    from ..data.tod import TODDataset
    from ..data.tod_labels import SampleError
    from .run import _spaced, build_net, checkpoint_modes, dataset_predictor, dataset_textures, load_checkpoint
    ck = load_checkpoint(checkpoint)
    out = Path(out)
    if out.exists() and not overwrite:
        raise ValueError(f"out: {out} exists; pass overwrite to replace it")
    data_cfg = (ck.get("config") or {}).get("data") or {}
    trained_on = data_cfg.get("root")
    if trained_on is not None and Path(trained_on).resolve() == Path(data_root).resolve():
        raise ValueError(f"data_root: {data_root} is the network's own training data (its training, validation and "
                         "test frames); calibrate on frames it was never shown, e.g. fresh mvpvnet-synth scenes")
    object_name = object_name or ck.get("object_name") or data_cfg.get("object")
    dataset = TODDataset(data_root, object_name, model_path=model_path, keypoints=np.asarray(ck["keypoints_3d"]))
    textures = dataset_textures(dataset, list(dataset.textures) if textures is None else textures,
                                f"{data_root}/{object_name}")
    idx = [i for i, e in enumerate(dataset.entries) if int(e[0]) in textures]
    if max_samples is not None and len(idx) > max_samples:
        idx = _spaced(idx, max_samples)
    modes = checkpoint_modes(ck, modes)
    device = torch.device(device or "cpu")
    net = build_net(ck, device, source=str(checkpoint))
    samples = []
    for i in idx:
        try:
            samples.append(dataset[i])
        except SampleError:
            continue
    if not samples:
        raise ValueError(f"data_root: no readable frames of textures {textures} under {data_root}")
    first = samples[0]
    rescale = ckpt.ImageRescale.of(first.left.shape, ckpt.image_scale(ck))
    symmetric = bool(getattr(dataset, "symmetric", ck.get("symmetric", False)))
    fitted = {}
    for m in modes:
        predictor = dataset_predictor(net, dict(ck, baseline=float(first.baseline)), rescale.intrinsics(first.K), m,
                                      True, device)
        fitted[m] = calibrate_system(predictor, samples, symmetric, ckpt.image_scale(ck), progress)
    calibration = dict(ck.get("calibration") or {})
    calibration.update({m: cal.to_dict() for m, (cal, _) in fitted.items()})
    ckpt.save(dict(ck, calibration=calibration), out)
    return fitted
