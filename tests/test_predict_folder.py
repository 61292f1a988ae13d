"""mvpvnet-predict: sources (pair, folder, TOD layout, videos, side-by-side), outputs, and user errors."""
import csv
import json

import cv2
import numpy as np
import pytest
import torch

from mvpvnet.cli.predict import main
from mvpvnet.io.bop import read_bop_results
from mvpvnet.nets.pvnet import PVNet
from mvpvnet.predict.folder import predict_folder
from mvpvnet.predict.sources import folder_source

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
KP3 = np.random.default_rng(0).uniform(-0.03, 0.03, (9, 3))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("ck")
    paths = {}
    for views in (1, 2):
        net = PVNet(num_keypoints=9, views=views, width=0.125, output_stride=16)
        paths[views] = d / f"v{views}.pt"
        torch.save({"model_config": net.config, "model_state": net.state_dict(), "keypoints_3d": KP3, "K": K,
                    "baseline": 0.1, "image_scale": 0.5, "min_mask_pixels": 10}, paths[views])
    return paths


def _img(seed, h=H, w=W):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_pair(d, stem, seed, h=H, w=W):
    d.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / f"{stem}_L.png"), _img(seed, h, w))
    cv2.imwrite(str(d / f"{stem}_R.png"), _img(seed + 100, h, w))


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_one_pair_writes_every_output(tmp_path, ckpt, capsys):
    _write_pair(tmp_path / "in", "a", 1)
    out = tmp_path / "out"
    args = ["--checkpoint", str(ckpt[1]), "--mode", "parallel", "--left", str(tmp_path / "in" / "a_L.png"),
            "--right", str(tmp_path / "in" / "a_R.png"), "--out", str(out), "--overlays", "--quiet", "--device", "cpu"]
    assert main(args) == 0
    recs = _lines(out / "poses.jsonl")
    assert len(recs) == 1
    r = recs[0]
    for key in ("R", "t", "valid", "reason", "keypoints_px", "keypoint_cov_px2", "views_used", "timings_ms", "name"):
        assert key in r
    assert np.asarray(r["keypoints_px"]).shape == (2, 9, 2) and np.asarray(r["keypoint_cov_px2"]).shape == (2, 9, 2, 2)
    assert r["valid"] == (r["reason"] is None)
    assert r["pose_cov"] is not None or r["reason"]
    if r["pose_cov"] is not None:  # no calibration file: raw and rectified frames are one
        C = np.asarray(r["pose_cov"])
        assert C.shape == (6, 6) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
        np.testing.assert_allclose(C, r["pose_cov_rectified"])
    assert {"network", "voting", "pnp", "total", "rectify"} <= set(r["timings_ms"])
    rows = list(csv.reader(open(out / "poses.csv")))
    assert rows[0][:4] == ["index", "name", "valid", "reason"] and len(rows) == 2
    assert len(read_bop_results(out / "bop_results.csv")) == int(r["valid"])
    assert (out / "overlays" / "a_L.png").is_file() and (out / "overlays" / "a_R.png").is_file()
    meta = json.loads((out / "run.json").read_text())
    assert meta["mode"] == "parallel" and meta["frames"] == 1
    # an existing non-empty --out is kept unless --overwrite
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mvpvnet-predict: --out:") and "--overwrite" in err and "\n" not in err
    assert main(args + ["--overwrite"]) == 0


def test_folder_and_tod_layout_keep_input_order(tmp_path, ckpt):
    root = tmp_path / "tod"
    for seq in ("texture_0_pose_0", "texture_1_pose_0"):
        for i in range(2):
            _write_pair(root / "mug_0" / seq, f"{i:06d}", i)
    src = folder_source(root)
    assert src.length == 4
    run = predict_folder(ckpt[2], src, tmp_path / "out", progress=False, batch=3)  # stereo (the net's default)
    names = [r["name"] for r in run.records]
    assert names == ["mug_0__texture_0_pose_0__000000", "mug_0__texture_0_pose_0__000001",
                     "mug_0__texture_1_pose_0__000000", "mug_0__texture_1_pose_0__000001"]
    assert [r["index"] for r in _lines(tmp_path / "out" / "poses.jsonl")] == [0, 1, 2, 3]
    assert all(len(r["views_used"]) == 2 for r in run.records)


