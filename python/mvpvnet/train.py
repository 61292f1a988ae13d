"""Training of the four systems with the thesis protocol (§4.3): leave-one-texture-out, 15% seeded
validation, augmentation, best checkpoint by validation ADD(-S) + Mask AP70.

``train(cfg)`` runs one split (``data.test_texture`` = T) or the ten in turn (``"all"``) and returns a
list of :class:`TrainResult`. Under ``torchrun`` it trains with DistributedDataParallel (gloo on CPU,
NCCL on CUDA); rank 0 alone logs, validates and writes checkpoints.

Files in the run folder (``<train.out_dir>/<name>/``, or ``.../<name>/T<k>/`` for ``all``):
``config.yaml``, ``last.pt`` (every ``checkpoint_every`` epochs and at a stop), ``best.pt``,
``train_log.csv`` (loss per logged step), ``val_log.csv`` (metrics per validation), ``tb/``
(TensorBoard, when the ``tensorboard`` package is installed). Checkpoints are written atomically and
hold what :meth:`mvpvnet.Predictor.from_checkpoint` needs (``model_config``, ``model_state``,
``keypoints_3d``, ``K``, ``baseline``, ``min_mask_pixels``) plus the optimiser, scheduler, RNG states,
epoch and step, so ``resume=True`` continues a killed run exactly.
"""
from __future__ import annotations

import contextlib
import csv
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from .augment import Augmenter
from .config import dump_config, validate
from .geometry import scale_intrinsics

__all__ = ["TrainResult", "ViewSampleSet", "Trainer", "train", "select_precision", "save_checkpoint_atomic",
           "split_indices", "view_layout", "resize_views", "run_dir_for"]


# ----------------------------------------------------------------------------------------------- data
def view_layout(system: str) -> tuple[tuple[int, ...], ...]:
    """Views fed to the network per training item: mono = left only; parallel = left and right as two
    separate single-view items; stereo = the (left, right) pair in one item."""
    if system == "mono":
        return ((0,),)
    if system == "parallel":
        return ((0,), (1,))
    if system == "stereo":
        return ((0, 1),)
    raise ValueError(f"system must be mono, parallel or stereo, got {system!r}")


