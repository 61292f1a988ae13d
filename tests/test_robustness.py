"""Hostile input: a user's mistake is one line and exit status 2 (never a traceback), any path the OS
accepts works, damaged files and folders are skipped and listed, values that make no sense are refused,
a failed write leaves nothing behind, and a pose is called valid only when the evidence says so."""
import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mvpvnet import checkpoint as ckpt
from mvpvnet.config import ConfigError, load_config

from cli_checks import assert_one_line_2, fill_disk

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "configs" / "demo.yaml"
PYTHON_DIR = REPO / "python"




# mvpvnet.config, mvpvnet.cli: bad settings and arguments ----------------------------------------------------
BAD_OVERRIDES = [
    ("model.num_keypoints=0", "model.num_keypoints"),
    ("model.num_keypoints=2", "model.num_keypoints"),
    ("model.num_keypoints=5", "model.num_keypoints"),  # fps9 gives 9
    ("train.lr=-1", "train.lr"),
    ("train.lr=nan", "train.lr"),
    ("train.lr=.inf", "train.lr"),
    ("data.num_workers=-1", "data.num_workers"),
    ("train.threads=0", "train.threads"),
    ("data.max_train_samples=0", "data.max_train_samples"),
    ("train.max_steps=0", "train.max_steps"),
    ("train.max_steps=-3", "train.max_steps"),
    ("data.image_scale=0", "data.image_scale"),
    ("data.image_scale=-1", "data.image_scale"),
    ("train.lr_milestones=[a]", "train.lr_milestones"),
    ("data.keypoints=bogus", "data.keypoints"),
    ("model.pretrained=/no/such/weights.pth", "model.pretrained"),
    ("augment.background_dir=/no/such/folder", "augment.background_dir"),
    ("train.device=banana", "train.device"),
    ("train.precision=fp16", "train.precision"),  # with train.device=cpu below
    ("train.grad_clip=0", "train.grad_clip"),
    ("train.weight_decay=-1", "train.weight_decay"),
]


@pytest.mark.parametrize("override,key", BAD_OVERRIDES)
def test_bad_config_values_are_refused_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(DEMO, ["train.device=cpu", override])


def test_config_fuzz_never_a_traceback(tiny_root, tmp_path, capsys, monkeypatch):
    """Random values of the wrong kind for random keys, run up to the built network, optimiser and first
    training item (the optimisation itself is cut): exit 2 with one line, or 0."""
    import mvpvnet.train.trainer as T
    from mvpvnet.cli.train import main
    from mvpvnet.config import SCHEMA

    def fit(self, resume=False):
        run = self._start()
        return T.TrainResult(self.run_dir, self.test_texture, self.best_path, self.last_path, 0.0, 0, 0, run.step, 0.0)

    monkeypatch.setattr(T.Trainer, "fit", fit)
    rng = np.random.default_rng(0)
    junk = ["-1", "0", "2", "nan", "-.inf", "1e400", "[a]", "[]", "banana", "null", "true", "[1, -2]", "3.5"]
    keys = sorted(k for k in SCHEMA if not k.startswith(("synth.", "eval.")) and k not in ("train.out_dir", "data.root"))
    base = ["--config", str(DEMO), f"data.root={tiny_root}", "data.object=mug_0", f"train.out_dir={tmp_path}", "data.test_texture=1",
            "train.device=cpu", "model.width=0.125", "model.output_stride=16", "train.max_steps=1",
            "augment.crop_px=[48, 64]"]
    for _ in range(40):
        key = keys[rng.integers(len(keys))]
        value = junk[rng.integers(len(junk))]
        rc = main(base + [f"{key}={value}"])
        cap = capsys.readouterr()
        assert rc in (0, 2), (key, value, cap.err)
        if rc == 2:
            assert cap.err.startswith("mvpvnet-train: ") and cap.err.count("\n") == 1, (key, value, cap.err)


