import numpy as np
import pytest
import torch

from mvpvnet.nets.pvnet import IMAGENET_MEAN, IMAGENET_STD, PVNet, PVNetOutput, count_parameters, normalize_rgb

# torchvision resnet18 parameter names of one block and the stem (the layout a user's file has)
_TV_KEYS = [
    "conv1.weight", "bn1.weight", "bn1.bias", "bn1.running_mean", "bn1.running_var",
    "layer1.0.conv1.weight", "layer1.0.bn2.running_var", "layer2.0.downsample.0.weight",
    "layer2.0.downsample.1.weight", "layer3.1.conv2.weight", "layer4.0.downsample.1.running_mean",
]


@pytest.mark.parametrize("views,backbone", [(1, "resnet18"), (2, "resnet18"), (2, "resnet34")])
def test_output_shapes_any_size(views, backbone):
    net = PVNet(num_keypoints=4, backbone=backbone, views=views).eval()
    x = torch.randn(2, 3 * views, 37, 51)  # not a multiple of 8
    with torch.no_grad():
        out = net(x)
    assert isinstance(out, PVNetOutput)
    assert out.seg.shape == (2, views, 2, 37, 51)
    assert out.vector_field.shape == (2, views, 4, 2, 37, 51)
    assert bool(torch.isfinite(out.vector_field).all())


def test_output_stride_8_with_dilation():
    net = PVNet(views=1).eval()
    with torch.no_grad():
        x2s, x4s, x8s, x32 = net.backbone(torch.randn(1, 3, 64, 96))
    assert x2s.shape[-2:] == (32, 48) and x4s.shape[-2:] == (16, 24)
    assert x8s.shape[-2:] == (8, 12) and x32.shape == (1, 512, 8, 12)
    assert net.backbone.layer3[0].conv1.dilation == (1, 1) and net.backbone.layer3[1].conv1.dilation == (2, 2)
    assert net.backbone.layer4[0].conv1.dilation == (2, 2) and net.backbone.layer4[1].conv1.dilation == (4, 4)


def test_parameter_counts_and_config():
    r18, r34 = PVNet(backbone="resnet18"), PVNet(backbone="resnet34", views=2)
    # backbone without fc: torchvision resnet18 11,689,512 - fc 513,000; resnet34 21,797,672 - 513,000
    assert count_parameters(r18.backbone) == 11_689_512 - 513_000
    assert count_parameters(r34.backbone) == 21_797_672 - 513_000 + 64 * 3 * 49  # 6-channel conv1
    again = PVNet(**r34.config)
    assert again.config == {"num_keypoints": 9, "backbone": "resnet34", "views": 2}
    assert count_parameters(again) == count_parameters(r34)


def test_views_are_separate_outputs_of_the_stacked_net():
    torch.manual_seed(0)
    net = PVNet(num_keypoints=3, views=2).eval()
    x = torch.randn(1, 6, 32, 40)
    with torch.no_grad():
        out = net(x)
        raw = net.convraw[1].weight.shape[0]
    assert raw == 2 * (2 + 2 * 3)
    assert not torch.allclose(out.seg[:, 0], out.seg[:, 1])


