"""Predictor(mode="parallel") on a calibrated rig of V >= 3 cameras."""
import numpy as np
import pytest
import torch

from mvpvnet.geometry import project
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.nets.pvnet import PVNetOutput
from mvpvnet.pnp.api import solve_multiview_pnp
from mvpvnet.predict.predictor import Predictor

H, W = 120, 200
K = np.array([[260.0, 0.0, 99.5], [0.0, 260.0, 59.5], [0.0, 0.0, 1.0]])
rng = np.random.default_rng(7)
KP3 = np.vstack([rng.uniform(-0.04, 0.04, (8, 3)), np.zeros((1, 3))])
R_GT = np.array([[0.9362934, -0.2896295, 0.1986693], [0.3129918, 0.9447025, -0.0978434],
                 [-0.1593451, 0.1537920, 0.9751703]])
T_GT = np.array([0.02, 0.01, 0.6])


def _T(tx=0.0, ty=0.0, yaw_deg=0.0):
    """camera <- reference: a camera at (-tx, -ty) in the reference frame, turned by yaw about y."""
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [tx, ty, 0.0]
    return T


RIG = [np.eye(4), _T(tx=-0.1), _T(ty=0.08, yaw_deg=4.0)]  # left, right, a camera above turned by 4 degrees
GREYS = (0, 255, 128)  # how the net tells the views apart


def _ideal(T, noise_deg=0.0, seed=0, t=T_GT):
    """Network output of camera T for the object at (R_GT, t): a disc mask and the unit field, rotated by
    Gaussian noise of noise_deg (about 70 degrees is a field of random directions)."""
    x = (T[:3, :3] @ (KP3 @ R_GT.T + t).T).T + T[:3, 3]
    kp = project(x, K, np.eye(3), np.zeros(3))
    vv, uu = np.mgrid[0:H, 0:W]
    m = torch.from_numpy((uu - kp[-1, 0]) ** 2 + (vv - kp[-1, 1]) ** 2 < 22.0 ** 2)
    field = vector_field_target(m[None, None], torch.from_numpy(kp).float()[None, None])[0, 0]
    if noise_deg:
        g = torch.Generator().manual_seed(seed)
        a = torch.deg2rad(torch.tensor(noise_deg)) * torch.randn(field.shape[0], H, W, generator=g)
        c, s = torch.cos(a), torch.sin(a)
        field = torch.stack([c * field[:, 0] - s * field[:, 1], s * field[:, 0] + c * field[:, 1]], 1)
    seg = torch.where(m, torch.tensor(8.0), torch.tensor(-8.0))
    return torch.stack([-seg, seg]), field, kp


class RigNet(torch.nn.Module):
    """Stands in for a trained views=1 PVNet: the ideal output of the camera whose grey image it sees."""

    def __init__(self, outputs):
        super().__init__()
        self.views, self.num_keypoints, self.backbone_name = 1, len(KP3), "ideal"
        self.outputs = outputs
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, x):
        # normalised grey g/255 -> the view whose grey is nearest
        means = x.mean(dim=(1, 2, 3))
        ref = torch.tensor([((g / 255.0) - 0.45) / 0.226 for g in GREYS])
        idx = [int(torch.argmin((ref - m).abs())) for m in means]
        self.seen.append(idx)
        seg = torch.stack([self.outputs[i][0] for i in idx])[:, None]
        field = torch.stack([self.outputs[i][1] for i in idx])[:, None]
        return PVNetOutput(seg, field)


IMAGES = [np.full((H, W, 3), g, np.uint8) for g in GREYS]


