"""Inputs a user gets wrong, read where they are read: calibration files, rig.json, checkpoint fields and
sequence folders are refused with one line naming the file and the key (or skipped and listed, as the
dataset reader does with damaged sequences), and an evaluation that fails to write leaves nothing behind."""
import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mvpvnet import checkpoint as ckpt
from mvpvnet.io.calibration import CalibrationError, read_calibration
from mvpvnet.predict.rig import StereoRig

from cli_checks import assert_one_line_2

K_GOOD = [[172.0, 0.0, 161.5], [0.0, 172.5, 91.0], [0.0, 0.0, 1.0]]
W, H = 320, 180




# mvpvnet.io.calibration: OpenCV FileStorage files -----------------------------------------------------------
def _node(rows, cols, data, dt="d"):
    return f"!!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: {dt}\n   data: [ {', '.join(map(str, data))} ]"


def _write_fs(path, **replace):
    """An OpenCV FileStorage YAML as cv2.FileStorage writes it; ``replace``: key -> node text."""
    nodes = {"image_width": str(W), "image_height": str(H),
             "K1": _node(3, 3, np.ravel(K_GOOD)), "D1": _node(1, 5, [-0.1, 0.02, 0, 0, 0]),
             "K2": _node(3, 3, np.ravel(K_GOOD)), "D2": _node(1, 5, [-0.1, 0.02, 0, 0, 0]),
             "R": _node(3, 3, np.eye(3).ravel()), "T": _node(3, 1, [-0.12, 0.0, 0.0])}
    nodes.update(replace)
    path.write_text("%YAML:1.0\n---\n" + "".join(f"{k}: {v}\n" for k, v in nodes.items()))
    return path


def test_a_good_filestorage_file_reads(tmp_path):
    c = read_calibration(_write_fs(tmp_path / "c.yaml"))
    np.testing.assert_allclose(c["K1"], K_GOOD)
    assert c["image_size"] == (W, H)


