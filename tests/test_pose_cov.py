"""PnPResult.cov: the Gauss-Newton pose covariance, checked against an independent finite-difference
reference and for calibration (the squared Mahalanobis pose error follows chi-square with 6 dof)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from mvpvnet.geometry import project
from mvpvnet.pnp.api import solve_multiview_pnp, solve_pnp, solve_stereo_pnp, solve_stereo_pnp_batch, stereo_rig

# TOD-like problems at 640 x 360: 9 keypoints of a ~10 cm object 0.5-1 m away, baseline 0.12 m
K = np.array([[337.8, 0.0, 320.0], [0.0, 337.8, 180.0], [0.0, 0.0, 1.0]])
BASELINE = 0.12
N_KP = 9


def _covariances(rng, shape):
    """Random anisotropic 2x2 covariances, standard deviations 0.5-3 px along random axes."""
    s = rng.uniform(0.5, 3.0, shape + (2,))
    a = rng.uniform(0, np.pi, shape)
    c, si = np.cos(a), np.sin(a)
    U = np.stack([np.stack([c, -si], -1), np.stack([si, c], -1)], -2)
    return U @ (s[..., :, None] ** 2 * np.swapaxes(U, -1, -2))


def _problems(rng, B):
    X = rng.uniform(-0.05, 0.05, (B, N_KP, 3))
    R = Rotation.random(B, random_state=rng).as_matrix()
    z = rng.uniform(0.5, 1.0, B)
    t = np.stack([rng.uniform(-0.1, 0.1, B) * z, rng.uniform(-0.05, 0.05, B) * z, z], 1)
    return X, R, t


def _noisy(rng, uv, cov):
    L = np.linalg.cholesky(cov)
    return uv + (L @ rng.normal(size=uv.shape + (1,)))[..., 0]


def _mahalanobis2(R_est, t_est, R, t, C):
    e = np.concatenate([Rotation.from_matrix(R_est @ np.swapaxes(R, -1, -2)).as_rotvec(), t_est - t], -1)
    return np.einsum("bi,bij,bj->b", e, np.linalg.inv(C), e)


def _coverage(d2):
    return (float(np.mean(d2 <= chi2.ppf(0.95, 6))), float(np.mean(d2 <= chi2.ppf(0.50, 6))))


def test_stereo_pose_covariance_is_calibrated():
    rng = np.random.default_rng(13)
    B = 3000
    X, R, t = _problems(rng, B)
    uv_l = np.stack([project(X[b], K, R[b], t[b]) for b in range(B)])
    uv_r = np.stack([project(X[b], K, R[b], t[b] + [-BASELINE, 0, 0]) for b in range(B)])
    cl, cr = _covariances(rng, (B, N_KP)), _covariances(rng, (B, N_KP))
    res = solve_stereo_pnp_batch(X, _noisy(rng, uv_l, cl), _noisy(rng, uv_r, cr), K, np.full(B, BASELINE), cl, cr,
                                 reject_ratio=np.inf)
    assert (res.error == "").all() and res.converged.all()
    assert res.cov.shape == (B, 6, 6) and np.isfinite(res.cov).all()
    assert np.all(np.linalg.eigvalsh(res.cov) > 0)
    p95, p50 = _coverage(_mahalanobis2(res.R, res.t, R, t, res.cov))
    assert 0.93 <= p95 <= 0.97, p95
    assert 0.47 <= p50 <= 0.53, p50


def test_mono_pose_covariance_is_calibrated():
    rng = np.random.default_rng(14)
    B = 3000
    X, R, t = _problems(rng, B)
    Rs, ts, Cs = np.empty((B, 3, 3)), np.empty((B, 3)), np.empty((B, 6, 6))
    for b in range(B):
        c = _covariances(rng, (N_KP,))
        uv = _noisy(rng, project(X[b], K, R[b], t[b]), c)
        r = solve_pnp(X[b], uv, K, c)
        assert r.converged
        Rs[b], ts[b], Cs[b] = r.R, r.t, r.cov
    p95, p50 = _coverage(_mahalanobis2(Rs, ts, R, t, Cs))
    assert 0.93 <= p95 <= 0.97, p95
    assert 0.47 <= p50 <= 0.53, p50


def _reference_cov(X, pts, Ks, Ts, covs, R, t, weighted=True):
    """Finite-difference Jacobian of the pixel residuals in e = (left rotation, translation) at (R, t),
    then (J^T W J)^-1 with W = Sigma^-1 (weighted) or the sandwich of the unweighted estimator."""
    def residuals(e):
        Re = Rotation.from_rotvec(e[:3]).as_matrix() @ R
        te = t + e[3:]
        out = []
        for uv, Kv, T in zip(pts, Ks, Ts):
            out.append(project(X, Kv, T[:3, :3] @ Re, T[:3, :3] @ te + T[:3, 3]) - uv)
        return np.concatenate(out).reshape(-1)

    h = 1e-6
    J = np.stack([(residuals(h * np.eye(6)[j]) - residuals(-h * np.eye(6)[j])) / (2 * h) for j in range(6)], 1)
    S = np.zeros((J.shape[0], J.shape[0]))
    for k, c in enumerate(np.concatenate(covs)):
        S[2 * k:2 * k + 2, 2 * k:2 * k + 2] = c
    if weighted:
        return np.linalg.inv(J.T @ np.linalg.inv(S) @ J)
    A = np.linalg.inv(J.T @ J)
    return A @ J.T @ S @ J @ A


@pytest.mark.parametrize("weighting", ["mahalanobis", "none", "inverse_cov"])
def test_cov_matches_finite_difference_reference(weighting):
    rng = np.random.default_rng(7)
    X, R, t = _problems(rng, 1)
    X, R, t = X[0], R[0], t[0]
    Ts = list(stereo_rig(BASELINE)) + [np.array([[0.98, 0, 0.2, -0.1], [0, 1, 0, 0.05], [-0.2, 0, 0.98, 0.02],
                                                 [0, 0, 0, 1.0]])]
    Ts[2][:3, :3] = Rotation.from_rotvec([0, 0.2, 0.05]).as_matrix()
    Ks = [K, K, K * [[1.1], [1.1], [1]]]
    covs = [_covariances(rng, (N_KP,)) for _ in Ts]
    pts = [_noisy(rng, project(X, Kv, T[:3, :3] @ R, T[:3, :3] @ t + T[:3, 3]), c) for Kv, T, c in zip(Ks, Ts, covs)]
    res = solve_multiview_pnp(X, pts, Ks, Ts, covs, weighting=weighting, reject_ratio=np.inf)
    assert res.converged
    if weighting == "inverse_cov":  # the residual Sigma^-1 r: a weighted estimator with weights Sigma^-2
        Wc = [np.linalg.inv(c) @ np.linalg.inv(c) for c in covs]
        ref = _sandwich(X, pts, Ks, Ts, covs, Wc, res.R, res.t)
    else:
        ref = _reference_cov(X, pts, Ks, Ts, covs, res.R, res.t, weighted=weighting == "mahalanobis")
    np.testing.assert_allclose(res.cov, ref, rtol=1e-5, atol=1e-12 * np.abs(ref).max())


def _sandwich(X, pts, Ks, Ts, covs, Ws, R, t):
    """(J^T W J)^-1 J^T W S W J (J^T W J)^-1 for per-keypoint 2x2 weights W and covariances S."""
    def residuals(e):
        Re = Rotation.from_rotvec(e[:3]).as_matrix() @ R
        return np.concatenate([project(X, Kv, T[:3, :3] @ Re, T[:3, :3] @ (t + e[3:]) + T[:3, 3]) - uv
                               for uv, Kv, T in zip(pts, Ks, Ts)]).reshape(-1)

    h = 1e-6
    J = np.stack([(residuals(h * np.eye(6)[j]) - residuals(-h * np.eye(6)[j])) / (2 * h) for j in range(6)], 1)
    n = J.shape[0]
    W, S = np.zeros((n, n)), np.zeros((n, n))
    for k, (w, c) in enumerate(zip(np.concatenate(Ws), np.concatenate(covs))):
        W[2 * k:2 * k + 2, 2 * k:2 * k + 2] = w
        S[2 * k:2 * k + 2, 2 * k:2 * k + 2] = c
    A = np.linalg.inv(J.T @ W @ J)
    return A @ J.T @ W @ S @ W @ J @ A


def test_cov_is_nan_where_it_has_no_meaning():
    rng = np.random.default_rng(3)
    X, R, t = _problems(rng, 1)
    X, R, t = X[0], R[0], t[0]
    uv_l = project(X, K, R, t)
    uv_r = project(X, K, R, t + [-BASELINE, 0, 0])
    c = _covariances(rng, (N_KP,))
    assert np.isfinite(solve_stereo_pnp(X, uv_l, uv_r, K, BASELINE, c, c).cov).all()
    assert np.isnan(solve_stereo_pnp(X, uv_l, uv_r, K, BASELINE).cov).all()  # no covariances
    assert np.isnan(solve_stereo_pnp(X, uv_l, uv_r, K, BASELINE, c, c, loss="huber").cov).all()
    assert np.isnan(solve_stereo_pnp(X, uv_l, uv_r, K, BASELINE, c, c, max_iterations=1,
                                     initial_pose=(np.eye(3), t + 0.05)).cov).all()  # not converged
    # a rejected view does not enter the covariance: it equals the left view's alone
    big = c * 100
    s = solve_stereo_pnp(X, uv_l, uv_r, K, BASELINE, c, big)
    assert list(s.views_used) == [True, False]
    np.testing.assert_allclose(s.cov, solve_pnp(X, uv_l, K, c).cov, rtol=1e-6)
    # the batch gives the single solve's covariance, NaN rows for bad problems
    b = solve_stereo_pnp_batch(X, np.stack([uv_l, uv_l]), np.stack([uv_r, uv_r]), K, np.array([BASELINE, -1.0]),
                               np.stack([c, c]), np.stack([c, c]))
    np.testing.assert_allclose(b.cov[0], solve_stereo_pnp(X, uv_l, uv_r, K, BASELINE, c, c).cov, rtol=1e-12)
    assert b.error[1] and np.isnan(b.cov[1]).all()
