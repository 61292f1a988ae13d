"""Frame confidence, the validity gate and the pose covariance calibration (mvpvnet.predict.confidence,
mvpvnet.eval.calibration, mvpvnet-calibrate): fits against known truths, the rule in the Predictor, the CLI."""
import math
import shutil

import numpy as np
import pytest

from cli_checks import assert_one_line_2
from mvpvnet.eval.calibration import auroc, coverage, reliability
from mvpvnet.predict.confidence import (CHI2_6, FEATURES, FrameCalibration, choose_min_confidence, fit_cov_scale,
                                        fit_frame_calibration, fit_logistic, logistic)


def test_fit_logistic_recovers_known_weights():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40000, 3)) * [1.0, 2.0, 0.5] + [0.0, 1.0, -3.0]
    true_w, true_b = np.array([1.5, -0.5, 0.0]), 0.3
    y = rng.random(len(X)) < logistic(true_b + X @ true_w)
    mean, std, w, b = fit_logistic(X, y, l2=0.0)
    # the fit works on standardised features: back to the raw ones
    raw_w = w / std
    raw_b = b - float(np.sum(raw_w * mean))
    assert np.allclose(raw_w, true_w, atol=0.06), raw_w
    assert abs(raw_b - true_b) < 0.1, raw_b


def test_fit_logistic_nan_features_count_as_the_mean():
    X = np.array([[0.0, 1.0], [1.0, np.nan], [2.0, 3.0], [3.0, 5.0]])
    mean, std, w, b = fit_logistic(X, np.array([0, 0, 1, 1], bool), l2=1.0)
    assert np.isfinite(w).all() and math.isfinite(b)
    assert mean[1] == pytest.approx(3.0)


def test_cov_scale_recovers_a_known_scale():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    C = A @ A.T + 6 * np.eye(6)
    true_scale = 7.3
    e = rng.multivariate_normal(np.zeros(6), true_scale * C, size=20000)
    d2 = np.einsum("ni,ij,nj->n", e, np.linalg.inv(C), e)
    s = fit_cov_scale(d2)
    assert s == pytest.approx(true_scale, rel=0.05)
    cov = coverage(d2 / s)
    assert cov["in50"] == pytest.approx(0.5, abs=0.02) and cov["in95"] == pytest.approx(0.95, abs=0.01)
    assert coverage(d2)["k"] == pytest.approx(math.sqrt(true_scale), rel=0.05)


def test_cov_scale_shares_the_miss_of_heavy_tailed_errors():
    # a mixture of tight and loose errors: no one factor gives both quantiles; the fit lands both
    # coverages inside their tolerances where the geometric mean of the two asks does not
    rng = np.random.default_rng(3)
    d2 = rng.chisquare(6, 4000) * np.where(rng.random(4000) < 0.85, 1.0, 3.0)
    s = fit_cov_scale(d2)
    cov = coverage(d2 / s)
    assert abs(cov["in50"] - 0.5) <= 0.10 and abs(cov["in95"] - 0.95) <= 0.04, cov
    asks = [np.quantile(d2, q) / CHI2_6[q] for q in (0.5, 0.95)]
    assert min(asks) < s < max(asks)
    geometric = coverage(d2 / math.sqrt(asks[0] * asks[1]))
    assert max(abs(geometric["in50"] - 0.5) / 0.10, abs(geometric["in95"] - 0.95) / 0.04) > \
        max(abs(cov["in50"] - 0.5) / 0.10, abs(cov["in95"] - 0.95) / 0.04)


def test_chi2_quantiles():
    # chi-square(6) has a closed-form CDF
    for q, x in CHI2_6.items():
        cdf = 1 - math.exp(-x / 2) * (1 + x / 2 + (x / 2) ** 2 / 2)
        assert cdf == pytest.approx(q, abs=1e-9)


