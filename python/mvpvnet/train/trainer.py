"""Training of the four systems with the thesis protocol (§4.3): leave-one-texture-out, 15% seeded
validation, augmentation, best checkpoint by validation ADD(-S) + Mask AP70.

``train(cfg)`` runs one split (``data.test_texture`` = T) or the ten in turn (``"all"``) and returns a
list of :class:`TrainResult`. Under ``torchrun`` it trains with DistributedDataParallel (gloo on CPU,
NCCL on CUDA); rank 0 alone logs, validates and writes checkpoints.

Files in the run folder (``<train.out_dir>/<name>/``, or ``.../<name>/T<k>/`` for ``all``):
``config.yaml``, ``last.pt`` (every ``checkpoint_every`` epochs and at a stop), ``best.pt`` (with the network's
object locator, :func:`mvpvnet.train.runs.add_locator`, fitted when training ends),
``train_log.csv`` (loss per logged step), ``val_log.csv`` (metrics per validation), ``tb/``
(TensorBoard, when the ``tensorboard`` package is installed). Checkpoints (:mod:`mvpvnet.checkpoint`)
are written atomically and hold what :meth:`mvpvnet.Predictor.from_checkpoint` needs plus the optimiser,
scheduler, RNG states, epoch and step, so ``resume=True`` continues a killed run exactly (and does
nothing for a finished one). Every start removes the temporary checkpoints a killed writer left
(:func:`remove_stale_temp_files`). The training items are :class:`mvpvnet.train.items.ViewSampleSet`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from .. import checkpoint as ckpt
from ..config import ConfigError, dump_config, validate
from ..devices import check_device, select_precision
from ..data.splits import leave_one_texture_out
from .items import ViewSampleSet
from ..keypoints import hull_points
from ..systems import network_views
from .dist import all_reduce_min, dist_info, init_distributed
from .logs import TrainLogger
from .runs import (add_locator, check_out_dir, pretrained_checkpoint, remove_stale_temp_files, run_dir_for,
                   training_depth_range, two_stage_settings)

__all__ = ["TrainResult", "Trainer", "train", "check_device_config", "MIN_IMAGE_PX"]

MIN_IMAGE_PX = 32  # the shorter side of a network image: two cells of the feature map at output stride 16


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




class Trainer:
    """One leave-one-texture-out split. ``Trainer(cfg, test_texture, dataset=None).fit(resume=False)``.

    ``dataset`` (a ``TODDataset``) can be passed to share one reader between splits.
    """

    def __init__(self, cfg: dict, test_texture: int, dataset=None):
        self.cfg = validate(cfg)
        self.test_texture = int(test_texture)
        self.rank, self.world, self.local_rank = dist_info()
        self.is_main = self.rank == 0
        self.device = self._device()
        self.autocast_dtype = select_precision(self.cfg["train"]["precision"], self.device)
        d = self.cfg["data"]
        if dataset is None:
            from ..data.tod import TODDataset
            dataset = TODDataset(d["root"], d["object"], model_path=d["model_path"], keypoints=d["keypoints"])
        self.dataset = dataset
        if self.test_texture not in set(getattr(dataset, "textures", [self.test_texture])):
            raise ConfigError(f"config key 'data.test_texture': texture {self.test_texture} is not in the data "
                              f"({getattr(dataset, 'root', '?')}, {d['object']}); textures there: "
                              f"{sorted(dataset.textures)}")
        n_kp = len(getattr(dataset, "keypoints_3d", ()))
        if n_kp and n_kp != self.cfg["model"]["num_keypoints"]:
            raise ConfigError(f"config key 'model.num_keypoints': {self.cfg['model']['num_keypoints']}, but "
                              f"data.keypoints={d['keypoints']} gives {n_kp} keypoints for {d['object']}")
        self.train_idx, self.val_idx, self.test_idx = leave_one_texture_out(dataset, self.test_texture, d["val_fraction"],
                                                                    self.cfg["seed"])
        if d["max_train_samples"] is not None:
            self.train_idx = list(self.train_idx)[: d["max_train_samples"]]
        if d["max_val_samples"] is not None:
            self.val_idx = list(self.val_idx)[: d["max_val_samples"]]
        self.depth_range_m = training_depth_range(dataset, self.train_idx, self.cfg["augment"])
        model = getattr(dataset, "model", None)
        self.hull_points_3d = None if model is None else hull_points(model.vertices)
        self.run_dir = run_dir_for(self.cfg, self.test_texture)
        self.last_path, self.best_path = self.run_dir / "last.pt", self.run_dir / "best.pt"

    def _device(self) -> torch.device:
        want = self.cfg["train"]["device"]
        if want == "auto":
            if torch.cuda.is_available():
                return torch.device("cuda", self.local_rank)
            return torch.device("cpu")
        dev = check_device(want, "config key 'train.device'")
        if dev.type == "cuda" and self.world > 1:
            dev = torch.device("cuda", self.local_rank)
        return dev

    # ------------------------------------------------------------------------------------- building
    def build(self):
        """The seeded network, its optimiser and the learning-rate schedule of ``train.*``."""
        from ..nets.pvnet import PVNet
        cfg, m = self.cfg, self.cfg["model"]
        torch.manual_seed(cfg["seed"])
        views = network_views(cfg["system"])
        start = pretrained_checkpoint(m["pretrained"])
        net = PVNet(num_keypoints=m["num_keypoints"], backbone=m["backbone"], views=views,
                    pretrained=None if start else m["pretrained"], width=m["width"], output_stride=m["output_stride"],
                    head_stride=m["head_stride"])
        if start:  # a trained mvpvnet network of the same shape: every layer (a mono one spread over the views)
            net.load_pvnet(start["model_state"], start["model_config"], source=f"model.pretrained {m['pretrained']}")
        net.to(self.device)
        if cfg["train"]["channels_last"]:
            net.to(memory_format=torch.channels_last)
        t = cfg["train"]
        params = net.parameters()
        if t["optimizer"] in ("adam", "adamw"):
            opt_class = torch.optim.Adam if t["optimizer"] == "adam" else torch.optim.AdamW
            opt = opt_class(params, lr=t["lr"], weight_decay=t["weight_decay"])
        else:
            opt = torch.optim.SGD(params, lr=t["lr"], momentum=0.9, weight_decay=t["weight_decay"])
        if t["lr_schedule"] == "onecycle":
            # warm-up then cosine decay, sized in optimiser steps so a budget means the same on any machine
            sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=t["lr"], total_steps=int(t["max_steps"]),
                                                        pct_start=t["warmup_fraction"], anneal_strategy="cos")
        else:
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
        t = self.cfg["train"]
        earlier = [p.name for p in (self.last_path, self.best_path) if p.is_file()]
        if earlier and not resume and not t["overwrite"]:
            raise FileExistsError(
                f"{self.run_dir} already holds a run ({', '.join(earlier)}): pass resume=True to continue it, "
                f"train.overwrite=true to replace it, or pick another name=")
        if t["threads"] is not None:
            torch.set_num_threads(t["threads"])
        run = self._start()
        if self.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            remove_stale_temp_files(self.run_dir)
        if resume:
            self._restore(run)
            done = self._finished(run)
            if done:
                if self.is_main:
                    print(f"[mvpvnet-train] {self.last_path} is already finished ({done}): nothing to do")
                run.t0 = time.time()
                run.epochs_done = run.start_epoch
                if self.is_main and self.best_path.exists():  # a run killed before its locator was written
                    add_locator(self.best_path, run.train_set, self.device)
                return self._result(run)
        if self.is_main:
            (self.run_dir / "config.yaml").write_text(dump_config(self.cfg))
        logger = TrainLogger(self.run_dir, enabled=self.is_main, tensorboard=t["tensorboard"], append=resume and run.step > 0,
                         resume_step=run.step)
        run.t0 = time.time()
        run.epochs_done = run.start_epoch
        try:
            for epoch in range(run.start_epoch, t["epochs"]):
                batch_in_epoch, stop = self._train_epoch(run, epoch, logger)
                if self._end_epoch(run, epoch, batch_in_epoch, stop, logger):
                    break
        finally:
            logger.close()
        if not self.best_path.exists() and self.is_main:
            raise RuntimeError(f"training of {self.run_dir} ended before any checkpoint was written")
        if self.is_main:
            add_locator(self.best_path, run.train_set, self.device)
        return self._result(run)

    def _result(self, run: "_Run") -> TrainResult:
        return TrainResult(self.run_dir, self.test_texture, self.best_path, self.last_path, run.best_score,
                           run.best_epoch, run.epochs_done, run.step, run.seconds(), run.history)

    def _finished(self, run: "_Run") -> str | None:
        """Why a restored run has nothing left to do (max_steps taken, or every epoch done), or None."""
        t = self.cfg["train"]
        if t["max_steps"] is not None and run.step >= t["max_steps"]:
            return f"step {run.step}, train.max_steps={t['max_steps']}"
        if run.start_epoch >= t["epochs"]:
            return f"epoch {run.start_epoch}, train.epochs={t['epochs']}"
        return None

    def _start(self) -> "_Run":
        """A fresh run: the seeded network, optimiser, scheduler, loss scaler and training items."""
        cfg = self.cfg
        net, opt, sched = self.build()
        model = net
        if self.world > 1:
            model = torch.nn.parallel.DistributedDataParallel(
                net, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        train_set = ViewSampleSet(self.dataset, self.train_idx, cfg["system"], augment_cfg=cfg["augment"],
                                  image_scale=cfg["data"]["image_scale"], seed=cfg["seed"], cache=cfg["data"]["cache"])
        images, _, _, K0, baseline0 = train_set.load_views(0)
        h, w = images.shape[1:3]
        if min(h, w) < MIN_IMAGE_PX:
            raise ConfigError(f"config key 'data.image_scale': {cfg['data']['image_scale']} makes the network's "
                              f"images {w}x{h} px; it needs at least {MIN_IMAGE_PX} px a side (raise data.image_scale)")
        # fp16 needs loss scaling; bf16 and fp32 do not (the scaler is then a no-op)
        scaler = torch.amp.GradScaler(self.device.type, enabled=self.autocast_dtype == torch.float16)
        return _Run(net, model, opt, sched, scaler, train_set, K0, baseline0, (images.shape[2], images.shape[1]))

    def _restore(self, run: "_Run") -> None:
        """Continue from last.pt when there is one: weights, optimiser, scheduler, scaler, RNG, counters."""
        if not self.last_path.is_file():
            if self.is_main:
                print(f"[mvpvnet-train] no {self.last_path} to resume from: starting fresh")
            return
        ck = ckpt.load(self.last_path, require=ckpt.TRAINING_KEYS)  # checks the counters' kinds and ranges
        check_resume_schedule(ck, self.last_path, self.cfg["train"])
        try:
            point = ckpt.restore_training(ck, run.net, run.opt, run.sched, run.scaler)
        except ValueError as exc:  # a state that does not fit (weights, optimiser, RNG): say which file
            raise ValueError(f"{self.last_path}: {exc}") from None
        run.start_epoch, run.skip_batches, run.step = point.epoch, point.batch_in_epoch, point.step
        run.best_score, run.best_epoch, run.history = point.best_score, point.best_epoch, point.history
        run.min_mask = point.min_mask
        run.elapsed_before = point.train_seconds

    def _train_epoch(self, run: "_Run", epoch: int, logger: "TrainLogger") -> tuple[int, bool]:
        """The optimiser steps of one epoch (from the resumed batch on). Returns (batches done in this
        epoch, whether train.max_steps was reached)."""
        from tqdm.auto import tqdm
        from ..nets.losses import pvnet_loss
        t = self.cfg["train"]
        loader = self._loader(run.train_set, epoch, run.skip_batches)
        batch_in_epoch = run.skip_batches
        run.skip_batches = 0
        run.model.train()
        bar = tqdm(loader, desc=f"{self.run_dir.name} epoch {epoch + 1}/{t['epochs']}",
                   disable=not self.is_main, leave=False, dynamic_ncols=True)
        stop = False
        for batch in bar:
            image = batch["image"].to(self.device, non_blocking=True)
            if t["channels_last"]:
                image = image.contiguous(memory_format=torch.channels_last)
            mask = batch["mask"].to(self.device, non_blocking=True)
            kp = batch["keypoints"].to(self.device, non_blocking=True)
            seen = batch["mask_pixels"][batch["mask_pixels"] > 0]  # a frame without its object shows no object size
            if len(seen):
                mm = int(seen.min())
                run.min_mask = mm if run.min_mask is None else min(run.min_mask, mm)
            with torch.autocast(self.device.type, dtype=self.autocast_dtype, enabled=self.autocast_dtype is not None):
                out = run.model(image)
            loss = pvnet_loss(out, mask, kp)
            run.opt.zero_grad(set_to_none=True)
            run.scaler.scale(loss.total).backward()
            if t["grad_clip"] is not None:
                run.scaler.unscale_(run.opt)
                torch.nn.utils.clip_grad_norm_(run.net.parameters(), t["grad_clip"])
            run.scaler.step(run.opt)
            run.scaler.update()
            run.step += 1
            # the one-cycle schedule has max_steps values, one for each step: none to move on to after the last
            if t["lr_schedule"] == "onecycle" and run.step < t["max_steps"]:
                run.sched.step()
            batch_in_epoch += 1
            lt, ls, lv = (float(x.detach()) for x in loss)
            if self.is_main and (run.step % t["log_every"] == 0 or run.step == 1):
                logger.step(run.step, epoch + 1, lt, ls, lv, run.opt.param_groups[0]["lr"])
            bar.set_postfix(loss=f"{lt:.4f}")
            if t["max_steps"] is not None and run.step >= t["max_steps"]:
                stop = True
                break
        bar.close()
        return batch_in_epoch, stop

    def _end_epoch(self, run: "_Run", epoch: int, batch_in_epoch: int, stop: bool, logger: "TrainLogger") -> bool:
        """After the steps of an epoch: the scheduler step, the time limit, validation (best.pt) and
        last.pt on rank 0. Returns whether training stops here."""
        t = self.cfg["train"]
        epoch_done = batch_in_epoch >= _n_batches(run.train_set, t, self.world)
        if epoch_done:
            if t["lr_schedule"] == "step":
                run.sched.step()
            run.epochs_done = epoch + 1
        minutes = run.seconds() / 60
        if t["max_minutes"] is not None and minutes >= t["max_minutes"]:
            stop = True
        last_epoch = epoch + 1 == t["epochs"]
        mask_min_all = all_reduce_min(run.min_mask, self.device)
        validate_now = stop or last_epoch or ((epoch + 1) % t["val_every"] == 0)
        state_epoch, state_batch = (epoch + 1, 0) if epoch_done else (epoch, batch_in_epoch)
        if self.is_main:
            ck = self._checkpoint(run, mask_min_all, state_epoch, state_batch)
            if validate_now and self.val_idx:
                self._validate_epoch(run, ck, epoch, logger)
            elif validate_now and not self.best_path.exists():
                ckpt.save(ck, self.best_path)  # nothing to validate on: the latest is the best
            ck.update(best_score=run.best_score, best_epoch=run.best_epoch, history=run.history)
            if stop or last_epoch or (epoch + 1) % t["checkpoint_every"] == 0:
                ckpt.save(ck, self.last_path)
        if self.world > 1:
            dist.barrier()
        return stop

    def _validate_epoch(self, run: "_Run", ck: dict, epoch: int, logger: "TrainLogger") -> None:
        """Validate the weights of ``ck``, log the numbers, and write best.pt when the score improved."""
        from ..eval.run import keypoint_cov_scale, validation_metrics, validation_score
        common = dict(mode=self.cfg["system"], priors=self.cfg["eval"]["priors"],
                      image_scale=self.cfg["data"]["image_scale"], device=self.device)
        # the validity rule judges poses against the keypoint covariances: calibrate them first
        scale = keypoint_cov_scale(run.net, ck, self.dataset, self.val_idx, **common)
        if scale is not None:
            ck["keypoint_cov_scale"] = scale
        metrics = validation_metrics(run.net, ck, self.dataset, self.val_idx, **common)
        score = validation_score(metrics)
        run.history.append({"epoch": epoch + 1, "step": run.step, **metrics, "score": score,
                            "keypoint_cov_scale": scale})
        logger.val(epoch + 1, run.step, metrics, score)
        if score > run.best_score:
            run.best_score, run.best_epoch = score, epoch + 1
            ck.update(best_score=run.best_score, best_epoch=run.best_epoch, history=run.history)
            ckpt.save(ck, self.best_path)

    def _checkpoint(self, run: "_Run", min_mask, epoch: int, batch_in_epoch: int) -> dict:
        cfg = self.cfg
        return ckpt.training_checkpoint(
            net=run.net, keypoints_3d=self.dataset.keypoints_3d, K=run.K0, image_size=run.image_size,
            depth_range_m=self.depth_range_m, hull_points_3d=self.hull_points_3d,
            baseline=run.baseline0, min_mask=min_mask, two_stage=two_stage_settings(cfg["augment"]),
            image_scale=cfg["data"]["image_scale"], system=cfg["system"], object_name=cfg["data"]["object"],
            test_texture=self.test_texture, symmetric=getattr(self.dataset, "symmetric", False),
            diameter_m=getattr(self.dataset, "diameter_m", float("nan")), optimizer=run.opt, scheduler=run.sched,
            scaler=run.scaler, epoch=epoch, batch_in_epoch=batch_in_epoch, step=run.step, config=cfg,
            best_score=run.best_score, best_epoch=run.best_epoch, history=run.history, seconds=run.seconds())


@dataclass
class _Run:
    """What one fit carries from step to step: the model and its optimiser, and the counters that a
    checkpoint records (``start_epoch`` / ``skip_batches``: where a resumed run goes on)."""
    net: Any
    model: Any
    opt: Any
    sched: Any
    scaler: Any
    train_set: ViewSampleSet
    K0: Any
    baseline0: float
    image_size: tuple  # (W, H) of the training images (after data.image_scale), the images K0 belongs to
    start_epoch: int = 0
    skip_batches: int = 0
    step: int = 0
    best_score: float = -math.inf
    best_epoch: int = -1
    history: list = field(default_factory=list)
    min_mask: int | None = None  # smallest training mask seen so far (px)
    elapsed_before: float = 0.0  # training seconds before a resume
    epochs_done: int = 0
    t0: float = 0.0

    def seconds(self) -> float:
        """Training wall time so far, earlier runs of a resumed split included."""
        return time.time() - self.t0 + self.elapsed_before


def _n_batches(train_set, t, world) -> int:
    n = len(train_set)
    per_rank = math.ceil(n / world)
    return math.ceil(per_rank / t["batch_size"])



def check_resume_schedule(ck: dict, path, t: dict) -> None:
    """Refuse (ConfigError naming the key) a resume whose ``train.lr_schedule`` or one-cycle length
    differs from the checkpoint's: a schedule cannot be changed halfway."""
    state = ck["scheduler_state"]
    if not isinstance(state, dict):
        return  # restore_training names it
    stored = "onecycle" if "total_steps" in state else "step"
    if stored != t["lr_schedule"]:
        raise ConfigError(f"config key 'train.lr_schedule': {path} was trained with the {stored} schedule, and a "
                          f"resumed run keeps it (got {t['lr_schedule']})")
    if stored == "onecycle" and state["total_steps"] != t["max_steps"]:
        raise ConfigError(f"config key 'train.max_steps': the one-cycle schedule of {path} is "
                          f"{state['total_steps']} steps long, and a resumed run keeps it (got {t['max_steps']})")


