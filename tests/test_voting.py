import numpy as np
import pytest
import torch

from mvpvnet.nets.losses import vector_field_target
from mvpvnet.voting.naive import ransac_voting_naive
from mvpvnet.voting.ransac import ransac_voting
from mvpvnet.voting.stages import (
    count_inliers,
    draw_hypotheses,
    hypothesis_distribution,
    inlier_mask,
    refine_keypoints,
    sample_pixels,
)


H, W = 90, 160
KP = torch.tensor([[80.3, 45.6], [101.2, 30.9], [-25.5, 20.25], [230.0, 140.0], [70.0, 50.0]])


@pytest.fixture
def scene(ellipse):
    """``scene()`` -> (masks (2,H,W), keypoints (2,5,2), ideal field (2,5,2,H,W)) of two objects."""
    def make():
        masks = torch.stack([ellipse(H, W, 80, 45, 35, 20), ellipse(H, W, 60, 50, 20, 25)])
        kps = torch.stack([KP, KP + torch.tensor([-7.0, 3.0])])
        field = vector_field_target(masks[:, None], kps[:, None])[:, 0]
        return masks, kps, field
    return make


def test_ideal_field_recovers_keypoints_inside_and_outside_image(scene):
    masks, kps, field = scene()
    # raw network outputs are not unit length: scale them, voting must not care
    res = ransac_voting(masks, field * 3.7, seed=0)
    assert res.mean.shape == (2, 5, 2) and res.cov.shape == (2, 5, 2, 2)
    assert bool(res.valid.all())
    err = (res.mean - kps).norm(dim=-1)
    assert err.max().item() < 0.5, err  # keypoint 2 lies left of the image, keypoint 3 below-right
    assert torch.all(res.inlier_ratio > 0.98)
    assert torch.all(res.cov.diagonal(dim1=-2, dim2=-1) < 1e-2)


def test_covariance_grows_with_angular_noise(scene, rotate_votes):
    masks, kps, field = scene()
    traces, errors = [], []
    for noise in (0.005, 0.04, 0.15):
        res = ransac_voting(masks, rotate_votes(field, noise, seed=1), seed=0)
        assert bool(res.valid.all())
        traces.append(res.cov.diagonal(dim1=-2, dim2=-1).sum(-1))
        errors.append((res.mean - kps).norm(dim=-1))
    near = [0, 1, 4]  # well-conditioned keypoints: the spread follows the noise step by step
    assert torch.all(traces[0][:, near] < traces[1][:, near]) and torch.all(traces[1][:, near] < traces[2][:, near])
    # far keypoints: the intersection geometry dominates small noise; large noise still shows
    assert torch.all(traces[0] < traces[2])
    # keypoints near the object stay accurate even at 0.15 rad (8.6 deg) of vote noise (the worst of
    # them, in the median over random subsets of the pixels and hypotheses: one draw is a noisy sample)
    noisy = rotate_votes(field, 0.15, seed=1)
    worst = [(ransac_voting(masks, noisy, seed=s).mean - kps)[:, [0, 1, 4]].norm(dim=-1).max().item() for s in range(5)]
    assert float(np.median(worst)) < 1.0, worst


def test_refinement_is_unbiased_for_far_keypoints(ellipse, rotate_votes):
    """Angular least squares: a keypoint ~110 px from a small object under 1.1 deg vote noise is found
    within 1.5 px on average (fitting perpendicular distances instead pulls it ~6.7 px towards the object)."""
    mask = ellipse(60, 107, 53, 30, 20, 13)[None]
    kp = torch.tensor([[[133.3, 100.0], [53.0, 30.0]]])
    field = vector_field_target(mask[:, None], kp[:, None])[:, 0]
    errs = []
    for seed in range(4):
        res = ransac_voting(mask, rotate_votes(field, 0.02, seed), seed=seed, max_pixels=4096)
        errs.append((res.mean[0, 0] - kp[0, 0]))
    mean_err = torch.stack(errs).mean(0).norm().item()
    assert mean_err < 1.5, mean_err


def test_matches_naive_reference_statistically(ellipse, rotate_votes):
    h, w = 40, 64
    mask = ellipse(h, w, 30, 20, 14, 9)[None]
    kp = torch.tensor([[[31.0, 19.5], [40.0, 12.0], [-8.0, 30.0], [70.0, 45.0]]])
    field = rotate_votes(vector_field_target(mask[:, None], kp[:, None])[:, 0], 0.03, seed=3)
    fast = [ransac_voting(mask, field, seed=s, n_hypotheses=256, topk=64) for s in range(4)]
    slow = [ransac_voting_naive(mask, field, seed=s, n_hypotheses=256, topk=64) for s in range(2)]
    assert all(bool(r.valid.all()) for r in fast + slow)
    f_mean = torch.stack([r.mean for r in fast]).mean(0)
    s_mean = torch.stack([r.mean for r in slow]).mean(0)
    assert (f_mean - s_mean).norm(dim=-1).max().item() < 0.1
    f_ratio = torch.stack([r.inlier_ratio for r in fast]).mean(0)
    s_ratio = torch.stack([r.inlier_ratio for r in slow]).mean(0)
    assert (f_ratio - s_ratio).abs().max().item() < 0.03
    # Eq. 2.4 spreads are heavy-tailed: compare the log-mean trace
    f_tr = torch.stack([r.cov.diagonal(dim1=-2, dim2=-1).sum(-1) for r in fast]).log().mean(0)
    s_tr = torch.stack([r.cov.diagonal(dim1=-2, dim2=-1).sum(-1) for r in slow]).log().mean(0)
    assert (f_tr - s_tr).abs().max().item() < np.log(2.0), (f_tr.exp(), s_tr.exp())