@pytest.mark.parametrize("key,node,needle", [
    ("K1", _node("[3]", 3, np.ravel(K_GOOD)), "K1: rows"),
    ("K1", _node(3, "three", np.ravel(K_GOOD)), "K1: cols"),
    ("T", "!!opencv-nd-matrix\n   sizes: [ x ]\n   dt: d\n   data: [ -0.12, 0, 0 ]", "T: sizes"),
    ("image_width", "true", "image_width"),
    ("image_height", "1000000", "image_height"),
])
def test_matrix_sizes_that_are_not_counts(tmp_path, key, node, needle):
    path = _write_fs(tmp_path / "c.yaml", **{key: node})
    with pytest.raises(CalibrationError, match=needle) as err:
        read_calibration(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("key", ["K1", "D2", "R", "T"])
@pytest.mark.parametrize("bad", [".Nan", "abc"])
def test_opencv_nan_or_a_string_names_the_file_and_key(tmp_path, key, bad):
    good = {"K1": (3, 3, list(np.ravel(K_GOOD))), "D2": (1, 5, [-0.1, 0.02, 0, 0, 0]),
            "R": (3, 3, list(np.eye(3).ravel())), "T": (3, 1, [-0.12, 0.0, 0.0])}[key]
    data = good[2][:]
    data[0] = bad
    path = _write_fs(tmp_path / "c.yaml", **{key: _node(good[0], good[1], data)})
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {key}:") and bad in msg and "could not convert" not in msg, msg


@pytest.mark.parametrize("K,needle", [
    ([[1.0, 0, 159.5], [0, 1.0, 89.5], [0, 0, 1]], "focal length"),          # a 1-px focal length
    ([[1e7, 0, 159.5], [0, 1e7, 89.5], [0, 0, 1]], "focal length"),
    ([[172.0, 0, 1e9], [0, 172.0, 89.5], [0, 0, 1]], "principal point"),
])
def test_implausible_intrinsics_are_refused_when_read(tmp_path, K, needle):
    path = _write_fs(tmp_path / "c.yaml", K2=_node(3, 3, np.ravel(K)))
    with pytest.raises(CalibrationError, match=f"K2: {needle}") as err:
        StereoRig.from_file(path)
    assert str(path) in str(err.value) and "320x180" in str(err.value)
    with pytest.raises(CalibrationError, match=f"K1: {needle}"):
        StereoRig(K, np.zeros(5), K_GOOD, np.zeros(5), np.eye(3), [-0.12, 0, 0], (W, H))


def test_a_rig_that_would_rectify_to_a_huge_image_is_refused():
    rig = StereoRig(K_GOOD, np.zeros(5), K_GOOD, np.zeros(5), np.eye(3), [-0.12, 0, 0], (W, H))
    with pytest.raises(ValueError, match="scale: .*rectified images of"):
        rig.scaled(1000.0)
    with pytest.raises(ValueError, match="K_net"):
        rig.for_network([[1e6, 0, 100], [0, 1e6, 100], [0, 0, 1]])


# mvpvnet.data.tod_rig: rig.json ------------------------------------------------------------------------------
def _rig_json(folder, K=None, T=None, image_size=(W, H)):
    T = np.eye(4).tolist() if T is None else T
    d = {"reference": "L", "views": {"L": {"image": "NNNNNN_L.png"}, "R": {"image": "NNNNNN_R.png"},
                                     "T": {"image": "NNNNNN_T.png", "mask": None, "K": K or K_GOOD, "T_cam_left": T}}}
    if image_size is not None:
        d["image_size"] = list(image_size)
    path = folder / "rig.json"
    path.write_text(json.dumps(d))
    return path


def test_a_good_rig_json_reads(tmp_path):
    from mvpvnet.data.tod_rig import read_rig_json
    (cam,) = read_rig_json(_rig_json(tmp_path))
    assert cam.name == "T" and cam.K[0, 0] == 172.0 and cam.T_cam_left.dtype == np.float64


@pytest.mark.parametrize("K,field,needle", [
    ([[-172.0, 0, 161.5], [0, 172.5, 91.0], [0, 0, 1]], "K", "focal length"),
    ([[0.0, 0, 161.5], [0, 172.5, 91.0], [0, 0, 1]], "K", "focal length"),
    ([[172.0, 0, 161.5], [0, 172.5, 91.0], [0, 1, 1]], "K", "last row"),
    ([[172.0, 0, 161.5], [0, 172.5, 91.0], [0, 0, 2]], "K", "last row"),
    ([[1.0, 0, 161.5], [0, 1.0, 91.0], [0, 0, 1]], "K", "focal length"),
    ([[172.0, 0, 161.5], [0, True, 91.0], [0, 0, 1]], "K", "bool"),
])
def test_rig_json_intrinsics_are_checked_naming_the_camera(tmp_path, K, field, needle):
    from mvpvnet.data.tod_rig import read_rig_json
    path = _rig_json(tmp_path, K=K)
    with pytest.raises(ValueError, match=needle) as err:
        read_rig_json(path)
    assert str(err.value).startswith(f"{path}: views.T.{field}:"), str(err.value)


@pytest.mark.parametrize("T,needle", [
    ([[True, False, False, False], [False, True, False, False], [False, False, True, False],
      [False, False, False, True]], "bool"),
    ([[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, True]], "bool"),
    ([[1, 0, 0, "0.1"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "'0.1'"),
])
def test_rig_json_transform_of_bools_or_strings(tmp_path, T, needle):
    from mvpvnet.data.tod_rig import read_rig_json
    path = _rig_json(tmp_path, T=T)
    with pytest.raises(ValueError, match=needle) as err:
        read_rig_json(path)
    assert str(err.value).startswith(f"{path}: views.T.T_cam_left:"), str(err.value)


@pytest.mark.parametrize("size", [[320], [0, 180], [320.5, 180], [True, 180], "320x180"])
def test_rig_json_image_size(tmp_path, size):
    from mvpvnet.data.tod_rig import read_rig_json
    path = _rig_json(tmp_path, image_size=size)
    with pytest.raises(ValueError) as err:
        read_rig_json(path)
    assert str(err.value).startswith(f"{path}: image_size:"), str(err.value)


# mvpvnet.checkpoint: fields checked when read ----------------------------------------------------------------
@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory):
    from mvpvnet.nets.pvnet import PVNet
    torch.manual_seed(0)
    net = PVNet(num_keypoints=9, views=1, width=0.125, output_stride=16)
    ck = {"model_config": net.config, "model_state": net.state_dict(),
          "keypoints_3d": np.random.default_rng(0).uniform(-0.03, 0.03, (9, 3)),
          "K": np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]), "baseline": 0.1,
          "config": {"data": {"root": "/data", "object": "mug_0"}, "seed": 0}, "min_mask_pixels": 10,
          "image_scale": 1.0, "object_name": "mug_0", "test_texture": 0}
    return ck


