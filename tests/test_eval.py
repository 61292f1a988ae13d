"""Evaluation: every output file and metric from a real (2-step) checkpoint; exact numbers with an oracle."""
import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import mvpvnet.eval.run as E
from mvpvnet.config import load_config
from mvpvnet.train.trainer import train
from mvpvnet.viz import accuracy_curve, box_corners

METRICS = ("p2d", "add_s", "lt_2cm", "cm5_deg5", "mae_m", "auc", "mask_ap70_left", "mask_ap70_right", "n",
           "n_failed", "model_add_s", "kp_mae_m", "kp_lt_2cm", "kp_auc")


@pytest.fixture(scope="module")
def trained(tiny_root, demo_config, tmp_path_factory):
    root = tiny_root
    out = tmp_path_factory.mktemp("runs")
    cfg = load_config(demo_config, [f"data.root={root}", "data.object=mug_0", f"train.out_dir={out}", "data.test_texture=1", "train.batch_size=2",
                             "train.max_steps=2", "data.val_fraction=0", "train.threads=1", "name=e",
                             "augment.crop_px=null"])
    return root, train(cfg)[0]


def test_evaluation_writes_every_file_and_metric(trained, tmp_path):
    root, res = trained
    out = tmp_path / "eval"
    rep = E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=out, overlays=2, progress=False)
    for name in ("summary.json", "per_sample.csv", "summary.md", "report.md", "results.csv",
                 "summary.csv", "report.json", "accuracy_curve.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert len(list((out / "overlays").glob("*.png"))) == 2
    from mvpvnet.io.bop import read_bop_results
    for system in ("mono", "parallel"):
        bop = read_bop_results(out / "bop" / f"{system}_tod-test.csv")
        assert all(r.obj_id == 7 for r in bop)  # mug_0 in the thesis's object order
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["systems"]) == {"mono", "parallel"}
    for system, per in summary["systems"].items():
        assert set(per) == {"T1", "average"}
        for key in METRICS:
            assert key in per["T1"], (system, key)
        assert per["T1"]["n"] == 4
    rows = list(csv.DictReader(open(out / "per_sample.csv")))
    assert len(rows) == 8
    for system in ("mono", "parallel"):
        failed = sum(int(r["failed"]) for r in rows if r["system"] == system)
        assert failed == summary["systems"][system]["T1"]["n_failed"]
        assert rep.summaries[system]["average"]["n"] == 4
    md = (out / "summary.md").read_text()
    assert "Pr-18 (published)" in md and "| T1" in md and "Average" in md


class _Oracle:
    """Predictor stand-in that returns the ground truth of the frame it is shown (found by its pixels)."""

    def __init__(self, dataset, views, scale_shift_m=0.0, keypoint_shift_px=(0.0, 0.0)):
        self.truth = {}
        for i in range(len(dataset)):
            s = dataset.load(i, extra_views=True)
            self.truth[s.left.tobytes()] = s
        self.views = views
        self.shift = scale_shift_m
        self.kp_shift = np.asarray(keypoint_shift_px, np.float64)

    def predict(self, left, right=None):
        s = self.truth[left.tobytes()]
        masks = np.stack([s.mask_left, s.mask_right][: self.views])
        kp = np.stack([s.keypoints_left, s.keypoints_right][: self.views]) + self.kp_shift
        t = s.t + np.array([0.0, 0.0, self.shift])
        cov = np.tile(4.0 * np.eye(2), kp.shape[:2] + (1, 1))  # 2 px standard deviation
        return SimpleNamespace(R=s.R, t=t, valid=True, keypoints_px=kp, masks=masks, keypoint_cov_px2=cov)


def test_the_voting_backends_give_the_same_evaluation(trained, tmp_path):
    """A real (2-step) network evaluated with the PyTorch and the C++ voting: the same records."""
    root, res = trained
    reps = [E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / b, overlays=0, progress=False,
                                  modes=["parallel"], voting_backend=b) for b in ("torch", "cpp")]
    a, b = (r.summaries["parallel"]["average"] for r in reps)
    assert a["n"] == b["n"] == 4 and a["n_failed"] == b["n_failed"]
    assert a["mask_ap70_left"] == b["mask_ap70_left"]
    for key in ("kp_px_median_left", "kp_px_median_right"):
        if a[key] is not None:
            assert b[key] == pytest.approx(a[key], rel=0.05, abs=0.5)
    with pytest.raises(ValueError, match="voting_backend: expected one of"):
        E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "x", voting_backend="numba")