def resize_views(images: np.ndarray, masks: np.ndarray, keypoints_px: np.ndarray, K: np.ndarray, scale: float):
    """Resize V views by ``scale``: images (V,H,W,3), masks (V,H,W), keypoints (V,K,2) px, K (3,3).

    Pixel centres map as u' = s (u + 0.5) - 0.5, so K's principal point moves the same way.
    """
    if scale == 1.0:
        return images, masks, keypoints_px, K
    import cv2
    V, H, W = masks.shape
    h, w = max(8, int(round(H * scale))), max(8, int(round(W * scale)))
    sx, sy = w / W, h / H
    imgs = np.stack([cv2.resize(images[v], (w, h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
                     for v in range(V)])
    msk = np.stack([cv2.resize(masks[v].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
                    for v in range(V)])
    kp = keypoints_px.copy()
    kp[..., 0] = sx * (kp[..., 0] + 0.5) - 0.5
    kp[..., 1] = sy * (kp[..., 1] + 0.5) - 0.5
    return imgs, msk, kp, scale_intrinsics(K, sx, sy)


def sample_views(sample, views: Sequence[int]):
    """StereoSample -> (images (V,H,W,3) uint8, masks (V,H,W) bool, keypoints (V,K,2) px) for ``views``."""
    imgs = [sample.left, sample.right]
    masks = [sample.mask_left, sample.mask_right]
    kps = [sample.keypoints_left, sample.keypoints_right]
    for v in views:
        if imgs[v] is None or masks[v] is None:
            raise ValueError(f"{sample.path}: view {v} has no image or mask")
    return (np.stack([np.asarray(imgs[v], np.uint8) for v in views]),
            np.stack([np.asarray(masks[v], bool) for v in views]),
            np.stack([np.asarray(kps[v], np.float64) for v in views]))


class ViewSampleSet(Dataset):
    """Training/validation items for a network: ``item -> dict(image (3V,H,W) float32 normalised,
    mask (V,H,W) bool, keypoints (V,K,2) float32 px, mask_pixels (V,) int64 before augmentation)``.

    The augmentation of item j in epoch e draws from ``default_rng((seed, e, j))``: identical across
    worker counts, processes and resumes. Damaged frames (``SampleError``) are replaced by the next
    frame and counted in ``skipped`` (per process).
    """

    def __init__(self, dataset, indices: Sequence[int], system: str, *, augment_cfg: dict | None = None,
                 image_scale: float = 1.0, seed: int = 0, cache: bool = False):
        self.dataset = dataset
        self.indices = list(indices)
        if not self.indices:
            raise ValueError("indices: no samples to train on")
        self.layout = view_layout(system)
        self.views = len(self.layout[0])
        self.items = [(i, lay) for i in self.indices for lay in self.layout]
        self.image_scale = float(image_scale)
        self.seed = int(seed)
        self.epoch = 0
        self.augmenter = None
        if augment_cfg is not None and augment_cfg.get("enabled", True):
            self.augmenter = Augmenter(augment_cfg, allow_rotation=(self.views == 1), seed=seed)
        self._cache: dict[int, Any] | None = {} if cache else None
        self.skipped = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def _load(self, i: int):
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        s = self.dataset[i]
        if self._cache is not None:
            self._cache[i] = s
        return s

    def load_views(self, j: int):
        """Raw (scaled) views of item j: images, masks, keypoints, K, baseline."""
        from .data.tod import SampleError
        for attempt in range(len(self.items)):
            i, lay = self.items[(j + attempt) % len(self.items)]
            try:
                s = self._load(i)
            except SampleError:
                self.skipped += 1
                continue
            imgs, masks, kps = sample_views(s, lay)
            imgs, masks, kps, K = resize_views(imgs, masks, kps, np.asarray(s.K, np.float64), self.image_scale)
            return imgs, masks, kps, K, float(s.baseline)
        raise ValueError("every sample of the set is damaged")

    def __getitem__(self, j: int) -> dict:
        from .nets import normalize_rgb
        imgs, masks, kps, K, baseline = self.load_views(j)
        mask_pixels = masks.reshape(masks.shape[0], -1).sum(1)
        if self.augmenter is not None:
            rng = np.random.default_rng((self.seed, self.epoch, j))
            fb = K[0, 0] * baseline
            # the replaced background is a plane at least 1 m away: disparity up to f*b / 1 m
            out = self.augmenter(imgs, masks, kps, rng, center_px=(K[0, 2], K[1, 2]),
                                 max_background_shift_px=fb / 1.0 if self.views == 2 else 0.0)
            imgs, masks, kps = out
        image = normalize_rgb(imgs).reshape(-1, imgs.shape[1], imgs.shape[2])  # (V,3,H,W) -> (3V,H,W)
        return {"image": image, "mask": torch.from_numpy(np.ascontiguousarray(masks)),
                "keypoints": torch.from_numpy(kps.astype(np.float32)),
                "mask_pixels": torch.from_numpy(mask_pixels.astype(np.int64))}


def split_indices(dataset, test_texture: int, val_fraction: float, seed: int):
    """(train, val, test) index lists: leave-one-texture-out with a seeded validation share."""
    from .data.tod import leave_one_texture_out
    return leave_one_texture_out(dataset, test_texture, val_fraction=val_fraction, seed=seed)


# ------------------------------------------------------------------------------------------ precision
def select_precision(requested: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for training: bf16 on CPUs with native bf16 (AVX512-BF16 / AMX), fp16 AMP on CUDA,
    None (fp32) otherwise. ``requested`` in auto | fp32 | bf16 | fp16."""
    if requested == "fp32":
        return None
    if requested == "bf16":
        return torch.bfloat16
    if requested == "fp16":
        if device.type != "cuda":
            raise ValueError("train.precision: fp16 needs a CUDA device")
        return torch.float16
    if requested != "auto":
        raise ValueError(f"train.precision must be auto, fp32, bf16 or fp16, got {requested!r}")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    cpu = getattr(torch, "cpu", None)
    native = False
    for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None:
            with contextlib.suppress(RuntimeError):
                native = native or bool(fn())
    return torch.bfloat16 if native else None


# ----------------------------------------------------------------------------------------- checkpoint
def save_checkpoint_atomic(state: dict, path: str | Path) -> None:
    """torch.save to a temporary file in the same folder, fsync, then os.replace: a kill mid-write
    leaves the previous checkpoint intact."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def run_dir_for(cfg: dict, test_texture: int) -> Path:
    base = Path(cfg["train"]["out_dir"]) / cfg["name"]
    return base / f"T{test_texture}" if cfg["data"]["test_texture"] == "all" else base


# -------------------------------------------------------------------------------------------- trainer
@dataclass
class TrainResult:
    """Outcome of one split: where the checkpoints are and what validation said."""
    run_dir: Path
    test_texture: int
    best_checkpoint: Path
    last_checkpoint: Path
    best_score: float
    best_epoch: int
    epochs_done: int
    steps_done: int
    train_seconds: float
    history: list = field(default_factory=list)


def _dist_info() -> tuple[int, int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))
    return 0, 1, 0


class Trainer:
    """One leave-one-texture-out split. ``Trainer(cfg, test_texture, dataset=None).fit(resume=False)``.

    ``dataset`` (a ``TODDataset``) can be passed to share one reader between splits.
    """

    def __init__(self, cfg: dict, test_texture: int, dataset=None):
        self.cfg = validate(cfg)
        self.test_texture = int(test_texture)
        self.rank, self.world, self.local_rank = _dist_info()
        self.is_main = self.rank == 0
        self.device = self._device()
        self.autocast_dtype = select_precision(self.cfg["train"]["precision"], self.device)
        d = self.cfg["data"]
        if dataset is None:
            from .data.tod import TODDataset
            dataset = TODDataset(d["root"], d["object"], model_path=d["model_path"], keypoints=d["keypoints"])
        self.dataset = dataset
        self.train_idx, self.val_idx, self.test_idx = split_indices(dataset, self.test_texture, d["val_fraction"],
                                                                    self.cfg["seed"])
        if d["max_train_samples"] is not None:
            self.train_idx = list(self.train_idx)[: d["max_train_samples"]]
        if d["max_val_samples"] is not None:
            self.val_idx = list(self.val_idx)[: d["max_val_samples"]]
        self.run_dir = run_dir_for(self.cfg, self.test_texture)

    def _device(self) -> torch.device:
        want = self.cfg["train"]["device"]
        if want == "auto":
            if torch.cuda.is_available():
                return torch.device("cuda", self.local_rank)
            return torch.device("cpu")
        dev = torch.device(want)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ValueError("train.device: CUDA requested but not available")
        if dev.type == "cuda" and self.world > 1:
            dev = torch.device("cuda", self.local_rank)
        return dev

    # ------------------------------------------------------------------------------------- building
    def _build(self):
        from .nets import PVNet
        cfg, m = self.cfg, self.cfg["model"]
        torch.manual_seed(cfg["seed"])
        views = 2 if cfg["system"] == "stereo" else 1
        net = PVNet(num_keypoints=m["num_keypoints"], backbone=m["backbone"], views=views, pretrained=m["pretrained"])
        net.to(self.device)
        t = cfg["train"]
        params = net.parameters()
        if t["optimizer"] == "adam":
            opt = torch.optim.Adam(params, lr=t["lr"], weight_decay=t["weight_decay"])
        elif t["optimizer"] == "adamw":
            opt = torch.optim.AdamW(params, lr=t["lr"], weight_decay=t["weight_decay"])
        else:
            opt = torch.optim.SGD(params, lr=t["lr"], momentum=0.9, weight_decay=t["weight_decay"])
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[int(x) for x in t["lr_milestones"]],
                                                     gamma=t["lr_gamma"])
        return net, opt, sched

    def _loader(self, train_set: ViewSampleSet, epoch: int, skip_batches: int) -> DataLoader:
        t = self.cfg["train"]
        n = len(train_set)
        g = torch.Generator().manual_seed(self.cfg["seed"] * 100003 + epoch)
        order = torch.randperm(n, generator=g).tolist()
        if self.world > 1:
            # DistributedSampler's contract: pad to a multiple of world size, then shard rank::world
            from torch.utils.data.distributed import DistributedSampler
            ds = DistributedSampler(train_set, num_replicas=self.world, rank=self.rank, shuffle=True,
                                    seed=self.cfg["seed"], drop_last=False)
            ds.set_epoch(epoch)
            order = list(ds)
        order = order[skip_batches * t["batch_size"]:]
        train_set.set_epoch(epoch)
        return DataLoader(train_set, batch_size=t["batch_size"], sampler=order, num_workers=self.cfg["data"]["num_workers"],
                          drop_last=False, pin_memory=self.device.type == "cuda")

    # ------------------------------------------------------------------------------------ fit
    def fit(self, resume: bool = False) -> TrainResult:
        """Train this split (resume from last.pt when asked); deterministic algorithms only while it runs."""
        before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            return self._fit(resume)
        finally:
            torch.use_deterministic_algorithms(before[0], warn_only=before[1])

    def _fit(self, resume: bool) -> TrainResult:
        from tqdm.auto import tqdm
        cfg, t = self.cfg, self.cfg["train"]
        earlier = [p.name for p in (self.run_dir / "last.pt", self.run_dir / "best.pt") if p.is_file()]
        if earlier and not resume and not t["overwrite"]:
            raise FileExistsError(
                f"{self.run_dir} already holds a run ({', '.join(earlier)}): pass --resume to continue it, "
                f"train.overwrite=true to replace it, or pick another name=")
        if t["threads"] is not None:
            torch.set_num_threads(t["threads"])
        net, opt, sched = self._build()
        model = net
        if self.world > 1:
            model = torch.nn.parallel.DistributedDataParallel(
                net, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        train_set = ViewSampleSet(self.dataset, self.train_idx, cfg["system"], augment_cfg=cfg["augment"],
                                  image_scale=cfg["data"]["image_scale"], seed=cfg["seed"], cache=cfg["data"]["cache"])
        _, _, _, K0, baseline0 = train_set.load_views(0)
        # fp16 needs loss scaling; bf16 and fp32 do not (the scaler is then a no-op)
        scaler = torch.amp.GradScaler(self.device.type, enabled=self.autocast_dtype == torch.float16)
        start_epoch, skip_batches, step = 0, 0, 0
        best_score, best_epoch, history = -math.inf, -1, []
        min_mask = None
        elapsed_before = 0.0
        last_path, best_path = self.run_dir / "last.pt", self.run_dir / "best.pt"
        if self.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        if resume and last_path.is_file():
            ck = torch.load(last_path, map_location="cpu", weights_only=False)
            net.load_state_dict(ck["model_state"])
            opt.load_state_dict(ck["optimizer_state"])
            sched.load_state_dict(ck["scheduler_state"])
            if ck.get("scaler_state"):
                scaler.load_state_dict(ck["scaler_state"])
            _set_rng_state(ck["rng_state"])
            start_epoch, skip_batches, step = ck["epoch"], ck["batch_in_epoch"], ck["global_step"]
            best_score, best_epoch, history = ck["best_score"], ck["best_epoch"], ck["history"]
            min_mask = ck["min_mask_pixels"] or None
            elapsed_before = ck.get("train_seconds", 0.0)
        elif resume and self.is_main:
            print(f"[mvpvnet-train] no {last_path} to resume from: starting fresh")
        if self.is_main:
            (self.run_dir / "config.yaml").write_text(dump_config(cfg))
        logger = _Logger(self.run_dir, enabled=self.is_main, tensorboard=t["tensorboard"], append=resume and step > 0)
        t0 = time.time()
        stop = False
        epochs_done = start_epoch
        mask_min_seen = min_mask
        try:
            for epoch in range(start_epoch, t["epochs"]):
                loader = self._loader(train_set, epoch, skip_batches)
                batch_in_epoch = skip_batches
                skip_batches = 0
                model.train()
                bar = tqdm(loader, desc=f"{self.run_dir.name} epoch {epoch + 1}/{t['epochs']}",
                           disable=not self.is_main, leave=False, dynamic_ncols=True)
                for batch in bar:
                    image = batch["image"].to(self.device, non_blocking=True)
                    mask = batch["mask"].to(self.device, non_blocking=True)
                    kp = batch["keypoints"].to(self.device, non_blocking=True)
                    mm = int(batch["mask_pixels"].min())
                    mask_min_seen = mm if mask_min_seen is None else min(mask_min_seen, mm)
                    with torch.autocast(self.device.type, dtype=self.autocast_dtype,
                                        enabled=self.autocast_dtype is not None):
                        out = model(image)
                    from .losses import pvnet_loss
                    loss = pvnet_loss(out, mask, kp)
                    opt.zero_grad(set_to_none=True)
                    scaler.scale(loss.total).backward()
                    if t["grad_clip"] is not None:
                        scaler.unscale_(opt)
                        torch.nn.utils.clip_grad_norm_(net.parameters(), t["grad_clip"])
                    scaler.step(opt)
                    scaler.update()
                    step += 1
                    batch_in_epoch += 1
                    lt, ls, lv = (float(x.detach()) for x in loss)
                    if self.is_main and (step % t["log_every"] == 0 or step == 1):
                        logger.step(step, epoch + 1, lt, ls, lv, opt.param_groups[0]["lr"])
                    bar.set_postfix(loss=f"{lt:.4f}")
                    if t["max_steps"] is not None and step >= t["max_steps"]:
                        stop = True
                        break
                bar.close()
                epoch_done = batch_in_epoch >= _n_batches(train_set, t, self.world)
                if epoch_done:
                    sched.step()
                    epochs_done = epoch + 1
                minutes = (time.time() - t0 + elapsed_before) / 60
                if t["max_minutes"] is not None and minutes >= t["max_minutes"]:
                    stop = True
                last_epoch = epoch + 1 == t["epochs"]
                mask_min_all = _all_reduce_min(mask_min_seen, self.device)
                validate_now = stop or last_epoch or ((epoch + 1) % t["val_every"] == 0)
                state_epoch, state_batch = (epoch + 1, 0) if epoch_done else (epoch, batch_in_epoch)
                ck = None
                if self.is_main:
                    ck = self._checkpoint(net, opt, sched, scaler, K0, baseline0, mask_min_all, state_epoch, state_batch, step,
                                          best_score, best_epoch, history, time.time() - t0 + elapsed_before)
                    if validate_now and self.val_idx:
                        metrics = self._validate(net, ck)
                        score = metrics["add_s"] + metrics["mask_ap70"]
                        history.append({"epoch": epoch + 1, "step": step, **metrics, "score": score})
                        logger.val(epoch + 1, step, metrics, score)
                        if score > best_score:
                            best_score, best_epoch = score, epoch + 1
                            ck.update(best_score=best_score, best_epoch=best_epoch, history=history)
                            save_checkpoint_atomic(ck, best_path)
                    elif validate_now and not best_path.exists():
                        save_checkpoint_atomic(ck, best_path)  # nothing to validate on: the latest is the best
                    ck.update(best_score=best_score, best_epoch=best_epoch, history=history)
                    if stop or last_epoch or (epoch + 1) % t["checkpoint_every"] == 0:
                        save_checkpoint_atomic(ck, last_path)
                if self.world > 1:
                    dist.barrier()
                if stop:
                    break
        finally:
            logger.close()
        if not best_path.exists() and self.is_main:
            raise RuntimeError(f"training of {self.run_dir} ended before any checkpoint was written")
        return TrainResult(self.run_dir, self.test_texture, best_path, last_path, best_score, best_epoch,
                           epochs_done, step, time.time() - t0 + elapsed_before, history)

    def _checkpoint(self, net, opt, sched, scaler, K, baseline, min_mask, epoch, batch_in_epoch, step, best_score,
                    best_epoch, history, seconds) -> dict:
        return {
            "model_config": dict(net.config),
            "model_state": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
            "keypoints_3d": np.asarray(self.dataset.keypoints_3d, np.float64),
            "K": np.asarray(K, np.float64),
            "baseline": float(baseline),
            "min_mask_pixels": int(min_mask) if min_mask is not None else 0,
            "image_scale": float(self.cfg["data"]["image_scale"]),
            "system": self.cfg["system"],
            "object_name": self.cfg["data"]["object"],
            "test_texture": self.test_texture,
            "symmetric": bool(getattr(self.dataset, "symmetric", False)),
            "diameter_m": float(getattr(self.dataset, "diameter_m", float("nan"))),
            "optimizer_state": opt.state_dict(),
            "scheduler_state": sched.state_dict(),
            "scaler_state": scaler.state_dict() if scaler.is_enabled() else None,
            "rng_state": _rng_state(),
            "epoch": int(epoch),
            "batch_in_epoch": int(batch_in_epoch),
            "global_step": int(step),
            "config": self.cfg,
            "best_score": best_score,
            "best_epoch": best_epoch,
            "history": list(history),
            "train_seconds": float(seconds),
        }

    def _validate(self, net, ck: dict) -> dict:
        from .evaluate import evaluate_indices
        was_training = net.training
        net.eval()
        try:
            mode = self.cfg["system"]
            records = evaluate_indices(net, ck, self.dataset, self.val_idx, mode=mode,
                                       priors=self.cfg["eval"]["priors"], image_scale=self.cfg["data"]["image_scale"],
                                       device=self.device, progress=False).records
            from .metrics import summarize
            s = summarize(records)
        finally:
            net.train(was_training)
        ap = [x for x in (getattr(s, "mask_ap70_left", None), getattr(s, "mask_ap70_right", None))
              if x is not None and not (isinstance(x, float) and math.isnan(x))]
        if mode == "mono":
            ap = ap[:1]
        add_s = 0.0 if s.add_s is None or math.isnan(s.add_s) else float(s.add_s)  # NaN: every frame failed
        return {"add_s": add_s, "mask_ap70": float(np.mean(ap)) if ap else 0.0,
                "mae_m": float(s.mae_m), "n_failed": int(s.n_failed)}


def _n_batches(train_set, t, world) -> int:
    n = len(train_set)
    per_rank = math.ceil(n / world)
    return math.ceil(per_rank / t["batch_size"])


def _all_reduce_min(value, device) -> int | None:
    if not (dist.is_available() and dist.is_initialized()):
        return value
    v = torch.tensor([value if value is not None else 2 ** 62], dtype=torch.int64,
                     device=device if device.type == "cuda" else "cpu")
    dist.all_reduce(v, op=dist.ReduceOp.MIN)
    return int(v.item())


class _Logger:
    """CSV logs (+ TensorBoard when installed) written by rank 0 only."""

    def __init__(self, run_dir: Path, enabled: bool, tensorboard: bool, append: bool):
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        mode = "a" if append else "w"
        self._train = open(run_dir / "train_log.csv", mode, newline="")
        self._val = open(run_dir / "val_log.csv", mode, newline="")
        self.tw = csv.writer(self._train)
        self.vw = csv.writer(self._val)
        if not append:
            self.tw.writerow(["step", "epoch", "loss", "loss_seg", "loss_vector_field", "lr", "wall_s"])
            self.vw.writerow(["epoch", "step", "add_s", "mask_ap70", "mae_m", "n_failed", "score"])
        self.t0 = time.time()
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                SummaryWriter = None
            if SummaryWriter is not None:
                self.tb = SummaryWriter(str(run_dir / "tb"))

    def step(self, step, epoch, loss, seg, vf, lr):
        self.tw.writerow([step, epoch, f"{loss:.6g}", f"{seg:.6g}", f"{vf:.6g}", f"{lr:.6g}", f"{time.time() - self.t0:.2f}"])
        self._train.flush()
        if self.tb is not None:
            for k, v in (("loss/total", loss), ("loss/seg", seg), ("loss/vector_field", vf), ("lr", lr)):
                self.tb.add_scalar(k, v, step)

    def val(self, epoch, step, m, score):
        self.vw.writerow([epoch, step, f"{m['add_s']:.6g}", f"{m['mask_ap70']:.6g}", f"{m['mae_m']:.6g}",
                          m["n_failed"], f"{score:.6g}"])
        self._val.flush()
        if self.tb is not None:
            for k in ("add_s", "mask_ap70", "mae_m"):
                self.tb.add_scalar(f"val/{k}", m[k], step)

    def close(self):
        if self.enabled:
            self._train.close()
            self._val.close()
            if self.tb is not None:
                self.tb.close()


def _init_distributed() -> bool:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1). Returns whether we did."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or (dist.is_available() and dist.is_initialized()):
        return False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group(backend=backend)
    return True


def train(cfg: dict, resume: bool = False, dataset=None) -> list[TrainResult]:
    """Train the configured system on one held-out texture or, with ``data.test_texture: all``, on each
    texture of the dataset in turn. Returns one TrainResult per split (on every rank)."""
    cfg = validate(cfg)
    started = _init_distributed()
    try:
        d = cfg["data"]
        if dataset is None:
            from .data.tod import TODDataset
            dataset = TODDataset(d["root"], d["object"], model_path=d["model_path"], keypoints=d["keypoints"])
        textures = sorted(dataset.textures) if d["test_texture"] == "all" else [int(d["test_texture"])]
        results = []
        for tex in textures:
            results.append(Trainer(cfg, tex, dataset=dataset).fit(resume=resume))
        return results
    finally:
        if started:
            dist.destroy_process_group()
