"""Poses for your own frames: image pairs, folders of pairs, stereo videos -> poses.jsonl / CSV / BOP / overlays.

:func:`predict_folder` is what ``mvpvnet-predict`` runs: it reads frames from a source
(:func:`pair_source`, :func:`folder_source`, :func:`video_source`), brings them to the network's
images (rectified through a :class:`mvpvnet.predict.rig.StereoRig` when a calibration is given, and resized to
the network's pixel scale), runs :class:`mvpvnet.Predictor` in batches and writes, in input order:

- ``poses.jsonl``: one JSON object per frame (see :func:`frame_record`);
- ``poses.csv``: index, name, valid, reason, R (9, row-major), t (m), views used, total ms;
- ``bop_results.csv``: the valid poses in the BOP results format (:mod:`mvpvnet.io.bop`);
- ``run.json``: checkpoint, mode, the rectified K and baseline the poses and keypoints refer to;
- ``overlays/<name>_L.png`` / ``_R.png`` (``overlays=True``): the 3D box and the voted keypoints.

Before anything is written, every image file of a file source is looked at (readable, an image, the left
and right of a pair of one size, a size the calibration or the network's K fits: PNGs by their header,
other formats when decoded) and the first frame is read and checked. The outputs are written into a
hidden folder inside ``out_dir`` and moved into place when every frame is done: a run that stops with an
error (a damaged frame, a full disk, Ctrl-C) leaves ``out_dir`` as it was.

Frames: R, t map the model into the left camera; with a calibration that is the raw (physical) left
camera (``R``, ``t``) and the rectified one (``R_rectified``, ``t_rectified``). Keypoints and
covariances are in the pixels of the rectified left / right images at the rectified size of the rig
(``run.json`` ``K_rectified``), or of the input images when they come rectified.
"""
from __future__ import annotations

import csv
import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..io.images import imwrite
from .input_geometry import input_geometry, input_predictor
from .outputs import (CSV_HEADER, StagedOutputs, check_out_dir, csv_row, draw_frame, frame_record, json_clean,
                      model_box_corners)
from .sources import Frame, check_files, check_frame, folder_source, pair_source

__all__ = ["load_model", "PredictRun", "predict_folder"]


# ------------------------------------------------------------------------------------------ model
def load_model(path, network=None, map_location="cpu"):
    """(net, meta) of a training checkpoint, or of a network exported by ``mvpvnet-export`` (which
    carries the same prediction keys). ``network``: an exported file or module to run instead of the
    checkpoint's weights. meta holds keypoints_3d, K, baseline, min_mask_pixels, image_scale and what
    else the checkpoint records (object_name, config)."""
    from .. import checkpoint as ckpt
    from .export import is_exported, load_exported
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint: no such file {path}")
    if is_exported(path):
        net, meta = load_exported(path)
    else:
        try:
            ck = ckpt.load(path, require=ckpt.PREDICTION_KEYS, map_location=map_location)
        except Exception as e:  # noqa: BLE001 - a file torch cannot read is a user error here
            raise ValueError(f"checkpoint: {path} is not an mvpvnet checkpoint ({str(e).splitlines()[0][:300]})") \
                from None
        net = ckpt.build_net(ck, source=f"checkpoint: {path}")
        meta = {k: v for k, v in ck.items() if k in ckpt.META_KEYS + ("config",)}  # config: the data, for overlays
    for key in ("keypoints_3d", "K"):
        if meta.get(key) is None:
            raise ValueError(f"checkpoint: {path} lacks {key!r}, which prediction needs")
    if network is not None:
        if isinstance(network, (str, Path)):
            if not Path(network).is_file():
                raise ValueError(f"network: no such file {network}")
            net, _ = load_exported(network)
        else:
            net = network
        if net.num_keypoints != len(meta["keypoints_3d"]):
            raise ValueError(f"network: predicts {net.num_keypoints} keypoints, the checkpoint has "
                             f"{len(meta['keypoints_3d'])}")
    return net, meta


# ------------------------------------------------------------------------------------------ the run
@dataclass
class PredictRun:
    """What :func:`predict_folder` did: the output folder, files written, frames and valid poses."""
    out_dir: Path
    files: dict
    n_frames: int
    n_valid: int
    records: list = field(default_factory=list)



