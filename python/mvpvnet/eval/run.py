"""Evaluation of a trained checkpoint with every metric of thesis §4.2, per held-out texture and averaged.

``evaluate_checkpoint(checkpoint, data_root, ...)`` runs the checkpoint's network as one or more of the
systems (``mono``: left view + uncertainty PnP; ``parallel``: the same mono weights on each view + the
joint stereo PnP; ``stereo``: a two-view network + the joint PnP) over the test frames and writes, into
``out_dir``:

- ``summary.json``: per system, per texture and averaged :class:`mvpvnet.eval.scoring.Summary` numbers,
  failed-detection counts, timings;
- ``per_sample.csv``: one row per (system, frame) with every per-sample error;
- ``bop/<system>_tod-test.csv`` (system = mono | parallel | stereo): estimated poses in the BOP challenge CSV layout (obj_id: 1-based
  index in the thesis's object order; scene_id = 100 * texture + pose; im_id = frame);
- ``summary.md``: the thesis-layout tables (a row per texture T0..T9 + average) and the AUC / <2 cm /
  MAE summary beside the published rows, as printed on the console;
- ``report.md``, ``results.csv``, ``summary.csv``, ``report.json``: the same through
  :func:`mvpvnet.eval.tables.write_report` (the layout shared with the benchmark);
- ``overlays/*.png``: left | right with 3D boxes (ground truth green, Mono blue, multi-view magenta),
  keypoint crosses and the predicted mask in yellow; ``accuracy_curve.png``: ADD(-S) accuracy vs
  threshold for each system.

The files are written by :mod:`mvpvnet.eval.outputs`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .. import checkpoint as ckpt
from ..checkpoint import ImageRescale
from ..geometry import project, stereo_right_transform
from .calibration import scale_from_whitened, whitened_keypoint_errors
from .errors import mask_iou
from ..systems import (SYSTEM_LABELS, image_views, network_variant, network_views, require_system, system_label,
                       systems_for)
from .crops import crop_label, gt_crops, parse_crop
from .scoring import evaluate_pose, is_failed, summarize, summary_values
from .tables import average_row

__all__ = ["SampleOutcome", "IndexEvaluation", "EvaluationReport", "evaluate_indices", "evaluate_checkpoint",
           "validation_metrics", "validation_score", "keypoint_cov_scale", "load_checkpoint", "build_net",
           "dataset_predictor"]


@dataclass
class SampleOutcome:
    """One evaluated frame: where it came from, the record of every metric, and what was predicted."""
    index: int
    texture: int
    pose: int
    frame: int
    record: Any                      # mvpvnet.eval.scoring.PoseRecord
    R: np.ndarray | None             # (3,3) estimate, None = failed detection
    t: np.ndarray | None             # (3,) m
    keypoints_px: np.ndarray | None  # (V,K,2) voted keypoints in the ORIGINAL image pixels
    masks: np.ndarray | None         # (V,H,W) predicted masks at the original size
    time_ms: float
    views_used: tuple = ()           # (V,) the views the pose rests on


@dataclass
class IndexEvaluation:
    """records: PoseRecord per frame; samples: SampleOutcome per frame; skipped: damaged frames;
    whitened_keypoint_errors: (M,) r^T Sigma^-1 r of every voted keypoint of the pair's views against its
    true projection, in the network's pixels (``mvpvnet.eval.calibration``)."""
    records: list
    samples: list
    skipped: int = 0
    whitened_keypoint_errors: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class EvaluationReport:
    """Numbers per system: ``summaries[system][texture or "average"]`` -> Summary values (a dict);
    ``summary_objects[(object, system label, texture)]`` -> Summary; files written."""
    summaries: dict
    samples: dict
    out_dir: Path | None
    files: dict = field(default_factory=dict)
    checkpoint: str = ""
    summary_objects: dict = field(default_factory=dict)  # (object, system label, texture) -> Summary
    labels: dict = field(default_factory=dict)  # system -> thesis name (depends on the backbone)

    def by_system(self) -> dict:
        """{system: {texture: Summary}} in the order evaluated."""
        out = {}
        for system, label in self.labels.items():
            out[system] = {t: s for (_, lab, t), s in self.summary_objects.items() if lab == label}
        return out


