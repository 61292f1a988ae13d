"""Arguments of the solver and the voting that make no sense are refused naming the argument, never cast
silently, never a crash: the C++ voting kernels as Python reaches them (in a subprocess, where a crash
shows as a signal), the solver's keypoint masks and baseline, start poses and keypoints that leave the
pose undetermined, and the voting options."""
import math
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import mvpvnet
from mvpvnet.pnp.api import solve_multiview_pnp, solve_pnp, solve_stereo_pnp, solve_stereo_pnp_batch, stereo_rig

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
BASELINE = 0.1


def _problem():
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.05, 0.05, (8, 3))
    t = np.array([0.01, -0.02, 0.6])
    x = X + t
    left = (x[:, :2] / x[:, 2:]) * 500.0 + np.array([320.0, 240.0])
    right = left - np.array([500.0 * BASELINE, 0.0]) / x[:, 2:]
    return X, left, right, t


X, LEFT, RIGHT, T_TRUE = _problem()


# ------------------------------------------------------------------ the voting kernels: no crash, one message
KERNEL_SCRIPT = textwrap.dedent("""
    import numpy as np
    from mvpvnet._mvpnp import voting as kv
    B, K, P, N = 1, 2, 6, 5
    rng = np.random.default_rng(0)
    uv = rng.normal(size=(B, 2, P)).astype(np.float32) * 10
    d = rng.normal(size=(B, K, 2, P)).astype(np.float32)
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    usable = np.ones((B, K, P), np.uint8)
    count = np.full(B, P, np.int64)
    r = rng.uniform(size=(B * K, N, 2)).astype(np.float32)
    planes = kv.cone_planes(uv, d, usable, count, tan_half=0.1)
    pts = rng.normal(size=(B * K, 2, N)).astype(np.float32)
    field = rng.normal(size=(B, K, 2, 4, 4)).astype(np.float32)
    mask = np.ones((B, 16), np.uint8)
    keys = rng.uniform(size=16).astype(np.float32)
    weights = np.ones((B * K, N), np.int32)
    nan = float("nan")

    def draw(**kw):
        a = dict(uv=uv, direction=d, usable=usable, count=count, r=r, parallel_sin=1e-3, far_px=1e5)
        a.update(kw)
        return kv.draw_hypotheses(**a)

    def refine(**kw):
        a = dict(uv=uv, direction=d, planes=planes, x=np.zeros((B * K, 2)), iterations=3, threads=1)
        a.update(kw)
        return kv.refine_keypoints(**a)

    def sample(**kw):
        a = dict(mask=mask, keys=keys, max_pixels=8, vector_field=field)
        a.update(kw)
        return kv.sample_pixels(**a)

    CASES = {
        "draw_negative_r": lambda: draw(r=-r),
        "draw_nan_r": lambda: draw(r=np.full_like(r, nan)),
        "draw_huge_r": lambda: draw(r=r * 1e9),
        "draw_no_pixels": lambda: draw(uv=uv[:, :, :0], direction=d[..., :0], usable=usable[..., :0],
                                       count=np.zeros(B, np.int64)),
        "draw_negative_count": lambda: draw(count=np.full(B, -1, np.int64)),
        "draw_nan_parallel_sin": lambda: draw(parallel_sin=nan),
        "draw_string_parallel_sin": lambda: draw(parallel_sin="0.001"),
        "draw_negative_far_px": lambda: draw(far_px=-1.0),
        "draw_nan_far_px": lambda: draw(far_px=nan),
        "draw_float_usable": lambda: draw(usable=np.full((B, K, P), 0.5)),
        "draw_complex_uv": lambda: draw(uv=uv.astype(complex)),
        "cone_nan_tan_half": lambda: kv.cone_planes(uv, d, usable, count, tan_half=nan),
        "cone_negative_tan_half": lambda: kv.cone_planes(uv, d, usable, count, tan_half=-0.1),
        "cone_bool_tan_half": lambda: kv.cone_planes(uv, d, usable, count, tan_half=True),
        "count_negative_threads": lambda: kv.count_inliers(planes, pts, threads=-1),
        "count_huge_threads": lambda: kv.count_inliers(planes, pts, threads=2 ** 40),
        "count_float_threads": lambda: kv.count_inliers(planes, pts, threads=1.5),
        "count_string_points": lambda: kv.count_inliers(planes, pts.astype(str)),
        "refine_huge_iterations": lambda: refine(iterations=10 ** 9),
        "refine_iterations_2e40": lambda: refine(iterations=2 ** 40),
        "refine_nan_x": lambda: refine(x=np.full((B * K, 2), nan)),
        "gather_negative_count": lambda: kv.gather_votes(np.zeros((B, 3), np.int64), np.full(B, -1), field),
        "gather_complex_field": lambda: kv.gather_votes(np.zeros((B, 3), np.int64), np.full(B, 3),
                                                        field.astype(complex)),
        "sample_nan_keys": lambda: sample(keys=np.full(16, nan, np.float32)),
        "sample_huge_max_pixels": lambda: sample(max_pixels=2 ** 40),
        "sample_float_mask": lambda: sample(mask=np.full((B, 16), 0.5)),
        "object_pixels_complex_mask": lambda: kv.count_object_pixels(mask.astype(complex)),
        "distribution_float_weights": lambda: kv.hypothesis_distribution(pts, weights + 0.5, topk=2),
        "distribution_negative_weights": lambda: kv.hypothesis_distribution(pts, -weights, topk=2),
        "distribution_huge_topk": lambda: kv.hypothesis_distribution(pts, weights, topk=2 ** 40),
    }
    for name, call in CASES.items():
        try:
            call()
            print(name, "accepted", sep="\\t", flush=True)
        except ValueError as e:
            print(name, str(e).replace("\\n", " "), sep="\\t", flush=True)
        except Exception as e:
            print(name, type(e).__name__ + ": " + str(e).replace("\\n", " "), sep="\\t", flush=True)
""")

