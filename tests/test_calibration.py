"""The keypoint covariance scale: r^T Sigma^-1 r against chi-square(2), and its use by Predictor."""
import numpy as np
import pytest

from mvpvnet.eval.calibration import MEDIAN_CHI2_2, whitened_keypoint_errors


def _covs(rng, n):
    s = rng.uniform(0.5, 3.0, (n, 2))
    a = rng.uniform(0, np.pi, n)
    U = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2)
    return U @ (s[..., :, None] ** 2 * np.swapaxes(U, -1, -2))


@pytest.mark.parametrize("true_scale", [1.0, 4.0, 25.0])
def test_scale_of_errors_drawn_from_scaled_covariances(true_scale):
    rng = np.random.default_rng(int(true_scale))
    cov = _covs(rng, 20000).reshape(2000, 10, 2, 2)
    truth = rng.uniform(0, 300, (2000, 10, 2))
    noise = (np.linalg.cholesky(true_scale * cov) @ rng.normal(size=(2000, 10, 2, 1)))[..., 0]
    d2 = whitened_keypoint_errors(truth + noise, cov, truth)
    assert d2.shape == (20000,)
    assert np.median(d2) / MEDIAN_CHI2_2 == pytest.approx(true_scale, rel=0.05)
    # the naive twin: one keypoint at a time
    for j in range(5):
        r = noise.reshape(-1, 2)[j]
        assert d2[j] == pytest.approx(float(r @ np.linalg.inv(cov.reshape(-1, 2, 2)[j]) @ r), rel=1e-9)


def test_unusable_keypoints_are_left_out():
    cov = np.tile(np.eye(2), (3, 1, 1))
    pred = np.array([[1.0, 0.0], [np.nan, 0.0], [0.0, 2.0]])
    d2 = whitened_keypoint_errors(pred, cov, np.zeros((3, 2)), valid=[True, True, False])
    np.testing.assert_allclose(d2, [1.0])
    with pytest.raises(ValueError, match="cov_px2"):
        whitened_keypoint_errors(pred, cov[:, :1], np.zeros((3, 2)))


def test_predictor_scales_covariances_and_keeps_the_pose():
    from test_predictor import BASELINE, KP3, K, LEFT, RIGHT, IdealNet
    from mvpvnet.predict.predictor import Predictor
    a = Predictor(IdealNet(1), KP3, K, BASELINE, mode="parallel").predict(LEFT, RIGHT)
    b = Predictor(IdealNet(1), KP3, K, BASELINE, mode="parallel", keypoint_cov_scale=9.0).predict(LEFT, RIGHT)
    np.testing.assert_allclose(b.keypoint_cov_px2, 9.0 * a.keypoint_cov_px2)
    np.testing.assert_allclose(b.t, a.t, atol=1e-9)
    np.testing.assert_allclose(b.pose_cov, 9.0 * a.pose_cov, rtol=1e-6)
    with pytest.raises(ValueError, match="keypoint_cov_scale"):
        Predictor(IdealNet(1), KP3, K, BASELINE, mode="parallel", keypoint_cov_scale=0.0)
