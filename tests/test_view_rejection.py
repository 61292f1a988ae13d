"""Evidence-driven view rejection: a view whose evidence fails is dropped and the pose solved again from the
views that remain, down to one; a frame fails only when no set of views gives a supported pose."""
import numpy as np
import pytest
import torch

from mvpvnet.predict.predictor import Predictor
from test_predictor_rig import IMAGES, KP3, RIG, T_GT, K, RigNet, _ideal

PAIR = RIG[:2]


WRONG_T = T_GT + np.array([0.04, -0.02, 0.05])  # a confident network, wrong about this view


def _predict(outs, rig, **kw):
    return Predictor(RigNet(outs), KP3, K, None, mode="parallel", T_cam_ref=rig, **kw).predict(*IMAGES[:len(rig)])


def test_an_ideal_view_and_a_random_field_give_the_ideal_views_pose():
    p = _predict([_ideal(PAIR[0]), _ideal(PAIR[1], 70.0, 1)], PAIR)
    assert p.valid, p.error
    assert p.views_used.tolist() == [True, False]
    assert p.view_errors[0] is None and "inlier ratio" in p.view_errors[1]
    assert np.linalg.norm(p.t - T_GT) < 2e-3


def test_a_confidently_wrong_view_is_dropped_when_the_views_disagree():
    # alone, each view passes the rule: the pose of the reference camera's view is kept (what Mono gives) and
    # the other is named as supporting another pose
    outs = [_ideal(PAIR[0]), _ideal(PAIR[1], 8.0, 5, t=WRONG_T)]
    joint = _predict(outs, PAIR, pnp_kwargs={"reject_ratio": np.inf})
    assert joint.valid and joint.views_used.tolist() == [True, False]
    assert "it supports alone a pose 4" in joint.view_errors[1] and "line of sight" in joint.view_errors[1]
    assert np.linalg.norm(joint.t - T_GT) < 2e-3
    # the same when the wrong view is the lower-variance one (a right image of another scene, sharp)
    outs = [_ideal(PAIR[0], 1.0, 5), _ideal(PAIR[1], t=WRONG_T)]
    sharp_wrong = _predict(outs, PAIR, pnp_kwargs={"reject_ratio": np.inf})
    assert sharp_wrong.valid and sharp_wrong.views_used.tolist() == [True, False], sharp_wrong.error
    assert np.linalg.norm(sharp_wrong.t - T_GT) < 5e-3
    # either view may be the wrong one: the lost left view is replaced by the right one
    right_only = _predict([_ideal(PAIR[0], 70.0, 2), _ideal(PAIR[1])], PAIR)
    assert right_only.valid and right_only.views_used.tolist() == [False, True], right_only.error
    assert np.linalg.norm(right_only.t - T_GT) < 2e-3


def _partial(out, radius_px=10.0):
    """The output ``out`` with its mask cut to a disc of ``radius_px`` about the object's centre keypoint."""
    seg, field, kp = out
    vv, uu = np.mgrid[0:seg.shape[1], 0:seg.shape[2]]
    inside = torch.from_numpy((uu - kp[-1, 0]) ** 2 + (vv - kp[-1, 1]) ** 2 < radius_px ** 2)
    return torch.stack([-(s := torch.where(inside, seg[1], torch.tensor(-8.0))), s]), field, kp


def test_a_partial_mask_joins_a_view_that_passes_but_never_stands_alone():
    # N_min 1000 px: the ideal discs hold ~1500 px, the partial one ~310 px (above the joint floor of 250)
    small = _partial(_ideal(PAIR[1]))
    assert 250 <= int((small[0][1] > 0).sum()) < 1000
    p = _predict([_ideal(PAIR[0]), small], PAIR, min_mask_pixels=1000)
    assert p.valid and p.views_used.tolist() == [True, True], (p.error, p.view_errors)
    assert np.linalg.norm(p.t - T_GT) < 2e-3
    # beside a lost view it is not enough: no view holds N_min
    alone = _predict([_ideal(PAIR[0], 70.0, 3), small], PAIR, min_mask_pixels=1000)
    assert not alone.valid and "fewer than the detection prior's 1000" in alone.error, alone.error
    # below the joint floor it is left out, and says so
    tiny = _partial(_ideal(PAIR[1]), 6.0)
    p = _predict([_ideal(PAIR[0]), tiny], PAIR, min_mask_pixels=1000)
    assert p.valid and p.views_used.tolist() == [True, False]
    assert "fewer than the detection prior's 1000" in p.view_errors[1]


