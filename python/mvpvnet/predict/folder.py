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

Frames: R, t map the model into the left camera; with a calibration that is the raw (physical) left
camera (``R``, ``t``) and the rectified one (``R_rectified``, ``t_rectified``). Keypoints and
covariances are in the pixels of the rectified left / right images at the rectified size of the rig
(``run.json`` ``K_rectified``), or of the input images when they come rectified.
"""
from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..io.images import imwrite
from .outputs import (
    CSV_HEADER,
    OUTPUT_FILES,
    csv_row,
    draw_frame,
    frame_record,
    json_clean,
    model_box_corners,
    prepare_out_dir,
)
from .sources import (
    Frame,
    FrameSource,
    folder_source,
    open_source,
    pair_source,
    read_rgb,  # noqa: F401 - re-exported from its old path
    video_source,
)

__all__ = ["Frame", "FrameSource", "pair_source", "folder_source", "video_source", "open_source", "load_model",
           "InputGeometry", "PredictRun", "predict_folder", "frame_record", "OUTPUT_FILES"]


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
        raise ValueError(f"--checkpoint: no such file {path}")
    if is_exported(path):
        net, meta = load_exported(path)
    else:
        try:
            ck = ckpt.load(path, require=ckpt.PREDICTION_KEYS, map_location=map_location)
        except Exception as e:  # noqa: BLE001 - a file torch cannot read is a user error here
            raise ValueError(f"--checkpoint: {path} is not an mvpvnet checkpoint ({str(e).splitlines()[0][:300]})") \
                from None
        net = ckpt.build_net(ck, source=f"--checkpoint: {path}")
        meta = {k: v for k, v in ck.items() if k in ("keypoints_3d", "K", "baseline", "min_mask_pixels",
                                                     "image_scale", "object_name", "config", "system",
                                                     "keypoint_cov_scale")}
    for key in ("keypoints_3d", "K"):
        if meta.get(key) is None:
            raise ValueError(f"--checkpoint: {path} lacks {key!r}, which prediction needs")
    if network is not None:
        if isinstance(network, (str, Path)):
            if not Path(network).is_file():
                raise ValueError(f"--network: no such file {network}")
            net, _ = load_exported(network)
        else:
            net = network
        if net.num_keypoints != len(meta["keypoints_3d"]):
            raise ValueError(f"--network: predicts {net.num_keypoints} keypoints, the checkpoint has "
                             f"{len(meta['keypoints_3d'])}")
    return net, meta


# ------------------------------------------------------------------------------------------ geometry
@dataclass
class InputGeometry:
    """How input frames become the network's images, and what the outputs are relative to.

    native: rectified images at the input (rig) resolution -- the frame of the reported pixels;
    network: the same resized so the focal length equals the network's (``rescale``).
    """
    K_native: np.ndarray
    K_net: np.ndarray
    T_right: np.ndarray
    baseline: float | None
    rescale: object  # checkpoint.ImageRescale native -> network
    rig: object = None  # StereoRig at the native scale
    rig_net: object = None  # StereoRig rectifying directly to the network's scale
    layout: str = "horizontal"
    R_cam_rect: np.ndarray = field(default_factory=lambda: np.eye(3))

    def network_images(self, left, right):
        if self.rig_net is not None:
            return self.rig_net.rectify(left, right)
        return self.rescale.image(left), None if right is None else self.rescale.image(right)

    def native_images(self, left, right):
        if self.rig is not None:
            return self.rig.rectify(left, right)
        return left, right

    def summary(self) -> dict:
        d = {"K_rectified": self.K_native.tolist(), "rectified_size": [self.rescale.width, self.rescale.height],
             "K_network": self.K_net.tolist(), "network_size": list(self.rescale.size[::-1]),
             "baseline_m": self.baseline, "T_right": self.T_right.tolist(), "layout": self.layout}
        if self.rig is not None:
            d["calibration"] = self.rig.summary()
        return d


def _implied_size(K) -> tuple[float, float]:
    """(w, h) of the images a K belongs to, guessed from its principal point (about the centre)."""
    return 2.0 * (K[0, 2] + 0.5), 2.0 * (K[1, 2] + 0.5)


def input_geometry(meta: dict, shape, *, rig=None, camera=None) -> InputGeometry:
    """Geometry for frames of ``shape`` (H, W, ...) given the checkpoint ``meta`` and either a
    StereoRig (raw images), a source camera (K, baseline, (w, h)) of rectified images, or neither
    (rectified images at the network's resolution, or at the stored one before ``image_scale``)."""
    from ..checkpoint import ImageRescale
    from ..geometry import scale_intrinsics, stereo_right_transform
    K_ck = np.asarray(meta["K"], np.float64)
    f_net = float(K_ck[0, 0])
    h, w = int(shape[0]), int(shape[1])
    if rig is not None:
        rig.check_image(np.empty((h, w, 0)), "left")
        rig_net = rig.for_network(K_ck)
        rescale = ImageRescale(rig.rectified_size[1], rig.rectified_size[0], rig_net.scale)
        return InputGeometry(rig.K, rig_net.K, rig.T_right, rig.baseline, rescale, rig, rig_net, rig.layout, rig.R1.T)
    baseline = meta.get("baseline")
    if camera is not None:
        K_img, baseline, size, where = camera
        if size != (w, h):
            raise ValueError(f"{where}: camera is {size[0]}x{size[1]} but the images are {w}x{h}")
        scale = f_net / float(K_img[0, 0])
    else:
        iw, ih = _implied_size(K_ck)
        s_ck = float(meta.get("image_scale") or 1.0)
        if abs(w - iw) <= 0.1 * iw + 8 and abs(h - ih) <= 0.1 * ih + 8:
            scale = 1.0
            K_img = K_ck
        elif s_ck != 1.0 and abs(w * s_ck - iw) <= 0.1 * iw + 8 and abs(h * s_ck - ih) <= 0.1 * ih + 8:
            scale = s_ck
            K_img = scale_intrinsics(K_ck, 1.0 / s_ck, 1.0 / s_ck)
        else:
            raise ValueError(f"input: images are {w}x{h} but the network's K (fx={f_net:.1f}, cx={K_ck[0, 2]:.1f}, "
                             f"cy={K_ck[1, 2]:.1f}) belongs to images of about {iw:.0f}x{ih:.0f}; pass --calibration "
                             "for your camera")
    rescale = ImageRescale(h, w, scale)
    T_right = stereo_right_transform(float(baseline)) if baseline else np.eye(4)
    return InputGeometry(np.asarray(K_img, np.float64), rescale.intrinsics(K_img), T_right,
                         None if baseline is None else float(baseline), rescale)


def make_predictor(net, meta: dict, geom: InputGeometry, mode: str, *, device=None, priors=True, **kwargs):
    """A Predictor for the network images of ``geom``; non-horizontal rigs get their true right-camera
    transform (mono and parallel only: a stereo network has learnt horizontal disparities)."""
    from .predictor import Predictor
    from ..systems import image_views
    if image_views(mode) == 2:
        if not geom.baseline:
            raise ValueError(f"--mode {mode}: needs a stereo baseline (from the checkpoint or --calibration)")
        if geom.layout != "horizontal" and mode == "stereo":
            raise ValueError(f"--calibration: the rectified rig is {geom.layout} (camera 2 "
                             f"{'below/above' if geom.layout == 'vertical' else 'left of'} camera 1); a stereo "
                             "network is trained on horizontal pairs with the right camera on the right: use "
                             "--mode parallel or --mode mono" + (", or swap the cameras" if geom.layout !=
                                                                 "vertical" else ""))
    n_min = meta.get("min_mask_pixels")
    if n_min and "min_mask_pixels" not in kwargs:
        kwargs["min_mask_pixels"] = int(n_min)
    if meta.get("keypoint_cov_scale") is not None and "keypoint_cov_scale" not in kwargs:
        kwargs["keypoint_cov_scale"] = float(meta["keypoint_cov_scale"])
    rig = None
    if image_views(mode) == 2 and geom.layout != "horizontal":
        rig = [np.eye(4), np.asarray(geom.T_right, np.float64)]
    return Predictor(net, np.asarray(meta["keypoints_3d"], np.float64), geom.K_net,
                     geom.baseline if image_views(mode) == 2 else None, mode=mode, priors=priors, device=device,
                     T_cam_ref=rig, **kwargs)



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
    previous run in a non-empty ``out_dir`` (otherwise ValueError).
    Returns a :class:`PredictRun`. User mistakes raise ValueError with one line naming the argument.
    """
    from ..io.bop import BOPResult, write_bop_results
    from .rig import StereoRig
    from ..systems import default_system, image_views, require_system

    if int(batch) < 1:
        raise ValueError(f"--batch: expected >= 1, got {batch}")
    out_dir = Path(out_dir)
    net, meta = load_model(checkpoint, network)
    if mode is None:
        mode = default_system(net.views)
    require_system(mode, "--mode")
    if net.views != (2 if mode == "stereo" else 1):
        raise ValueError(f"--mode {mode}: needs a views={2 if mode == 'stereo' else 1} network, this one has "
                         f"views={net.views} (try --mode {default_system(net.views)})")
    rig = calibration
    if calibration is not None and not isinstance(calibration, StereoRig):
        rig = StereoRig.from_file(calibration, right_calibration, units=calibration_units, alpha=alpha)
    views = image_views(mode)
    if source is None:
        raise ValueError("input: give --left/--right, --pairs or --video")
    if isinstance(source, (str, Path)):
        source = folder_source(source, need_right=views == 2)
    elif isinstance(source, (tuple, list)):
        source = pair_source(*source)
    prepare_out_dir(out_dir, overwrite)

    corners = model_box_corners(meta, model_path) if overlays else None
    files = {"poses_jsonl": out_dir / "poses.jsonl", "poses_csv": out_dir / "poses.csv",
             "bop_csv": out_dir / "bop_results.csv", "run_json": out_dir / "run.json"}
    if overlays:
        files["overlays"] = []
        (out_dir / "overlays").mkdir(exist_ok=True)
    from tqdm.auto import tqdm
    bar = tqdm(total=source.length, desc=f"predict {mode}", unit="frame", disable=not progress, dynamic_ncols=True)
    geoms: dict = {}
    predictors: dict = {}
    records, bop = [], []
    n_valid = 0
    import cv2
    with open(files["poses_jsonl"], "w", encoding="utf-8") as fj, \
            open(files["poses_csv"], "w", newline="", encoding="utf-8") as fc:
        writer = csv.writer(fc)
        writer.writerow(CSV_HEADER)
        it = iter(source)
        while True:
            t_read = time.perf_counter()
            chunk: list[Frame] = []
            try:
                for f in it:
                    chunk.append(f)
                    if len(chunk) >= int(batch) or chunk[0].left.shape != f.left.shape:
                        break
            finally:
                read_ms = (time.perf_counter() - t_read) * 1e3
            if not chunk:
                break
            groups = list(_batches(chunk, int(batch)))
            for group in groups:
                shape = group[0].left.shape
                for f in group:
                    if views == 2 and f.right is None:
                        raise ValueError(f"{f.files[0] if f.files else f.name}: no right image for mode {mode!r}")
                    if f.right is not None and f.right.shape != f.left.shape:
                        raise ValueError(f"{f.files[-1] if f.files else f.name}: right image is "
                                         f"{f.right.shape[1]}x{f.right.shape[0]}, left {shape[1]}x{shape[0]}")
                key = tuple(shape)
                if key not in geoms:
                    geoms[key] = input_geometry(meta, shape, rig=rig, camera=source.camera if rig is None else None)
                    predictors[key] = make_predictor(net, meta, geoms[key], mode, device=device, priors=priors,
                                                     **(predictor_kwargs or {}))
                geom, pred = geoms[key], predictors[key]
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
                        bop.append(BOPResult(f.scene_id, f.im_id, int(obj_id), 1.0, np.asarray(rec["R"]),
                                             np.asarray(rec["t"]), rec["timings_ms"]["total"] / 1e3))
                    if overlays:
                        native = geom.native_images(f.left, f.right if views == 2 else None)
                        for v, pic in enumerate(draw_frame(native, rec, p, geom, corners, mode)):
                            path = out_dir / "overlays" / f"{f.name}_{'LR'[v]}.png"
                            imwrite(path, cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
                            files["overlays"].append(path)
                    bar.update(1)
                fj.flush()
    bar.close()
    write_bop_results(files["bop_csv"], bop)
    first = next(iter(geoms.values()), None)
    run = {"checkpoint": str(checkpoint), "network": None if network is None else str(network), "mode": mode,
           "source": source.description, "frames": len(records), "valid": n_valid, "obj_id": int(obj_id),
           "pose_frame": "raw left camera (R, t); rectified left camera (R_rectified, t_rectified)"
           if rig is not None else "left camera (the input images are rectified)",
           "keypoints_frame": "pixels of the rectified images at rectified_size (K_rectified)",
           "geometry": None if first is None else first.summary()}
    files["run_json"].write_text(json.dumps(json_clean(run), indent=2) + "\n", encoding="utf-8")
    return PredictRun(out_dir, files, len(records), n_valid, records)
