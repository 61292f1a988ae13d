"""Tests of the Ceres multi-view PnP solver against ground truth and an independent scipy reference."""
import inspect
import math
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import mvpvnet
from mvpvnet.pnp.api import epnp, solve_multiview_pnp, solve_pnp, solve_stereo_pnp, solve_stereo_pnp_batch, stereo_rig

K = np.array([[675.6, 0.0, 640.0], [0.0, 675.6, 360.0], [0.0, 0.0, 1.0]])
BASELINE = 0.12


def random_cov(rng, n, sigma_lo=0.5, sigma_hi=3.0):
    """(n, 2, 2) anisotropic covariances, px^2."""
    a = rng.uniform(0, np.pi, n)
    Q = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2)
    s = rng.uniform(sigma_lo, sigma_hi, (n, 2))
    return Q @ (s[..., None] ** 2 * np.eye(2)) @ np.swapaxes(Q, -1, -2)


def project_view(X, R, t, T, Kv=K):
    x = X @ R.T + t
    x = x @ T[:3, :3].T + T[:3, 3]
    uvw = x @ Kv.T
    return uvw[:, :2] / uvw[:, 2:]


def make_problem(rng, rig, n=9, noise=1.0, sigma_scale=None):
    """Random TOD-like problem. rig: list of V (4,4). Returns X, R, t, points, covs."""
    X = rng.uniform(-0.08, 0.08, (n, 3))
    X[-1] = 0.0  # the centre keypoint sits at the model origin
    R = Rotation.random(random_state=rng).as_matrix()
    t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.45, 1.0)])
    pts, covs = [], []
    for v, T in enumerate(rig):
        c = random_cov(rng, n)
        if sigma_scale is not None:
            c = c * sigma_scale[v] ** 2
        e = np.einsum("nij,nj->ni", np.linalg.cholesky(c), rng.standard_normal((n, 2)))
        pts.append(project_view(X, R, t, T) + noise * e)
        covs.append(c)
    return X, R, t, pts, covs


def rot_err_deg(Ra, Rb):
    # |Ra - Rb|_F = 2 sqrt(2) sin(angle / 2): accurate near zero, unlike acos of the trace
    s = np.linalg.norm(Ra - Rb) / (2 * math.sqrt(2))
    return math.degrees(2 * math.asin(min(1.0, s)))


# ----------------------------------------------------------------------------- slow reference
def whitening(cov, weighting):
    """(n,2,2) -> (n,2,2) W with weighted residual W r (independent numpy version)."""
    if cov is None or weighting == "none":
        return None
    inv = np.linalg.inv(cov)
    if weighting == "inverse_cov":
        return inv
    return np.swapaxes(np.linalg.cholesky(inv), -1, -2)  # L^T with L L^T = Sigma^-1


def reference_residuals(x, X, pts, rig, Ws, valid, loss=None, scale=1.0):
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    out = []
    for v, T in enumerate(rig):
        r = project_view(X, R, x[3:], T) - pts[v]
        if Ws[v] is not None:
            r = np.einsum("nij,nj->ni", Ws[v], r)
        r = r[valid[v]]
        if loss is not None:
            s = np.sum(r * r, 1)
            rho = s if loss == "none" else (
                np.where(s <= scale**2, s, 2 * scale * np.sqrt(s) - scale**2) if loss == "huber"
                else scale**2 * np.log1p(s / scale**2))
            f = np.sqrt(np.where(s > 1e-300, rho / np.maximum(s, 1e-300), 1.0))
            r = r * f[:, None]  # |r f|^2 = rho(|r|^2): same objective as a per-keypoint robust loss
        out.append(r.ravel())
    return np.concatenate(out)


