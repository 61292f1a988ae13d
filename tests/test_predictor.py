import numpy as np
import pytest
import torch

from mvpvnet.geometry import project
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.nets.pvnet import PVNet, PVNetOutput
from mvpvnet.predict.frame_pose import PosePrediction
from mvpvnet.predict.predictor import Predictor

H, W = 120, 200
K = np.array([[260.0, 0.0, 99.5], [0.0, 260.0, 59.5], [0.0, 0.0, 1.0]])
BASELINE = 0.1
rng = np.random.default_rng(4)
KP3 = np.vstack([rng.uniform(-0.04, 0.04, (8, 3)), np.zeros((1, 3))])


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


R_GT = _rot([0.3, 1.0, 0.2], 35.0)
T_GT = np.array([0.03, -0.02, 0.55])


def _ideal_view(t_view):
    """Ideal network output for one view: a disc mask around the object and the exact unit field."""
    kp = project(KP3, K, R_GT, t_view)
    vv, uu = np.mgrid[0:H, 0:W]
    c = kp[-1]
    mask = (uu - c[0]) ** 2 + (vv - c[1]) ** 2 < 22.0**2
    m = torch.from_numpy(mask)
    field = vector_field_target(m[None, None], torch.from_numpy(kp).float()[None, None])[0, 0]
    seg = torch.where(m, torch.tensor(8.0), torch.tensor(-8.0))
    seg = torch.stack([-seg, seg])
    return seg, field, kp


LEFT_OUT = _ideal_view(T_GT)
RIGHT_OUT = _ideal_view(T_GT + np.array([-BASELINE, 0.0, 0.0]))


class IdealNet(torch.nn.Module):
    """Stands in for a trained PVNet: returns the ideal outputs of the view it is shown.

    The left test image is black and the right one white, which is how it tells them apart.
    """

    def __init__(self, views):
        super().__init__()
        self.views, self.num_keypoints, self.backbone_name = views, len(KP3), "ideal"
        self.dummy = torch.nn.Parameter(torch.zeros(1))

    def _one(self, img):
        seg, field, _ = LEFT_OUT if img.mean() < 0 else RIGHT_OUT
        return seg, field

    def forward(self, x):
        B = x.shape[0]
        if self.views == 1:
            outs = [self._one(x[b]) for b in range(B)]
            return PVNetOutput(torch.stack([o[0] for o in outs])[:, None], torch.stack([o[1] for o in outs])[:, None])
        seg = torch.stack([torch.stack([LEFT_OUT[0], RIGHT_OUT[0]])] * B)
        field = torch.stack([torch.stack([LEFT_OUT[1], RIGHT_OUT[1]])] * B)
        return PVNetOutput(seg, field)


LEFT = np.zeros((H, W, 3), np.uint8)
RIGHT = np.full((H, W, 3), 255, np.uint8)


