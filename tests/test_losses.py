import math

import numpy as np
import pytest
import torch

from mvpvnet.nets.losses import pvnet_loss, vector_field_target
from mvpvnet.nets.pvnet import PVNet, PVNetOutput, normalize_rgb
from mvpvnet.voting.ransac import ransac_voting


def test_vector_field_target_points_at_keypoints():
    mask = torch.zeros(1, 1, 8, 10, dtype=torch.bool)
    mask[0, 0, 2:5, 3:7] = True
    kp = torch.tensor([[[[9.0, 7.0], [-3.0, 2.0], [4.0, 3.0]]]])  # last one sits on pixel (row 3, col 4)
    f = vector_field_target(mask, kp)
    assert f.shape == (1, 1, 3, 2, 8, 10)
    assert torch.all(f[..., ~mask[0, 0]] == 0)
    for k in range(3):
        for v, u in zip(*np.nonzero(mask[0, 0].numpy())):
            d = np.array([kp[0, 0, k, 0] - u, kp[0, 0, k, 1] - v], np.float64)
            n = np.linalg.norm(d)
            expected = d / n if n > 0 else np.zeros(2)
            np.testing.assert_allclose(f[0, 0, k, :, v, u].numpy(), expected, atol=1e-6)


def test_pvnet_loss_normalisation():
    B, V, K, H, W = 2, 2, 3, 12, 16
    mask = torch.zeros(B, V, H, W, dtype=torch.bool)
    mask[:, :, 3:9, 4:12] = True
    mask[1, 1, 3:9, 4:8] = False  # different pixel counts per view
    kp = torch.rand(B, V, K, 2) * 20 - 2
    target = vector_field_target(mask, kp)
    seg = torch.where(mask[:, :, None], torch.tensor([-20.0, 20.0]).view(1, 1, 2, 1, 1), torch.tensor([20.0, -20.0]).view(1, 1, 2, 1, 1))
    perfect = pvnet_loss(PVNetOutput(seg, target), mask, kp)
    assert perfect.total.item() < 1e-6
    # offset 0.1 on every component inside the mask: smooth-L1 = 0.5 * 0.1^2 per element, normalised by
    # (mask pixels x 2K) -> 0.005 per view, summed over 2 views
    off = pvnet_loss(PVNetOutput(seg, target + 0.1), mask, kp)
    assert off.vector_field.item() == pytest.approx(0.01, rel=1e-4)
    # uniform logits: cross-entropy log(2) per pixel and view
    flat = pvnet_loss(PVNetOutput(torch.zeros_like(seg), target), mask, kp)
    assert flat.seg.item() == pytest.approx(2 * math.log(2), rel=1e-5)
    assert flat.total.item() == pytest.approx(flat.seg.item() + flat.vector_field.item())


def test_pvnet_loss_shape_errors():
    mask = torch.zeros(1, 2, 8, 8, dtype=torch.bool)
    kp = torch.zeros(1, 2, 3, 2)
    out = PVNetOutput(torch.zeros(1, 2, 2, 8, 8), torch.zeros(1, 2, 3, 2, 8, 8))
    with pytest.raises(ValueError, match="mask"):
        pvnet_loss(out, mask[0], kp)
    with pytest.raises(ValueError, match="keypoints_2d"):
        pvnet_loss(out, mask, kp[:, :1])
    with pytest.raises(ValueError, match="vector_field"):
        pvnet_loss(PVNetOutput(out.seg, out.vector_field[:, :, :2]), mask, kp)


def test_small_stereo_net_overfits_one_sample(ellipse):
    """A stereo PVNet learns one hand-made stereo sample on CPU: loss falls > 10x, keypoints within 3 px."""
    torch.manual_seed(0)
    H, W, K = 64, 96, 5
    g = torch.Generator().manual_seed(0)
    texture = (torch.rand(2, H, W, 3, generator=g) * 255).to(torch.uint8)
    # object: a bright ellipse, shifted 10 px left in the right view (disparity)
    masks = torch.stack([ellipse(H, W, 50, 32, 18, 12), ellipse(H, W, 40, 32, 18, 12)])
    imgs = texture.clone()
    imgs[masks] = torch.tensor([230, 200, 120], dtype=torch.uint8)
    kp_left = torch.tensor([[50.0, 32.0], [62.0, 28.0], [38.0, 38.0], [55.0, 41.0], [70.0, 20.0]])
    kp = torch.stack([kp_left, kp_left - torch.tensor([10.0, 0.0])])[None]  # (1,2,K,2)
    x = torch.cat([normalize_rgb(imgs[0:1]), normalize_rgb(imgs[1:2])], 1)
    mask = masks[None]
    net = PVNet(num_keypoints=K, backbone="resnet18", views=2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    first = None
    for step in range(150):
        loss = pvnet_loss(net(x), mask, kp).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
        if step >= 40 and loss.item() < first / 20:
            break
    print(f"overfit: {step + 1} steps, loss {first:.3f} -> {loss.item():.4f}")
    net.eval()
    with torch.no_grad():
        out = net(x)
    final = pvnet_loss(out, mask, kp).total.item()
    assert final < first / 10, (first, final)
    pred_mask = out.seg.argmax(2)[0].bool()  # (V,H,W)
    iou = (pred_mask & masks).sum() / (pred_mask | masks).sum()
    assert iou > 0.9
    vote = ransac_voting(pred_mask, out.vector_field[0], seed=0)
    assert bool(vote.valid.all())
    err = (vote.mean - kp[0]).norm(dim=-1)
    assert err.max().item() < 3.0, err
