"""The CPU kernels of RANSAC voting (backend="cpp", cpp/voting/voting.h) against the PyTorch stages they
replace: the same values bit for bit where the arithmetic is the same, and within float rounding where
it is not (inlier counts on a cone's edge, the float64 refinement, the unit votes where PyTorch's sqrt is not
correctly rounded)."""
import pytest
import torch

from mvpvnet.voting import stages as vs
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.voting.naive import ransac_voting_naive
from mvpvnet.voting.ransac import ransac_voting

H, W = 90, 160
KP = torch.tensor([[80.3, 45.6], [101.2, 30.9], [-25.5, 20.25], [230.0, 140.0], [70.0, 50.0]])


@pytest.fixture
def inputs(ellipse, rotate_votes):
    """(masks (3,H,W), keypoints (3,5,2), noisy field (3,5,2,H,W)); image 2 has fewer object pixels
    than the 300 kept, so its pixel list is padded."""
    masks = torch.stack([ellipse(H, W, 80, 45, 35, 20), ellipse(H, W, 60, 50, 20, 25), ellipse(H, W, 40, 30, 6, 5)])
    kps = torch.stack([KP, KP + torch.tensor([-7.0, 3.0]), KP * 0.5])
    field = vector_field_target(masks[:, None], kps[:, None])[:, 0]
    noisy = rotate_votes(field, 0.05, seed=2) * 3.0  # any length
    noisy[0, 1, :, 40, 80] = 0.0  # a zero vote
    noisy[1, 2, 0, 45:55, 55:65] = float("nan")  # broken votes
    return masks, kps, noisy


