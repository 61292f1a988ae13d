"""Training: a 2-step run from demo.yaml, determinism, resume after SIGKILL, DDP on 2 gloo processes."""
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from mvpvnet.config import load_config
from mvpvnet.nets.pvnet import PVNet
from mvpvnet.checkpoint import save as save_checkpoint_atomic
from mvpvnet.train.items import ViewSampleSet, resize_views, view_layout
from mvpvnet.devices import select_precision
from mvpvnet.train.trainer import train

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
REQUIRED = ("model_config", "model_state", "keypoints_3d", "K", "baseline", "min_mask_pixels", "optimizer_state",
            "scheduler_state", "rng_state", "epoch", "global_step", "config")


def tiny_overrides(root, out):
    return [f"data.root={root}", "data.object=mug_0", f"train.out_dir={out}", "data.test_texture=1", "train.batch_size=2",
            "data.max_val_samples=2", "train.max_minutes=null", "train.threads=1", "train.log_every=1",
            "augment.background_p=0.5", "augment.crop_px=[48, 64]", "data.val_fraction=0.15",
            "train.lr_schedule=step", "train.max_steps=null"]


def tiny_cfg(root, out, *extra):
    return load_config(DEMO, tiny_overrides(root, out) + list(extra))


def _states_equal(a, b):
    return all(torch.equal(a[k], b[k]) for k in a) and a.keys() == b.keys()


