"""mvpvnet-predict and mvpvnet-export on hostile input: paths of any bytes, damaged images and videos,
frames that fit nothing, full or unwritable disks. A mistake is one line and exit status 2, and a run
that stops leaves its output folder as it was (no partial poses.*, no partial net.ts)."""
import errno
import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import mvpvnet
from mvpvnet.cli.export import main as export_main
from mvpvnet.cli.predict import main as predict_main
from mvpvnet.nets.pvnet import PVNet

from cli_checks import assert_one_line_2, fill_disk

PYTHON_DIR = Path(mvpvnet.__file__).resolve().parents[1]  # where this run imports the package from (installed or not)
H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
KP3 = np.random.default_rng(0).uniform(-0.03, 0.03, (9, 3))
BAD = b"\xff"  # a byte that is no UTF-8


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """A one-view network for 64x48 frames (K above)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "v1.pt"
    net = PVNet(num_keypoints=9, views=1, width=0.125, output_stride=16)
    torch.save({"model_config": net.config, "model_state": net.state_dict(), "keypoints_3d": KP3, "K": K,
                "baseline": 0.1, "min_mask_pixels": 10}, path)
    return path


def _img(seed, h=H, w=W):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _png(seed, h=H, w=W) -> bytes:
    return cv2.imencode(".png", _img(seed, h, w))[1].tobytes()


def _write(path: bytes | Path, data: bytes):
    with open(path, "wb") as f:
        f.write(data)


def _pairs(d: Path, n=2, sizes=None):
    d.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        h, w = (sizes or {}).get(i, (H, W))
        _write(d / f"{i:02d}_L.png", _png(i, h, w))
        _write(d / f"{i:02d}_R.png", _png(50 + i, h, w))
    return d


def _video(path: Path, frames):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def _predict_args(ckpt, out, *source):
    return ["--checkpoint", str(ckpt), "--mode", "parallel", "--quiet", "--device", "cpu", "--out", str(out),
            *source]


def _env():
    return dict(os.environ, PYTHONPATH=str(PYTHON_DIR), OMP_NUM_THREADS="1")


# ------------------------------------------------------------------------------------------ videos
def test_video_under_a_non_utf8_path_runs(ckpt, tmp_path):
    # OpenCV takes a C string: this path crashed cv2.VideoCapture (SIGSEGV); a subprocess sees a crash
    d = os.fsencode(tmp_path)
    names = []
    for side, seed in ((b"L", 0), (b"R", 10)):
        ascii_name = tmp_path / f"{side.decode()}.avi"
        _video(ascii_name, [_img(seed + i) for i in range(3)])
        names.append(d + b"/v" + BAD + side + b".avi")
        os.rename(ascii_name, names[-1])
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mvpvnet.cli.predict", *_predict_args(ckpt, out, "--video"), *map(os.fsdecode, names)]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    recs = [json.loads(x) for x in (out / "poses.jsonl").read_text().splitlines()]
    assert [r["name"] for r in recs] == ["frame_000000", "frame_000001", "frame_000002"]
    assert [os.fsencode(f) for f in recs[0]["files"]] == names
    assert not list(Path(os.fsdecode(d)).glob("*.tmp*"))


def test_damaged_video_is_one_line_without_ffmpeg_noise(ckpt, tmp_path, capfd):
    # FFmpeg printed "moov atom not found" on fd 2 before our own message
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"garbage" * 100)
    rc = predict_main(_predict_args(ckpt, tmp_path / "out", "--video", str(bad), "--sbs"))
    assert_one_line_2(capfd.readouterr().err, rc, "bad.mp4", "not a video")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------ export
def _export_under_rlimit(ckpt, out, limit):
    code = ("import resource, signal, sys\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, resource.RLIM_INFINITY))\n"
            "from mvpvnet.cli.export import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    return subprocess.run([sys.executable, "-c", code, "--checkpoint", str(ckpt), "--out", str(out)], env=_env(),
                          capture_output=True, text=True, timeout=120)


def test_export_onto_a_full_disk_is_one_line_and_leaves_nothing(ckpt, tmp_path):
    # a write that fails part way (the file-size limit stands in for a full disk): torch's writer aborted
    # (exit 134) and left a partial net.ts
    d = tmp_path / "exp"
    d.mkdir()
    res = _export_under_rlimit(ckpt, d / "net.ts", 20000)
    assert_one_line_2(res.stderr, res.returncode, "net.ts", "File too large")
    assert list(d.iterdir()) == []


def test_export_enospc_is_one_line_and_leaves_nothing(ckpt, tmp_path, monkeypatch, capsys):
    fill_disk(monkeypatch, written_fraction=0.5)
    rc = export_main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "e" / "net.ts")])
    assert_one_line_2(capsys.readouterr().err, rc, "net.ts", "No space left on device")
    assert list((tmp_path / "e").iterdir()) == []


@pytest.mark.parametrize("kind", ["file_in_the_way", "proc", "read_only"])
def test_export_to_an_unwritable_out_is_one_line(ckpt, tmp_path, monkeypatch, capsys, kind):
    if kind == "file_in_the_way":
        (tmp_path / "a_file").write_text("x")
        out = tmp_path / "a_file" / "sub" / "net.ts"
        needles = ["--out", "a_file"]
    elif kind == "proc":  # a folder no one can create files in, root included
        if not Path("/proc/self").is_dir():
            pytest.skip("no /proc")
        out = Path("/proc/net.ts")
        needles = ["net.ts"]
    else:  # a read-only file system (root writes into read-only folders, so it is simulated)
        import tempfile

        def read_only(*a, **k):
            raise OSError(errno.EROFS, "Read-only file system", k.get("dir"))
        monkeypatch.setattr(tempfile, "mkstemp", read_only)
        out = tmp_path / "net.ts"
        needles = ["Read-only file system"]
    rc = export_main(["--checkpoint", str(ckpt), "--out", str(out)])
    assert_one_line_2(capsys.readouterr().err, rc, *needles)
    assert not out.exists()


def test_export_to_a_non_utf8_out_works(ckpt, tmp_path, capsys):
    from mvpvnet.predict.export import load_exported
    out = os.fsencode(tmp_path) + b"/net" + BAD + b".ts"
    assert export_main(["--checkpoint", str(ckpt), "--out", os.fsdecode(out)]) == 0, capsys.readouterr().err
    net, meta = load_exported(Path(os.fsdecode(out)))
    assert net.num_keypoints == 9 and np.allclose(meta["K"], K)


# ------------------------------------------------------------------------------------------ predict: no partial output
def _bad_input(kind, d: Path, cal: Path):
    """(source arguments, extra arguments, what the message says) for a folder with one bad frame."""
    sizes = {"size_mid_run": {1: (2 * H + 20, 2 * W + 30)}, "fits_no_k": {0: (H + 30, W + 40)}}.get(kind)
    _pairs(d, 2, sizes)
    extra = []
    if kind == "corrupt":
        _write(d / "01_L.png", np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
        needle = "01_L.png"
    elif kind == "truncated_first":
        data = _png(0)
        _write(d / "00_L.png", data[: len(data) // 2])
        needle = "00_L.png"
    elif kind == "truncated_mid":
        data = _png(1)
        _write(d / "01_R.png", data[: len(data) // 2])
        needle = "01_R.png"
    elif kind == "zero_bytes":
        _write(d / "01_R.png", b"")
        needle = "01_R.png"
    elif kind == "text":
        (d / "01_L.png").write_text("this is not a picture\n")
        needle = "01_L.png"
    elif kind == "lr_size":
        _write(d / "01_R.png", _png(3, H, W + 2))
        needle = "01_R.png"
    elif kind == "size_mid_run":
        needle = ("images are 158x116", "01_L.png is the first frame of this size")
        extra = ["--batch", "2"]
    elif kind == "fits_no_k":
        needle = "give the calibration"
    elif kind == "calibration":
        fs = cv2.FileStorage(str(cal), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 80)
        fs.write("image_height", 60)
        for k, v in (("K1", K), ("D1", np.zeros((1, 5))), ("K2", K), ("D2", np.zeros((1, 5))), ("R", np.eye(3)),
                     ("T", np.array([[-0.1], [0.0], [0.0]]))):
            fs.write(k, v)
        fs.release()
        extra = ["--calibration", str(cal)]
        needle = "80x60"
    return ["--pairs", str(d)], extra, needle


BAD_KINDS = ["corrupt", "truncated_first", "truncated_mid", "zero_bytes", "text", "lr_size", "size_mid_run",
             "fits_no_k", "calibration"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_a_bad_frame_leaves_no_partial_output(ckpt, tmp_path, capsys, kind):
    src, extra, needle = _bad_input(kind, tmp_path / "in", tmp_path / "calib.yaml")
    out = tmp_path / "out"
    rc = predict_main(_predict_args(ckpt, out, *src, *extra))
    assert_one_line_2(capsys.readouterr().err, rc, *(needle if isinstance(needle, tuple) else (needle,)))
    assert not out.exists()


def test_a_failed_run_keeps_what_the_folder_had(ckpt, tmp_path, capsys):
    # a previous run's outputs and a user's own file: a failing --overwrite run changes none of them
    out = tmp_path / "out"
    assert predict_main(_predict_args(ckpt, out, "--pairs", str(_pairs(tmp_path / "good", 1)), "--overlays")) == 0
    (out / "notes.txt").write_text("mine")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    src, _, needle = _bad_input("truncated_mid", tmp_path / "in", tmp_path / "calib.yaml")
    rc = predict_main(_predict_args(ckpt, out, *src, "--overwrite", "--overlays"))
    assert_one_line_2(capsys.readouterr().err, rc, needle)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in out.iterdir()) == sorted(["notes.txt", "poses.jsonl", "poses.csv",
                                                            "bop_results.csv", "run.json", "overlays"])


def test_a_failed_move_into_place_puts_the_previous_run_back(ckpt, tmp_path, capsys, monkeypatch):
    import mvpvnet.predict.outputs as outputs
    out = tmp_path / "out"
    src = str(_pairs(tmp_path / "in", 1))
    assert predict_main(_predict_args(ckpt, out, "--pairs", src, "--overlays")) == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    real_replace, calls = os.replace, []

    def flaky_replace(a, b):
        calls.append(a)
        if len(calls) == 8:  # the previous run's 5 outputs moved aside, 2 new ones in, then a failure
            raise OSError(errno.EIO, "Input/output error", str(b))
        real_replace(a, b)
    monkeypatch.setattr(outputs.os, "replace", flaky_replace)
    rc = predict_main(_predict_args(ckpt, out, "--pairs", src, "--overwrite"))
    assert_one_line_2(capsys.readouterr().err, rc, "Input/output error")
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_staging_folder_of_a_killed_run_is_removed(ckpt, tmp_path, capsys):
    # a run killed mid-way leaves its hidden staging folder; the next run into that folder removes it
    out = tmp_path / "out"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = out / f".mvpvnet-predict-{dead.pid}-x1"
    stale.mkdir(parents=True)
    (stale / "poses.jsonl").write_text("{partial")
    assert predict_main(_predict_args(ckpt, out, "--pairs", str(_pairs(tmp_path / "in", 1)))) == 0, \
        capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["bop_results.csv", "poses.csv", "poses.jsonl", "run.json"]


def test_odd_side_by_side_width_leaves_no_output(ckpt, tmp_path, capsys):
    # OpenCV's writer rounds widths to even; a YUV4MPEG2 file (a header and raw planes) keeps 129
    w = 2 * W + 1
    sbs = tmp_path / "sbs.y4m"
    with open(sbs, "wb") as f:
        f.write(b"YUV4MPEG2 W%d H%d F10:1 Ip A1:1 C444\n" % (w, H))
        for i in range(2):
            f.write(b"FRAME\n" + np.random.default_rng(i).integers(0, 256, (3, H, w), dtype=np.uint8).tobytes())
    out = tmp_path / "out"
    rc = predict_main(_predict_args(ckpt, out, "--video", str(sbs), "--sbs"))
    assert_one_line_2(capsys.readouterr().err, rc, "even width")
    assert not out.exists()


def test_a_full_disk_mid_run_leaves_no_partial_output(ckpt, tmp_path, capsys):
    # the file-size limit makes every write past 3000 bytes fail, as a full disk does
    src = _pairs(tmp_path / "in", 3)
    out = tmp_path / "out"
    old_limit, old_handler = resource.getrlimit(resource.RLIMIT_FSIZE), signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (3000, old_limit[1]))
        rc = predict_main(_predict_args(ckpt, out, "--pairs", str(src)))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
        signal.signal(signal.SIGXFSZ, old_handler)
    assert_one_line_2(capsys.readouterr().err, rc, "File too large")
    assert not out.exists()


def test_help_says_what_a_failed_run_leaves(capsys):
    with pytest.raises(SystemExit):
        predict_main(["--help"])
    assert "leaves --out as it was" in " ".join(capsys.readouterr().out.split())


# ------------------------------------------------------------------------------------------ predict: any path
def test_non_utf8_pairs_subfolder_and_file_names(ckpt, tmp_path, capsys):
    root = os.fsencode(tmp_path)
    sub = root + b"/in/seq" + BAD
    os.makedirs(sub)
    for side, seed in ((b"L", 1), (b"R", 2)):
        _write(sub + b"/a_" + side + b".png", _png(seed))
        _write(root + b"/x" + BAD + b"_" + side + b".png", _png(seed))
    out1, out2 = tmp_path / "o1", tmp_path / "o2"
    assert predict_main(_predict_args(ckpt, out1, "--pairs", str(tmp_path / "in"))) == 0, capsys.readouterr().err
    left, right = (os.fsdecode(root + b"/x" + BAD + s + b".png") for s in (b"_L", b"_R"))
    assert predict_main(_predict_args(ckpt, out2, "--left", left, "--right", right)) == 0, capsys.readouterr().err
    rec = json.loads((out1 / "poses.jsonl").read_text())
    assert os.fsencode(rec["name"]) == b"seq" + BAD + b"__a"
    assert b"seq" + BAD + b"__a" in (out1 / "poses.csv").read_bytes()  # the name's own bytes
    assert os.fsencode(json.loads((out2 / "poses.jsonl").read_text())["files"][0]) == os.fsencode(left)


def test_network_under_a_non_utf8_path(ckpt, tmp_path, capsys):
    ts = os.fsdecode(os.fsencode(tmp_path) + b"/net" + BAD + b".ts")
    assert export_main(["--checkpoint", str(ckpt), "--out", ts]) == 0, capsys.readouterr().err
    src = str(_pairs(tmp_path / "in", 1))
    for args in (["--network", ts], []):
        out = tmp_path / f"o{len(args)}"
        ck = ckpt if args else ts  # --checkpoint net.ts too
        rc = predict_main(_predict_args(ck, out, "--pairs", src, *args))
        assert rc == 0, capsys.readouterr().err
        assert len((out / "poses.jsonl").read_text().splitlines()) == 1


# ------------------------------------------------------------------------------------------ predict: BOP ids
@pytest.mark.parametrize("obj_id", ["-5", "0"])
def test_non_positive_obj_id_is_refused(ckpt, tmp_path, capsys, obj_id):
    out = tmp_path / "out"
    rc = predict_main(_predict_args(ckpt, out, "--pairs", str(_pairs(tmp_path / "in", 1)), "--obj-id", obj_id))
    assert_one_line_2(capsys.readouterr().err, rc, "--obj-id", obj_id)
    assert not out.exists()