def load_checkpoint(path: str | Path) -> dict:
    """Read a training checkpoint and check the keys the evaluation needs; ValueError names the missing one."""
    return ckpt.load(path, require=ckpt.EVALUATION_KEYS)


def build_net(ck: dict, device, source="checkpoint"):
    """The checkpoint's network on ``device``, in eval mode (ValueError naming ``source`` when its
    weights do not fit its ``model_config``)."""
    return ckpt.build_net(ck, device, source=source)


CAMERAS = ("pair", "all")  # evaluate_*(cameras=...): the rectified pair, or every camera of the rig


def dataset_predictor(net, ck: dict, K_scaled: np.ndarray, mode: str, priors: bool, device, T_cam_ref=None,
                   voting_backend: str = "auto", image_size=None):
    """Predictor of ``net`` as system ``mode`` for images of intrinsics ``K_scaled`` ((3, 3), or one per
    camera) (the checkpoint's keypoints, baseline and detection-prior N_min); ``T_cam_ref``: a rig's
    camera <- left transforms ("parallel" on more than the pair); ``voting_backend``: ``ransac_voting``'s
    ``backend``; ``image_size``: (W, H) of the images K belongs to (a crop's)."""
    from ..predict.predictor import Predictor
    kwargs = dict(mode=mode, priors=priors, device=device, T_cam_ref=T_cam_ref, image_size=image_size,
                  voting_kwargs={"backend": voting_backend}, **ckpt.predictor_kwargs(ck, mode))
    return Predictor(net, np.asarray(ck["keypoints_3d"], np.float64), K_scaled, float(ck["baseline"]), **kwargs)