def test_two_steps_write_a_usable_checkpoint(tiny_root, tmp_path):
    cfg = tiny_cfg(tiny_root, tmp_path, "train.max_steps=2", "name=two")
    res = train(cfg)[0]
    assert res.steps_done == 2
    for path in (res.best_checkpoint, res.last_checkpoint):
        ck = torch.load(path, weights_only=False)
        for key in REQUIRED:
            assert key in ck, key
        net = PVNet(**ck["model_config"])
        net.load_state_dict(ck["model_state"])
        assert ck["global_step"] == 2 and ck["keypoints_3d"].shape == (9, 3)
        assert ck["min_mask_pixels"] > 0
    run = res.run_dir
    assert (run / "config.yaml").is_file()
    rows = (run / "train_log.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 3
    val = (run / "val_log.csv").read_text().strip().splitlines()
    assert len(val) == 2  # header + the validation at the stop
    # the validation measured the voting covariances' scale and the best checkpoint carries it
    best = torch.load(res.best_checkpoint, weights_only=False)
    scale = res.history[-1]["keypoint_cov_scale"]
    assert scale is None or (1.0 <= scale <= 1e4 and best["keypoint_cov_scale"] == scale)
    # no temporary files left behind by the atomic writes
    assert not [p for p in run.iterdir() if ".tmp" in p.name]
    # the checkpoint finds its run's split again: held-out texture 1, val_fraction 0.15, seed 0
    from mvpvnet.checkpoint import training_split
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.data.splits import leave_one_texture_out
    ds = TODDataset(tiny_root, "mug_0")
    again, used = training_split(best, ds), leave_one_texture_out(ds, 1, 0.15, 0)
    assert (again.train, again.val, again.test) == (used.train, used.val, used.test) and again.val and again.test


def test_a_stereo_run_starts_from_a_mono_checkpoint(tiny_root, tmp_path):
    mono = train(tiny_cfg(tiny_root, tmp_path, "train.max_steps=2", "name=views"))[0]
    before = torch.load(mono.best_checkpoint, weights_only=False)["model_state"]
    cfg = tiny_cfg(tiny_root, tmp_path, "train.max_steps=1", "name=pair", "system=stereo", "train.lr=1e-12",
                   f"model.pretrained={mono.best_checkpoint}")
    ck = torch.load(train(cfg)[0].last_checkpoint, weights_only=False)
    assert ck["model_config"]["views"] == 2
    w, w0 = ck["model_state"]["backbone.conv1.weight"], before["backbone.conv1.weight"]
    # one step at a vanishing rate: still the mono kernels, spread over the views (batch-norm statistics move)
    assert torch.allclose(w, torch.cat([w0, w0], 1) / 2, atol=1e-6)
    assert torch.allclose(ck["model_state"]["backbone.layer4.0.conv1.weight"],
                          before["backbone.layer4.0.conv1.weight"], atol=1e-6)
    with pytest.raises(Exception, match="model.pretrained"):
        train(tiny_cfg(tiny_root, tmp_path, "name=bad", "system=stereo", "model.width=0.5",
                       f"model.pretrained={mono.best_checkpoint}"))


def test_a_second_run_of_the_same_name_does_not_overwrite(tiny_root, tmp_path):
    first = train(tiny_cfg(tiny_root, tmp_path, "train.max_steps=1", "name=keep", "train.overwrite=false"))[0]
    before = first.last_checkpoint.read_bytes()
    with pytest.raises(FileExistsError, match="resume=True"):
        train(tiny_cfg(tiny_root, tmp_path, "train.max_steps=1", "name=keep", "train.overwrite=false"))
    assert first.last_checkpoint.read_bytes() == before


def test_training_is_deterministic_for_a_seed(tiny_root, tmp_path):
    states = []
    for name in ("d1", "d2"):
        res = train(tiny_cfg(tiny_root, tmp_path, "train.max_steps=2", f"name={name}", "train.val_every=100",
                             "data.val_fraction=0"))[0]
        states.append(torch.load(res.last_checkpoint, weights_only=False)["model_state"])
    assert _states_equal(*states)
    other = train(tiny_cfg(tiny_root, tmp_path, "train.max_steps=2", "name=d3", "seed=1", "data.val_fraction=0"))[0]
    assert not _states_equal(states[0], torch.load(other.last_checkpoint, weights_only=False)["model_state"])


@pytest.mark.parametrize("schedule", ["step", "onecycle"])
def test_resume_after_sigkill_continues_exactly(tiny_root, tmp_path, schedule):
    common = ["data.val_fraction=0", "train.checkpoint_every=1", "train.val_every=1000", f"train.lr_schedule={schedule}"]
    if schedule == "onecycle":  # sized in steps; the epochs end the run first
        common.append("train.max_steps=1000")
    cfg_args = tiny_overrides(tiny_root, tmp_path) + ["name=killed", "train.epochs=100", *common]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "mvpvnet.cli.train", "--config", str(DEMO), *cfg_args],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last = tmp_path / "killed" / "last.pt"
    deadline = time.time() + 240
    try:
        while not last.exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.time() < deadline, "no checkpoint within 240 s"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = torch.load(last, weights_only=False)["epoch"]
    assert done >= 1
    target = done + 1
    resumed = train(tiny_cfg(tiny_root, tmp_path, "name=killed", f"train.epochs={target}", *common), resume=True)[0]
    straight = train(tiny_cfg(tiny_root, tmp_path, "name=straight", f"train.epochs={target}", *common))[0]
    a = torch.load(resumed.last_checkpoint, weights_only=False)
    b = torch.load(straight.last_checkpoint, weights_only=False)
    assert a["epoch"] == b["epoch"] == target and a["global_step"] == b["global_step"]
    assert _states_equal(a["model_state"], b["model_state"])
    # the step schedule moves once an epoch, the one-cycle schedule once an optimiser step
    expected = target if schedule == "step" else a["global_step"]
    assert a["scheduler_state"]["last_epoch"] == b["scheduler_state"]["last_epoch"] == expected
    assert a["optimizer_state"]["param_groups"][0]["lr"] == b["optimizer_state"]["param_groups"][0]["lr"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_entry(rank, world, port, root, out):
    """One torchrun-like rank: env rendezvous on 127.0.0.1, one step, then report its weights."""
    import mvpvnet.train.trainer as T
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    seen = {}
    orig_build = T.Trainer.build

    def build(self):
        net, opt, sched = orig_build(self)
        opt_step = opt.step

        def step(*a, **k):
            r = opt_step(*a, **k)
            # parameters only: BatchNorm running stats are per rank (DDP re-broadcasts rank 0's each forward)
            seen["state"] = {k_: v.detach().clone() for k_, v in net.named_parameters()}
            return r

        opt.step = step
        return net, opt, sched

    T.Trainer.build = build
    res = train(tiny_cfg(root, out, "name=ddp", "train.max_steps=1", "data.val_fraction=0"))[0]
    torch.save({"steps": res.steps_done, "state": seen["state"]}, Path(out) / f"rank{rank}.pt")


def test_ddp_two_gloo_processes_one_step(tiny_root, tmp_path):
    import torch.multiprocessing as mp
    port = _free_port()
    mp.start_processes(_ddp_entry, args=(2, port, str(tiny_root), str(tmp_path)), nprocs=2, join=True,
                       start_method="spawn")
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert r0["steps"] == r1["steps"] == 1
    assert _states_equal(r0["state"], r1["state"])
    assert (tmp_path / "ddp" / "last.pt").is_file()
    # the step changed the weights (a real update happened, identically on both ranks)
    torch.manual_seed(0)
    fresh = dict(PVNet(**torch.load(tmp_path / "ddp" / "last.pt", weights_only=False)["model_config"]).named_parameters())
    assert not _states_equal({k: v.detach() for k, v in fresh.items()}, r0["state"])
    saved = torch.load(tmp_path / "ddp" / "last.pt", weights_only=False)["model_state"]
    assert all(torch.equal(saved[k], v) for k, v in r0["state"].items())


def test_view_layout_and_items(tiny_root):
    from mvpvnet.data.tod import TODDataset
    ds = TODDataset(tiny_root, "mug_0")
    assert view_layout("mono") == ((0,),) and view_layout("parallel") == ((0,), (1,))
    with pytest.raises(ValueError, match="system"):
        view_layout("quad")
    par = ViewSampleSet(ds, [0, 1], "parallel")
    st = ViewSampleSet(ds, [0, 1], "stereo")
    assert len(par) == 4 and len(st) == 2
    item = st[0]
    H, W = ds[0].left.shape[:2]
    assert item["image"].shape == (6, H, W) and item["mask"].shape == (2, H, W)
    assert item["keypoints"].shape == (2, 9, 2)
    # without augmentation, the keypoint targets are the dataset's projections
    assert np.allclose(item["keypoints"][1].numpy(), ds[0].keypoints_right, atol=1e-4)
    assert np.allclose(par[1]["keypoints"][0].numpy(), ds[0].keypoints_right, atol=1e-4)


def test_resize_views_keeps_projection_consistent():
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    X = np.array([[0.01, -0.02, 0.5], [0.03, 0.01, 0.6]])
    uv = (X @ K.T)[:, :2] / X[:, 2:]
    imgs = np.zeros((1, 48, 64, 3), np.uint8)
    _, _, kp, K2 = resize_views(imgs, np.zeros((1, 48, 64), bool), uv[None], K, 0.5)
    uv2 = (X @ K2.T)[:, :2] / X[:, 2:]
    assert np.allclose(kp[0], uv2)


def test_atomic_checkpoint_replaces_whole_file(tmp_path):
    p = tmp_path / "c.pt"
    save_checkpoint_atomic({"a": 1}, p)
    save_checkpoint_atomic({"a": 2}, p)
    assert torch.load(p)["a"] == 2 and [x.name for x in tmp_path.iterdir()] == ["c.pt"]


def test_precision_selection():
    cpu = torch.device("cpu")
    assert select_precision("fp32", cpu) is None
    assert select_precision("bf16", cpu) is torch.bfloat16
    assert select_precision("auto", cpu) in (None, torch.bfloat16)
    with pytest.raises(ValueError, match="fp16"):
        select_precision("fp16", cpu)