def check_device_config(cfg: dict) -> None:
    """Refuse, before any work starts, a ``train.device`` this machine does not have and fp16 without
    CUDA (ValueError naming the key)."""
    t = cfg["train"]
    want = t["device"]
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu") if want == "auto" else \
        check_device(want, "config key 'train.device'")
    if t["precision"] == "fp16" and dev.type != "cuda":
        raise ConfigError(f"config key 'train.precision': fp16 needs a CUDA device, the run is on {dev.type} "
                          f"(use bf16 or fp32)")


def train(cfg: dict, resume: bool = False, dataset=None) -> list[TrainResult]:
    """Train the configured system on one held-out texture or, with ``data.test_texture: all``, on each
    texture of the dataset in turn. Returns one TrainResult per split (on every rank)."""
    cfg = validate(cfg)
    check_out_dir(cfg["train"]["out_dir"])
    check_device_config(cfg)
    started = init_distributed()
    try:
        d = cfg["data"]
        if dataset is None:
            from ..data.tod import TODDataset
            dataset = TODDataset(d["root"], d["object"], model_path=d["model_path"], keypoints=d["keypoints"])
        textures = sorted(dataset.textures) if d["test_texture"] == "all" else [int(d["test_texture"])]
        results = []
        for tex in textures:
            results.append(Trainer(cfg, tex, dataset=dataset).fit(resume=resume))
        return results
    finally:
        if started:
            dist.destroy_process_group()