def test_oracle_predictions_give_exact_metrics(trained, tmp_path, monkeypatch):
    root, res = trained
    from mvpvnet.data.tod import TODDataset
    ds = TODDataset(root, "mug_0")
    monkeypatch.setattr(E, "dataset_predictor",
                        lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_: _Oracle(ds, 1 if mode == "mono" else 2))
    rep = E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "o", overlays=0, progress=False,
                                dataset=ds)
    for system in ("mono", "parallel"):
        a = rep.summaries[system]["average"]
        assert a["add_s"] == 1.0 and a["lt_2cm"] == 1.0 and a["p2d"] == 1.0 and a["cm5_deg5"] == 1.0
        assert a["mae_m"] == pytest.approx(0.0, abs=1e-9) and a["auc"] == pytest.approx(1.0)
        assert a["mask_ap70_left"] == 1.0 and a["n_failed"] == 0
    assert rep.summaries["parallel"]["average"]["mask_ap70_right"] == 1.0
    for key in ("kp_px_median_left", "kp_px_p90_left"):  # the voting stage's error: the labels' rounding only
        assert rep.summaries["mono"]["average"][key] == pytest.approx(0.0, abs=1e-3)
    assert rep.summaries["mono"]["average"]["kp_px_median_right"] is None
    assert rep.summaries["parallel"]["average"]["kp_px_p90_right"] == pytest.approx(0.0, abs=1e-3)
    # keypoints 5 px off (3, 4) in both views, pose exact: the stage error is 5 px, the pose metrics unchanged
    monkeypatch.setattr(E, "dataset_predictor",
                        lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_: _Oracle(ds, 2, keypoint_shift_px=(3.0, 4.0)))
    rep = E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "k", overlays=0, progress=False,
                                dataset=ds, modes=["parallel"])
    a = rep.summaries["parallel"]["average"]
    assert a["kp_px_median_left"] == pytest.approx(5.0, abs=1e-3) and a["kp_px_p90_right"] == pytest.approx(5.0, abs=1e-3)
    assert a["mae_m"] == pytest.approx(0.0, abs=1e-9)
    rows = list(csv.DictReader(open(tmp_path / "k" / "per_sample.csv")))
    assert rows and all(float(r["kp_px_median_left"]) == pytest.approx(5.0, abs=1e-3) for r in rows)
    # a pose 2 m too far is a failed detection (MAE > 1 m): counted, excluded
    monkeypatch.setattr(E, "dataset_predictor",
                        lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_: _Oracle(ds, 1 if mode == "mono" else 2, 2.0))
    rep = E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "f", overlays=0, progress=False,
                                dataset=ds, modes=["mono"])
    assert rep.summaries["mono"]["average"]["n_failed"] == 4
    # 3 cm too far: MAE is exactly 0.03 m for every frame
    monkeypatch.setattr(E, "dataset_predictor",
                        lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_: _Oracle(ds, 1, 0.03))
    rep = E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "g", overlays=0, progress=False,
                                dataset=ds, modes=["mono"])
    a = rep.summaries["mono"]["average"]
    assert a["mae_m"] == pytest.approx(0.03, abs=1e-9) and a["lt_2cm"] == 0.0
    assert a["auc"] == pytest.approx(1.0 - 0.03 / 0.10, abs=1e-9)