def test_auroc_against_pair_count():
    rng = np.random.default_rng(2)
    score = np.round(rng.random(200), 1)  # ties
    label = rng.random(200) < 0.4
    pos, neg = score[label], score[~label]
    slow = np.mean([1.0 if p > n else 0.5 if p == n else 0.0 for p in pos for n in neg])
    assert auroc(score, label) == pytest.approx(slow)
    assert auroc(score, np.ones(200, bool)) != auroc(score, np.ones(200, bool))  # NaN: one class


def test_reliability_bins():
    c = np.array([0.05, 0.1, 0.5, 0.55, 0.95, 1.0])
    y = np.array([0, 0, 1, 0, 1, 1], bool)
    bins = reliability(c, y, bins=5)
    assert [(b[2], b[4]) for b in bins] == [(2, 0.0), (2, 0.5), (2, 1.0)]


def test_choose_min_confidence():
    c = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95])
    e = np.array([0.30, 0.01, 0.06, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
    # 0.30 m off at 0.1 and 0.06 m at 0.3: the least threshold without them is 0.4
    assert choose_min_confidence(c, e, keep_right=0.5) == pytest.approx(0.4)
    # keeping 9 in 10 of the right poses (8 of them) caps the threshold at the second-lowest right one
    assert choose_min_confidence(c, e, keep_right=0.9) == pytest.approx(0.2)
    assert choose_min_confidence(c, np.full(10, 0.01)) == 0.0


def _synthetic_calibration(seed=3, n=400):
    """Frames whose first feature (the outline IoU) says how far off the pose is."""
    rng = np.random.default_rng(seed)
    iou = rng.uniform(0.3, 0.95, n)
    err = np.exp(rng.normal(np.log(0.2) - 6.0 * (iou - 0.3), 0.3))
    X = np.full((n, len(FEATURES)), np.nan)
    X[:, 0] = iou
    X[:, 5] = 2.0
    d2 = rng.chisquare(6, n) * 4.0
    return X, err, d2, np.full(n, 2)


def test_fit_frame_calibration_orders_and_gates():
    X, err, d2, nv = _synthetic_calibration()
    cal = fit_frame_calibration(X, err, d2, nv)
    conf = cal.confidence(X)
    assert auroc(conf, err < 0.02) > 0.9
    assert cal.cov_scale(2) == pytest.approx(4.0, rel=0.2) and cal.cov_scale(1) == cal.pose_cov_scale["all"]
    # fresh frames of the same kind: the gate leaves few > 5 cm poses valid and keeps most right ones
    Xt, et, _, _ = _synthetic_calibration(seed=4)
    kept = cal.plausibility(Xt) >= cal.min_plausibility
    assert np.mean(et[kept] > 0.05) < 0.05
    assert np.mean(kept[et < 0.02]) > 0.8


def test_calibration_dict_round_trip_and_refusals():
    X, err, d2, nv = _synthetic_calibration()
    cal = fit_frame_calibration(X, err, d2, nv)
    back = FrameCalibration.from_dict(cal.to_dict())
    assert np.allclose(back.confidence(X), cal.confidence(X))
    assert back.min_plausibility == cal.min_plausibility and back.pose_cov_scale == cal.pose_cov_scale
    bad = dict(cal.to_dict(), std=[0.0] * len(FEATURES))
    with pytest.raises(ValueError, match="calibration: std"):
        FrameCalibration.from_dict(bad)
    with pytest.raises(ValueError, match="min_plausibility"):
        FrameCalibration.from_dict(dict(cal.to_dict(), min_plausibility="high"))
    with pytest.raises(ValueError, match="features"):
        FrameCalibration.from_dict(dict(cal.to_dict(), features=["a"]))
    with pytest.raises(ValueError, match="missing field"):
        FrameCalibration.from_dict({"features": list(FEATURES)})
    with pytest.raises(ValueError, match="right"):
        fit_frame_calibration(X, np.full(len(X), 0.001), d2, nv)


# ------------------------------------------------------------------------------------ the Predictor
def _gate(min_plausibility: float, scale: float = 3.0) -> dict:
    F = len(FEATURES)
    return FrameCalibration(FEATURES, np.zeros(F), np.ones(F), np.zeros(F), 0.0, np.zeros(F), 0.0,
                            min_plausibility, {"all": scale}).to_dict()


def test_predictor_applies_the_calibration(trained_run):
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.predict.predictor import Predictor
    ckpt, root = trained_run
    ds = TODDataset(root, "bottle_0", textures=[1, 2])
    # whole images: a refused pose is predicted again on them, which is then the pose kept for inspection
    whole = dict(mode="parallel", locator=None, epipolar_windows=False)
    plain = Predictor.from_checkpoint(ckpt, **whole)
    assert plain.calibration is None
    passing = Predictor.from_checkpoint(ckpt, calibration=_gate(0.0, scale=3.0), **whole)
    refusing = Predictor.from_checkpoint(ckpt, calibration=_gate(0.99), **whole)
    n_valid = 0
    for i in range(len(ds)):
        s = ds[i]
        a, b, c = (p.predict(s.left, s.right) for p in (plain, passing, refusing))
        assert a.confidence is None
        assert b.valid == a.valid and not c.valid
        if a.valid:
            n_valid += 1
            assert b.confidence == pytest.approx(0.5)  # zero weights: the logistic of 0
            assert np.allclose(b.pose_cov, 3.0 * a.pose_cov)
            assert "plausibility" in c.error and c.confidence == 0.0
            assert np.allclose(c.R, a.R)  # the refused pose is kept for inspection
        else:
            assert b.confidence == 0.0
    assert n_valid > 0


def test_garbage_is_never_valid_with_a_calibration(trained_run):
    from mvpvnet.predict.predictor import Predictor
    ckpt, _ = trained_run
    p = Predictor.from_checkpoint(ckpt, mode="parallel", calibration=_gate(0.0))
    W, H = p.image_size
    rng = np.random.default_rng(0)
    for img in (np.zeros((H, W, 3), np.uint8), rng.integers(0, 256, (H, W, 3), dtype=np.uint8)):
        q = p.predict(img, img)
        assert not q.valid and q.confidence == 0.0


# ------------------------------------------------------------------------------------ mvpvnet-calibrate
def test_calibrate_cli_end_to_end(trained_run, tmp_path, capsys):
    from mvpvnet.checkpoint import load
    from mvpvnet.cli.calibrate import main
    from mvpvnet.predict.predictor import Predictor
    ckpt, root = trained_run
    # the network's own frames under another root (its seen textures give right poses, texture 0 wrong ones)
    calib = tmp_path / "calib"
    shutil.copytree(root, calib)
    out = tmp_path / "calibrated.pt"
    assert main(["--checkpoint", str(ckpt), "--data", str(calib), "--out", str(out), "--mode", "parallel"]) == 0
    assert "parallel" in capsys.readouterr().out
    ck = load(out)
    assert set(ck["calibration"]) == {"parallel"}
    assert FrameCalibration.from_dict(ck["calibration"]["parallel"]).frames > 0
    assert load(ckpt).get("calibration") is None  # the given checkpoint is untouched
    p = Predictor.from_checkpoint(out, mode="parallel")
    assert p.calibration is not None and Predictor.from_checkpoint(out, mode="mono").calibration is None
    # an existing --out is not replaced without --overwrite
    assert_one_line_2(capsys, main(["--checkpoint", str(ckpt), "--data", str(calib), "--out", str(out)]),
                      "--out", "exists")


def test_calibrate_refuses_the_training_data(trained_run, tmp_path, capsys):
    from mvpvnet.cli.calibrate import main
    ckpt, root = trained_run
    rc = main(["--checkpoint", str(ckpt), "--data", str(root), "--out", str(tmp_path / "c.pt")])
    assert_one_line_2(capsys, rc, "--data", "training data")
    assert not (tmp_path / "c.pt").exists()