def _saved(ck, tmp_path, **changes):
    path = tmp_path / "changed.pt"
    torch.save({**ck, **changes}, path)
    return path


def test_a_good_checkpoint_loads(small_ckpt, tmp_path):
    ck = ckpt.load(_saved(small_ckpt, tmp_path, config=None))  # None: not recorded
    assert ck["baseline"] == 0.1


K0 = np.array([[0.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])


@pytest.mark.parametrize("field,value,needle", [
    ("K", K0, "K: focal length"),
    ("K", np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 1, 1]]), "K: expected"),
    ("K", np.eye(2), "K: expected"),
    ("baseline", "0.12", "baseline: expected"),
    ("baseline", "1e400", "baseline: expected"),
    ("baseline", float("inf"), "baseline: expected"),
    ("baseline", -0.1, "baseline: expected"),
    ("baseline", True, "baseline: expected"),
    ("keypoints_3d", np.full((9, 3), np.nan), "keypoints_3d: expected"),
    ("config", 5, "config: expected"),
    ("config", {"data": 5}, "config.data: expected"),
    ("config", {"data": {"root": 5}}, "config.data.root: expected"),
    ("config", {"seed": "x"}, "config.seed: expected"),
    ("image_scale", "1", "image_scale: expected"),
    ("image_scale", 0.0, "image_scale: expected"),
    ("min_mask_pixels", -1, "min_mask_pixels: expected"),
    ("min_mask_pixels", 2.5, "min_mask_pixels: expected"),
    ("keypoint_cov_scale", float("nan"), "keypoint_cov_scale: expected"),
    ("object_name", 7, "object_name: expected"),
    ("test_texture", "zero", "test_texture: expected"),
    ("global_step", -4, "global_step: expected"),
    ("epoch", 1.5, "epoch: expected"),
])
def test_checkpoint_fields_are_checked_naming_the_file_and_field(small_ckpt, tmp_path, field, value, needle):
    path = _saved(small_ckpt, tmp_path, **{field: value})
    with pytest.raises(ValueError, match=needle) as err:
        ckpt.load(path)
    assert str(err.value).startswith(f"{path}: {field}"), str(err.value)


def test_a_damaged_rng_state_names_the_field(small_ckpt):
    from mvpvnet.nets.pvnet import PVNet
    net = PVNet(**small_ckpt["model_config"])
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.StepLR(opt, 1)
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    ck = {**small_ckpt, "optimizer_state": opt.state_dict(), "scheduler_state": sched.state_dict(),
          "rng_state": {"torch": torch.zeros(3, dtype=torch.uint8), "numpy": "x", "python": None},
          "epoch": 0, "batch_in_epoch": 0, "global_step": 0, "best_score": 0.0, "best_epoch": 0, "history": []}
    with pytest.raises(ValueError, match="rng_state"):
        ckpt.restore_training(ck, net, opt, sched, scaler)


# mvpvnet-eval on the trained checkpoint ---------------------------------------------------------------------
EVAL_ARGS = ["--mode", "mono", "--max-samples", "1", "--overlays", "0", "--device", "cpu"]