def _pixels(masks, field, backend, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return vs.sample_pixels(masks, field, 300, gen, backend), gen


def test_sample_pixels_planes_and_hypotheses_are_the_same_bit_for_bit(inputs):
    masks, _, noisy = inputs
    # a channels-last field (what the network gives) is read through its strides, without a copy
    strided = noisy.reshape(15, 2, H, W).contiguous(memory_format=torch.channels_last).reshape(3, 5, 2, H, W)
    for field in (noisy, strided, noisy.double()):
        (pt, gt), (pc, gc) = _pixels(masks, field, "torch"), _pixels(masks, field, "cpp")
        assert int(pc.count[2]) < 300 and bool((~pc.usable[1, 2]).any())
        for name, a, b in zip(pt._fields, pt, pc):
            assert a.dtype == b.dtype and a.shape == b.shape, name
            if name == "direction":
                # the kernel's sqrt is IEEE's; PyTorch's float32 sqrt is not correctly rounded on some
                # CPUs (AMD EPYC ones among them): the unit vectors agree to 2^-23
                assert (a - b).abs().max().item() <= 2.0 ** -23, name
            else:
                assert torch.equal(a, b), name
        # the stages after it, on the same pixels, are the same bit for bit
        assert torch.equal(vs.cone_planes(pc, 0.99), vs.cone_planes(pc, 0.99, "cpp"))
        ht, okt = vs.draw_hypotheses(pc, 700, gt)
        hc, okc = vs.draw_hypotheses(pc, 700, gc, "cpp")
        assert okt.dtype == okc.dtype == torch.bool and torch.equal(okt, okc) and torch.equal(ht, hc)
        assert hc.shape == (3, 5, 700, 2) and 0.5 < float(okc.float().mean()) < 1.0


def test_counts_agree_with_the_matrix_product_and_the_definition(inputs):
    masks, _, noisy = inputs
    px, gen = _pixels(masks, noisy, "cpp")
    h, ok = vs.draw_hypotheses(px, 203, gen, "cpp")  # not a multiple of the kernel's block of 8
    for cos in (0.99, 0.9):
        cpp = vs.count_inliers(px, h, cos, ok, backend="cpp")
        ref = vs.count_inliers(px, h, cos, ok)
        assert cpp.dtype == torch.int64 and cpp.shape == (3, 5, 203)
        # exact float64 cosines: the definition of Eq. 2.2
        r = h.double()[:, :, :, None] - px.uv.double()[:, None, None]
        c = (px.direction.double()[:, :, None] * r).sum(-1) / r.norm(dim=-1)
        exact = ((c > cos) & px.usable[:, :, None]).sum(-1) * ok
        for n in (cpp, ref):
            assert (n - exact).abs().max().item() <= 1 and (n != exact).float().mean().item() < 0.01
        assert (cpp != ref).float().mean().item() < 0.01


def test_refinement_agrees_with_the_float32_stage(inputs):
    masks, kps, noisy = inputs
    px, gen = _pixels(masks, noisy, "cpp")
    h, ok = vs.draw_hypotheses(px, 256, gen, "cpp")
    w = vs.count_inliers(px, h, 0.99, ok)
    best = torch.gather(h, 2, w.argmax(2)[..., None, None].expand(3, 5, 1, 2))[:, :, 0].double()
    a = vs.refine_keypoints(px, best, backend="cpp")
    b = vs.refine_keypoints(px, best)
    assert a.dtype == torch.float64 and a.shape == (3, 5, 2)
    assert (a - b).abs().max().item() < 1e-3  # float64 against float32 sums
    err = (a + px.centre[:, None] - kps).norm(dim=-1)
    assert err[:2][:, [0, 1, 4]].max().item() < 0.5


def test_hypothesis_distribution_agrees_with_the_stage(inputs):
    masks, _, noisy = inputs
    px, gen = _pixels(masks, noisy, "cpp")
    h, ok = vs.draw_hypotheses(px, 300, gen, "cpp")
    w = vs.count_inliers(px, h, 0.99, ok)
    from mvpvnet._mvpnp import voting
    pts = h.transpose(2, 3).contiguous().reshape(15, 2, 300).numpy()
    for topk in (None, 64, 300):
        mu, cov, ws = vs.hypothesis_distribution(h, w, topk)
        m2, c2, w2 = voting.hypothesis_distribution(pts, w.reshape(15, 300).int().numpy(),
                                                topk=-1 if topk is None else topk)
        assert torch.allclose(mu.reshape(15, 2), torch.from_numpy(m2), rtol=1e-12, atol=1e-9)
        assert torch.allclose(cov.reshape(15, 2, 2), torch.from_numpy(c2), rtol=1e-10, atol=1e-9)
        assert torch.equal(ws.reshape(15), torch.from_numpy(w2))


@pytest.mark.parametrize("threads", [1, 2])
def test_ransac_voting_backends_agree(inputs, threads):
    masks, _, noisy = inputs
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for seed in range(3):
            t = ransac_voting(masks, noisy, seed=seed, max_pixels=300)
            c = ransac_voting(masks, noisy, seed=seed, max_pixels=300, backend="cpp")
            assert torch.equal(t.valid, c.valid) and bool(c.valid[:2].all())
            assert (t.mean - c.mean).norm(dim=-1).max().item() < 0.05
            assert (t.inlier_ratio - c.inlier_ratio).abs().max().item() <= 1.0 / 300 + 1e-6
            assert torch.allclose(t.cov, c.cov, rtol=0.05, atol=1e-3)
    finally:
        torch.set_num_threads(old)


def test_cpp_backend_matches_the_naive_reference_statistically(ellipse, rotate_votes):
    mask = ellipse(40, 64, 30, 20, 14, 9)[None]
    kp = torch.tensor([[[31.0, 19.5], [40.0, 12.0], [-8.0, 30.0], [70.0, 45.0]]])
    field = rotate_votes(vector_field_target(mask[:, None], kp[:, None])[:, 0], 0.03, seed=3)
    fast = [ransac_voting(mask, field, seed=s, n_hypotheses=256, topk=64, backend="cpp") for s in range(4)]
    slow = [ransac_voting_naive(mask, field, seed=s, n_hypotheses=256, topk=64) for s in range(2)]
    f_mean = torch.stack([r.mean for r in fast]).mean(0)
    s_mean = torch.stack([r.mean for r in slow]).mean(0)
    assert all(bool(r.valid.all()) for r in fast) and (f_mean - s_mean).norm(dim=-1).max().item() < 0.1
    assert (f_mean[0, :2] - kp[0, :2]).norm(dim=-1).max().item() < 0.2


def test_bad_backend_and_arrays_are_named():
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    field = torch.ones(1, 2, 2, 8, 8)
    with pytest.raises(ValueError, match="backend: expected one of"):
        ransac_voting(mask, field, backend="gpu")
    with pytest.raises(ValueError, match="backend: 'cpp' runs on CPU tensors"):
        vs.check_backend("cpp", "cuda")
    from mvpvnet._mvpnp import voting
    planes = torch.zeros(4, 3, 10).numpy()
    with pytest.raises(ValueError, match="points: expected shape \\(4, 2, N\\)"):
        voting.count_inliers(planes, torch.zeros(3, 2, 5).numpy())
    with pytest.raises(ValueError, match="planes: expected"):
        voting.count_inliers(torch.zeros(4, 3, 9).numpy(), torch.zeros(4, 2, 5).numpy())
    with pytest.raises(ValueError, match="idx: pixel index out of the image"):
        voting.gather_votes(torch.tensor([[64]]).numpy(), torch.tensor([1]).numpy(), field.numpy())


def test_unimodal_prior_backends_agree(ellipse, rotate_votes):
    """Two blobs voting for two centres: both backends cut away the same second blob."""
    from mvpvnet.voting.priors import unimodal_mask
    a, b = ellipse(H, W, 50, 45, 18, 14), ellipse(H, W, 120, 40, 12, 10)
    kp = torch.tensor([[[50.0, 45.0]]])
    field = vector_field_target(a[None, None], kp[:, None])[:, 0]
    field2 = vector_field_target(b[None, None], torch.tensor([[[120.0, 40.0]]])[:, None])[:, 0]
    field = rotate_votes(torch.where(b[None, None, None], field2, field), 0.02, seed=1)
    mask = (a | b)[None]
    t = unimodal_mask(mask, field, seed=0, centre_index=0)
    c = unimodal_mask(mask, field, seed=0, centre_index=0, backend="cpp")
    assert torch.equal(t, c) and bool(t[0][a].all()) and not bool(t[0][b].any())


def test_cpp_backend_empty_and_tiny_masks_are_invalid_never_nan(inputs):
    masks, _, noisy = inputs
    masks = masks.clone()
    masks[0] = False  # no object pixel
    masks[1] = False
    masks[1, 40, 60:63] = True  # 3 pixels: fewer than min_pixels
    r = ransac_voting(masks, noisy, seed=0, backend="cpp")
    t = ransac_voting(masks, noisy, seed=0)
    assert not bool(r.valid[:2].any()) and bool(r.valid[2].all()) and torch.equal(r.valid, t.valid)
    for x in r:
        assert bool(torch.isfinite(x.float()).all())
    assert bool((r.mean[:2] == 0).all()) and bool((r.cov[:2] == 0).all()) and bool((r.inlier_ratio[:2] == 0).all())


def test_the_default_backend_is_the_kernels_on_the_cpu(inputs):
    masks, _, noisy = inputs
    assert vs.check_backend("auto", "cpu") == "cpp" and vs.check_backend("auto", "meta") == "torch"
    default, cpp, torch_ = (ransac_voting(masks, noisy, seed=3, **kw) for kw in ({}, {"backend": "cpp"},
                                                                                  {"backend": "torch"}))
    for name in ("mean", "cov", "inlier_ratio", "valid"):
        assert torch.equal(getattr(default, name), getattr(cpp, name)), name
    assert torch.allclose(default.mean, torch_.mean, atol=1e-2)