def _batches(source: Iterable[Frame], size: int) -> Iterator[list[Frame]]:
    batch: list[Frame] = []
    for f in source:
        if batch and (f.left.shape != batch[0].left.shape):
            yield batch
            batch = []
        batch.append(f)
        if len(batch) >= size:
            yield batch
            batch = []
    if batch:
        yield batch


def predict_folder(checkpoint, source, out_dir, *, mode: str | None = None, calibration=None,
                   right_calibration=None, calibration_units: str = "m", network=None, device=None,
                   batch: int = 1, overlays: bool = False, overwrite: bool = False, progress: bool = True,
                   priors: bool = True, model_path=None, obj_id: int = 1, alpha: float = 0.0,
                   predictor_kwargs: dict | None = None) -> PredictRun:
    """Predict the pose in every frame of ``source`` and write the outputs into ``out_dir``.

    checkpoint: a checkpoint of ``mvpvnet-train`` or a network from ``mvpvnet-export``.
    source: a :class:`FrameSource`, a folder of pairs / TOD-layout folder, or a (left, right) pair of
        image paths.
    mode: "mono", "parallel" or "stereo" (default: the network's, "stereo" for a views=2 net).
    calibration: a :class:`mvpvnet.predict.rig.StereoRig`, or a calibration file (``right_calibration``: the
        right ROS camera_info file); the frames are then the raw images of that rig.
    network: an exported network (file or module) to run instead of the checkpoint's weights.
    batch: frames per network forward. overlays: write overlays/. overwrite: replace the poses of a
    previous run in a non-empty ``out_dir`` (otherwise ValueError). obj_id: the object's BOP id (>= 1) in
    bop_results.csv.
    Returns a :class:`PredictRun`. User mistakes raise ValueError with one line naming the argument; a
    run that stops (error or Ctrl-C) leaves ``out_dir`` as it was.
    """
    from ..io.bop import BOPResult, write_bop_results
    from .rig import StereoRig
    from ..systems import default_system, image_views, require_system

    if int(batch) < 1:
        raise ValueError(f"batch: expected >= 1, got {batch}")
    obj_id = _check_obj_id(obj_id)
    out_dir = Path(out_dir)
    check_out_dir(out_dir, overwrite)
    net, meta = load_model(checkpoint, network)
    if mode is None:
        mode = default_system(net.views)
    require_system(mode, "mode")
    if net.views != (2 if mode == "stereo" else 1):
        raise ValueError(f"mode {mode!r}: needs a views={2 if mode == 'stereo' else 1} network, this one has "
                         f"views={net.views} (try mode={default_system(net.views)!r})")
    rig = calibration
    if calibration is not None and not isinstance(calibration, StereoRig):
        rig = StereoRig.from_file(calibration, right_calibration, units=calibration_units, alpha=alpha)
    views = image_views(mode)
    if source is None:
        raise ValueError("source: give a FrameSource, a folder of pairs, or a (left, right) pair of image paths")
    if isinstance(source, (str, Path)):
        source = folder_source(source, need_right=views == 2)
    elif isinstance(source, (tuple, list)):
        source = pair_source(*source)

    geoms: dict = {}
    predictors: dict = {}

    def prepare(shape):
        """The geometry and Predictor of frames of ``shape`` (a ValueError when nothing fits them)."""
        key = tuple(shape)
        if key not in geoms:
            geoms[key] = input_geometry(meta, shape, rig=rig, camera=source.camera if rig is None else None)
            predictors[key] = input_predictor(net, meta, geoms[key], mode, device=device, priors=priors,
                                             **(predictor_kwargs or {}))
        return geoms[key], predictors[key]

    # everything that can be checked before a file is written: the image files, then the first frame
    for k, (shape, where) in enumerate(check_files(source).items()):
        try:
            prepare(shape)
        except ValueError as exc:
            raise ValueError(f"{exc} ({where} is the first frame of this size)" if k else str(exc)) from None
    t_read = time.perf_counter()
    it = iter(source)
    first = next(it, None)
    first_read_ms = (time.perf_counter() - t_read) * 1e3
    if first is not None:
        check_frame(first, views, mode)
        prepare(first.left.shape)
        it = itertools.chain([first], it)
    corners = model_box_corners(meta, model_path) if overlays else None

    names = {"poses_jsonl": "poses.jsonl", "poses_csv": "poses.csv", "bop_csv": "bop_results.csv",
             "run_json": "run.json"}
    files: dict = {k: out_dir / n for k, n in names.items()}
    if overlays:
        files["overlays"] = []
    from tqdm.auto import tqdm
    records, bop = [], []
    n_valid = 0
    import cv2
    with StagedOutputs(out_dir, overwrite) as staged, \
            tqdm(total=source.length, desc=f"predict {mode}", unit="frame", disable=not progress,
                 dynamic_ncols=True) as bar:
        if overlays:
            staged.path("overlays").mkdir()
        # surrogateescape: a name from a non-UTF-8 path is written as its own bytes
        with open(staged.path(names["poses_jsonl"]), "w", encoding="utf-8") as fj, \
                open(staged.path(names["poses_csv"]), "w", newline="", encoding="utf-8",
                     errors="surrogateescape") as fc:
            writer = csv.writer(fc)
            writer.writerow(CSV_HEADER)
            pending_ms = first_read_ms  # the first frame was read above
            while True:
                t_read = time.perf_counter()
                chunk: list[Frame] = []
                for f in it:
                    chunk.append(f)
                    if len(chunk) >= int(batch) or chunk[0].left.shape != f.left.shape:
                        break
                read_ms = (time.perf_counter() - t_read) * 1e3 + pending_ms
                pending_ms = 0.0
                if not chunk:
                    break
                for group in _batches(chunk, int(batch)):
                    for f in group:
                        check_frame(f, views, mode)
                    geom, pred = prepare(group[0].left.shape)
                    t0 = time.perf_counter()
                    nets = [geom.network_images(f.left, f.right if views == 2 else None) for f in group]
                    rect_ms = (time.perf_counter() - t0) * 1e3 / len(group)
                    L = np.stack([n[0] for n in nets])
                    Rt = np.stack([n[1] for n in nets]) if views == 2 else None
                    preds = pred.predict(L, Rt) if Rt is not None else pred.predict(L)
                    for f, p in zip(group, preds):
                        rec = frame_record(f, p, geom, {"read": read_ms / len(chunk), "rectify": rect_ms})
                        fj.write(json.dumps(rec) + "\n")
                        writer.writerow(csv_row(rec))
                        records.append(rec)
                        if rec["valid"]:
                            n_valid += 1
                            bop.append(BOPResult(f.scene_id, f.im_id, obj_id, 1.0, np.asarray(rec["R"]),
                                                 np.asarray(rec["t"]), rec["timings_ms"]["total"] / 1e3))
                        if overlays:
                            native = geom.native_images(f.left, f.right if views == 2 else None)
                            for v, pic in enumerate(draw_frame(native, rec, p, geom, corners, mode)):
                                name = f"{f.name}_{'LR'[v]}.png"
                                imwrite(staged.path("overlays") / name, cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
                                files["overlays"].append(out_dir / "overlays" / name)
                        bar.update(1)
        write_bop_results(staged.path(names["bop_csv"]), bop)
        run = {"checkpoint": str(checkpoint), "network": None if network is None else str(network), "mode": mode,
               "source": source.description, "frames": len(records), "valid": n_valid, "obj_id": obj_id,
               "pose_frame": "raw left camera (R, t); rectified left camera (R_rectified, t_rectified)"
               if rig is not None else "left camera (the input images are rectified)",
               "keypoints_frame": "pixels of the rectified images at rectified_size (K_rectified)",
               "geometry": None if first is None else geoms[tuple(first.left.shape)].summary()}
        staged.path(names["run_json"]).write_text(json.dumps(json_clean(run), indent=2) + "\n", encoding="utf-8")
        staged.commit()
    return PredictRun(out_dir, files, len(records), n_valid, records)


def _check_obj_id(obj_id) -> int:
    """A BOP object id: an integer >= 1."""
    if isinstance(obj_id, bool) or not isinstance(obj_id, (int, np.integer)) or obj_id < 1:
        raise ValueError(f"obj_id: BOP object ids are integers >= 1, got {obj_id!r}")
    return int(obj_id)