def reference_cost(X, pts, rig, covs, weighting, R0, t0, valid=None, loss=None, scale=1.0):
    V = len(rig)
    valid = [np.ones(len(X), bool)] * V if valid is None else valid
    Ws = [whitening(None if covs is None else covs[v], weighting) for v in range(V)]
    x0 = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), t0])
    sol = least_squares(reference_residuals, x0, args=(X, pts, rig, Ws, valid, loss, scale),
                        method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    return sol.cost, sol.x


# ----------------------------------------------------------------------------- exact recovery
RIGS = {
    1: [np.eye(4)],
    2: stereo_rig(BASELINE),
    3: stereo_rig(BASELINE) + [np.array([[0.0, 0.0, -1.0, 0.5], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.7],
                                         [0.0, 0.0, 0.0, 1.0]])],
}


# "triangulate" needs a rectified stereo pair, so it runs on the 2-view rig only.
VIEW_INIT_CASES = [(n, init) for n in (1, 2, 3) for init in ("lowest_variance", "epnp", "triangulate", "given", None)
                   if init != "triangulate" or n == 2]


@pytest.mark.parametrize("n_views,init", VIEW_INIT_CASES)
@pytest.mark.parametrize("weighting", ["mahalanobis", "none", "inverse_cov"])
def test_exact_recovery_without_noise(n_views, init, weighting):
    rng = np.random.default_rng(100 * n_views + len(str(init)))
    rig = RIGS[n_views]
    for _ in range(5):
        X, R, t, pts, covs = make_problem(rng, rig, noise=0.0)
        pose = None
        if init == "given":
            pose = (Rotation.from_rotvec(Rotation.from_matrix(R).as_rotvec() + 0.05).as_matrix(), t + 0.01)
        res = solve_multiview_pnp(X, pts, K, rig, covs, weighting=weighting, init=init, initial_pose=pose)
        assert res.converged
        assert rot_err_deg(res.R, R) < 1e-7
        np.testing.assert_allclose(res.t, t, atol=1e-9)
        assert res.cost < 1e-12
        assert np.all(res.rms_px < 1e-6)
        assert res.views_used.all()
        expected = init or "lowest_variance"
        assert res.init == expected


def test_third_view_sees_the_object():
    # sanity check of the 3-view rig used above: the object is in front of every camera
    rng = np.random.default_rng(3)
    X, R, t, pts, covs = make_problem(rng, RIGS[3], noise=0.0)
    for T in RIGS[3]:
        z = (X @ R.T + t) @ T[:3, :3].T + T[:3, 3]
        assert np.all(z[:, 2] > 0.1)


def assert_same_result(a, b):
    for name, x, y in zip(a._fields, a, b):
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_mono_and_stereo_wrappers_equal_multiview():
    # One path for every number of views: the wrappers' results are the multi-view solver's, bit for bit.
    rng = np.random.default_rng(7)
    X, R, t, pts, covs = make_problem(rng, RIGS[2])
    a = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], loss="huber")
    b = solve_multiview_pnp(X, pts, K, stereo_rig(BASELINE), covs, loss="huber")
    assert_same_result(a, b)
    assert_same_result(solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1]),
                       solve_multiview_pnp(X, pts, K, stereo_rig(BASELINE), covs))
    c = solve_pnp(X, pts[0], K, covs[0])
    d = solve_multiview_pnp(X, pts[:1], K, [np.eye(4)], covs[:1])
    assert_same_result(c, d)
    assert c.rms_px.shape == (1,) and a.rms_px.shape == (2,)


def test_options_cross_the_binding_by_name():
    from mvpvnet import _mvpnp
    o = _mvpnp.PnPOptions()
    assert (o.weighting, o.init, o.reject_ratio, o.loss, o.loss_scale_px, o.initial_pose, o.max_iterations) == (
        "mahalanobis", None, 3.0, "none", 2.0, None, 50)
    for f in (solve_pnp, solve_stereo_pnp, solve_multiview_pnp, solve_stereo_pnp_batch):
        params = inspect.signature(f).parameters
        for name in ("weighting", "reject_ratio", "loss", "loss_scale_px", "max_iterations"):
            if name in params:  # solve_pnp has one view, nothing to reject
                assert params[name].kind is inspect.Parameter.KEYWORD_ONLY
                assert params[name].default == getattr(o, name), (f.__name__, name)
    X, R, t, pts, covs = make_problem(np.random.default_rng(8), RIGS[2])
    with pytest.raises(TypeError):
        _mvpnp.PnPOptions("none")  # options are keyword-only
    with pytest.raises(TypeError):
        _mvpnp.solve(X, pts, [K, K], stereo_rig(BASELINE), covs, None, o)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    given = _mvpnp.PnPOptions(weighting="none", init="given", initial_pose=T, max_iterations=7)
    assert given.init == "given" and given.max_iterations == 7
    np.testing.assert_array_equal(given.initial_pose, T)
    assert_same_result(_mvpnp.solve(X, pts, [K, K], stereo_rig(BASELINE), cov=covs, options=given),
                       solve_multiview_pnp(X, pts, K, stereo_rig(BASELINE), covs, weighting="none", init="given",
                                           initial_pose=(R, t), max_iterations=7))


