"""The object locator and located decoding (mvpvnet.nets.locator, mvpvnet.predict.windows.located_groups)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mvpvnet import checkpoint as ckpt
from mvpvnet.nets.locator import CELL_PX, Locator, fit_locator, locator_prob
from mvpvnet.nets.pvnet import PVNet, PVNetOutput
from mvpvnet.predict import windows
from mvpvnet.predict.windows import MARGIN_PX, Window, located_groups


def _random_net(head_stride: int, views: int) -> PVNet:
    torch.manual_seed(head_stride + 10 * views)
    net = PVNet(9, width=0.25, output_stride=16, head_stride=head_stride, views=views).eval()
    for m in net.modules():  # batch norms that are not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 2.0)
    return net


def _decode(net):
    return lambda *parts: net.split_outputs(net.decode(*parts))


@pytest.mark.parametrize("head_stride,views", [(2, 1), (1, 1), (2, 2)])
def test_located_decoding_is_the_whole_images_in_the_window(monkeypatch, head_stride, views):
    net = _random_net(head_stride, views)
    x = torch.randn(3, 3 * views, 180, 330)  # not a multiple of the output stride: padded
    wins = [Window(0, 0, 96, 128), Window(192, 80, 96, 128), None]  # at a corner, inside and at the far side
    monkeypatch.setattr(windows, "object_windows", lambda *a, **k: wins)
    locator = Locator(np.zeros(net.conv4s[0].out_channels), 0.0)
    with torch.inference_mode():
        whole = net(x)
        groups = located_groups(net.encode, _decode(net), locator, x, (96, 128))
    seen = set()
    for items, wins_g, out in groups:
        for n, i in enumerate(items):
            w = wins_g[n] if wins_g is not None else Window(0, 0, 180, 330)
            assert (wins_g is None) == (wins[i] is None)
            ys, xs = slice(w.y0, w.y0 + w.h), slice(w.x0, w.x0 + w.w)
            torch.testing.assert_close(out.seg[n], whole.seg[i, ..., ys, xs], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(out.vector_field[n], whole.vector_field[i, ..., ys, xs], atol=1e-5, rtol=1e-5)
            seen.add(i)
    assert seen == {0, 1, 2}


def test_located_decoding_needs_its_margin(monkeypatch):
    """Without the margin the window's border differs from the whole image's outputs: the margin is what makes
    them equal, not a coincidence of the test."""
    net = _random_net(2, 1)
    x = torch.randn(1, 3, 180, 330)
    monkeypatch.setattr(windows, "object_windows", lambda *a, **k: [Window(192, 80, 96, 128)])
    monkeypatch.setattr(windows, "MARGIN_PX", 0)
    with torch.inference_mode():
        whole = net(x)
        (_, _, out), = located_groups(net.encode, _decode(net), Locator(np.zeros(32), 0.0), x, (96, 128))
    assert float((out.seg[0] - whole.seg[0, ..., 80:176, 192:320]).abs().max()) > 1e-3
    assert MARGIN_PX >= 8


class _PlantedNet:
    """encode: f4s whose channel 0 is +1 on the object's cells and -1 elsewhere (channel 1 noise); decode: the
    object's segmentation logits from that channel. A locator must learn channel 0."""
    views = 1

    def __init__(self, boxes):
        self.boxes = boxes  # per input: (y0, y1, x0, x1) in cells

    def encode(self, x):
        B, _, H, W = x.shape
        f4s = -torch.ones(B, 2, H // CELL_PX, W // CELL_PX)
        for b, (y0, y1, x0, x1) in enumerate(self.boxes[:B]):
            f4s[b, 0, y0:y1, x0:x1] = 1.0
        f4s[:, 1] = torch.randn(B, H // CELL_PX, W // CELL_PX, generator=torch.Generator().manual_seed(0))
        return torch.zeros(B, 1, H // 2, W // 2), f4s, x

    def decode(self, x2s, f4s, xp):
        logit = torch.nn.functional.interpolate(4.0 * f4s[:, :1], scale_factor=CELL_PX, mode="nearest")
        return torch.cat([-logit, logit], 1)

    def split_outputs(self, out):
        return PVNetOutput(out[:, None], out.new_zeros(out.shape[0], 1, 1, 2, *out.shape[2:]))


def test_fit_locator_learns_where_the_network_sees_the_object():
    boxes = [(4, 9, 10, 16), (20, 24, 3, 12)]
    net = _PlantedNet(boxes)
    x = torch.zeros(2, 3, 128, 160)
    loc = fit_locator(net, [x[:1], x[1:]])
    assert loc.weight[0] > 10 * abs(loc.weight[1])
    f4s = net.encode(x)[1]
    prob = locator_prob(loc, f4s)
    inside = f4s[:, 0] > 0
    assert bool((prob[inside] > 0.5).all()) and bool((prob[~inside] < 0.5).all())
    # and the boxes it reads off are the objects'
    got = [windows.object_box(p.numpy()) for p in prob]
    assert got == [(10.0, 4.0, 16.0, 9.0), (3.0, 20.0, 12.0, 24.0)]


def test_fit_locator_refuses_images_without_the_object():
    net = _PlantedNet([(0, 0, 0, 0)])
    with pytest.raises(ValueError, match="inputs: the network finds the object in none"):
        fit_locator(net, [torch.zeros(1, 3, 64, 64)])


@pytest.mark.parametrize("value,match", [
    ({"weight": [1.0, 2.0]}, "expected {weight"),
    ({"weight": [], "bias": 0.0}, "non-empty"),
    ({"weight": [1.0, float("nan")], "bias": 0.0}, "finite"),
    ({"weight": [1.0, 2.0], "bias": 0.0}, "2 weights, but the network's 1/4-resolution features have 32"),
])
def test_locator_refuses_bad_values(value, match):
    with pytest.raises(ValueError, match=match):
        Locator.from_dict(value, "locator", channels=32)


def test_checkpoint_refuses_a_malformed_locator(tmp_path):
    net = PVNet(9, width=0.25, output_stride=16)
    path = tmp_path / "bad.pt"
    torch.save({"model_config": net.config, "model_state": net.state_dict(), "locator": [1, 2]}, path)
    with pytest.raises(ValueError, match="locator"):
        ckpt.load(path, require=ckpt.PREDICTION_KEYS)


def test_trained_network_gets_a_locator_and_keeps_its_poses(trained_run):
    """Training writes a locator into best.pt; with it the Predictor decodes windows, and its poses are as right as
    those of whole images: the same frames valid, the median error within 5 mm (the masks differ only outside the
    windows, which moves the detection prior's threshold and the voting's samples)."""
    from mvpvnet import Predictor
    from mvpvnet.data.tod import TODDataset
    last, root = trained_run
    best = last.parent / "best.pt"
    ck = ckpt.load(best, require=ckpt.PREDICTION_KEYS)
    assert ck.get("locator") is not None
    ds = TODDataset(root, "bottle_0")
    for mode in ("mono", "parallel"):
        located = Predictor.from_checkpoint(best, mode=mode)
        whole = Predictor.from_checkpoint(best, mode=mode, locator=None, epipolar_windows=False)
        assert located.locator is not None and whole.locator is None
        errors = ([], [])
        for i in range(len(ds)):
            s = ds[i]
            args = (s.left,) if mode == "mono" else (s.left, s.right)
            a, b = located.predict(*args), whole.predict(*args)
            assert a.valid == b.valid, (mode, i, a.error, b.error)
            if a.valid:
                errors[0].append(np.linalg.norm(a.t - s.t))
                errors[1].append(np.linalg.norm(b.t - s.t))
        assert len(errors[0]) >= 3, mode
        assert np.median(errors[0]) <= np.median(errors[1]) + 5e-3, (mode, errors)