def test_naive_reference_recovers_ideal_keypoints(ellipse):
    h, w = 30, 40
    mask = ellipse(h, w, 20, 15, 9, 6)[None]
    kp = torch.tensor([[[21.3, 14.2], [-5.0, 3.0]]])
    res = ransac_voting_naive(mask, vector_field_target(mask[:, None], kp[:, None])[:, 0], seed=0, n_hypotheses=64)
    assert bool(res.valid.all())
    assert (res.mean - kp).norm(dim=-1).max().item() < 0.5


def test_too_few_pixels_is_invalid_never_nan(scene):
    masks, kps, field = scene()
    masks = masks.clone()
    masks[0] = False
    masks[1] = False
    masks[1, 10, 10:13] = True  # 3 pixels < min_pixels
    res = ransac_voting(masks, field, seed=0)
    assert not bool(res.valid.any())
    for t in res:
        assert bool(torch.isfinite(t.float()).all())
    # zero vectors (e.g. an untrained net) likewise
    masks2, _, _ = scene()
    res = ransac_voting(masks2, torch.zeros(2, 5, 2, H, W), seed=0)
    assert not bool(res.valid.any()) and bool(torch.isfinite(res.mean).all())


def test_seeded_and_batched(scene, rotate_votes):
    masks, kps, field = scene()
    noisy = rotate_votes(field, 0.05, seed=2)
    a = ransac_voting(masks, noisy, seed=7)
    b = ransac_voting(masks, noisy, seed=7)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    single = ransac_voting(masks[1:], noisy[1:], seed=7)
    # other random draws, same answer up to the noise: compare well-conditioned keypoints
    assert (single.mean[0] - a.mean[1])[[0, 1, 4]].norm(dim=-1).max().item() < 0.2


def test_wrong_shapes_raise(scene):
    masks, kps, field = scene()
    with pytest.raises(ValueError, match="mask"):
        ransac_voting(masks[0], field)
    with pytest.raises(ValueError, match="vector_field"):
        ransac_voting(masks, field[:, :, :1])
    with pytest.raises(ValueError, match="vector_field"):
        ransac_voting(masks, field[..., :-1])
    with pytest.raises(ValueError, match="inlier_cos"):
        ransac_voting(masks, field, inlier_cos=1.5)
    with pytest.raises(ValueError, match="n_hypotheses"):
        ransac_voting(masks, field, n_hypotheses=0)


@pytest.fixture
def stage_inputs(scene, rotate_votes):
    """(masks, keypoints, noisy field, sampled pixels, generator) shared by the stage tests."""
    masks, kps, field = scene()
    noisy = rotate_votes(field, 0.05, seed=2)
    noisy[0, 1, :, 40, 80] = 0.0  # one pixel with a zero vote
    gen = torch.Generator().manual_seed(0)
    px = sample_pixels(masks, noisy, max_pixels=300, generator=gen)
    return masks, kps, noisy, px, gen


def test_sample_pixels_keeps_a_random_subset_of_object_pixels(stage_inputs):
    masks, kps, noisy, px, _ = stage_inputs
    B, K, P = 2, 5, 300
    assert px.uv.shape == (B, P, 2) and px.direction.shape == (B, K, P, 2) and px.usable.shape == (B, K, P)
    assert torch.equal(px.count, torch.tensor([300, 300]))
    uv = px.uv + px.centre[:, None]
    cols, rows = uv[..., 0].round().long(), uv[..., 1].round().long()
    for b in range(B):
        assert bool(masks[b, rows[b], cols[b]].all())  # object pixels only
        assert len(set((rows[b] * W + cols[b]).tolist())) == P  # no pixel twice
        assert torch.allclose(uv[b].mean(0), px.centre[b])
    norm = px.direction.norm(dim=-1)
    assert torch.allclose(norm[px.usable], torch.ones(()), atol=1e-6) and bool((norm[~px.usable] == 0).all())
    small = sample_pixels(masks[:1] & (torch.arange(W) < 50), noisy[:1], max_pixels=10**6)
    assert int(small.count) == int((masks[0] & (torch.arange(W) < 50)).sum()) == small.uv.shape[1]