def test_public_names_and_docs():
    assert mvpvnet.solve_stereo_pnp is solve_stereo_pnp
    doc = mvpvnet.solve_stereo_pnp.__doc__
    for word in ("left_cov", "baseline", "px", "PnPResult"):
        assert word in doc
    assert set(mvpvnet.PnPResult._fields) == {"R", "t", "cost", "rms_px", "iterations", "converged",
                                               "views_used", "init", "view_scores", "cov"}


# ----------------------------------------------------------------------------- against the reference
@pytest.mark.parametrize("weighting,n_views", [("mahalanobis", 2), ("none", 2), ("inverse_cov", 2),
                                               ("mahalanobis", 1), ("mahalanobis", 3)])
def test_cost_equals_scipy_reference(weighting, n_views):
    # both start from the truth: the minimum found must be the same
    rng = np.random.default_rng(2024 + n_views + len(weighting))
    rig = RIGS[n_views]
    agree = 0
    for _ in range(100):
        X, R, t, pts, covs = make_problem(rng, rig)
        res = solve_multiview_pnp(X, pts, K, rig, covs, weighting=weighting, reject_ratio=math.inf,
                                  initial_pose=(R, t))
        ref, _ = reference_cost(X, pts, rig, covs, weighting, R, t)
        agree += res.converged and abs(res.cost - ref) <= 1e-6 * ref
    assert agree >= 99


@pytest.mark.parametrize("init,n_views,need", [(None, 2, 99), ("epnp", 2, 99), ("triangulate", 2, 99),
                                               (None, 1, 97), ("epnp", 1, 99), (None, 3, 99)])
def test_default_inits_reach_the_reference_minimum(init, n_views, need):
    rng = np.random.default_rng(77 + n_views)
    rig = RIGS[n_views]
    agree = 0
    for _ in range(100):
        X, R, t, pts, covs = make_problem(rng, rig)
        res = solve_multiview_pnp(X, pts, K, rig, covs, init=init, reject_ratio=math.inf)
        ref, _ = reference_cost(X, pts, rig, covs, "mahalanobis", R, t)
        agree += res.converged and abs(res.cost - ref) <= 1e-6 * ref
    assert agree >= need


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_cost_equals_reference(loss):
    rng = np.random.default_rng(11)
    agree = 0
    for _ in range(50):
        X, R, t, pts, covs = make_problem(rng, RIGS[2])
        pts[0][2] += 25.0  # an outlier
        res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], loss=loss, loss_scale_px=2.0,
                               reject_ratio=math.inf, initial_pose=(R, t))
        ref, _ = reference_cost(X, pts, RIGS[2], covs, "mahalanobis", R, t, loss=loss, scale=2.0)
        agree += res.converged and abs(res.cost - ref) <= 1e-6 * ref
    assert agree >= 49


@pytest.mark.parametrize("loss,weighting,n_views", [("huber", "mahalanobis", 2), ("huber", "none", 3),
                                                    ("huber", "mahalanobis", 3), ("cauchy", "mahalanobis", 2),
                                                    ("cauchy", "none", 3), ("cauchy", "inverse_cov", 1)])
