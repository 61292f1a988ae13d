import pytest
import torch

from mvpvnet.nets.losses import vector_field_target
from mvpvnet.voting.priors import enforce_detection, unimodal_mask


def _enforce_loop(seg_logits, min_pixels, step):
    """Obvious reference: raise the object probability step by step until enough pixels pass."""
    out = []
    for logits in seg_logits:
        p = torch.softmax(logits.double(), 0)[1]
        mask = p > 0.5
        k = 0
        while not mask.any() or (k > 0 and mask.sum() < min_pixels):
            k += 1
            mask = p + k * step > 0.5
        out.append(mask)
    return torch.stack(out)


def test_enforce_detection_fills_only_empty_masks():
    H, W = 30, 40
    g = torch.Generator().manual_seed(0)
    seg = torch.zeros(3, 2, H, W)
    seg[:, 1] = -4 + 2 * torch.rand(3, H, W, generator=g)  # all background
    seg[1, 1, 5:7, 5:8] = 3.0  # a tiny but non-empty detection: must stay as it is
    seg[2, 1] = -6 + 0.5 * torch.randn(H, W, generator=g)
    m = enforce_detection(seg, min_pixels=50, step=0.005)
    assert m.shape == (3, H, W) and m.dtype == torch.bool
    assert m[0].sum() >= 50 and m[2].sum() >= 50
    assert m[1].sum() == 6 and bool(m[1, 5:7, 5:8].all())
    assert torch.equal(m, _enforce_loop(seg, 50, 0.005))
    # the forced pixels are the most probable ones
    p = torch.softmax(seg[2], 0)[1]
    assert p[m[2]].min() >= p[~m[2]].max()


def test_enforce_detection_bad_input():
    with pytest.raises(ValueError, match="seg_logits"):
        enforce_detection(torch.zeros(1, 3, 4, 4), 5, 0.01)
    with pytest.raises(ValueError, match="min_pixels"):
        enforce_detection(torch.zeros(1, 2, 4, 4), 0, 0.01)
    with pytest.raises(ValueError, match="step"):
        enforce_detection(torch.zeros(1, 2, 4, 4), 5, 0.0)


@pytest.fixture
def two_blobs(ellipse, rotate_votes):
    """``two_blobs(noise_rad, seed)`` -> (big mask, small mask, noisy field (1,2,2,H,W)): an object and a
    small false detection whose votes point at its own centre."""
    def make(noise_rad, seed):
        H, W = 90, 160
        big = ellipse(H, W, 50, 45, 25, 18)
        small = ellipse(H, W, 130, 30, 6, 6)
        field = vector_field_target(big[None, None], torch.tensor([[[[60.0, 40.0], [50.0, 45.0]]]]))
        field = field + vector_field_target(small[None, None], torch.tensor([[[[128.0, 35.0], [130.0, 30.0]]]]))
        return big, small, rotate_votes(field[:, 0], noise_rad, seed)
    return make


@pytest.mark.parametrize("noise_rad", [0.0, 0.05])
def test_unimodal_mask_drops_the_small_blob(noise_rad, two_blobs):
    big, small, field = two_blobs(noise_rad, seed=1)
    for seed in range(3):
        out = unimodal_mask((big | small)[None], field, seed=seed)[0]
        assert not bool((out & small).any())
        assert torch.equal(out & big, big)


@pytest.mark.parametrize("noise_rad", [0.0, 0.05, 0.1])
def test_unimodal_mask_keeps_a_single_object(noise_rad, two_blobs):
    big, _, field = two_blobs(noise_rad, seed=2)
    for seed in range(3):
        assert torch.equal(unimodal_mask(big[None], field, seed=seed)[0], big)


def test_unimodal_mask_bad_input(two_blobs):
    big, small, field = two_blobs(0.0, 0)
    with pytest.raises(ValueError, match="mask"):
        unimodal_mask(big, field)
    with pytest.raises(ValueError, match="vector_field"):
        unimodal_mask(big[None], field[..., :-1])
    with pytest.raises(ValueError, match="centre_index"):
        unimodal_mask(big[None], field, centre_index=5)