def test_yaml_that_is_not_utf8_is_one_line(tmp_path, capsys):
    from mvpvnet.cli.train import main
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("name: caf\xe9\n".encode("latin-1"))
    assert_one_line_2(capsys, main(["--config", str(bad)]), "latin1.yaml", "UTF-8")


def test_output_folder_that_is_a_file_or_unwritable(tmp_path, capsys):
    from mvpvnet.cli.train import main
    f = tmp_path / "file"
    f.write_text("x")
    assert_one_line_2(capsys, main(["--config", str(DEMO), f"train.out_dir={f}"]), "train.out_dir")
    ro = tmp_path / "ro"
    ro.mkdir()
    real_write = Path.write_bytes

    def write_bytes(self, data):  # a read-only folder (also for root, who writes anywhere)
        if self.parent == ro:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_write(self, data)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Path, "write_bytes", write_bytes)
        assert_one_line_2(capsys, main(["--config", str(DEMO), f"train.out_dir={ro}"]), "train.out_dir",
                    "Permission denied")


def test_missing_cuda_and_fp16_on_cpu_are_one_line(tmp_path, capsys, monkeypatch):
    from mvpvnet.cli.train import main
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for extra, key in ((["train.device=cuda"], "train.device"), (["train.precision=fp16"], "train.precision")):
        rc = main(["--config", str(DEMO), f"train.out_dir={tmp_path}", "data.root=/nonexistent", *extra])
        assert_one_line_2(capsys, rc, key)


def test_test_texture_not_in_the_data(tiny_root, tmp_path, capsys):
    from mvpvnet.cli.train import main
    rc = main(["--config", str(DEMO), f"data.root={tiny_root}", "data.object=mug_0", f"train.out_dir={tmp_path}", "data.test_texture=7",
               "train.max_steps=1"])
    assert_one_line_2(capsys, rc, "data.test_texture", "[0, 1]")


def test_debug_flag_keeps_the_traceback(tmp_path):
    from mvpvnet.cli.train import main
    with pytest.raises(ConfigError):
        main(["--debug", "--config", str(DEMO), "train.lr=-1"])


# mvpvnet.checkpoint: damaged checkpoints --------------------------------------------------------------------
def _tiny_net(views=1):
    from mvpvnet.nets.pvnet import PVNet
    torch.manual_seed(0)
    return PVNet(num_keypoints=9, views=views, width=0.125, output_stride=16)


@pytest.fixture(scope="module")
def good_ckpt(tmp_path_factory):
    net = _tiny_net()
    kp3 = np.random.default_rng(0).uniform(-0.03, 0.03, (9, 3))
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    path = tmp_path_factory.mktemp("ck") / "good.pt"
    torch.save({"model_config": net.config, "model_state": net.state_dict(), "keypoints_3d": kp3, "K": K,
                "baseline": 0.1}, path)
    return path


def _damaged(kind, good, d):
    p = d / f"{kind}.pt"
    if kind == "truncated":
        p.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif kind == "text":
        p.write_text("not a checkpoint")
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "list":
        torch.save([1, 2, 3], p)
    elif kind == "state_dict":
        torch.save(torch.load(good, weights_only=False)["model_state"], p)
    elif kind == "missing":
        ck = torch.load(good, weights_only=False)
        del ck["K"], ck["baseline"]
        torch.save(ck, p)
    elif kind == "architecture":
        ck = torch.load(good, weights_only=False)
        ck["model_config"] = dict(ck["model_config"], width=0.25)
        torch.save(ck, p)
    elif kind == "keys":
        ck = torch.load(good, weights_only=False)
        ck["model_state"] = {k: v for i, (k, v) in enumerate(ck["model_state"].items()) if i % 2}
        torch.save(ck, p)
    return p


DAMAGE = {"truncated": "truncated", "text": "not a readable", "empty": "not a readable", "list": "holds a builtins.list",
          "state_dict": "bare state_dict", "missing": "it holds a dict", "architecture": "does not fit",
          "keys": "Missing key"}


