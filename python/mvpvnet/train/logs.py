"""Training logs (:mod:`mvpvnet.train.trainer`): ``train_log.csv`` (loss per logged step), ``val_log.csv``
(metrics per validation) and TensorBoard when installed, written by rank 0 only; a resumed run first
drops the rows logged after its checkpoint."""
from __future__ import annotations

import contextlib
import csv
import os
import time
from pathlib import Path

__all__ = ["TrainLogger", "truncate_log"]


def truncate_log(path: Path, column: str, last: int) -> None:
    """Keep the header and the rows of CSV ``path`` whose ``column`` is <= ``last`` (rewritten atomically)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or column not in rows[0]:
        return
    col = rows[0].index(column)
    keep = [rows[0]]
    for row in rows[1:]:
        try:
            if int(row[col]) <= last:
                keep.append(row)
        except (IndexError, ValueError):  # a row cut short by a kill
            continue
    if len(keep) == len(rows):
        return
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(keep)
    os.replace(tmp, path)


class TrainLogger:
    """CSV logs (+ TensorBoard when installed) written by rank 0 only."""

    def __init__(self, run_dir: Path, enabled: bool, tensorboard: bool, append: bool, resume_step: int | None = None):
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        if append and resume_step is not None:
            # rows logged after the checkpoint a resumed run starts from are logged again by it: drop them
            truncate_log(run_dir / "train_log.csv", "step", resume_step)
            truncate_log(run_dir / "val_log.csv", "step", resume_step)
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
            with contextlib.suppress(ImportError):  # the tensorboard package is optional
                from torch.utils.tensorboard import SummaryWriter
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