def test_loads_torchvision_layout_state_dict(tmp_path):
    torch.manual_seed(0)
    src = PVNet(views=1)
    state = {k: v.clone() for k, v in src.backbone.state_dict().items()}
    for k in _TV_KEYS:
        assert k in state
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    mono = PVNet(views=1, pretrained=str(path))
    assert torch.equal(mono.backbone.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    stereo = PVNet(views=2, pretrained=path)
    w = state["conv1.weight"]
    assert torch.allclose(stereo.backbone.conv1.weight, torch.cat([w, w], 1) / 2)
    # same image in both views -> same stem response as the mono net
    img = torch.randn(1, 3, 16, 16)
    with torch.no_grad():
        assert torch.allclose(stereo.backbone.conv1(torch.cat([img, img], 1)), mono.backbone.conv1(img), atol=1e-5)
    with pytest.raises(ValueError, match="resnet34"):
        PVNet(backbone="resnet34", pretrained=path)
    with pytest.raises(ValueError, match="pretrained"):
        PVNet(pretrained=tmp_path / "missing.pth")


@pytest.mark.parametrize("head_stride", [1, 2])
def test_a_stereo_network_starts_from_a_trained_mono_checkpoint(tmp_path, head_stride):
    from mvpvnet import checkpoint
    torch.manual_seed(0)
    kw = dict(width=0.25, output_stride=16, head_stride=head_stride)
    mono = PVNet(views=1, **kw)
    for m in mono.modules():  # trained-looking batch-norm statistics, so eval mode is not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    path = tmp_path / "best.pt"
    checkpoint.save({"model_config": mono.config, "model_state": mono.state_dict(), "K": np.eye(3)}, path)
    from mvpvnet.train.runs import pretrained_checkpoint
    start = pretrained_checkpoint(path)
    with pytest.raises(ValueError, match="load_pvnet"):  # the network reads torchvision files only
        PVNet(views=2, pretrained=path, **kw)
    stereo = PVNet(views=2, **kw)
    stereo.load_pvnet(start["model_state"], start["model_config"])
    stereo.eval()
    mono.eval()
    img, other = torch.randn(1, 3, 48, 64), torch.randn(1, 3, 48, 64)
    with torch.no_grad():
        a, b = mono(img), stereo(torch.cat([img, img], 1))
        for v in range(2):  # both views' outputs are the mono network's on the image
            assert torch.allclose(b.seg[:, v], a.seg[:, 0], atol=1e-4)
            assert torch.allclose(b.vector_field[:, v], a.vector_field[:, 0], atol=1e-4)
        assert not torch.allclose(stereo(torch.cat([img, other], 1)).seg[:, 0], a.seg[:, 0], atol=1e-2)
    same = PVNet(views=1, **kw)  # mono from mono: the very weights
    same.load_pvnet(start["model_state"], start["model_config"])
    assert all(torch.equal(x, y) for x, y in zip(same.state_dict().values(), mono.state_dict().values()))
    with pytest.raises(ValueError, match="width"):
        PVNet(views=2, width=0.5, output_stride=16, head_stride=head_stride).load_pvnet(
            start["model_state"], start["model_config"])
    with pytest.raises(ValueError, match="backbone"):
        PVNet(views=2, backbone="resnet34", **kw).load_pvnet(start["model_state"], start["model_config"])
    assert pretrained_checkpoint(None) is None and pretrained_checkpoint("imagenet") is None


def test_normalize_rgb_layouts():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
    a = normalize_rgb(img)
    b = normalize_rgb(torch.from_numpy(img).permute(0, 3, 1, 2))
    c = normalize_rgb(img[0])
    assert a.shape == (2, 3, 5, 7) and a.dtype == torch.float32
    assert torch.allclose(a, b) and torch.allclose(a[:1], c)
    expected = (img[1, 2, 3, 1] / 255.0 - IMAGENET_MEAN[1]) / IMAGENET_STD[1]
    assert a[1, 1, 2, 3].item() == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="images"):
        normalize_rgb(img[..., :2])


def test_bad_arguments_and_input_shapes():
    with pytest.raises(ValueError, match="views"):
        PVNet(views=3)
    with pytest.raises(ValueError, match="backbone"):
        PVNet(backbone="resnet50")
    with pytest.raises(ValueError, match="num_keypoints"):
        PVNet(num_keypoints=0)
    net = PVNet(views=2)
    with pytest.raises(ValueError, match="x"):
        net(torch.zeros(1, 3, 16, 16))
    with pytest.raises(ValueError, match="x"):
        net(torch.zeros(6, 16, 16))


def _torchvision_layout_state(backbone="resnet18"):
    torch.manual_seed(1)
    src = PVNet(backbone=backbone, views=1).backbone.state_dict()
    src["fc.weight"] = torch.zeros(1000, 512)
    return src


def test_imagenet_weights_load_from_the_hub_cache(tmp_path, monkeypatch):
    from mvpvnet.nets.resnet import IMAGENET_URLS
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    (tmp_path / "checkpoints").mkdir()
    src = _torchvision_layout_state()
    torch.save(src, tmp_path / "checkpoints" / IMAGENET_URLS["resnet18"].rsplit("/", 1)[1])
    mono = PVNet(views=1, pretrained="imagenet")
    for k, v in mono.backbone.state_dict().items():
        assert torch.equal(v, src[k]), k
    stereo = PVNet(views=2, pretrained="imagenet")
    w = stereo.backbone.conv1.weight
    # the 6-channel stem: each view's half holds the RGB filters, halved
    assert torch.equal(w[:, :3], src["conv1.weight"] / 2) and torch.equal(w[:, 3:], src["conv1.weight"] / 2)
    with pytest.raises(ValueError, match="width 1 only"):
        PVNet(pretrained="imagenet", width=0.5)