def _brute_force_counts(px, points, cos):
    """float64 cosines of every pixel-point pair, the definition of Eq. 2.2."""
    r = points.double()[:, :, :, None] - px.uv.double()[:, None, None]  # (B,K,N,P,2)
    c = (px.direction.double()[:, :, None] * r).sum(-1) / r.norm(dim=-1)
    return ((c > cos) & px.usable[:, :, None]).sum(-1)


def test_count_inliers_matches_the_cosine_definition(stage_inputs):
    masks, kps, noisy, px, gen = stage_inputs
    h, ok = draw_hypotheses(px, 200, gen)
    assert h.shape == (2, 5, 200, 2) and ok.shape == (2, 5, 200) and bool(ok.float().mean() > 0.9)
    assert bool((h[~ok] == 0).all())
    for cos in (0.99, 0.9):
        n = count_inliers(px, h, cos, ok)
        ref = _brute_force_counts(px, h, cos) * ok
        assert n.dtype == torch.int64 and n.shape == (2, 5, 200)
        # float32 against float64: a pair on a cone's edge may flip
        assert (n - ref).abs().max().item() <= 1 and (n != ref).float().mean().item() < 0.01
        m = inlier_mask(px, h, cos)
        assert m.shape == (2, 5, 200, 300) and torch.equal(m.sum(-1) * ok, n)
    # points far away and at pixels, and unusable (zero) votes never count
    far = torch.tensor([1e4, -3e4]).expand(2, 5, 1, 2)
    assert torch.equal(count_inliers(px, far), _brute_force_counts(px, far, 0.99))
    assert not bool(inlier_mask(px, px.uv[:, None, :1].expand(2, 5, 1, 2))[:, :, 0, 0].any())
    assert not bool((inlier_mask(px, h) & ~px.usable[:, :, None]).any())


def test_refine_and_distribution_stages(stage_inputs):
    masks, kps, noisy, px, gen = stage_inputs
    h, ok = draw_hypotheses(px, 256, gen)
    w = count_inliers(px, h, 0.99, ok)
    best = torch.gather(h, 2, w.argmax(2)[..., None, None].expand(2, 5, 1, 2))[:, :, 0]
    x = refine_keypoints(px, best)
    assert x.shape == (2, 5, 2) and x.dtype == best.dtype
    err = (x + px.centre[:, None] - kps).norm(dim=-1)
    assert err[:, [0, 1, 4]].max().item() < 0.5
    assert torch.all(err <= (best + px.centre[:, None] - kps).norm(dim=-1) + 0.05)
    mu, cov, wsum = hypothesis_distribution(h, w, topk=64)
    assert mu.shape == (2, 5, 2) and cov.shape == (2, 5, 2, 2) and wsum.shape == (2, 5)
    # the 64 largest weights, ties to the lower index (a stable sort by decreasing weight)
    top_idx = torch.stack([torch.stack([torch.tensor(sorted(range(256), key=lambda i: (-int(w[b, k, i]), i))[:64])
                                        for k in range(5)]) for b in range(2)])
    hs = torch.gather(h, 2, top_idx[..., None].expand(2, 5, 64, 2)).double()
    wt = torch.gather(w, 2, top_idx).double()
    ref_mu = (wt[..., None] * hs).sum(2) / wt.sum(2)[..., None]
    d = hs - ref_mu[:, :, None]
    ref_cov = torch.einsum("bkn,bkni,bknj->bkij", wt, d, d) / wt.sum(2)[..., None, None]
    assert torch.allclose(mu, ref_mu) and torch.allclose(cov, ref_cov) and torch.equal(wsum, wt.sum(2))


def test_ransac_voting_is_built_from_the_stages(stage_inputs):
    """Same seed, same draws: the stages chained by hand give ransac_voting's answer (no extra rounds
    are needed at this noise)."""
    masks, kps, noisy, _, _ = stage_inputs
    res = ransac_voting(masks, noisy, seed=3, max_pixels=300, max_rounds=4)
    gen = torch.Generator().manual_seed(3)
    px = sample_pixels(masks, noisy, 300, gen)
    h, ok = draw_hypotheses(px, 512, gen)
    w = count_inliers(px, h, 0.99, ok)
    assert torch.allclose(res.inlier_ratio, w.amax(2).float() / 300)
    best = torch.gather(h, 2, w.argmax(2)[..., None, None].expand(2, 5, 1, 2))[:, :, 0]
    mean = (refine_keypoints(px, best.double()) + px.centre.double()[:, None]).float()
    assert torch.equal(res.mean, mean)
    assert torch.equal(res.cov, hypothesis_distribution(h, w, 128)[1].float())


def test_voting_modules_export_only_what_they_define():
    import importlib

    import mvpvnet.voting as pkg
    for name in ("stages", "kernels", "ransac", "naive", "priors"):
        mod = importlib.import_module(f"mvpvnet.voting.{name}")
        for attr in mod.__all__:
            obj = getattr(mod, attr)
            assert getattr(obj, "__module__", mod.__name__) == mod.__name__, (name, attr)
    for attr in pkg.__all__:
        assert hasattr(pkg, attr), attr