KERNEL_CASES = {
    "draw_negative_r": "r", "draw_nan_r": "r", "draw_huge_r": "r", "draw_no_pixels": "uv",
    "draw_negative_count": "count", "draw_nan_parallel_sin": "parallel_sin", "draw_string_parallel_sin": "parallel_sin",
    "draw_negative_far_px": "far_px", "draw_nan_far_px": "far_px", "draw_float_usable": "usable",
    "draw_complex_uv": "uv", "cone_nan_tan_half": "tan_half", "cone_negative_tan_half": "tan_half",
    "cone_bool_tan_half": "tan_half", "count_negative_threads": "threads", "count_huge_threads": "threads",
    "count_float_threads": "threads", "count_string_points": "points", "refine_huge_iterations": "iterations",
    "refine_iterations_2e40": "iterations", "refine_nan_x": "x", "gather_negative_count": "count",
    "gather_complex_field": "vector_field", "sample_nan_keys": "keys", "sample_huge_max_pixels": "max_pixels",
    "sample_float_mask": "mask", "object_pixels_complex_mask": "mask", "distribution_float_weights": "weights",
    "distribution_negative_weights": "weights", "distribution_huge_topk": "topk",
}


@pytest.fixture(scope="module")
def kernel_run():
    """(exit status, {case: message}) of every bad kernel call, in one child process."""
    env = {**os.environ, "PYTHONPATH": str(Path(mvpvnet.__file__).parents[1]), "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", KERNEL_SCRIPT], capture_output=True, text=True, timeout=60, env=env)
    got = dict(line.split("\t", 1) for line in p.stdout.splitlines() if "\t" in line)
    return p.returncode, got, p.stderr[-2000:]


@pytest.mark.parametrize("case", sorted(KERNEL_CASES))
def test_voting_kernels_refuse_bad_arguments_without_crashing(kernel_run, case):
    rc, got, err = kernel_run
    assert rc == 0, f"the kernels crashed (exit status {rc}) after {list(got)}: {err}"
    assert got[case].startswith(KERNEL_CASES[case] + ": "), got[case]


