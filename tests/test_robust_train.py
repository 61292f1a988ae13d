"""Training and synthesis robustness: documented ranges for numeric settings, safe run names, non-UTF-8
paths, a damaged or finished run resumed, exactly ``train.max_steps`` optimiser steps, stale temporary
checkpoints removed, meshes in any text encoding."""
import os
import shutil
import sys
from pathlib import Path

import pytest
import torch

from mvpvnet.config import ConfigError, load_config
from mvpvnet.train.trainer import train

from cli_checks import assert_one_line_2

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "configs" / "demo.yaml"




def _dead_pid() -> int:
    """A pid no process can have (one above the kernel's largest)."""
    try:
        return int(Path("/proc/sys/kernel/pid_max").read_text()) + 1
    except OSError:
        return 2 ** 22 + 1


def _tiny_cfg(root, out, *extra):
    return load_config(DEMO, [f"data.root={root}", "data.object=mug_0", f"train.out_dir={out}", "data.test_texture=1",
                              "train.batch_size=2", "data.val_fraction=0", "train.max_minutes=null", "train.threads=1",
                              "train.log_every=1", "train.val_every=1000", "augment.crop_px=[48, 64]",
                              "train.device=cpu", *extra])


# ------------------------------------------------------------------------------------------ config ranges
OUT_OF_RANGE = [
    ("data.image_scale=50", "data.image_scale"),
    ("data.image_scale=1e-6", "data.image_scale"),  # 8x8 images
    ("data.image_scale=.nan", "data.image_scale"),
    ("augment.crop_px=[100000, 100000]", "augment.crop_px"),
    ("augment.rotation_deg=1e308", "augment.rotation_deg"),
    ("augment.blur_sigma_px=[1e6, 1e6]", "augment.blur_sigma_px"),
    ("augment.blur_sigma_px=[1000000.0, 1000000.0]", "augment.blur_sigma_px"),
    ("augment.scale_range=[0.0001, 1000.0]", "augment.scale_range"),
    ("augment.brightness=5.0", "augment.brightness"),
    ("augment.hue=0.9", "augment.hue"),
    ("seed=1180591620717411303424", "seed"),  # 2**70
    ("seed=-1", "seed"),
    ("seed=1" + "0" * 400, "seed"),  # an int too large for a float
    ("train.lr=1e308", "train.lr"),
    ("train.lr=1" + "0" * 400, "train.lr"),  # an int too large for a float
    ("train.lr_gamma=0", "train.lr_gamma"),
    ("train.batch_size=1180591620717411303424", "train.batch_size"),
    ("train.threads=100000", "train.threads"),
    ("data.num_workers=100000", "data.num_workers"),
    ("synth.scale=1e-9", "synth.scale"),
    ("name=../../x", "'name'"),
    ("name=", "'name'"),
    ("name=..", "'name'"),
    ("name=a/b", "'name'"),
    ("name=/tmp/x", "'name'"),
]


@pytest.mark.parametrize("override,key", OUT_OF_RANGE)
def test_out_of_range_settings_are_one_line_naming_the_key(override, key, capsys, tmp_path):
    from mvpvnet.cli.train import main
    rc = main(["--config", str(DEMO), f"train.out_dir={tmp_path / 'runs'}", "train.device=cpu", override])
    assert_one_line_2(capsys, rc, key)
    assert not (tmp_path / "runs").exists() and not (tmp_path.parent / "x").exists()  # nothing written


@pytest.mark.parametrize("override,key,value", [
    ("augment.scale_range=[1e-1, 2e0]", "scale_range", [0.1, 2.0]),  # YAML 1.1 reads 1e-1 as a string
    ("augment.blur_sigma_px=[5e-1, 1.5]", "blur_sigma_px", [0.5, 1.5]),
    ("augment.rotation_deg=180", "rotation_deg", 180.0),
    ("augment.crop_px=[4096, 16]", "crop_px", [4096, 16]),
])
def test_settings_at_the_edges_of_their_range_are_accepted(override, key, value):
    assert load_config(DEMO, [override])["augment"][key] == value


def test_run_names_that_are_one_path_component_are_accepted():
    assert load_config(DEMO, ["name=run-1.b_2"])["name"] == "run-1.b_2"


def test_non_utf8_paths_in_overrides_are_accepted(tmp_path):
    root = os.fsdecode(os.fsencode(tmp_path) + b"/data\xff")
    cfg = load_config(DEMO, [f"data.root={root}"])
    assert cfg["data"]["root"] == root and os.fsencode(cfg["data"]["root"]).endswith(b"/data\xff")
    model = os.fsencode(tmp_path) + b"/m\xe9.obj"
    Path(os.fsdecode(model)).write_text("v 0 0 0\n")
    assert load_config(DEMO, [f"data.model_path={os.fsdecode(model)}"])["data"]["model_path"] == os.fsdecode(model)