def _changed_real(trained_run, tmp_path, **changes):
    last, _ = trained_run
    ck = torch.load(last, weights_only=False)
    ck.update(changes)
    path = tmp_path / "changed.pt"
    torch.save(ck, path)
    return path


def test_eval_on_a_checkpoint_whose_config_is_none(trained_run, tmp_path, capsys):
    from mvpvnet.cli.evaluate import main
    _, root = trained_run
    path = _changed_real(trained_run, tmp_path, config=None)
    out = tmp_path / "ev"
    rc = main(["--checkpoint", str(path), "--data", str(root), "--out", str(out), *EVAL_ARGS])
    assert rc == 0, capsys.readouterr().err
    assert (out / "summary.json").is_file()
    # without --data the root is not recorded anywhere: one line
    rc = main(["--checkpoint", str(path), "--out", str(tmp_path / "ev2"), *EVAL_ARGS])
    assert_one_line_2(capsys, rc, "data_root")


@pytest.mark.parametrize("changes,needle", [({"config": {"data": 5}}, "config.data"),
                                            ({"config": 3}, "config"),
                                            ({"baseline": "0.12x"}, "baseline"),
                                            ({"K": K0}, "K: focal length")])
@pytest.mark.parametrize("textures", [[], ["--textures", "all"]])
def test_eval_cli_on_damaged_checkpoint_fields(trained_run, tmp_path, capsys, changes, needle, textures):
    from mvpvnet.cli.evaluate import main
    path = _changed_real(trained_run, tmp_path, **changes)
    rc = main(["--checkpoint", str(path), "--out", str(tmp_path / "ev"), *textures, *EVAL_ARGS])
    assert_one_line_2(capsys, rc, str(path), needle)
    assert not (tmp_path / "ev").exists()


def test_eval_on_a_full_disk_leaves_no_partial_output(trained_run, tmp_path, capsys, monkeypatch):
    import mvpvnet.viz as viz
    from mvpvnet.cli.evaluate import main
    last, root = trained_run
    out = tmp_path / "ev"
    out.mkdir()
    (out / "summary.json").write_text("the previous evaluation")
    (out / "notes.txt").write_text("mine")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*")}

    def full(path, *a, **k):  # the last file of an evaluation: every other one is written by now
        Path(path).write_bytes(b"\x89PNG partial")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(viz, "accuracy_curve_png", full)
    rc = main(["--checkpoint", str(last), "--data", str(root), "--out", str(out), *EVAL_ARGS])
    assert_one_line_2(capsys, rc, "No space left", str(out))
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*")}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev"]
    # and into a folder that did not exist: nothing at all
    rc = main(["--checkpoint", str(last), "--data", str(root), "--out", str(tmp_path / "new" / "ev"), *EVAL_ARGS])
    assert_one_line_2(capsys, rc, "No space left")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev"]


def test_eval_replaces_its_own_files_and_keeps_the_others(trained_run, tmp_path, capsys):
    from mvpvnet.cli.evaluate import main
    last, root = trained_run
    out = tmp_path / "ev"
    (out / "bop").mkdir(parents=True)
    (out / "summary.json").write_text("old")
    (out / "bop" / "mine.csv").write_text("mine")
    (out / "notes.txt").write_text("mine")
    rc = main(["--checkpoint", str(last), "--data", str(root), "--out", str(out), *EVAL_ARGS])
    assert rc == 0, capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["systems"]["mono"]
    assert (out / "notes.txt").read_text() == "mine" and (out / "bop" / "mine.csv").read_text() == "mine"
    assert (out / "bop" / "mono_tod-test.csv").is_file()
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]
    assert str(out) in capsys.readouterr().out