def test_robust_with_outliers_reaches_the_reference(loss, weighting, n_views):
    # two outliers per view. With Huber and 2 or 3 views the solver's own initialisation must reach
    # the reference minimum; Cauchy (not convex in the residuals) and a single view (2 of 9
    # keypoints 30 px off) have other local minima near a start that bad, so there both start
    # from the truth. (A single view, or weighting="inverse_cov", is often too flat for 50 steps.)
    rng = np.random.default_rng(31 + n_views)
    rig = RIGS[n_views]
    agree = 0
    for _ in range(100):
        X, R, t, pts, covs = make_problem(rng, rig)
        for v in range(n_views):
            pts[v][rng.choice(9, 2, replace=False)] += rng.uniform(-30.0, 30.0, (2, 2))
        res = solve_multiview_pnp(X, pts, K, rig, covs, weighting=weighting, loss=loss, loss_scale_px=2.0,
                                  reject_ratio=math.inf,
                                  initial_pose=(R, t) if loss == "cauchy" else None)
        ref, _ = reference_cost(X, pts, rig, covs, weighting, R, t, loss=loss, scale=2.0)
        agree += res.converged and abs(res.cost - ref) <= 1e-6 * ref
    assert agree >= 98


def test_valid_mask_equals_dropping_points():
    rng = np.random.default_rng(5)
    X, R, t, pts, covs = make_problem(rng, RIGS[2], n=12)
    lv = np.ones(12, bool)
    lv[[1, 4]] = False
    rv = np.ones(12, bool)
    rv[7] = False
    left = pts[0].copy()
    left[1] = np.nan  # an invalid keypoint may hold anything
    lcov = covs[0].copy()
    lcov[4] = np.nan
    res = solve_stereo_pnp(X, left, pts[1], K, BASELINE, lcov, covs[1], left_valid=lv, right_valid=rv,
                           reject_ratio=math.inf)
    ref, _ = reference_cost(X, pts, RIGS[2], covs, "mahalanobis", R, t, valid=[lv, rv])
    assert res.converged
    assert abs(res.cost - ref) <= 1e-6 * ref


# ----------------------------------------------------------------------------- weighting and rejection
def test_weighted_beats_unweighted_with_one_noisy_view():
    rng = np.random.default_rng(8)
    err_w, err_u = [], []
    for _ in range(60):
        X, R, t, pts, covs = make_problem(rng, RIGS[2], sigma_scale=[1.0, 8.0])
        w = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], reject_ratio=math.inf)
        u = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE)
        err_w.append(np.linalg.norm(w.t - t))
        err_u.append(np.linalg.norm(u.t - t))
    assert np.median(err_w) < 0.7 * np.median(err_u)


@pytest.mark.parametrize("ratio", [3.0, 5.0])
def test_view_rejection_fires_exactly_past_the_ratio(ratio):
    rng = np.random.default_rng(9)
    X, R, t, pts, _ = make_problem(rng, RIGS[2], noise=0.0)
    n = len(X)
    s_left = 1.3
    left_cov = np.tile(np.eye(2) * s_left, (n, 1, 1))
    for factor, rejected in [(1 + 1e-6, True), (1 - 1e-6, False)]:
        right_cov = np.tile(np.eye(2) * s_left * ratio * factor, (n, 1, 1))
        # only the 4 lowest-variance keypoints count: the others may be far noisier
        right_cov[4:] *= 100.0
        res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, left_cov, right_cov, reject_ratio=ratio)
        assert list(res.views_used) == [True, not rejected]
        # the worst view may also be the left one
        res2 = solve_stereo_pnp(X, pts[1], pts[0], K, BASELINE, right_cov, left_cov, reject_ratio=ratio)
        assert list(res2.views_used) == [not rejected, True]