def test_mode_checks_and_missing_checkpoint(trained, tmp_path):
    root, res = trained
    with pytest.raises(ValueError, match="stereo"):
        E.evaluate_checkpoint(res.best_checkpoint, root, modes=["stereo"], out_dir=tmp_path, progress=False)
    with pytest.raises(FileNotFoundError):
        E.load_checkpoint(tmp_path / "none.pt")
    torch.save({"model_state": {}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="model_config"):
        E.load_checkpoint(tmp_path / "bad.pt")


def test_accuracy_curve_and_box_corners():
    th, acc = accuracy_curve([0.01, 0.02, 0.05, 0.2], max_threshold_m=0.1, steps=11)
    assert th[1] == pytest.approx(0.01) and acc[0] == 0.0 and acc[2] == 0.25  # errors < 0.02: only 0.01
    assert acc[-1] == 0.75
    c = box_corners(np.array([[0, 0, 0], [1, 2, 3], [0.5, 0.5, 0.5]]))
    assert c.shape == (8, 3) and np.allclose(c.min(0), 0) and np.allclose(c.max(0), [1, 2, 3])
    assert len({tuple(x) for x in c}) == 8


def test_validation_scores_every_frame_and_breaks_ties_by_keypoint_error(trained, monkeypatch):
    root, res = trained
    from mvpvnet.data.tod import TODDataset
    ds = TODDataset(root, "mug_0")
    ck = E.load_checkpoint(res.best_checkpoint)
    idx = list(range(len(ds)))
    # poses 2 m off: every frame failed, yet the masks are exact and so is the segmentation score
    monkeypatch.setattr(E, "dataset_predictor", lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_: _Oracle(ds, 2, 2.0))
    m = E.validation_metrics(E.build_net(ck, "cpu"), ck, ds, idx, mode="parallel", priors=True, image_scale=None,
                             device="cpu")
    assert m["add_s"] == 0.0 and m["n_failed"] == len(idx) and m["mask_ap70"] == 1.0
    assert m["kp_px"] == pytest.approx(0.0, abs=1e-3)
    monkeypatch.setattr(E, "dataset_predictor", lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_: _Oracle(ds, 1))
    good = E.validation_metrics(E.build_net(ck, "cpu"), ck, ds, idx, mode="mono", priors=True, image_scale=None,
                                device="cpu")
    assert good["add_s"] == 1.0 and good["mask_ap70"] == 1.0
    tie = dict(add_s=0.0, mask_ap70=0.0, mae_m=float("nan"), n_failed=3)
    assert E.validation_score({**tie, "kp_px": 5.0}) > E.validation_score({**tie, "kp_px": 50.0}) > 0
    assert E.validation_score({**tie, "kp_px": float("inf")}) == 0.0
    assert E.validation_score(good) == pytest.approx(2.0, abs=1e-3)


def test_every_camera_of_a_trinocular_rig(trained, tmp_path, monkeypatch):
    """cameras="all": the third camera joins Parallel; metrics stay on the left camera, its mask is scored."""
    root, res = trained
    from mvpvnet.data.synth import generate
    from mvpvnet.data.tod import TODDataset
    tri = tmp_path / "tri"
    generate(tri, objects=["mug_0"], textures=[1], poses=1, frames=2, scale=0.1, seed=3, rig="trinocular",
             progress=False)
    ds = TODDataset(tri, "mug_0")
    assert len(ds.load(0, extra_views=True).extra_views) == 1
    # the real 2-step network through the 3-camera Predictor: runs, labelled, 2 frames scored
    rep = E.evaluate_checkpoint(res.best_checkpoint, tri, textures=[1], modes=["parallel"], out_dir=tmp_path / "r",
                                overlays=0, progress=False, cameras="all")
    assert rep.labels["parallel"].endswith("(3 cameras)")
    a = rep.summaries["parallel"]["average"]
    assert a["n"] == 2
    with pytest.raises(ValueError, match="cameras"):
        E.evaluate_indices(None, {}, ds, [0], mode="mono", cameras="all")

    class Oracle3(_Oracle):
        def predict(self, left, right=None, *more):
            assert len(more) == 1 and more[0].shape == left.shape
            s = self.truth[left.tobytes()]
            masks = np.stack([s.mask_left, s.mask_right, s.extra_views[0].mask])
            kp = np.stack([s.keypoints_left, s.keypoints_right, s.extra_views[0].keypoints])
            return SimpleNamespace(R=s.R, t=s.t, valid=True, keypoints_px=kp, masks=masks)

    seen = []

    def fake(net, ck, K, mode, priors, device, T_cam_ref=None, **_):
        seen.append((np.shape(K), len(T_cam_ref)))
        return Oracle3(ds, 3)

    monkeypatch.setattr(E, "dataset_predictor", fake)
    rep = E.evaluate_checkpoint(res.best_checkpoint, tri, textures=[1], modes=["parallel"], out_dir=tmp_path / "o",
                                overlays=0, progress=False, dataset=ds, cameras="all")
    assert seen and seen[0] == ((3, 3, 3), 3)
    np.testing.assert_allclose(seen and ds.rig_cameras(0)[0].T_cam_left[1, 3], 0.08)
    a = rep.summaries["parallel"]["average"]
    assert a["mae_m"] == pytest.approx(0.0, abs=1e-9) and a["mask_ap70_left"] == 1.0
    assert tuple(a["mask_ap70_extra"]) == (1.0,)
    rows = list(csv.DictReader(open(tmp_path / "o" / "per_sample.csv")))
    assert rows and all(float(r["mask_iou_extra"]) == 1.0 for r in rows)


def test_whitened_keypoint_errors_of_an_evaluation(trained, monkeypatch):
    """Keypoints 5 px off under a 2 px standard deviation: r^T Sigma^-1 r = 25 / 4 for each of them."""
    root, res = trained
    from mvpvnet.data.tod import TODDataset
    ds = TODDataset(root, "mug_0")
    monkeypatch.setattr(E, "dataset_predictor", lambda net, ck, K, mode, priors, device, T_cam_ref=None, **_:
                        _Oracle(ds, 2, keypoint_shift_px=(3.0, 4.0)))
    ck = E.load_checkpoint(res.best_checkpoint)
    ev = E.evaluate_indices(None, ck, ds, [0, 1, 2], mode="parallel", device="cpu", progress=False,
                            image_scale=1.0)
    assert ev.whitened_keypoint_errors.shape == (3 * 2 * 9,)
    np.testing.assert_allclose(ev.whitened_keypoint_errors, 25.0 / 4.0, rtol=1e-3)


class _CropOracle(_Oracle):
    """The ground truth of the ground-truth crop it is shown: masks and keypoints in the crop's pixels."""

    def __init__(self, dataset, views, keypoints_3d, crop):
        from mvpvnet.eval.crops import gt_crops
        super().__init__(dataset, views)
        self.crops = {}
        for s in self.truth.values():
            images, _, offsets = gt_crops(s, keypoints_3d, crop, views)
            self.crops[images[0].tobytes()] = (s, offsets)
        self.crop = crop

    def predict(self, left, right=None):
        s, offsets = self.crops[np.ascontiguousarray(left).tobytes()]
        W, H = self.crop
        masks = np.stack([m[y0:y0 + H, x0:x0 + W] for m, (x0, y0) in zip([s.mask_left, s.mask_right], offsets)])
        kp = np.stack([k - (x0, y0) for k, (x0, y0) in zip([s.keypoints_left, s.keypoints_right], offsets)])
        cov = np.tile(4.0 * np.eye(2), kp.shape[:2] + (1, 1))
        return SimpleNamespace(R=s.R, t=s.t, valid=True, keypoints_px=kp, masks=masks, keypoint_cov_px2=cov)


def test_ground_truth_crop_scores_in_the_whole_image(trained, tmp_path, monkeypatch):
    """The oracle protocol: an oracle of the crops scores exactly (masks and keypoints put back where the crop
    was cut), its labels say so, and the predictor gets the crop's intrinsics and size."""
    root, res = trained
    from mvpvnet.data.tod import TODDataset
    ds = TODDataset(root, "mug_0")
    seen = []

    def oracle(net, ck_, K, mode, priors, device, T_cam_ref=None, image_size=None, **_):
        seen.append((np.asarray(K).shape, image_size))
        return _CropOracle(ds, 2, ck_["keypoints_3d"], (64, 48))

    monkeypatch.setattr(E, "dataset_predictor", oracle)
    rep = E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "c", overlays=0, progress=False,
                                dataset=ds, modes=["parallel"], crop="64x48")
    a = rep.summaries["parallel"]["average"]
    assert a["mask_ap70_left"] == 1.0 and a["mask_ap70_right"] == 1.0 and a["mae_m"] == pytest.approx(0.0, abs=1e-9)
    assert a["kp_px_median_left"] == pytest.approx(0.0, abs=1e-3) and a["kp_px_p90_right"] == pytest.approx(0.0, abs=1e-3)
    assert rep.labels["parallel"].endswith("(GT crop 64x48, oracle)")
    assert seen and all(shape == (2, 3, 3) and size == (64, 48) for shape, size in seen)
    with pytest.raises(ValueError, match="crop: 4000x48 px is larger than"):
        E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / "d", overlays=0, progress=False,
                              dataset=ds, modes=["parallel"], crop="4000x48")


def test_ground_truth_crop_of_the_whole_image_is_the_whole_image(trained, tmp_path):
    """A real (2-step) network: the crop the size of the image evaluates as no crop does."""
    root, res = trained
    from mvpvnet.data.tod import TODDataset
    s = TODDataset(root, "mug_0")[0]
    h, w = s.left.shape[:2]
    a, b = (E.evaluate_checkpoint(res.best_checkpoint, root, out_dir=tmp_path / n, overlays=0, progress=False,
                                  modes=["mono"], crop=c).summaries["mono"]["average"]
            for n, c in (("whole", None), ("crop", f"{w}x{h}")))
    for key in ("n", "n_failed", "mask_ap70_left", "p2d", "mae_m", "kp_px_median_left"):
        assert a[key] == b[key] or a[key] == pytest.approx(b[key]), key
