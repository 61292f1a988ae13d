import numpy as np
import pytest
import torch

from mvpvnet.losses import vector_field_target
from mvpvnet.voting import ransac_voting, ransac_voting_naive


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
    # keypoints near the object stay accurate even at 0.15 rad (8.6 deg) of vote noise
    assert errors[2][:, [0, 1, 4]].max().item() < 1.0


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