def test_view_scores_are_the_rejection_scores():
    # independent numpy score: sum of the 4 smallest covariance traces over the valid keypoints
    rng = np.random.default_rng(21)
    for _ in range(20):
        X, R, t, pts, covs = make_problem(rng, RIGS[3], sigma_scale=rng.uniform(0.5, 4.0, 3))
        valid = [rng.uniform(size=9) > 0.2 for _ in range(3)]
        for v in valid:
            v[:4] = True
        res = solve_multiview_pnp(X, pts, K, RIGS[3], covs, valid=valid, reject_ratio=2.0)
        want = np.array([np.sort(np.trace(c[m], axis1=1, axis2=2))[:4].sum() for c, m in zip(covs, valid)])
        np.testing.assert_allclose(res.view_scores, want, rtol=1e-12)
        worst = int(np.argmax(want))
        assert res.views_used[worst] == (want[worst] <= 2.0 * want.min())
        assert res.views_used.sum() >= 2
    # fewer than 4 valid keypoints: the sum scaled to 4; none: inf
    n = len(X)
    lv = np.zeros(n, bool)
    lv[:2] = True
    res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], left_valid=lv)
    tr = np.trace(covs[0][:2], axis1=1, axis2=2)
    np.testing.assert_allclose(res.view_scores[0], tr.sum() * 2.0, rtol=1e-12)
    res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], left_valid=np.zeros(n, bool))
    assert res.view_scores[0] == math.inf and np.isfinite(res.view_scores[1])
    assert np.isnan(solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE).view_scores).all()  # no covariances


def test_rejection_keeps_the_only_solvable_view():
    # left: 3 usable keypoints with a low score; right: all 9, much noisier. The left view cannot be
    # solved alone, so it cannot be the best view and the right one must not be rejected.
    rng = np.random.default_rng(11)
    X, R, t, pts, _ = make_problem(rng, RIGS[2], noise=0.0)
    n = len(X)
    left_valid = np.zeros(n, bool)
    left_valid[:3] = True
    res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, np.tile(np.eye(2), (n, 1, 1)),
                           np.tile(30.0 * np.eye(2), (n, 1, 1)), left_valid=left_valid)
    assert res.converged and res.views_used[1]
    assert rot_err_deg(res.R, R) < 1e-6 and np.linalg.norm(res.t - t) < 1e-9


def test_rejected_view_has_no_weight():
    rng = np.random.default_rng(10)
    X, R, t, pts, covs = make_problem(rng, RIGS[2], sigma_scale=[1.0, 10.0])
    res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1])
    assert list(res.views_used) == [True, False]
    mono = solve_pnp(X, pts[0], K, covs[0])
    np.testing.assert_allclose(res.cost, mono.cost, rtol=1e-9)
    np.testing.assert_allclose(res.t, mono.t, atol=1e-9)
    assert np.isfinite(res.rms_px[1])  # still reported in pixels


def test_not_converged_is_reported():
    rng = np.random.default_rng(12)
    X, R, t, pts, covs = make_problem(rng, RIGS[2])
    far = (Rotation.from_rotvec([0.0, 1.2, 0.0]).as_matrix() @ R, t + np.array([0.05, 0.0, 0.2]))
    res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], initial_pose=far, max_iterations=1)
    assert not res.converged
    assert np.all(np.isfinite(res.R)) and not np.allclose(res.R, np.eye(3))


def test_iteration_count_and_limit_agree():
    # without a robust loss `iterations` counts LM steps tried: a limit of that many steps gives the
    # same converged solve, one step fewer stops at the limit unconverged
    rng = np.random.default_rng(18)
    for _ in range(10):
        X, R, t, pts, covs = make_problem(rng, RIGS[2])
        start = (Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix() @ R, t + np.array([0.01, 0.0, 0.03]))
        full = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], initial_pose=start)
        assert full.converged and full.iterations >= 2
        same = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], initial_pose=start,
                                max_iterations=full.iterations)
        assert same.converged and same.iterations == full.iterations and same.cost == full.cost
        short = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], initial_pose=start,
                                 max_iterations=full.iterations - 1)
        assert not short.converged and short.iterations == full.iterations - 1
        assert short.cost >= full.cost  # the last step tried may be one that was not taken


@pytest.mark.parametrize("loss", ["none", "huber"])
def test_start_behind_the_camera_is_reported(loss):
    rng = np.random.default_rng(19)
    X, R, t, pts, covs = make_problem(rng, RIGS[2])
    res = solve_stereo_pnp(X, pts[0], pts[1], K, BASELINE, covs[0], covs[1], loss=loss,
                           initial_pose=(R, t * np.array([1.0, 1.0, -1.0])))
    assert not res.converged and np.isnan(res.cost)