# mvpvnet.data.tod: a sequence folder that cannot be read ----------------------------------------------------
def test_sequence_folder_whose_data_params_cannot_be_stat_is_skipped(tiny_root, tmp_path, monkeypatch):
    from mvpvnet.data.tod import TODDataset
    root = tmp_path / "r"
    shutil.copytree(tiny_root, root)
    seq = sorted((root / "mug_0").glob("texture_1_pose_*"))[0]
    real_is_file, real_iterdir = Path.is_file, Path.iterdir

    def denied(self):  # what a folder without search permission does to the files in it (root reads any)
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "is_file", lambda self: denied(self) if self.parent == seq else real_is_file(self))
    monkeypatch.setattr(Path, "iterdir", lambda self: denied(self) if self == seq else real_iterdir(self))
    with pytest.warns(UserWarning, match="cannot read"):
        ds = TODDataset(root, "mug_0")
    assert ds.textures == [0] and len(ds) > 0
    assert any(p == str(seq) and "Permission denied" in r for p, r in ds.skipped), ds.skipped


# mvpvnet.io.bop: ids that are not BOP ids -------------------------------------------------------------------
@pytest.mark.parametrize("field,value", [("obj_id", -5), ("obj_id", 2.5), ("im_id", True), ("scene_id", "3")])
def test_bop_ids_are_checked_before_the_file_is_written(tmp_path, field, value):
    from mvpvnet.io.bop import BOPResult, write_bop_results
    good = BOPResult(1, 2, 3, 1.0, np.eye(3), np.array([0.0, 0.0, 0.5]))
    with pytest.raises(ValueError, match=rf"results\[1\]\.{field}: expected an integer >= 0"):
        write_bop_results(tmp_path / "r.csv", [good, good._replace(**{field: value})])
    assert not (tmp_path / "r.csv").exists()


# images of another size than the checkpoint's K, transforms of no real numbers, writes through bytes ----------
def test_images_of_another_size_than_the_checkpoints_are_refused(small_ckpt, tmp_path):
    from mvpvnet.predict.predictor import Predictor
    path = _saved(small_ckpt, tmp_path, image_size=[64, 48])
    pred = Predictor.from_checkpoint(path, mode="mono")
    pred.predict(np.zeros((48, 64, 3), np.uint8))  # the training size
    # 1.3x the size: its principal point still lies in the central part of the image, the stored size tells
    with pytest.raises(ValueError, match=r"left: images of 83x62 px, but the intrinsics of the checkpoint .* 64x48"):
        pred.predict(np.zeros((62, 83, 3), np.uint8))
    # the K of one's own images lifts the check
    K = np.array([[78.0, 0, 41.0], [0, 78.0, 30.5], [0, 0, 1]])
    Predictor.from_checkpoint(path, mode="mono", K=K).predict(np.zeros((62, 83, 3), np.uint8))
    with pytest.raises(ValueError, match="image_size"):
        ckpt.load(_saved(small_ckpt, tmp_path, image_size=[64, 0]))


@pytest.mark.parametrize("T", [np.eye(4) + 0j, np.eye(4, dtype=bool), [["1"] * 4] * 4])
def test_a_rig_transform_of_no_real_numbers_is_refused(small_ckpt, tmp_path, T):
    from mvpvnet.predict.predictor import Predictor
    right = np.eye(4)
    right[0, 3] = -0.1
    with pytest.raises(ValueError, match=r"T_cam_ref\[0\]: expected a finite \(4, 4\) matrix of real numbers"):
        Predictor.from_checkpoint(_saved(small_ckpt, tmp_path), mode="parallel", T_cam_ref=[T, right])


def test_a_calibration_is_saved_atomically_under_a_non_utf8_name(tmp_path):
    rig = StereoRig(K_GOOD, np.zeros(5), K_GOOD, np.zeros(5), np.eye(3), np.array([-0.12, 0.0, 0.0]), (W, H))
    for name in (b"calib-\xff.yaml", b"calib-\xff.json"):
        path = Path(os.fsdecode(bytes(tmp_path) + b"/" + name))
        rig.save(path)
        back = StereoRig.from_file(path)
        np.testing.assert_allclose(back.K1, K_GOOD)
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
