"""Evidence-driven view rejection: a view whose evidence fails is dropped and the pose solved again from the
views that remain, down to one; a frame fails only when no set of views gives a supported pose."""
import numpy as np
import torch

from mvpvnet.geometry import project
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.predict.predictor import Predictor
from test_predictor_rig import IMAGES, KP3, R_GT, RIG, T_GT, H, K, RigNet, W

PAIR = RIG[:2]


def _view(T, t=T_GT, noise_deg=0.0, seed=0):
    """Network output of camera T for the object at (R_GT, t): a disc mask and the unit field (rotated by
    Gaussian noise of noise_deg: about 70 degrees is a field of random directions)."""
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


WRONG_T = T_GT + np.array([0.04, -0.02, 0.05])  # a confident network, wrong about this view


def _predict(outs, rig, **kw):
    return Predictor(RigNet(outs), KP3, K, None, mode="parallel", T_cam_ref=rig, **kw).predict(*IMAGES[:len(rig)])


def test_an_ideal_view_and_a_random_field_give_the_ideal_views_pose():
    p = _predict([_view(PAIR[0]), _view(PAIR[1], noise_deg=70.0, seed=1)], PAIR)
    assert p.valid, p.error
    assert p.views_used.tolist() == [True, False]
    assert p.view_errors[0] is None and "inlier ratio" in p.view_errors[1]
    assert np.linalg.norm(p.t - T_GT) < 2e-3


def test_a_confidently_wrong_view_is_dropped_when_the_views_disagree():
    # the wrong view is also the noisier one (larger keypoint covariances): alone, each view passes the
    # rule, and the pose of the lower-variance one wins
    outs = [_view(PAIR[0]), _view(PAIR[1], t=WRONG_T, noise_deg=8.0, seed=5)]
    joint = _predict(outs, PAIR, pnp_kwargs={"reject_ratio": np.inf})
    assert joint.valid and joint.views_used.tolist() == [True, False]
    assert "do not fit the pose of the other views" in joint.view_errors[1]
    assert np.linalg.norm(joint.t - T_GT) < 2e-3
    # either view may be the wrong one: the lost left view is replaced by the right one
    right_only = _predict([_view(PAIR[0], noise_deg=70.0, seed=2), _view(PAIR[1])], PAIR)
    assert right_only.valid and right_only.views_used.tolist() == [False, True], right_only.error
    assert np.linalg.norm(right_only.t - T_GT) < 2e-3


def test_any_number_of_cameras():
    outs = [_view(RIG[0]), _view(RIG[1]), _view(RIG[2], t=WRONG_T, noise_deg=8.0, seed=6)]
    p = _predict(outs, RIG, pnp_kwargs={"reject_ratio": np.inf})
    assert p.valid and p.views_used.tolist() == [True, True, False], p.error
    assert p.view_errors[2].startswith("view camera 2: left out")
    assert np.linalg.norm(p.t - T_GT) < 1e-3


def test_a_frame_fails_only_when_no_view_supports_a_pose():
    p = _predict([_view(PAIR[0], noise_deg=70.0, seed=3), _view(PAIR[1], noise_deg=70.0, seed=4)], PAIR)
    assert not p.valid and "inlier ratio" in p.error
    good = _predict([_view(PAIR[0]), _view(PAIR[1])], PAIR)
    assert good.valid and good.views_used.all() and good.view_errors == [None, None]