def test_kernels_read_a_field_with_odd_strides_right():
    """A float32 field inside a structured array (strides not a multiple of 4 bytes) reads as its copy."""
    from mvpvnet._mvpnp import voting as kv
    rng = np.random.default_rng(1)
    rec = np.zeros((1, 2, 2, 4, 4), dtype=[("f", "<f4"), ("pad", "u1")])
    rec["f"] = rng.normal(size=rec.shape)
    field = rec["f"]
    assert field.strides[-1] == 5
    idx = np.array([[0, 3, 7, 12, 15]], np.int64)
    got = kv.gather_votes(idx, np.array([5]), field)
    want = kv.gather_votes(idx, np.array([5]), np.ascontiguousarray(field))
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def test_good_kernel_calls_still_work():
    from mvpvnet._mvpnp import voting as kv
    rng = np.random.default_rng(0)
    uv = rng.normal(size=(1, 2, 6)).astype(np.float32)
    d = rng.normal(size=(1, 2, 2, 6)).astype(np.float32)
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    r = rng.uniform(size=(2, 5, 2)).astype(np.float32)
    r[0, 0] = 1.0  # the top of [0, 1] is the last pixel
    pts, ok = kv.draw_hypotheses(uv, d, np.ones((1, 2, 6), bool), np.array([6]), r, parallel_sin=0.0,
                                 far_px=math.inf)
    assert pts.shape == (2, 2, 5) and ok.shape == (2, 5)
    planes = kv.cone_planes(uv, d, np.ones((1, 2, 6), np.uint8), np.array([6]), tan_half=0.0)
    counts = kv.count_inliers(planes, pts, threads=0)
    assert counts.shape == (2, 5)
    mean, cov, wsum = kv.hypothesis_distribution(pts, counts, topk=-1)
    assert np.all(np.isfinite(mean)) and np.all(wsum >= 0)


# ------------------------------------------------------------------ the solver's keypoint masks
BAD_MASKS = {
    "nan": np.full(8, np.nan), "half": np.full(8, 0.5), "two": np.full(8, 2), "complex": np.ones(8, complex),
    "strings": np.array(["1"] * 8), "objects": np.array([None] * 8, object), "negative": -np.ones(8),
}


def _mask_calls(m):
    """(entry point, argument name, call) of every solve that takes a keypoint mask."""
    mb = np.asarray(m)[None]
    return [
        ("mono", "valid", lambda: solve_pnp(X, LEFT, K, valid=m)),
        ("stereo", "left_valid", lambda: solve_stereo_pnp(X, LEFT, RIGHT, K, BASELINE, left_valid=m)),
        ("stereo", "right_valid", lambda: solve_stereo_pnp(X, LEFT, RIGHT, K, BASELINE, right_valid=m)),
        ("multi", "valid[1]", lambda: solve_multiview_pnp(X, [LEFT, RIGHT], K, stereo_rig(BASELINE), valid=[None, m])),
        ("batch", "left_valid", lambda: solve_stereo_pnp_batch(X, LEFT[None], RIGHT[None], K, BASELINE, left_valid=mb)),
        ("batch", "right_valid", lambda: solve_stereo_pnp_batch(X, LEFT[None], RIGHT[None], K, BASELINE,
                                                                right_valid=mb)),
    ]


@pytest.mark.parametrize("kind", sorted(BAD_MASKS))
def test_keypoint_masks_that_are_not_masks_are_refused(kind):
    for entry, name, call in _mask_calls(BAD_MASKS[kind]):
        with pytest.raises(ValueError, match=rf"^{re.escape(name)}: "):
            call()


def test_keypoint_masks_of_bools_and_of_0_1_numbers_mean_the_same():
    bad = LEFT.copy()
    bad[2] = [5000.0, -300.0]  # a wrong keypoint, masked out
    want = np.ones(8, bool)
    want[2] = False
    ref = solve_pnp(X, bad, K, valid=want)
    assert ref.converged and np.linalg.norm(ref.t - T_TRUE) < 1e-6
    for m in (want.astype(np.int64), want.astype(np.uint8), want.astype(np.float32), want.astype(float).tolist()):
        res = solve_pnp(X, bad, K, valid=m)
        np.testing.assert_array_equal(res.t, ref.t)
        st = solve_stereo_pnp(X, bad, RIGHT, K, BASELINE, left_valid=m)
        assert st.converged and np.linalg.norm(st.t - T_TRUE) < 1e-6
        b = solve_stereo_pnp_batch(X, bad[None], RIGHT[None], K, BASELINE, left_valid=np.asarray(m)[None])
        assert b.error[0] == "" and np.linalg.norm(b.t[0] - T_TRUE) < 1e-6


# ------------------------------------------------------------------ the baseline
BAD_BASELINES = {"string": "0.12", "bytes": b"0.12", "bool": True, "complex": 0.12 + 0j, "nan": math.nan,
                 "inf": math.inf, "zero": 0.0, "negative": -0.12, "none": None, "list": [0.12],
                 "string_array": np.array("0.12"), "object": object()}