def _faint(out):
    """The output ``out`` with the network's object probability 0.45 on its disc (0.5 is its mask's threshold):
    the network calls no pixel object, and the detection prior makes the mask."""
    seg, field, kp = out
    faint = torch.where(seg[1] > 0, torch.tensor(-0.1), torch.tensor(-8.0))
    return torch.stack([-faint, faint]), field, kp


def test_a_mask_the_detection_prior_made_joins_a_view_that_passes_but_never_stands_alone():
    # with the network's own detection in the other view it joins the solve, as a partial mask does
    p = _predict([_ideal(PAIR[0]), _faint(_ideal(PAIR[1]))], PAIR)
    assert p.mask_score[0] > 0.5 >= p.mask_score[1]
    assert p.valid and p.views_used.tolist() == [True, True], (p.error, p.view_errors)
    assert np.linalg.norm(p.t - T_GT) < 2e-3
    # alone (the other view lost), or beside a partial mask of the network's own, it gives no valid pose
    alone = _predict([_faint(_ideal(PAIR[0])), _ideal(PAIR[1], 70.0, 3)], PAIR)
    assert not alone.valid and "no used view's mask is the network's own detection" in alone.error, alone.error
    both = _predict([_faint(_ideal(PAIR[0])), _faint(_ideal(PAIR[1]))], PAIR)
    assert not both.valid and "no used view's mask is the network's own detection" in both.error, both.error
    beside_partial = _predict([_partial(_ideal(PAIR[0])), _faint(_ideal(PAIR[1]))], PAIR, min_mask_pixels=1000)
    assert not beside_partial.valid and "fewer than the detection prior's 1000" in beside_partial.error
    mono = Predictor(RigNet([_faint(_ideal(PAIR[0]))]), KP3, K, None, mode="mono").predict(IMAGES[0])
    assert np.linalg.norm(mono.t - T_GT) < 2e-3  # the prior's mask still gives the pose, kept for inspection
    assert not mono.valid and "detection prior" in mono.error, mono.error


def test_any_number_of_cameras():
    outs = [_ideal(RIG[0]), _ideal(RIG[1]), _ideal(RIG[2], 8.0, 6, t=WRONG_T)]
    p = _predict(outs, RIG, pnp_kwargs={"reject_ratio": np.inf})
    assert p.valid and p.views_used.tolist() == [True, True, False], p.error
    assert p.view_errors[2].startswith("view camera 2: left out")
    assert np.linalg.norm(p.t - T_GT) < 1e-3


def test_two_views_that_support_different_poses_without_the_reference_camera_are_not_valid():
    outs = [_ideal(RIG[0], 70.0, 3), _ideal(RIG[1]), _ideal(RIG[2], t=WRONG_T)]
    p = _predict(outs, RIG, pnp_kwargs={"reject_ratio": np.inf})
    assert not p.valid and p.error.startswith("the views disagree: view camera 2 supports alone a pose"), p.error
    # views that agree across the line of sight, the other one off in depth only, are one pose
    along = T_GT * 1.03
    p = _predict([_ideal(RIG[0], 70.0, 3), _ideal(RIG[1]), _ideal(RIG[2], t=along)], RIG,
                 pnp_kwargs={"reject_ratio": np.inf})
    assert p.valid, (p.error, p.view_errors)


def test_a_frame_fails_only_when_no_view_supports_a_pose():
    p = _predict([_ideal(PAIR[0], 70.0, 3), _ideal(PAIR[1], 70.0, 4)], PAIR)
    assert not p.valid and "inlier ratio" in p.error
    good = _predict([_ideal(PAIR[0]), _ideal(PAIR[1])], PAIR)
    assert good.valid and good.views_used.all() and good.view_errors == [None, None]


def test_with_trained_weights_parallel_has_a_pose_wherever_mono_has_one(trained_run):
    from mvpvnet.data.tod import TODDataset
    checkpoint, root = trained_run
    mono = Predictor.from_checkpoint(checkpoint, mode="mono")
    parallel = Predictor.from_checkpoint(checkpoint, mode="parallel")
    ds = TODDataset(root, "bottle_0")
    mono_posed = parallel_posed = 0
    for i in range(len(ds)):
        s = ds[i]
        m, p = mono.predict(s.left), parallel.predict(s.left, s.right)
        mono_posed += m.valid
        parallel_posed += p.valid
        assert p.valid or not m.valid, (i, m.error, p.error, p.view_errors)
    assert mono_posed >= 3 and parallel_posed >= mono_posed