def _rot_err_deg(R):
    return np.rad2deg(np.arccos(np.clip((np.trace(R.T @ R_GT) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("mode,backend", [("mono", "torch"), ("parallel", "torch"), ("stereo", "torch"),
                                          ("parallel", "cpp")])
def test_ideal_outputs_give_the_pose(mode, backend):
    net = IdealNet(2 if mode == "stereo" else 1)
    pred = Predictor(net, KP3, K, BASELINE, mode=mode, voting_kwargs={"backend": backend})
    p = pred.predict(LEFT, None if mode == "mono" else RIGHT)
    assert isinstance(p, PosePrediction) and p.valid, p.error
    assert np.linalg.norm(p.t - T_GT) < 1e-3
    assert _rot_err_deg(p.R) < 0.1
    V = 1 if mode == "mono" else 2
    assert p.keypoints_px.shape == (V, 9, 2) and p.keypoint_cov_px2.shape == (V, 9, 2, 2)
    assert p.masks.shape == (V, H, W) and p.views_used.shape == (V,) and bool(p.views_used.all())
    np.testing.assert_allclose(p.keypoints_px[0], LEFT_OUT[2], atol=0.05)
    if V == 2:
        np.testing.assert_allclose(p.keypoints_px[1], RIGHT_OUT[2], atol=0.05)
    assert set(p.timings_ms) == {"network", "voting", "priors", "pnp", "total"}
    assert all(v >= 0 for v in p.timings_ms.values())


def test_batch_and_tensor_input_and_no_priors():
    pred = Predictor(IdealNet(1), KP3, K, BASELINE, mode="parallel", priors=False)
    left = torch.from_numpy(np.stack([LEFT, LEFT])).permute(0, 3, 1, 2)  # (B,3,H,W) uint8
    right = torch.from_numpy(np.stack([RIGHT, RIGHT])).permute(0, 3, 1, 2)
    ps = pred.predict(left, right)
    assert isinstance(ps, list) and len(ps) == 2
    for p in ps:
        assert p.valid and np.linalg.norm(p.t - T_GT) < 1e-3 and _rot_err_deg(p.R) < 0.1


class EmptyNet(IdealNet):
    def forward(self, x):
        out = super().forward(x)
        return PVNetOutput(torch.stack([out.seg[:, :, 0] * 0 + 5, out.seg[:, :, 1] * 0 - 5], 2), out.vector_field)


def test_no_detection_is_invalid_not_identity():
    p = Predictor(EmptyNet(1), KP3, K, BASELINE, mode="mono", priors=False).predict(LEFT)
    assert not p.valid and p.pnp is None and p.error
    assert np.all(np.isnan(p.R)) and np.all(np.isnan(p.t))
    assert not p.keypoint_valid.any() and not p.views_used.any()
    # with the detection prior the empty mask becomes a forced detection of >= min_mask_pixels
    p = Predictor(EmptyNet(1), KP3, K, BASELINE, mode="mono", min_mask_pixels=40).predict(LEFT)
    assert p.masks[0].sum() >= 40


def test_wrong_inputs_raise():
    mono = Predictor(IdealNet(1), KP3, K, None, mode="mono")
    with pytest.raises(ValueError, match="left"):
        mono.predict(LEFT[..., :2])
    with pytest.raises(ValueError, match="left"):
        mono.predict(LEFT.astype(np.float32))
    with pytest.raises(ValueError, match="right"):
        mono.predict(LEFT, RIGHT)
    par = Predictor(IdealNet(1), KP3, K, BASELINE, mode="parallel")
    with pytest.raises(ValueError, match="right"):
        par.predict(LEFT)
    with pytest.raises(ValueError, match="right"):
        par.predict(LEFT, RIGHT[:-1])
    with pytest.raises(ValueError, match="net"):
        Predictor(IdealNet(1), KP3, K, BASELINE, mode="stereo")
    with pytest.raises(ValueError, match="keypoints_3d"):
        Predictor(IdealNet(1), KP3[:5], K, BASELINE)
    with pytest.raises(ValueError, match="K"):
        Predictor(IdealNet(1), KP3, K[:2], BASELINE)
    with pytest.raises(ValueError, match="baseline"):
        Predictor(IdealNet(1), KP3, K, None, mode="parallel")
    with pytest.raises(ValueError, match="mode"):
        Predictor(IdealNet(1), KP3, K, BASELINE, mode="triple")
    with pytest.raises(ValueError, match="priors"):
        Predictor(IdealNet(1), KP3, K, BASELINE, priors={"detection", "bogus"})
    with pytest.raises(ValueError, match="voting_kwargs: backend: expected one of"):
        Predictor(IdealNet(1), KP3, K, BASELINE, voting_kwargs={"backend": "fast"})
    # the voting options are checked when the predictor is made, not at its first prediction
    for bad in ({"n_hypotheses": float("inf")}, {"seed": -1}, {"inlier_cos": "0.99"}):
        with pytest.raises(ValueError, match=f"voting_kwargs: {next(iter(bad))}: expected"):
            Predictor(IdealNet(1), KP3, K, BASELINE, voting_kwargs=bad)
    for bad in (float("inf"), 0, "50", 2.5):
        with pytest.raises(ValueError, match="min_mask_pixels: expected an integer"):
            Predictor(IdealNet(1), KP3, K, BASELINE, min_mask_pixels=bad)


def test_from_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    net = PVNet(num_keypoints=9, backbone="resnet18", views=2)
    path = tmp_path / "ck.pt"
    torch.save({"model_config": net.config, "model_state": net.state_dict(), "keypoints_3d": KP3, "K": K,
                "baseline": BASELINE, "min_mask_pixels": 77}, path)
    pred = Predictor.from_checkpoint(path)
    assert pred.mode == "stereo" and pred.min_mask_pixels == 77 and pred.baseline == BASELINE
    for a, b in zip(pred.net.state_dict().values(), net.state_dict().values()):
        assert torch.equal(a, b)
    img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    p = pred.predict(img, img)  # an untrained net: any outcome, but a well-formed one
    assert p.keypoints_px.shape == (2, 9, 2) and p.masks.shape == (2, H, W)
    assert not p.valid or bool(np.all(np.isfinite(p.t)))
    assert p.valid or p.error
    small = img[:40, :56]
    with pytest.raises(ValueError, match="56x40"):  # images that do not fit the checkpoint's K
        pred.predict(small, small)
    with pytest.raises(ValueError, match="path"):
        Predictor.from_checkpoint(tmp_path / "nope.pt")


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_pose_cov_comes_from_the_solver(mode):
    p = Predictor(IdealNet(2 if mode == "stereo" else 1), KP3, K, BASELINE, mode=mode).predict(
        LEFT, None if mode == "mono" else RIGHT)
    assert p.valid and p.pose_cov.shape == (6, 6)
    np.testing.assert_array_equal(p.pose_cov, p.pnp.cov)
    assert np.all(np.linalg.eigvalsh(p.pose_cov) > 0)
    assert Predictor(EmptyNet(1), KP3, K, BASELINE, mode="mono", priors=False).predict(LEFT).pose_cov is None