def test_a_run_trains_on_a_data_root_that_is_not_utf8(tiny_root, tmp_path):
    root = os.fsdecode(os.fsencode(tmp_path) + b"/data\xff")
    shutil.copytree(tiny_root, root)
    res = train(_tiny_cfg(root, tmp_path / "runs", "train.max_steps=1", "name=nu"))[0]
    assert res.steps_done == 1 and res.last_checkpoint.is_file()
    assert load_config(res.run_dir / "config.yaml")["data"]["root"] == root


def test_images_the_scale_makes_too_small_are_refused(tiny_root, tmp_path):
    # 0.25 is in range, but makes the 128x72 images of the tiny set 32x18
    with pytest.raises(ConfigError, match=r"data\.image_scale.*18"):
        train(_tiny_cfg(tiny_root, tmp_path, "data.image_scale=0.25", "train.max_steps=1", "name=small"))
    assert not (tmp_path / "small" / "last.pt").exists()


# ------------------------------------------------------------------------------ steps, resume, temp files
@pytest.fixture(scope="module")
def finished(tiny_root, tmp_path_factory):
    """Two finished 2-step runs (one-cycle and step schedule); a stale temporary checkpoint of a dead
    writer lay in the first's folder before it started."""
    out = tmp_path_factory.mktemp("finished")
    (out / "oc").mkdir()
    stale = out / "oc" / f".last.pt.tmp{_dead_pid()}"
    stale.write_bytes(b"partial")
    runs = {}
    for name, schedule in (("oc", "onecycle"), ("st", "step")):
        args = (f"name={name}", f"train.lr_schedule={schedule}", "train.max_steps=2")
        runs[name] = (train(_tiny_cfg(tiny_root, out, *args))[0], args)
    return out, runs, stale


def test_a_run_takes_exactly_max_steps_and_ends_on_its_schedule(finished):
    _, runs, _ = finished
    res, _ = runs["oc"]
    ck = torch.load(res.last_checkpoint, weights_only=False)
    assert res.steps_done == ck["global_step"] == 2
    assert {int(s["step"]) for s in ck["optimizer_state"]["state"].values()} == {2}  # Adam's step count
    sched = ck["scheduler_state"]
    assert sched["last_epoch"] < sched["total_steps"]  # never past the one-cycle schedule
    group = ck["optimizer_state"]["param_groups"][0]
    # the last lr is the schedule's last value: max_lr / (div_factor * final_div_factor)
    assert group["lr"] == pytest.approx(3e-3 / (25.0 * 1e4), rel=1e-9)
    assert len((res.run_dir / "train_log.csv").read_text().strip().splitlines()) == 1 + 2


def test_a_stale_temporary_checkpoint_is_removed_at_the_start(finished):
    _, _, stale = finished
    assert not stale.exists()


@pytest.mark.parametrize("name", ["oc", "st"])
def test_resuming_a_finished_run_is_a_no_op(finished, tiny_root, capsys, name):
    out, runs, _ = finished
    res, args = runs[name]
    before = {p.name: p.read_bytes() for p in res.run_dir.iterdir() if p.is_file()}
    again = train(_tiny_cfg(tiny_root, out, *args), resume=True)[0]
    assert again.steps_done == 2
    assert {p.name: p.read_bytes() for p in res.run_dir.iterdir() if p.is_file()} == before
    assert "already finished" in capsys.readouterr().out


def test_resuming_with_another_onecycle_length_is_refused(finished, tiny_root):
    out, runs, _ = finished
    res, args = runs["oc"]
    with pytest.raises(ConfigError, match=r"train\.max_steps.*2"):
        train(_tiny_cfg(tiny_root, out, *args, "train.max_steps=5"), resume=True)


def test_resuming_with_another_schedule_is_refused(finished, tiny_root):
    out, runs, _ = finished
    res, args = runs["st"]
    with pytest.raises(ConfigError, match=r"train\.lr_schedule.*step schedule"):
        train(_tiny_cfg(tiny_root, out, *args, "train.lr_schedule=onecycle"), resume=True)


def _damage(ck, field, value):
    if field.startswith("rng_state."):
        ck["rng_state"][field.split(".", 1)[1]] = value
    else:
        ck[field] = value


DAMAGE = [
    ("rng_state", None),
    ("rng_state", {"torch": torch.get_rng_state()}),
    ("rng_state.torch", torch.zeros(10, dtype=torch.uint8)),
    ("rng_state.numpy", ("MT19937", "garbage")),
    ("rng_state.python", (1, 2)),
    ("global_step", "2"),
    ("global_step", -1),
    ("global_step", 2.5),
    ("epoch", None),
    ("batch_in_epoch", -3),
]