@pytest.mark.parametrize("kind", sorted(BAD_BASELINES))
def test_baselines_that_are_not_positive_real_numbers_are_refused(kind):
    b = BAD_BASELINES[kind]
    with pytest.raises(ValueError, match="^baseline: "):
        solve_stereo_pnp(X, LEFT, RIGHT, K, b)
    with pytest.raises(ValueError, match="^baseline: "):
        stereo_rig(b)


@pytest.mark.parametrize("kind", ["string", "bytes", "bool", "complex", "none", "object"])
def test_batch_and_extension_refuse_a_baseline_that_is_no_number(kind):
    b = BAD_BASELINES[kind]
    with pytest.raises(ValueError, match="^baseline: "):
        solve_stereo_pnp_batch(X, LEFT[None], RIGHT[None], K, b)
    from mvpvnet import _mvpnp
    with pytest.raises(ValueError, match="^baseline: "):
        _mvpnp.solve_stereo(X, LEFT, RIGHT, K, b, options=_mvpnp.PnPOptions())


def test_numeric_baselines_still_solve():
    for b in (BASELINE, np.float32(BASELINE), np.array(BASELINE), 1, np.int64(1)):
        right = LEFT - np.array([500.0 * float(b), 0.0]) / (X[:, 2:] + T_TRUE[2])
        res = solve_stereo_pnp(X, LEFT, right, K, b)
        assert res.converged and np.linalg.norm(res.t - T_TRUE) < 1e-6


@pytest.mark.parametrize("option,value", [("reject_ratio", "3"), ("loss_scale_px", b"2"), ("loss_scale_px", "nan"),
                                          ("reject_ratio", None), ("max_iterations", "50")])
def test_numeric_solver_options_given_as_strings_are_refused(option, value):
    with pytest.raises(ValueError, match=rf"^{option}: "):
        solve_stereo_pnp(X, LEFT, RIGHT, K, BASELINE, **{option: value})
    with pytest.raises(ValueError, match=rf"^{option}: "):
        solve_stereo_pnp_batch(X, LEFT[None], RIGHT[None], K, BASELINE, **{option: value})


@pytest.mark.parametrize("option,value", [("reject_ratio", True), ("loss_scale_px", "2"), ("max_iterations", 2.0),
                                          ("max_iterations", 2 ** 40), ("max_iterations", True)])
def test_the_extension_options_take_only_numbers(option, value):
    from mvpvnet import _mvpnp
    with pytest.raises(ValueError, match=rf"^{option}: "):
        _mvpnp.PnPOptions(**{option: value})


# ------------------------------------------------------------------ poses at infinity are never converged
def _far_start(z):
    T = np.eye(4)
    T[2, 3] = z
    return T


@pytest.mark.parametrize("z", [1e300, 1e30, 1e12])
def test_a_start_pose_at_infinity_does_not_converge(z):
    T = _far_start(z)
    assert not solve_pnp(X, LEFT, K, initial_pose=T).converged
    assert not solve_stereo_pnp(X, LEFT, RIGHT, K, BASELINE, initial_pose=T).converged
    assert not solve_multiview_pnp(X, [LEFT, RIGHT], K, stereo_rig(BASELINE), initial_pose=T).converged
    b = solve_stereo_pnp_batch(X, np.stack([LEFT, LEFT]), np.stack([RIGHT, RIGHT]), K, BASELINE,
                               initial_pose=np.stack([T, _far_start(0.5)]))
    assert list(b.converged) == [False, True] and np.linalg.norm(b.t[1] - T_TRUE) < 1e-6


def test_a_sane_start_pose_still_converges():
    res = solve_pnp(X, LEFT, K, initial_pose=_far_start(3.0))
    assert res.converged and np.linalg.norm(res.t - T_TRUE) < 1e-6


# ------------------------------------------------------------------ keypoints that determine no pose
ONE_PIXEL = np.tile([[320.0, 240.0]], (8, 1))
LINE = np.stack([np.linspace(100.0, 400.0, 8), np.full(8, 240.0)], 1)
COV = np.tile(np.eye(2), (8, 1, 1))


