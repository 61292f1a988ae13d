"""mvpvnet-export: TorchScript (and ONNX when installed) equal eager PyTorch, any image size, and run in a Predictor."""
import numpy as np
import pytest
import torch

from mvpvnet.cli.export import main
from mvpvnet.predict.export import is_exported, load_exported
from mvpvnet.nets.pvnet import PVNet
from mvpvnet.predict.folder import predict_folder
from mvpvnet.predict.predictor import Predictor

K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
KP3 = np.random.default_rng(0).uniform(-0.03, 0.03, (9, 3))


def _checkpoint(path, views):
    torch.manual_seed(views)
    net = PVNet(num_keypoints=9, views=views, width=0.125, output_stride=16, head_stride=views).eval()  # both heads
    with torch.no_grad():  # non-trivial batch-norm statistics
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    torch.save({"model_config": net.config, "model_state": net.state_dict(), "keypoints_3d": KP3, "K": K,
                "baseline": 0.1, "min_mask_pixels": 10}, path)
    return net, path


def _compare(net, exported, views):
    g = torch.Generator().manual_seed(1)
    for h, w in ((48, 64), (37, 53), (80, 112)):
        x = torch.randn(2, 3 * views, h, w, generator=g)
        with torch.no_grad():
            a, b = net(x), exported(x)
        assert b.seg.shape == a.seg.shape and b.vector_field.shape == a.vector_field.shape
        assert (a.seg - b.seg).abs().max() < 1e-4 and (a.vector_field - b.vector_field).abs().max() < 1e-4


@pytest.mark.parametrize("views", [1, 2])
def test_torchscript_equals_eager_and_runs_in_the_predictor(tmp_path, views, capsys):
    net, ck = _checkpoint(tmp_path / "ck.pt", views)
    out = tmp_path / "net.ts"
    assert main(["--checkpoint", str(ck), "--format", "torchscript", "--out", str(out)]) == 0
    assert is_exported(out) and not is_exported(ck)
    exported, meta = load_exported(out)
    np.testing.assert_allclose(meta["K"], K)
    np.testing.assert_allclose(meta["keypoints_3d"], KP3)
    assert exported.views == views and exported.num_keypoints == 9
    _compare(net, exported, views)
    mode = "stereo" if views == 2 else "parallel"
    img = np.random.default_rng(2).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    # the eager network as it is (not the fused inference copy, whose float rounding differs at 1e-5)
    p_eager = Predictor(net, KP3, K, 0.1, mode=mode, optimize=False).predict(img, img[::-1].copy())
    p_ts = Predictor(exported, KP3, K, 0.1, mode=mode).predict(img, img[::-1].copy())
    assert np.array_equal(p_eager.masks, p_ts.masks)
    np.testing.assert_allclose(p_eager.keypoints_px, p_ts.keypoints_px, atol=1e-3)
    # an existing --out is kept
    capsys.readouterr()
    assert main(["--checkpoint", str(ck), "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_predict_folder_runs_an_exported_network(tmp_path):
    import cv2
    net, ck = _checkpoint(tmp_path / "ck.pt", 1)
    assert main(["--checkpoint", str(ck), "--out", str(tmp_path / "net.ts")]) == 0
    d = tmp_path / "in"
    d.mkdir()
    for s in "LR":
        cv2.imwrite(str(d / f"a_{s}.png"), np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8))
    a = predict_folder(ck, d, tmp_path / "o1", mode="parallel", progress=False).records[0]
    b = predict_folder(tmp_path / "net.ts", d, tmp_path / "o2", mode="parallel", progress=False).records[0]
    c = predict_folder(ck, d, tmp_path / "o3", mode="parallel", network=tmp_path / "net.ts", progress=False).records[0]
    for r in (b, c):
        np.testing.assert_allclose(np.asarray(r["keypoints_px"], float), np.asarray(a["keypoints_px"], float), atol=1e-3)


def test_bad_checkpoint_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    assert main(["--checkpoint", str(bad), "--out", str(tmp_path / "n.ts")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mvpvnet-export: --checkpoint:") and "\n" not in err


def test_onnx_equals_eager(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    for views in (1, 2):
        net, ck = _checkpoint(tmp_path / f"ck{views}.pt", views)
        out = tmp_path / f"net{views}.onnx"
        assert main(["--checkpoint", str(ck), "--format", "onnx", "--out", str(out)]) == 0
        exported, meta = load_exported(out)
        assert exported.views == views
        _compare(net, exported, views)


@pytest.mark.parametrize("views", [1, 2])
def test_onnxruntime_runtime_equals_pytorch_in_the_predictor(tmp_path, views):
    pytest.importorskip("onnxruntime")
    net, _ = _checkpoint(tmp_path / "ck.pt", views)
    mode = "stereo" if views == 2 else "parallel"
    torch_pred = Predictor(net, KP3, K, 0.1, mode=mode, min_mask_pixels=10)
    ort_pred = Predictor(net, KP3, K, 0.1, mode=mode, min_mask_pixels=10, runtime="onnxruntime")
    assert ort_pred.runtime == "onnxruntime" and ort_pred._forward_net.session is not None
    _compare(torch_pred._forward_net, ort_pred._forward_net, views)
    g = np.random.default_rng(2)
    left, right = (g.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(2))
    a, b = torch_pred.predict(left, right), ort_pred.predict(left, right)
    np.testing.assert_array_equal(a.masks, b.masks)  # the same network outputs: the same masks and votes
    np.testing.assert_allclose(a.keypoints_px, b.keypoints_px, atol=1e-2)


def test_a_runtime_that_is_not_one_is_refused_by_name():
    net = PVNet(num_keypoints=9, width=0.125, output_stride=16).eval()
    with pytest.raises(ValueError, match="runtime"):
        Predictor(net, KP3, K, 0.1, mode="mono", runtime="tensorrt")