def test_three_cameras_give_the_pose_and_every_view_is_used():
    outs = [_ideal(T) for T in RIG]
    net = RigNet(outs)
    pred = Predictor(net, KP3, K, None, mode="parallel", T_cam_ref=RIG)
    assert pred.views == 3 and pred.view_names == ("left", "right", "camera 2")
    p = pred.predict(*IMAGES)
    assert p.valid, p.error
    assert net.seen == [[0, 1, 2]]  # one batched forward over the three cameras, in rig order
    assert p.keypoints_px.shape == (3, 9, 2) and p.masks.shape == (3, H, W)
    for v in range(3):
        np.testing.assert_allclose(p.keypoints_px[v], outs[v][2], atol=0.05)
    assert bool(p.views_used.all())
    assert np.linalg.norm(p.t - T_GT) < 1e-3
    assert np.abs(p.R - R_GT).max() < 1e-3
    assert p.pose_cov.shape == (6, 6)
    # the same as predict_views, and as the solver run on the voted keypoints directly
    q = pred.predict_views(IMAGES)
    np.testing.assert_allclose(q.t, p.t)
    ref = solve_multiview_pnp(KP3, list(p.keypoints_px), [K] * 3, RIG, list(p.keypoint_cov_px2),
                              valid=list(p.keypoint_valid), weighting="mahalanobis", init="lowest_variance")
    np.testing.assert_allclose(p.t, ref.t, atol=1e-9)


def test_batches_keep_frames_and_cameras_apart():
    pred = Predictor(RigNet([_ideal(T) for T in RIG]), KP3, K, None, mode="parallel", T_cam_ref=RIG)
    batch = [np.stack([img, img]) for img in IMAGES]
    ps = pred.predict(*batch)
    assert len(ps) == 2 and all(p.valid and np.linalg.norm(p.t - T_GT) < 1e-3 for p in ps)


def test_a_bad_third_view_is_rejected():
    outs = [_ideal(RIG[0], 1.0, 1), _ideal(RIG[1], 1.0, 2), _ideal(RIG[2], 70.0, 3)]  # camera 2: near random
    pred = Predictor(RigNet(outs), KP3, K, None, mode="parallel", T_cam_ref=RIG, chi2_quantile=False)
    p = pred.predict(*IMAGES)
    assert p.views_used.tolist() == [True, True, False]
    assert p.view_scores[2] > 3 * min(p.view_scores[:2])
    assert np.linalg.norm(p.t - T_GT) < 0.01


def test_more_cameras_beat_two_under_vote_noise():
    """Averaged over frames, the third camera's extra evidence lowers the translation error."""
    errs = {2: [], 3: []}
    for seed in range(12):  # 12 deg of vote noise: at a few degrees the voted keypoints are too good to tell
        outs = [_ideal(T, 12.0, 10 * seed + v) for v, T in enumerate(RIG)]
        for n in (2, 3):
            pred = Predictor(RigNet(outs[:n]), KP3, K, None, mode="parallel", T_cam_ref=RIG[:n],
                             pnp_kwargs={"reject_ratio": np.inf}, voting_kwargs={"seed": seed})
            p = pred.predict(*IMAGES[:n])
            errs[n].append(np.linalg.norm(p.t - T_GT))
    assert np.mean(errs[3]) < np.mean(errs[2])


def test_rig_arguments_are_checked():
    net = RigNet([_ideal(T) for T in RIG])
    with pytest.raises(ValueError, match="T_cam_ref: mode 'mono'"):
        Predictor(net, KP3, K, None, mode="mono", T_cam_ref=RIG)
    with pytest.raises(ValueError, match=r"T_cam_ref: mode 'parallel' takes >= 2"):
        Predictor(net, KP3, K, None, mode="parallel", T_cam_ref=RIG[:1])
    bad = [RIG[0], RIG[1], np.diag([1.0, 1.0, -1.0, 1.0])]
    with pytest.raises(ValueError, match=r"T_cam_ref\[2\]: not a rigid"):
        Predictor(net, KP3, K, None, mode="parallel", T_cam_ref=bad)
    with pytest.raises(ValueError, match=r"T_cam_ref\[1\]: expected a finite \(4, 4\)"):
        Predictor(net, KP3, K, None, mode="parallel", T_cam_ref=[RIG[0], np.eye(3)])
    with pytest.raises(ValueError, match="K: expected"):
        Predictor(net, KP3, np.stack([K, K]), None, mode="parallel", T_cam_ref=RIG)
    pred = Predictor(net, KP3, K, None, mode="parallel", T_cam_ref=RIG)
    with pytest.raises(ValueError, match="3 cameras, got 2 images"):
        pred.predict(IMAGES[0], IMAGES[1])
    with pytest.raises(ValueError, match="camera 2: shape"):
        pred.predict(IMAGES[0], IMAGES[1], IMAGES[2][:-1])