# ----------------------------------------------------------------------------- EPnP
def test_epnp_agrees_with_opencv():
    # Without noise both are exact. With noise EPnP depends on its control points, i.e. on the signs
    # of the PCA axes each SVD returns, so the two agree in accuracy, not digit for digit.
    rng = np.random.default_rng(13)
    for n in (5, 6, 9, 20):  # with 4 points EPnP (OpenCV's and ours) is unreliable: see p3p4
        for _ in range(10):
            X, R, t, pts, _ = make_problem(rng, RIGS[1], n=n, noise=0.0)
            Re, te = epnp(X, pts[0], K)
            ok, rvec, tvec = cv2.solvePnP(X, pts[0], K, None, flags=cv2.SOLVEPNP_EPNP)
            assert ok
            assert rot_err_deg(Re, cv2.Rodrigues(rvec)[0]) < 1e-7
            np.testing.assert_allclose(te, tvec.ravel(), atol=1e-9)
            assert rot_err_deg(Re, R) < 1e-7
    for n in (9, 20):
        ours, theirs = [], []
        for _ in range(150):
            X, R, t, pts, _ = make_problem(rng, RIGS[1], n=n, noise=1.0)
            Re, te = epnp(X, pts[0], K)
            ok, rvec, tvec = cv2.solvePnP(X, pts[0], K, None, flags=cv2.SOLVEPNP_EPNP)
            ours.append(rot_err_deg(Re, R))
            theirs.append(rot_err_deg(cv2.Rodrigues(rvec)[0], R))
        assert 0.8 < np.median(ours) / np.median(theirs) < 1.25, (n, np.median(ours), np.median(theirs))


def test_p3p4_recovers_the_pose():
    from mvpvnet.pnp.api import p3p4
    rng = np.random.default_rng(21)
    for _ in range(50):
        X, R, t, pts, _ = make_problem(rng, RIGS[1], n=4, noise=0.0)
        Re, te = p3p4(X, pts[0], K)
        assert rot_err_deg(Re, R) < 1e-5
        np.testing.assert_allclose(te, t, atol=1e-7)


# ----------------------------------------------------------------------------- bad input
def _stereo_args():
    rng = np.random.default_rng(14)
    X, R, t, pts, covs = make_problem(rng, RIGS[2])
    return dict(object_points=X, left_points=pts[0], right_points=pts[1], K=K.copy(), baseline=BASELINE,
                left_cov=covs[0], right_cov=covs[1])


def _with(d, key, fn):
    d = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
    d[key] = fn(d[key])
    return d


def _set(a, idx, value):
    a[idx] = value
    return a


BAD_STEREO = [
    ("left_points", lambda a: _set(a, (2, 0), np.nan)),
    ("right_points", lambda a: _set(a, (0, 1), np.inf)),
    ("object_points", lambda a: _set(a, (3, 2), np.nan)),
    ("left_cov", lambda a: _set(a, (1, 0, 1), a[1, 0, 1] + 0.5)),          # not symmetric
    ("right_cov", lambda a: _set(a, 2, np.array([[1.0, 2.0], [2.0, 1.0]]))),  # not positive definite
    ("left_cov", lambda a: _set(a, 0, -np.eye(2))),
    ("right_cov", lambda a: _set(a, (5, 1, 1), np.nan)),
    ("right_points", lambda a: a[:-1]),                                    # shape mismatch
    ("left_cov", lambda a: a[:, :, :1]),
    ("object_points", lambda a: a[:, :2]),
    ("K", lambda a: a[:2]),
    ("K", lambda a: _set(a, (0, 0), -1.0)),
    ("K", lambda a: _set(a, (2, 2), np.nan)),
    ("baseline", lambda b: 0.0),
    ("baseline", lambda b: -0.12),
    ("baseline", lambda b: float("nan")),
    ("right_cov", lambda c: None),                                          # only one side
    ("object_points", lambda a: np.zeros_like(a)),                          # coincident keypoints
    ("object_points", lambda a: np.outer(np.arange(len(a)), [0.01, 0.02, 0.0])),  # collinear
]