@pytest.mark.parametrize("field,value", DAMAGE, ids=[f"{f}-{i}" for i, (f, _) in enumerate(DAMAGE)])
def test_resuming_a_damaged_checkpoint_names_the_file_and_field(finished, tiny_root, tmp_path, field, value):
    out, runs, _ = finished
    res, _ = runs["st"]
    run = tmp_path / "damaged"
    shutil.copytree(res.run_dir, run)
    ck = torch.load(run / "last.pt", weights_only=False)
    _damage(ck, field, value)
    torch.save(ck, run / "last.pt")
    with pytest.raises(ValueError) as err:
        train(_tiny_cfg(tiny_root, tmp_path, "name=damaged", "train.lr_schedule=step", "train.max_steps=4"),
              resume=True)
    msg = str(err.value)
    assert msg.startswith(str(run / "last.pt")) and field.split(".")[0] in msg, msg


def test_resuming_a_damaged_checkpoint_from_the_cli_is_one_line(finished, tiny_root, tmp_path, capsys):
    from mvpvnet.cli.train import main
    out, runs, _ = finished
    res, _ = runs["st"]
    run = tmp_path / "damaged"
    shutil.copytree(res.run_dir, run)
    ck = torch.load(run / "last.pt", weights_only=False)
    ck["rng_state"]["torch"] = torch.zeros(10, dtype=torch.uint8)
    torch.save(ck, run / "last.pt")
    rc = main(["--config", str(DEMO), f"data.root={tiny_root}", "data.object=mug_0", f"train.out_dir={tmp_path}",
               "data.test_texture=1", "name=damaged", "train.lr_schedule=step", "train.max_steps=4",
               "train.device=cpu", "data.val_fraction=0", "--resume"])
    assert_one_line_2(capsys, rc, "last.pt", "rng_state")


def test_only_temporary_checkpoints_of_dead_writers_are_removed(tmp_path):
    import subprocess
    from mvpvnet.train.runs import remove_stale_temp_files
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        dead = [tmp_path / f".last.pt.tmp{_dead_pid()}", tmp_path / f".best.pt.tmp{_dead_pid()}",
                tmp_path / ".last.pt.tmp99999999999999999999"]
        kept = [tmp_path / f".last.pt.tmp{alive.pid}", tmp_path / ".last.pt.tmpabc", tmp_path / "notes.tmp1",
                tmp_path / "last.pt"]
        for p in dead + kept:
            p.write_bytes(b"x")
        assert sorted(remove_stale_temp_files(tmp_path)) == sorted(dead)
        assert all(p.exists() for p in kept) and not any(p.exists() for p in dead)
        assert remove_stale_temp_files(tmp_path / "missing") == []
    finally:
        alive.kill()
        alive.wait()


# ------------------------------------------------------------------------------------------------- synth
def _box_obj_bytes() -> bytes:
    import trimesh
    return trimesh.creation.box(extents=(0.05, 0.06, 0.07)).export(file_type="obj").encode()


SYNTH_FAST = ["--textures", "0", "--poses", "1", "--frames", "1", "--scale", "0.05", "--antialias", "1", "--quiet"]


@pytest.mark.parametrize("args,flag", [
    (["--scale", "1e-9"], "--scale"),
    (["--scale", "50"], "--scale"),
    (["--seed", "-1"], "--seed"),
    (["--seed", "1180591620717411303424"], "--seed"),
])
def test_synth_out_of_range_numbers_are_one_line(args, flag, tmp_path, capsys):
    from mvpvnet.cli.synth import main
    rc = main([str(tmp_path / "out"), "--textures", "0", "--poses", "1", "--frames", "1", "--quiet", *args])
    assert_one_line_2(capsys, rc, flag)
    assert not (tmp_path / "out").exists()


def test_synth_reads_an_obj_with_a_latin1_comment(tmp_path, capsys):
    from mvpvnet.cli.synth import main
    model = tmp_path / "tasse.obj"
    model.write_bytes(b"# tasse \xe0 caf\xe9 (Latin-1)\n" + _box_obj_bytes())
    rc = main([str(tmp_path / "out"), "--model", str(model), *SYNTH_FAST])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "out" / "objects" / "tasse.obj").is_file()


def test_synth_reads_a_model_whose_path_is_not_utf8(tmp_path, capsys):
    from mvpvnet.cli.synth import main
    folder = os.fsencode(tmp_path) + b"/meshes\xff"
    os.mkdir(folder)
    model = os.fsdecode(folder + b"/b\xffx.obj")
    Path(model).write_bytes(_box_obj_bytes())
    rc = main([str(tmp_path / "out"), "--model", model, "--name", "box", *SYNTH_FAST])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "out" / "objects" / "box.obj").is_file()
    assert any((tmp_path / "out" / "box").rglob("*_L.png"))