@pytest.mark.parametrize("points", ["one_pixel", "nearly_one_pixel", "line"])
def test_keypoints_on_one_pixel_or_one_line_are_refused(points):
    uv = {"one_pixel": ONE_PIXEL, "nearly_one_pixel": ONE_PIXEL + np.random.default_rng(0).normal(0, 1e-3, (8, 2)),
          "line": LINE}[points]
    for cov in (None, COV):
        with pytest.raises(ValueError, match="^points: .*(coincide|one line)"):
            solve_pnp(X, uv, K, cov)
        with pytest.raises(ValueError, match="^left_points/right_points: .*(coincide|one line)"):
            solve_stereo_pnp(X, uv, uv - [1.0, 0.0], K, BASELINE, cov, None if cov is None else COV)
        with pytest.raises(ValueError, match="^points: .*(coincide|one line)"):
            solve_multiview_pnp(X, [uv, uv], K, stereo_rig(BASELINE), None if cov is None else [COV, COV])
    with pytest.raises(ValueError, match="^left_points/right_points: "):
        solve_stereo_pnp(X, uv, uv, K, BASELINE, init="triangulate")
    b = solve_stereo_pnp_batch(X, np.stack([uv, LEFT]), np.stack([uv, RIGHT]), K, BASELINE)
    assert "left_points/right_points: " in b.error[0] and not b.converged[0]
    assert b.error[1] == "" and b.converged[1] and np.linalg.norm(b.t[1] - T_TRUE) < 1e-6


def test_one_view_without_spread_leaves_the_other_view_to_decide():
    """Only when every view is degenerate is there no pose: a right view with one keypoint (no spread) is
    no reason to refuse the pair."""
    res = solve_stereo_pnp(X, LEFT, RIGHT, K, BASELINE, right_valid=np.arange(8) < 1)
    assert res.converged and np.linalg.norm(res.t - T_TRUE) < 1e-6


# ------------------------------------------------------------------ the voting options
_OPTS = {
    "n_hypotheses": [math.inf, math.nan, -1, 0, 2.5, True, "512", 10 ** 12],
    "round_hypotheses": [math.inf, 0, 1.5, False, 10 ** 12],
    "max_rounds": [math.inf, 0, -3, 2.5, 10 ** 9],
    "inlier_cos": [math.nan, 0.0, 1.0, 1.5, True, "0.99", 1 + 0j],
    "confidence": [math.nan, math.inf, 0.0, 1.0, "0.99"],
    "topk": [math.inf, 0, -1, 2.5, True, 2 ** 40],
    "max_pixels": [math.inf, 1, 2.5, True, 2 ** 40],
    "min_pixels": [math.nan, 1, 2.5, True, 2 ** 40],
    "seed": [2 ** 70, -1, 1.5, True, "0", math.nan],
}
OPTION_CASES = [(k, v) for k, vs in _OPTS.items() for v in vs]


@pytest.mark.parametrize("option,value", OPTION_CASES, ids=[f"{k}={v!r}" for k, v in OPTION_CASES])
def test_voting_options_out_of_range_are_refused_naming_the_option(option, value):
    from mvpvnet.voting.naive import ransac_voting_naive
    from mvpvnet.voting.ransac import ransac_voting
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    field = torch.randn(1, 2, 2, 8, 8, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=rf"^{option}: "):
        ransac_voting(mask, field, **{option: value})
    if option != "max_pixels":
        with pytest.raises(ValueError, match=rf"^{option}: "):
            ransac_voting_naive(mask, field, **{option: value})


@pytest.mark.parametrize("option,value", [("n_hypotheses", math.inf), ("n_hypotheses", 2.5), ("max_pixels", 2 ** 40),
                                          ("seed", 2 ** 70), ("inlier_cos", math.nan)])
def test_unimodal_prior_refuses_the_same_options(option, value):
    from mvpvnet.voting.priors import unimodal_mask
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    with pytest.raises(ValueError, match=rf"^{option}: "):
        unimodal_mask(mask, torch.randn(1, 2, 2, 8, 8), **{option: value})


def test_voting_options_in_range_are_taken_as_numbers():
    from mvpvnet.voting.ransac import ransac_voting
    mask = torch.zeros(1, 16, 16, dtype=torch.bool)
    mask[0, 4:12, 4:12] = True
    field = torch.randn(1, 1, 2, 16, 16, generator=torch.Generator().manual_seed(0))
    a = ransac_voting(mask, field, n_hypotheses=64, round_hypotheses=32, seed=3, topk=None)
    b = ransac_voting(mask, field, n_hypotheses=64.0, round_hypotheses=np.int64(32), seed=np.uint64(3), topk=None,
                      inlier_cos=np.float32(0.99), max_pixels=2 ** 31 - 1)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