def evaluate_indices(net, ck: dict, dataset, indices: Sequence[int], *, mode: str, priors: bool = True,
                     image_scale: float | None = None, device=None, progress: bool = True,
                     keep_predictions: Sequence[int] = (), desc: str | None = None,
                     cameras: str = "pair", voting_backend: str = "auto", crop=None) -> IndexEvaluation:
    """Run ``net`` (weights of checkpoint dict ``ck``) as system ``mode`` over dataset frames ``indices``.

    Images are resized by ``image_scale`` (default: the checkpoint's) before the network; metrics use the
    stored image's intrinsics, so P2D is in the dataset's pixels whatever the network's resolution.
    ``keep_predictions``: dataset indices whose masks and keypoints are kept in the outcomes (overlays).
    ``cameras="all"`` (mode "parallel"): every camera of the frame's rig (``StereoSample.extra_views``)
    joins the solve; the pose metrics stay on the left camera, and the masks of the cameras beyond the
    pair are scored into ``PoseRecord.mask_iou_extra``. ``voting_backend``: ``ransac_voting``'s ``backend``
    ("torch" or "cpp"). ``crop`` (W, H): every view cropped around its projected ground-truth object centre first
    (:mod:`mvpvnet.eval.crops`, an oracle protocol); masks and keypoints are scored in the whole image.
    Damaged frames (SampleError) are skipped and counted.
    """
    from tqdm.auto import tqdm
    from ..data.tod_labels import SampleError
    require_system(mode, "mode")
    if cameras not in CAMERAS:
        raise ValueError(f"cameras: expected one of {CAMERAS}, got {cameras!r}")
    if cameras == "all" and mode != "parallel":
        raise ValueError(f"cameras: 'all' needs mode 'parallel' (one network per camera), got mode {mode!r}")
    if cameras == "all" and crop is not None:
        raise ValueError("crop: the ground-truth crop is of the pair; it does not take cameras='all'")
    if device is None:
        device = next(net.parameters()).device
    scale = ckpt.image_scale(ck, image_scale)
    keep = set(int(i) for i in keep_predictions)
    predictors: dict[bytes, Any] = {}
    records, samples, skipped, whitened = [], [], 0, []
    points = np.asarray(ck["keypoints_3d"], np.float64)
    model_points = getattr(getattr(dataset, "model", None), "vertices", None)
    lab_points = getattr(getattr(dataset, "model", None), "keypoints", None)
    perms = getattr(dataset, "labelled_keypoint_permutations", None)
    diameter = float(getattr(dataset, "diameter_m", ck.get("diameter_m")))
    symmetric = bool(getattr(dataset, "symmetric", ck.get("symmetric", False)))
    bar = tqdm(list(indices), desc=desc or f"eval {SYSTEM_LABELS[mode]}", disable=not progress, leave=False,
               dynamic_ncols=True)
    with torch.no_grad():
        for i in bar:
            try:
                s = dataset.load(i, extra_views=True) if cameras == "all" else dataset[i]
            except SampleError:
                skipped += 1
                continue
            K = np.asarray(s.K, np.float64)
            views, offsets = [s.left, s.right], np.zeros((2, 2))
            rescale = ImageRescale.of(s.left.shape, scale)
            Ks = rescale.intrinsics(K)
            if crop is not None:
                views, K_crops, offs = gt_crops(s, points, crop, image_views(mode), shared=network_views(mode) == 2)
                offsets[:len(offs)] = offs
                rescale = ImageRescale.of(views[0].shape, scale)
                Ks = np.stack([rescale.intrinsics(k) for k in K_crops]) if len(K_crops) > 1 else rescale.intrinsics(K_crops[0])
                predictors.clear()  # one K per frame
            extra = tuple(s.extra_views) if cameras == "all" else ()
            rig = None
            if extra:
                rig = [np.eye(4), stereo_right_transform(float(s.baseline))] + [np.asarray(c.T_cam_left) for c in extra]
                Ks = np.stack([Ks, Ks] + [rescale.intrinsics(np.asarray(c.K, np.float64)) for c in extra])
            images = [rescale.image(views[0])]
            if image_views(mode) == 2:
                images += [rescale.image(views[1])] + [rescale.image(c.image) for c in extra]
            key = Ks.tobytes() + np.float64(s.baseline).tobytes() + b"".join(T.tobytes() for T in rig or ())
            if key not in predictors:
                ck_view = dict(ck, baseline=float(s.baseline))
                size = None if crop is None else images[0].shape[1::-1]
                predictors[key] = dataset_predictor(net, ck_view, Ks, mode, priors, device, T_cam_ref=rig,
                                                 voting_backend=voting_backend, image_size=size)
            pred = predictors[key]
            t0 = time.perf_counter()
            p = pred.predict(*images)
            ms = (time.perf_counter() - t0) * 1e3
            ok = bool(p.valid) and p.R is not None and np.all(np.isfinite(p.R)) and np.all(np.isfinite(p.t))
            R_est, t_est = (np.asarray(p.R, np.float64), np.asarray(p.t, np.float64).reshape(3)) if ok else (None, None)
            masks = np.asarray(p.masks) if p.masks is not None else None
            if masks is not None:  # in the stored image's pixels (a crop's pasted where it was cut)
                masks = np.stack([_pasted(rescale.stored_mask(m), offsets[v], s.left.shape) if v < 2
                                  else rescale.stored_mask(m) for v, m in enumerate(masks)])
            m_left = masks[0] if masks is not None else None
            m_right = masks[1] if masks is not None and len(masks) > 1 else None
            kp_pred, kp_stored = [None, None], None
            if p.keypoints_px is not None:  # in the stored image's pixels (a crop's moved by its offset)
                kp_stored = np.array(rescale.stored_px(p.keypoints_px), np.float64)
                kp_stored[:2] += offsets[:len(kp_stored[:2]), None]
                kp_all = kp_stored.copy()
                voted = getattr(p, "keypoint_valid", None)
                if voted is not None:
                    kp_all[~np.asarray(voted, bool)] = np.nan
                kp_pred[:len(kp_all)] = list(kp_all[:2])
            # true projections of the network's keypoints: left camera, and the right one b to its right
            kp_true = (project(points, K, s.R, s.t), project(points, K, s.R, np.asarray(s.t) - [s.baseline, 0, 0]))
            kp_cov = getattr(p, "keypoint_cov_px2", None)
            if p.keypoints_px is not None and kp_cov is not None:
                n = min(len(p.keypoints_px), 2)
                voted = getattr(p, "keypoint_valid", None)
                whitened.append(whitened_keypoint_errors(
                    p.keypoints_px[:n], kp_cov[:n], np.stack([rescale.network_px(k - offsets[v]) for v, k in enumerate(kp_true[:n])]),
                    None if voted is None else np.asarray(voted)[:n]))
            rec = evaluate_pose(
                R_est, t_est, s.R, s.t, points=points, K=K, diameter_m=diameter, symmetric=symmetric,
                keypoints_pred_left=kp_pred[0], keypoints_gt_left=kp_true[0] if kp_pred[0] is not None else None,
                keypoints_pred_right=kp_pred[1], keypoints_gt_right=kp_true[1] if kp_pred[1] is not None else None,
                labelled_points=lab_points if lab_points is not None and len(lab_points) else None,
                labelled_points_cam=s.labelled_keypoints_cam if lab_points is not None and len(lab_points) else None,
                labelled_permutations=perms, model_points=model_points,
                mask_pred_left=m_left, mask_gt_left=s.mask_left if m_left is not None else None,
                mask_pred_right=m_right, mask_gt_right=s.mask_right if m_right is not None else None)
            if extra and masks is not None:
                rec = replace(rec, mask_iou_extra=tuple(mask_iou(masks[2 + c], cam.mask)
                                                        for c, cam in enumerate(extra)))
            records.append(rec)
            kp = kp_stored if i in keep else None
            kept_masks = masks if i in keep else None
            used = tuple(np.asarray(getattr(p, "views_used", ()), bool).tolist()) if p.valid else ()
            samples.append(SampleOutcome(int(i), int(s.texture), int(s.pose), int(s.frame), rec, R_est, t_est,
                                         kp, kept_masks, ms, used))
    bar.close()
    return IndexEvaluation(records, samples, skipped,
                           np.concatenate(whitened) if whitened else np.zeros(0))