@pytest.mark.parametrize("name,change", BAD_STEREO)
def test_bad_stereo_input_raises_naming_the_argument(name, change):
    args = _with(_stereo_args(), name, change)
    with pytest.raises(ValueError, match=rf"^{name}"):
        solve_stereo_pnp(**args)


@pytest.mark.parametrize("kwargs,name", [
    (dict(weighting="mahalanobi"), "weighting"),
    (dict(init="p3p"), "init"),
    (dict(loss="l1"), "loss"),
    (dict(reject_ratio=0.5), "reject_ratio"),
    (dict(loss_scale_px=0.0), "loss_scale_px"),
    (dict(max_iterations=0), "max_iterations"),
    (dict(initial_pose=np.eye(4) * 2), "initial_pose"),
    (dict(initial_pose=np.eye(3)), "initial_pose"),
    (dict(init="epnp", initial_pose=np.eye(4)), "initial_pose"),
    (dict(init="given"), "initial_pose"),
    (dict(left_valid=np.zeros(9, bool), right_valid=np.zeros(9, bool)), "left_points/right_points"),
    (dict(left_valid=np.zeros(8, bool)), "left_valid"),
])
def test_bad_options_raise(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}"):
        solve_stereo_pnp(**_stereo_args(), **kwargs)


def test_bad_mono_and_multiview_input():
    rng = np.random.default_rng(15)
    X, R, t, pts, covs = make_problem(rng, RIGS[3])
    valid = np.zeros(9, bool)
    valid[:3] = True
    with pytest.raises(ValueError, match=r"^points"):
        solve_pnp(X, pts[0], K, valid=valid)  # 3 usable keypoints
    with pytest.raises(ValueError, match=r"^object_points"):
        solve_pnp(X[:3], pts[0][:3], K)
    with pytest.raises(ValueError, match=r"^init"):
        solve_pnp(X, pts[0], K, init="lowest_variance")  # needs covariances
    with pytest.raises(ValueError, match=r"^init"):
        solve_pnp(X, pts[0], K, covs[0], init="triangulate")
    bad = [c.copy() for c in covs]
    bad[1][3] = np.diag([1.0, -1.0])
    with pytest.raises(ValueError, match=r"^cov\[1\]"):
        solve_multiview_pnp(X, pts, K, RIGS[3], bad)
    with pytest.raises(ValueError, match=r"^points\[2\]"):
        solve_multiview_pnp(X, pts[:2] + [pts[2][:5]], K, RIGS[3], covs)
    T = [T.copy() for T in RIGS[3]]
    T[2][:3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"^T_cam_ref\[2\]"):
        solve_multiview_pnp(X, pts, K, T, covs)
    with pytest.raises(ValueError, match=r"^K"):
        solve_multiview_pnp(X, pts, [K, K], RIGS[3], covs)
    with pytest.raises(ValueError, match=r"^init"):  # not a rectified pair
        solve_multiview_pnp(X, pts[::2], K, RIGS[3][::2], covs[::2], init="triangulate")