@pytest.mark.parametrize("kind", sorted(DAMAGE))
def test_damaged_checkpoint_says_what_it_is(kind, good_ckpt, tmp_path):
    p = _damaged(kind, good_ckpt, tmp_path)
    with pytest.raises(ValueError, match=str(p.name).replace(".", r"\.")) as err:
        ck = ckpt.load(p)
        ckpt.build_net(ck, source=str(p))
    assert DAMAGE[kind] in str(err.value), str(err.value)
    from mvpvnet import Predictor
    with pytest.raises(ValueError, match="path|K: not in checkpoint") as err:
        Predictor.from_checkpoint(p)
    assert p.name in str(err.value)


@pytest.mark.parametrize("kind", ["truncated", "state_dict", "architecture"])
def test_eval_cli_on_a_damaged_checkpoint_is_one_line(kind, good_ckpt, tiny_root, tmp_path, capsys):
    from mvpvnet.cli.evaluate import main
    p = _damaged(kind, good_ckpt, tmp_path)
    rc = main(["--checkpoint", str(p), "--data", str(tiny_root), "--object", "mug_0", "--device", "cpu",
               "--out", str(tmp_path / "ev"), "--textures", "0"])
    assert_one_line_2(capsys, rc, p.name, DAMAGE[kind])


def test_eval_cli_device_without_cuda(good_ckpt, tmp_path, capsys, monkeypatch):
    from mvpvnet.cli.evaluate import main
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert_one_line_2(capsys, main(["--checkpoint", str(good_ckpt), "--device", "cuda"]), "--device", "CUDA")
    assert_one_line_2(capsys, main(["--checkpoint", str(good_ckpt), "--device", "banana"]), "--device")


def test_resume_from_a_damaged_last_pt(tiny_root, tmp_path, capsys, good_ckpt):
    from mvpvnet.cli.train import main
    run = tmp_path / "r"
    run.mkdir()
    (run / "last.pt").write_bytes(good_ckpt.read_bytes()[:1000])
    rc = main(["--config", str(DEMO), f"data.root={tiny_root}", "data.object=mug_0", f"train.out_dir={tmp_path}", "name=r",
               "data.test_texture=1", "train.max_steps=1", "train.device=cpu", "--resume"])
    assert_one_line_2(capsys, rc, "last.pt", "truncated")


# mvpvnet.checkpoint, mvpvnet.data.synth, mvpvnet.train.logs: failed writes ----------------------------------
def test_checkpoint_save_on_a_full_disk_leaves_no_temp_file(tmp_path, monkeypatch):
    def full(obj, f, *a, **k):
        f.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt.torch, "save", full)
    with pytest.raises(OSError, match="best.pt.*No space left.*MiB free"):
        ckpt.save({"a": 1}, tmp_path / "best.pt")
    assert list(tmp_path.iterdir()) == []


def test_synth_write_on_a_full_disk_is_one_line(tmp_path, monkeypatch, capsys):
    from mvpvnet.cli.synth import main

    fill_disk(monkeypatch)
    rc = main([str(tmp_path / "out"), "--textures", "0", "--poses", "1", "--frames", "1", "--scale", "0.05",
               "--quiet"])
    assert_one_line_2(capsys, rc, "No space left", "MiB free")
    assert not [p for p in (tmp_path / "out").rglob("*") if ".tmp" in p.name]


def test_resumed_train_log_has_no_duplicate_steps(tmp_path):
    from mvpvnet.train.logs import TrainLogger
    log = TrainLogger(tmp_path, enabled=True, tensorboard=False, append=False)
    for step in range(1, 8):
        log.step(step, 1, 1.0, 0.5, 0.5, 1e-3)
    log.close()
    log = TrainLogger(tmp_path, enabled=True, tensorboard=False, append=True, resume_step=4)  # last.pt at step 4
    for step in range(5, 9):
        log.step(step, 1, 1.0, 0.5, 0.5, 1e-3)
    log.close()
    steps = [int(r.split(",")[0]) for r in (tmp_path / "train_log.csv").read_text().splitlines()[1:]]
    assert steps == list(range(1, 9))