def test_imagenet_offline_fails_at_once_naming_url_and_path_option(tmp_path, monkeypatch):
    import socket
    import time
    from mvpvnet.nets.resnet import IMAGENET_URLS

    def unreachable(*a, **k):
        raise OSError("Network is unreachable")

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    monkeypatch.setattr(socket, "create_connection", unreachable)
    t0 = time.time()
    with pytest.raises(ValueError) as err:
        PVNet(backbone="resnet34", pretrained="imagenet")
    assert time.time() - t0 < 5
    assert IMAGENET_URLS["resnet34"] in str(err.value) and "model.pretrained=PATH" in str(err.value)


def test_cpu_variant_width_and_output_stride():
    net = PVNet(num_keypoints=3, views=1, width=0.25, output_stride=16).eval()
    assert net.config == {"num_keypoints": 3, "backbone": "resnet18", "views": 1, "width": 0.25, "output_stride": 16}
    assert count_parameters(PVNet(**net.config)) == count_parameters(net) < count_parameters(PVNet(3)) / 10
    with torch.no_grad():
        x2s, x4s, x8s, top = net.backbone(torch.randn(1, 3, 64, 96))
        out = net(torch.randn(2, 3, 37, 51))  # not a multiple of 16
    assert top.shape == (1, 128, 4, 6) and x8s.shape == (1, 32, 8, 12)
    assert out.seg.shape == (2, 1, 2, 37, 51) and out.vector_field.shape == (2, 1, 3, 2, 37, 51)
    with pytest.raises(ValueError, match="output_stride"):
        PVNet(output_stride=32)
    with pytest.raises(ValueError, match="width"):
        PVNet(width=0)


def test_head_stride_2_runs_the_last_convolution_at_half_resolution():
    torch.manual_seed(0)
    net = PVNet(num_keypoints=3, views=1, width=0.25, output_stride=16, head_stride=2).eval()
    assert net.config["head_stride"] == 2 and PVNet(**net.config).head_stride == 2
    assert "head_stride" not in PVNet(3).config  # the thesis network's config is unchanged
    full = PVNet(num_keypoints=3, views=1, width=0.25, output_stride=16).eval()
    assert count_parameters(full) == count_parameters(net)  # the same layers, run at another resolution
    full.load_state_dict(net.state_dict())
    x = torch.randn(2, 3, 37, 51)
    with torch.no_grad():
        out = net(x)
        # the reference: the decoder up to conv2s as the thesis head runs it, then convraw at 1/2 by hand
        xp = torch.nn.functional.pad(x, [0, 13, 0, 11], mode="replicate")
        x2s, x4s, x8s, x32 = full.backbone(xp)
        up = lambda t: torch.nn.functional.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=False)  # noqa: E731
        fm = full.conv8s(torch.cat([up(full.head8s(x32)), x8s], 1))
        fm = full.conv4s(torch.cat([up(fm), x4s], 1))
        fm = full.conv2s(torch.cat([up(fm), x2s], 1))
        ref = up(full.convraw(torch.cat([fm, torch.nn.functional.avg_pool2d(xp, 2)], 1)))[:, :, :37, :51]
    assert out.seg.shape == (2, 1, 2, 37, 51) and out.vector_field.shape == (2, 1, 3, 2, 37, 51)
    torch.testing.assert_close(out.seg.reshape(2, 2, 37, 51), ref[:, :2], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.vector_field.reshape(2, 6, 37, 51), ref[:, 2:], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="head_stride"):
        PVNet(head_stride=4)


@pytest.mark.parametrize("kwargs", [dict(backbone="resnet18", views=1, width=0.25, output_stride=16, head_stride=2),
                                    dict(backbone="resnet34", views=2, width=0.125)])
def test_folded_batch_norm_copy_equals_the_network(kwargs):
    from mvpvnet.nets.fuse import fuse_conv_bn, inference_copy
    torch.manual_seed(3)
    net = PVNet(num_keypoints=5, **kwargs).eval()
    with torch.no_grad():  # non-trivial statistics and affine parameters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.4, 1.6)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    fused, n = fuse_conv_bn(net)
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert n == n_bn and not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # the original is untouched
    fast = inference_copy(net)
    x = torch.randn(2, 3 * kwargs["views"], 45, 70)
    with torch.no_grad():
        ref = net(x)
        for out in (fused(x), fast(x.contiguous(memory_format=torch.channels_last))):
            torch.testing.assert_close(out.seg, ref.seg, atol=2e-4, rtol=1e-4)
            torch.testing.assert_close(out.vector_field, ref.vector_field, atol=2e-4, rtol=1e-4)