def test_worst_inputs_do_not_kill_the_interpreter():
    script = textwrap.dedent("""
        import numpy as np
        import mvpvnet
        from mvpvnet.pnp.api import solve_stereo_pnp, solve_pnp, solve_multiview_pnp, solve_stereo_pnp_batch, epnp
        K = np.array([[675.6, 0, 640], [0, 675.6, 360], [0, 0, 1.0]])
        X = np.random.default_rng(0).uniform(-0.1, 0.1, (9, 3))
        uv = np.full((9, 2), 100.0)
        nan = np.full((9, 2), np.nan)
        cases = [
            lambda: solve_stereo_pnp(np.full((9, 3), np.nan), nan, nan, K, 0.12, np.full((9, 2, 2), np.nan), None),
            lambda: solve_stereo_pnp(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), K, 0.12),
            lambda: solve_stereo_pnp(X, uv, uv, np.zeros((3, 3)), 0.12),
            lambda: solve_stereo_pnp(X, uv, uv, K, 1e308, np.zeros((9, 2, 2)), np.zeros((9, 2, 2))),
            lambda: solve_stereo_pnp(X, "abc", uv, K, 0.12),
            lambda: solve_stereo_pnp(X, uv, uv, K, "wide"),
            lambda: solve_stereo_pnp(X, uv, uv, K, 0.12, np.full((9, 2, 2), 1e-300), np.full((9, 2, 2), 1e-300)),
            lambda: solve_pnp(X, uv, K, initial_pose=(np.full((3, 3), np.nan), np.zeros(3))),
            lambda: solve_multiview_pnp(X, [], K, []),
            lambda: solve_multiview_pnp(X, [uv, None], K, [np.eye(4), np.eye(4)]),
            lambda: epnp(X[:3], uv[:3], K),
            lambda: epnp(np.zeros((9, 3)), uv, K),
        ]
        for case in cases:
            try:
                case()
            except ValueError:
                pass
        # behind the camera, crazy values: must return (not converged) or raise, never abort
        for pts in (uv, uv * 1e12, -uv):
            try:
                r = solve_stereo_pnp(X, pts, pts, K, 0.12)
                assert np.all(np.isfinite(r.R)) or not r.converged
            except ValueError:
                pass
        b = solve_stereo_pnp_batch(np.stack([X, X * np.nan]), np.stack([uv, uv]), np.stack([uv, uv]), K, 0.12)
        assert b.error[1].startswith("object_points")
        print("survived")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "survived" in proc.stdout


# ----------------------------------------------------------------------------- batch
@pytest.mark.parametrize("with_cov", [True, False])
def test_batch_equals_loop(with_cov):
    rng = np.random.default_rng(16)
    B = 40
    probs = [make_problem(rng, RIGS[2]) for _ in range(B)]
    X = np.stack([p[0] for p in probs])
    L = np.stack([p[3][0] for p in probs])
    Rr = np.stack([p[3][1] for p in probs])
    CL = np.stack([p[4][0] for p in probs]) if with_cov else None
    CR = np.stack([p[4][1] for p in probs]) if with_cov else None
    L[7, 3] = np.nan  # one bad problem must not stop the others
    base = np.full(B, BASELINE)
    base[11] = -1.0
    out = solve_stereo_pnp_batch(X, L, Rr, K, base, CL, CR, n_threads=2)
    assert out.R.shape == (B, 3, 3) and out.rms_px.shape == (B, 2) and out.error.shape == (B,)
    for b in range(B):
        if b in (7, 11):
            assert out.error[b].startswith("left_points" if b == 7 else "baseline")
            assert not out.converged[b] and np.isnan(out.cost[b])
            continue
        one = solve_stereo_pnp(X[b], L[b], Rr[b], K, base[b], None if CL is None else CL[b],
                               None if CR is None else CR[b])
        assert out.error[b] == ""
        np.testing.assert_allclose(out.R[b], one.R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.t[b], one.t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.cost[b], one.cost, rtol=1e-12)
        np.testing.assert_allclose(out.rms_px[b], one.rms_px, rtol=1e-12)
        assert out.iterations[b] == one.iterations and out.converged[b] == one.converged
        assert list(out.views_used[b]) == list(one.views_used)
        np.testing.assert_array_equal(out.view_scores[b], one.view_scores)


def test_batch_shared_object_points_and_given_pose():
    rng = np.random.default_rng(17)
    X, R, t, pts, covs = make_problem(rng, RIGS[2], noise=0.0)
    B = 5
    out = solve_stereo_pnp_batch(X, np.stack([pts[0]] * B), np.stack([pts[1]] * B), K, BASELINE,
                                 initial_pose=(R, t + 0.01))
    assert (out.error == "").all() and out.converged.all()
    np.testing.assert_allclose(out.t, np.tile(t, (B, 1)), atol=1e-9)