def _pasted(mask: np.ndarray, offset, image_shape) -> np.ndarray:
    """``mask`` of a crop at ``offset`` (x0, y0) in an image of ``image_shape``; the whole image's mask as it is."""
    if mask.shape == tuple(image_shape[:2]):
        return mask
    out = np.zeros(image_shape[:2], bool)
    x0, y0 = (int(v) for v in offset)
    out[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]] = mask
    return out


def keypoint_cov_scale(net, ck: dict, dataset, indices: Sequence[int], *, mode: str, priors: bool = True,
                       image_scale: float | None = None, device=None) -> float | None:
    """The keypoint covariance scale (:mod:`mvpvnet.eval.calibration`) of ``net`` run as ``mode`` over
    dataset frames ``indices``, clipped to ``SCALE_RANGE``; None without a usable keypoint. The net is
    left in the mode it was in."""
    ck1 = {k: v for k, v in ck.items() if k != "keypoint_cov_scale"}  # measure the raw voting covariances
    was_training = net.training
    net.eval()
    try:
        d2 = evaluate_indices(net, ck1, dataset, indices, mode=mode, priors=priors, image_scale=image_scale,
                              device=device, progress=False).whitened_keypoint_errors
    finally:
        net.train(was_training)
    return scale_from_whitened(d2)