def test_with_trained_weights_garbage_is_never_valid(trained_run):
    checkpoint, _ = trained_run
    H, W = 180, 320  # the size the tiny run was trained at
    rng = np.random.default_rng(0)
    garbage = {"black": np.zeros((H, W, 3), np.uint8), "white": np.full((H, W, 3), 255, np.uint8),
               "noise": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
               "checkerboard": (np.indices((H, W)).sum(0) // 16 % 2 * 255).astype(np.uint8)[..., None].repeat(3, -1)}
    for mode in ("mono", "parallel"):
        for seed in range(6):
            pred = Predictor.from_checkpoint(checkpoint, mode=mode, voting_kwargs={"seed": seed})
            for name, img in garbage.items():
                p = pred.predict(img) if mode == "mono" else pred.predict(img, img)
                assert not p.valid, (mode, seed, name, p.view_errors)
        batch = np.stack(list(garbage.values()) * 4)
        pred = Predictor.from_checkpoint(checkpoint, mode=mode)
        ps = pred.predict(batch) if mode == "mono" else pred.predict(batch, batch[::-1].copy())
        assert not any(p.valid for p in ps), mode


def test_with_trained_weights_the_table_without_the_object_is_never_valid(trained_run):
    from mvpvnet.data.synth.generate import render_stereo_frame
    checkpoint, _ = trained_run
    # the scenes of the tiny run's data (conftest), re-rendered with the object taken away
    frames = [render_stereo_frame("bottle_0", texture, pose, 0, scale=0.25, seed=1, texture_per_pose=True,
                                  with_object=False) for texture in (0, 1) for pose in range(4)]
    for mode in ("mono", "parallel"):
        for seed in range(3):
            pred = Predictor.from_checkpoint(checkpoint, mode=mode, voting_kwargs={"seed": seed})
            for i, f in enumerate(frames):
                p = pred.predict(f.left) if mode == "mono" else pred.predict(f.left, f.right)
                assert not p.valid, (mode, seed, i, p.view_errors)


def test_with_trained_weights_a_right_image_of_another_scene_never_gives_that_scenes_pose(trained_run):
    from mvpvnet.data.tod import TODDataset
    checkpoint, root = trained_run
    mono = Predictor.from_checkpoint(checkpoint, mode="mono")
    parallel = Predictor.from_checkpoint(checkpoint, mode="parallel")
    ds = TODDataset(root, "bottle_0")
    n, checked = len(ds), 0
    for i in range(n):
        for j in range(n):
            left, other = ds[i], ds[j]
            # another scene whose object lies on other rows (on the same rows, a right image of another scene
            # is a stereo view of an object at another depth: only the apparent sizes tell, within noise)
            if i == j or abs(left.keypoints_left[:, 1].mean() - other.keypoints_right[:, 1].mean()) < 8:
                continue
            m, p = mono.predict(left.left), parallel.predict(left.left, other.right)
            # a pose on the left view is the left view's (what Mono gives), never the other scene's; where Mono has
            # a pose, Parallel has that one or none. Only a left view that gives nothing (Mono invalid too) leaves
            # the right image alone, whose own scene's pose no evidence can tell from a right one
            if p.valid and (p.views_used[0] or m.valid):
                assert m.valid and p.views_used[0] and np.linalg.norm(p.t - m.t) < 0.01, \
                    (i, j, p.views_used, p.view_errors)
            checked += 1
            break
    assert checked >= 6


def test_with_trained_weights_a_focal_length_beyond_the_training_depths_is_never_valid(trained_run):
    import torch
    from mvpvnet.data.splits import leave_one_texture_out
    from mvpvnet.data.tod import TODDataset
    from mvpvnet.predict.validity import DEPTH_MARGIN
    checkpoint, root = trained_run
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    ds = TODDataset(root, "bottle_0")
    split = leave_one_texture_out(ds, 0, 0.1, 0)  # the demo recipe's split (conftest)
    z = np.array([ds.label(i).t[2] for i in split.train])
    near, far = ck["depth_range_m"]  # the training depths, scale augmentation 0.8-1.2 included
    assert near == pytest.approx(z.min() / 1.2) and far == pytest.approx(z.max() / 0.8)
    # a focal length f times too long puts every pose at about f times its depth: beyond the trained depths
    # (and their margin) for every frame once f exceeds far * margin / (the nearest test depth)
    z_test = np.array([ds.label(i).t[2] for i in split.test])
    factor = 1.25 * far * DEPTH_MARGIN / z_test.min()  # 1.25: room for the error of the depth itself
    for mode in ("mono", "parallel"):
        K = np.array(ck["K"], np.float64)
        K[0, 0] *= factor
        K[1, 1] *= factor
        pred = Predictor.from_checkpoint(checkpoint, mode=mode, K=K)
        for i in split.test:
            s = ds[i]
            p = pred.predict(s.left) if mode == "mono" else pred.predict(s.left, s.right)
            assert not p.valid, (mode, i, p.t)