# mvpvnet.data.tod: any path ---------------------------------------------------------------------------------
def test_dataset_under_a_non_utf8_path(tiny_root, tmp_path):
    root = Path(os.fsdecode(os.fsencode(str(tmp_path)) + b"/d\xff\xfe"))
    shutil.copytree(tiny_root, root)
    code = ("import sys; from mvpvnet.data.tod import TODDataset; ds = TODDataset(sys.argv[1], 'mug_0'); "
            "s = ds[0]; print(len(ds), s.left.shape, int(s.mask_left.sum()) > 0)")
    env = dict(os.environ, PYTHONPATH=str(PYTHON_DIR))
    out = subprocess.run([sys.executable, "-c", code, os.fsencode(str(root))], env=env, capture_output=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr.decode(errors="replace")[-1500:]
    assert b"True" in out.stdout


def test_unreadable_sequence_folder_is_skipped_and_listed(tiny_root, tmp_path, monkeypatch):
    from mvpvnet.data.tod import TODDataset
    root = tmp_path / "r"
    shutil.copytree(tiny_root, root)
    seq = sorted((root / "mug_0").glob("texture_1_pose_*"))[0]
    real_iterdir = Path.iterdir

    def iterdir(self):  # what a folder without read permission does (also for root, who reads any)
        if self == seq:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_iterdir(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    with pytest.warns(UserWarning, match="cannot read"):
        ds = TODDataset(root, "mug_0")
    assert ds.textures == [0]
    assert any(str(seq) == p and "cannot read" in r for p, r in ds.skipped)


# mvpvnet.data.tod_labels: labels that make no sense ---------------------------------------------------------
@pytest.mark.parametrize("field,value", [("fx", "inf"), ("cy", "nan"), ("cx", "1e30"), ("u", "1e30"),
                                         ("z", "inf"), ("baseline", "1e9")])
def test_absurd_label_values_are_skipped_naming_the_field(tiny_root, tmp_path, field, value):
    import re
    from mvpvnet.data.tod import TODDataset
    root = tmp_path / "r"
    shutil.copytree(tiny_root, root)
    label = sorted((root / "mug_0").glob("texture_0_pose_*/*_L.pbtxt"))[0]
    text = label.read_text()
    new, n = re.subn(rf"(\b{field}: )[-0-9.e+]+", rf"\g<1>{value}", text, count=1)
    assert n == 1, text[:400]
    label.write_text(new)
    with pytest.warns(UserWarning):
        ds = TODDataset(root, "mug_0")
    assert any(p == str(label) and field in r for p, r in ds.skipped), ds.skipped
    for i in range(len(ds)):
        lab = ds.label(i)
        assert np.all(np.isfinite(lab.K)) and np.linalg.norm(lab.t) < 10


# mvpvnet.pnp: what the solver refuses -----------------------------------------------------------------------
def _pnp_problem():
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.05, 0.05, (8, 3))
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    t = np.array([0.01, -0.02, 0.6])
    x = X + t
    uv = (x[:, :2] / x[:, 2:]) * 500.0 + np.array([320.0, 240.0])
    return X, uv, K


@pytest.mark.parametrize("case,name", [
    ("complex_points", "points"), ("bool_points", "points"), ("object_K", "K"), ("complex_X", "object_points"),
    ("bool_baseline", "baseline"), ("iter_huge", "max_iterations"), ("iter_2e31", "max_iterations"),
    ("iter_2e40", "max_iterations"), ("last_row", "initial_pose"), ("threads_huge", "n_threads"),
])
def test_solver_refuses_input_that_makes_no_sense(case, name):
    from mvpvnet.pnp.api import solve_pnp, solve_stereo_pnp, solve_stereo_pnp_batch
    X, uv, K = _pnp_problem()
    uvr = uv - np.array([500.0 * 0.1 / 0.6, 0.0])
    T = np.eye(4)
    T[2, 3] = 0.6
    calls = {
        "complex_points": lambda: solve_pnp(X, uv.astype(complex) + 1j, K),
        "bool_points": lambda: solve_pnp(X, uv > 300, K),
        "object_K": lambda: solve_pnp(X, uv, K.astype(object)),
        "complex_X": lambda: solve_pnp(X.astype(complex), uv, K),
        "bool_baseline": lambda: solve_stereo_pnp(X, uv, uvr, K, True),
        "iter_huge": lambda: solve_pnp(X, uv, K, max_iterations=10 ** 6 + 1),
        "iter_2e31": lambda: solve_pnp(X, uv, K, max_iterations=2 ** 31 - 1),
        "iter_2e40": lambda: solve_pnp(X, uv, K, max_iterations=2 ** 40),
        "last_row": lambda: solve_pnp(X, uv, K, initial_pose=np.vstack([T[:3], [1.0, 1, 1, 1]])),
        "threads_huge": lambda: solve_stereo_pnp_batch(X, uv[None], uvr[None], K, 0.1, n_threads=2 ** 40),
    }
    with pytest.raises(ValueError, match=rf"^{name}"):
        calls[case]()


def test_epnp_on_collinear_points_is_a_value_error():
    from mvpvnet.pnp.api import epnp, p3p4
    X, uv, K = _pnp_problem()
    line = np.outer(np.linspace(-0.05, 0.05, 8), [1.0, 0.5, 0.2])
    with pytest.raises(ValueError, match="^object_points: .*collinear"):
        epnp(line, uv, K)
    with pytest.raises(ValueError, match="collinear"):
        p3p4(line[:4], uv[:4], K)
    R, t = epnp(X, uv, K)  # a proper configuration still solves
    assert abs(t[2] - 0.6) < 1e-3
    from mvpvnet.pnp.api import solve_pnp  # integer arrays and numpy scalars are still numbers
    res = solve_pnp(X, np.round(uv).astype(np.int64), K.astype(np.float32), max_iterations=np.int64(30))
    assert np.all(np.isfinite(res.t)) and abs(res.t[2] - 0.6) < 0.01


# mvpvnet.predict.validity: no garbage pose is valid ---------------------------------------------------------
def _ideal():
    import test_predictor as tp
    return tp


def test_keypoints_no_pose_explains_fail_the_reprojection_test():
    """Confident votes (tight covariances) for keypoints that no rigid pose fits: converged, but the
    whitened residuals are far beyond chi^2(2N)."""
    from mvpvnet.nets.losses import vector_field_target
    from mvpvnet.predict.predictor import Predictor
    tp = _ideal()
    seg, _, kp = tp.LEFT_OUT
    bad = kp.copy()
    bad[:4] += np.array([6.0, -5.0])  # half the keypoints moved by 8 px
    mask = seg[1] > 0
    field = vector_field_target(mask[None, None], torch.from_numpy(bad).float()[None, None])[0, 0]
    pred = Predictor(_FieldNet(mask, field), tp.KP3, tp.K, None, mode="mono")
    p = pred.predict(tp.LEFT)
    assert p.pnp is not None and p.pnp.converged
    assert not p.valid and "reprojection test" in p.error, p.error
    loose = Predictor(_FieldNet(mask, field), tp.KP3, tp.K, None, mode="mono", chi2_quantile=False)
    assert loose.predict(tp.LEFT).valid  # the test alone makes the difference
    for mode in ("mono", "parallel", "stereo"):  # the ideal outputs pass every part of the rule
        ideal = Predictor(tp.IdealNet(2 if mode == "stereo" else 1), tp.KP3, tp.K, tp.BASELINE, mode=mode)
        q = ideal.predict(tp.LEFT, None if mode == "mono" else tp.RIGHT)
        assert q.valid and np.linalg.norm(q.t - tp.T_GT) < 2e-3, (mode, q.error)
        used = q.views_used
        assert np.array_equal(q.view_scores[used], np.asarray(q.pnp.view_scores)[used])


@pytest.mark.parametrize("size", [(8, 8), (3, 3), (240, 400), (60, 100)])
def test_images_that_do_not_fit_k_are_refused(size):
    from mvpvnet.predict.predictor import Predictor
    tp = _ideal()
    pred = Predictor(tp.IdealNet(1), tp.KP3, tp.K, tp.BASELINE, mode="mono")
    img = np.zeros(size + (3,), np.uint8)
    with pytest.raises(ValueError, match=f"{size[1]}x{size[0]}"):
        pred.predict(img)


class _FieldNet(torch.nn.Module):
    """Fixed outputs: ``mask`` (H, W) bool and a (K, 2, H, W) field."""

    def __init__(self, mask, field):
        super().__init__()
        self.views, self.num_keypoints, self.backbone_name = 1, field.shape[0], "fixed"
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        seg = torch.where(mask, torch.tensor(8.0), torch.tensor(-8.0))
        self.seg, self.field = torch.stack([-seg, seg]), field

    def forward(self, x):
        from mvpvnet.nets.pvnet import PVNetOutput
        B = x.shape[0]
        return PVNetOutput(self.seg.expand(B, 1, *self.seg.shape).clone(), self.field.expand(B, 1, *self.field.shape).clone())


def test_random_vector_field_is_not_a_valid_pose():
    from mvpvnet.predict.predictor import Predictor
    tp = _ideal()
    _, _, kp = tp.LEFT_OUT
    vv, uu = np.mgrid[0:tp.H, 0:tp.W]
    mask = torch.from_numpy((uu - kp[-1][0]) ** 2 + (vv - kp[-1][1]) ** 2 < 22.0 ** 2)
    field = torch.randn(len(tp.KP3), 2, tp.H, tp.W, generator=torch.Generator().manual_seed(0))
    p = Predictor(_FieldNet(mask, field), tp.KP3, tp.K, None, mode="mono").predict(tp.LEFT)
    assert not p.valid and p.error


def test_a_mask_over_the_whole_image_is_not_a_valid_pose():
    from mvpvnet.predict.predictor import Predictor
    tp = _ideal()
    _, field, _ = tp.LEFT_OUT
    mask = torch.ones(tp.H, tp.W, dtype=torch.bool)
    p = Predictor(_FieldNet(mask, field), tp.KP3, tp.K, None, mode="mono", priors=False).predict(tp.LEFT)
    assert not p.valid and "mask covers" in p.error


# mvpvnet.predict.predictor: empty batches, bad images and devices -------------------------------------------
def test_empty_batches_give_empty_results():
    from mvpvnet.predict.predictor import Predictor
    from mvpvnet.voting.ransac import ransac_voting
    tp = _ideal()
    pred = Predictor(tp.IdealNet(1), tp.KP3, tp.K, tp.BASELINE, mode="parallel")
    empty = np.zeros((0, tp.H, tp.W, 3), np.uint8)
    assert pred.predict(empty, empty) == []
    res = ransac_voting(torch.zeros(0, 20, 30, dtype=torch.bool), torch.zeros(0, 9, 2, 20, 30))
    assert res.mean.shape == (0, 9, 2) and res.cov.shape == (0, 9, 2, 2) and res.valid.shape == (0, 9)
    res = ransac_voting(torch.zeros(2, 0, 30, dtype=torch.bool), torch.zeros(2, 9, 2, 0, 30))
    assert res.valid.shape == (2, 9) and not res.valid.any()


def test_float_image_holding_0_255_is_refused():
    from mvpvnet.nets.pvnet import normalize_rgb
    img = np.random.default_rng(0).uniform(0, 255, (16, 16, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        normalize_rgb(img)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        normalize_rgb(torch.from_numpy(img))
    assert normalize_rgb(img / 255.0).shape == (1, 3, 16, 16)


def test_predictor_device_without_cuda_is_a_value_error(monkeypatch):
    from mvpvnet.predict.predictor import Predictor
    tp = _ideal()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="device.*CUDA"):
        Predictor(tp.IdealNet(1), tp.KP3, tp.K, None, mode="mono", device="cuda")