def test_stored_resolution_is_brought_to_the_network(tmp_path, ckpt):
    # the checkpoint's K belongs to 64x48 network images (image_scale 0.5): 128x96 frames are shrunk
    _write_pair(tmp_path / "in", "big", 3, 2 * H, 2 * W)
    run = predict_folder(ckpt[1], tmp_path / "in", tmp_path / "out", mode="mono", progress=False)
    meta = json.loads((tmp_path / "out" / "run.json").read_text())
    assert meta["geometry"]["network_size"] == [W, H] and meta["geometry"]["rectified_size"] == [2 * W, 2 * H]
    assert run.n_frames == 1


def _video(path, frames, fourcc="MJPG"):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def test_videos_and_side_by_side(tmp_path, ckpt):
    lefts, rights = [_img(i) for i in range(3)], [_img(10 + i) for i in range(3)]
    lv, rv = _video(tmp_path / "l.avi", lefts), _video(tmp_path / "r.avi", rights)
    sbs = _video(tmp_path / "sbs.avi", [np.concatenate([a, b], 1) for a, b in zip(lefts, rights)])
    base = ["--checkpoint", str(ckpt[1]), "--mode", "parallel", "--quiet", "--batch", "2"]
    assert main(base + ["--video", str(lv), str(rv), "--out", str(tmp_path / "o1")]) == 0
    assert main(base + ["--video", str(sbs), "--sbs", "--out", str(tmp_path / "o2")]) == 0
    for o in ("o1", "o2"):
        recs = _lines(tmp_path / o / "poses.jsonl")
        assert [r["name"] for r in recs] == ["frame_000000", "frame_000001", "frame_000002"]


def _calib(path, size=(W, H), fx=60.0, T=(-0.1, 0.0, 0.0), R=np.eye(3)):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    Kc = np.array([[fx, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
    for k, v in (("K1", Kc), ("D1", np.zeros((1, 5))), ("K2", Kc), ("D2", np.zeros((1, 5))), ("R", R),
                 ("T", np.asarray(T, float).reshape(3, 1))):
        fs.write(k, v)
    fs.release()
    return path


@pytest.mark.parametrize("kind,needle", [
    ("focal", "K1: focal length must be positive"),
    ("rotation", "R: not a rotation"),
    ("size", "image_width x image_height 80x48"),
    ("missing", "missing key 'T'"),
    ("vertical", "vertical"),
    ("input", "--pairs: no such folder"),
    ("mode", "--mode stereo: needs a views=2 network"),
])
def test_user_errors_are_one_line_with_exit_2(tmp_path, ckpt, capsys, kind, needle):
    _write_pair(tmp_path / "in", "a", 1)
    cal = tmp_path / "calib.yaml"
    mode = "parallel"
    if kind == "focal":
        _calib(cal, fx=-60.0)
    elif kind == "rotation":
        _calib(cal, R=np.diag([1.0, 1.0, 1.3]))
    elif kind == "size":
        _calib(cal, size=(80, 48))
    elif kind == "missing":
        _calib(cal)
        cal.write_text(cal.read_text().split("T: !!")[0])
    elif kind == "vertical":
        _calib(cal, T=(0.0, -0.1, 0.0))
        ck, mode = ckpt[2], "stereo"
    else:
        _calib(cal)
    if kind == "mode":
        mode = "stereo"
    ck = ckpt[2] if kind == "vertical" else ckpt[1]
    pairs = str(tmp_path / ("nope" if kind == "input" else "in"))
    args = ["--checkpoint", str(ck), "--mode", mode, "--pairs", pairs, "--calibration", str(cal),
            "--out", str(tmp_path / "out"), "--quiet"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mvpvnet-predict: ") and needle in err and "\n" not in err, err
    assert "Traceback" not in err
    with pytest.raises(ValueError):
        main(args + ["--debug", "--overwrite"])


def test_vertical_rig_runs_in_parallel_mode(tmp_path, ckpt):
    _write_pair(tmp_path / "in", "a", 1)
    cal = _calib(tmp_path / "calib.yaml", T=(0.0, -0.1, 0.0))
    predict_folder(ckpt[1], tmp_path / "in", tmp_path / "out", mode="parallel", calibration=cal, progress=False)
    geo = json.loads((tmp_path / "out" / "run.json").read_text())["geometry"]
    assert geo["layout"] == "vertical" and abs(geo["T_right"][1][3] + 0.1) < 1e-9