def validation_metrics(net, ck: dict, dataset, indices: Sequence[int], *, mode: str, priors: bool,
                       image_scale: float | None, device) -> dict:
    """What training selects its best checkpoint by (thesis §4.3: ADD(-S) + Mask AP70), over every frame:
    ``add_s`` (share of the frames with a pose whose ADD(-S) is under 10 % of the diameter; a failed or
    invalid pose counts as wrong), ``mask_ap70`` (mean over the views the system uses of the share of
    frames whose mask IoU is >= 0.7: the segmentation is scored whether or not a pose came out),
    ``kp_px`` (median voted-keypoint error, left view, the tie-breaker), ``mae_m``, ``n_failed`` of
    ``net`` run as ``mode`` over dataset frames ``indices``. The net is left in the mode it was in."""
    was_training = net.training
    net.eval()
    try:
        records = evaluate_indices(net, ck, dataset, indices, mode=mode, priors=priors, image_scale=image_scale,
                                   device=device, progress=False).records
        s = summarize(records)
    finally:
        net.train(was_training)
    n = max(len(records), 1)
    add_s = sum(1 for r in records if not is_failed(r) and r.add_s_m < 0.1 * r.diameter_m) / n
    sides = ("left",) if image_views(mode) == 1 else ("left", "right")
    ap = [float(np.mean([iou >= 0.7 for iou in ious])) for side in sides
          if (ious := [getattr(r, f"mask_iou_{side}") for r in records if getattr(r, f"mask_iou_{side}") is not None])]
    kp = s.kp_px_median_left
    return {"add_s": add_s, "mask_ap70": float(np.mean(ap)) if ap else 0.0,
            "kp_px": float(kp) if kp is not None else float("inf"), "mae_m": float(s.mae_m), "n_failed": int(s.n_failed)}


def validation_score(metrics: dict) -> float:
    """ADD(-S) + Mask AP70 (thesis §4.3), plus < 1e-3 that prefers smaller keypoint errors on a tie (e.g.
    every frame of an early model failing)."""
    kp = metrics.get("kp_px", float("inf"))
    return metrics["add_s"] + metrics["mask_ap70"] + (1e-3 / (1.0 + kp) if math.isfinite(kp) else 0.0)


def _spaced(idx: list, count: int) -> list:
    """``count`` evenly spaced entries of ``idx`` (first and last included)."""
    return [idx[int(j)] for j in np.linspace(0, len(idx) - 1, count).round().astype(int)]


def checkpoint_modes(ck: dict, modes: Sequence[str] | None) -> list:
    """``modes`` (default: every system the checkpoint's network runs as), each checked against them."""
    views = int(ck["model_config"].get("views", 1))
    allowed = systems_for(views)
    modes = list(modes) if modes else list(allowed)
    for m in modes:
        if m not in allowed:
            raise ValueError(f"modes: a {views}-view network runs as {list(allowed)}, not {m!r}")
    return modes


def dataset_textures(dataset, textures: Sequence[int], where: str) -> list:
    """``textures`` as ints, each one ``dataset`` (the frames under ``where``) holds (ValueError naming the
    missing ones)."""
    textures = [int(t) for t in textures]
    missing = [t for t in textures if t not in dataset.textures]
    if missing:
        raise ValueError(f"textures: {missing} not in {where} (has {dataset.textures})")
    return textures


def evaluate_checkpoint(checkpoint: str | Path, data_root: str | Path | None = None, *, object_name: str | None = None,
                        textures: Sequence[int] | None = None, modes: Sequence[str] | None = None,
                        out_dir: str | Path | None = None, priors: bool = True, max_samples: int | None = None,
                        overlays: int = 4, device=None, model_path=None, progress: bool = True,
                        dataset=None, cameras: str = "pair", voting_backend: str = "auto", crop=None) -> EvaluationReport:
    """Evaluate ``checkpoint`` on ``textures`` (default: the checkpoint's held-out texture) of
    ``object_name`` (default: the checkpoint's) under ``data_root`` (default: the training root).

    modes: systems to run (default: all the network supports: mono+parallel for a mono net, stereo for
    a stereo net). max_samples: cap per texture (evenly spaced frames). cameras: "pair", or "all" to run
    "parallel" on every camera of the data's rig (``rig.json``; its label then says how many cameras).
    voting_backend: ``ransac_voting``'s ``backend``: "auto" (the default: "cpp" on the CPU, else "torch"),
    "torch" (plain PyTorch) or "cpp" (the extension's CPU kernels, several times faster on a CPU). crop: (W, H) or
    "WxH" in the stored images' pixels, the ground-truth crop (:mod:`mvpvnet.eval.crops`, an oracle protocol: every
    label says so). Returns the numbers and writes the files listed in the module docstring into ``out_dir``
    (default ``<checkpoint dir>/eval``).
    """
    crop = None if crop is None else parse_crop(crop, "crop")
    if cameras not in CAMERAS:
        raise ValueError(f"cameras: expected one of {CAMERAS}, got {cameras!r}")
    from ..voting.stages import BACKENDS
    if voting_backend not in BACKENDS:
        raise ValueError(f"voting_backend: expected one of {BACKENDS}, got {voting_backend!r}")
    ck = load_checkpoint(checkpoint)
    data_cfg = (ck.get("config") or {}).get("data") or {}
    object_name = object_name or ck.get("object_name") or data_cfg.get("object")
    data_root = data_root or data_cfg.get("root")
    if object_name is None or data_root is None:
        raise ValueError("object_name and data_root: not given and not recorded in the checkpoint")
    modes = checkpoint_modes(ck, modes)
    if device is None:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if dataset is None:
        from ..data.tod import TODDataset
        mp = model_path or data_cfg.get("model_path")
        dataset = TODDataset(data_root, object_name, model_path=mp, keypoints=np.asarray(ck["keypoints_3d"]))
    if textures is None:
        tt = ck.get("test_texture")
        textures = [int(tt)] if tt is not None else list(dataset.textures)
    textures = dataset_textures(dataset, textures, f"{data_root}/{object_name}")
    net = build_net(ck, device, source=str(checkpoint))
    per_tex_idx = {}
    for t in textures:
        idx = [i for i, e in enumerate(dataset.entries) if int(e[0]) == t]
        if max_samples is not None and len(idx) > max_samples:
            idx = _spaced(idx, max_samples)
        per_tex_idx[t] = idx
    overlay_idx = []
    if overlays > 0:
        for t in textures:
            idx = per_tex_idx[t]
            take = max(1, overlays // len(textures))
            overlay_idx += _spaced(idx, min(take, len(idx)))
        overlay_idx = overlay_idx[:max(overlays, len(textures))]
    summaries: dict = {}
    summary_objs: dict = {}
    samples: dict = {}
    skipped = 0
    variant = network_variant(ck["model_config"])
    labels = {m: system_label(m, ck["model_config"].get("backbone", "resnet18")) + variant
              + ("" if crop is None else crop_label(crop)) for m in modes}
    if cameras == "all" and "parallel" in modes:
        first = next((per_tex_idx[t][0] for t in textures if per_tex_idx[t]), None)
        n_cams = 2 + (len(dataset.rig_cameras(first)) if first is not None else 0)
        if n_cams > 2:
            labels["parallel"] += f" ({n_cams} cameras)"
    for mode in modes:
        per_texture = {}
        samples[mode] = []
        for t in textures:
            res = evaluate_indices(net, ck, dataset, per_tex_idx[t], mode=mode, priors=priors, device=device,
                                   progress=progress, keep_predictions=overlay_idx,
                                   desc=f"{labels[mode]} T{t}", cameras=cameras if mode == "parallel" else "pair",
                                   voting_backend=voting_backend, crop=crop)
            per_texture[t] = summary_objs[(object_name, labels[mode], t)] = summarize(res.records)
            samples[mode] += res.samples
            skipped += res.skipped
        summaries[mode] = {t: summary_values(s) for t, s in per_texture.items()}
        summaries[mode]["average"] = average_row(per_texture)
    report = EvaluationReport(summaries, samples, None, checkpoint=str(checkpoint), summary_objects=summary_objs,
                              labels=labels)
    if out_dir is None:
        out_dir = Path(checkpoint).resolve().parent / "eval"
    from .outputs import write_outputs
    write_outputs(report, Path(out_dir), dataset=dataset, ck=ck, object_name=object_name,
                  overlay_indices=overlay_idx, skipped=skipped)
    return report
