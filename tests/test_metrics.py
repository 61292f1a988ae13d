"""Metrics: hand-computed cases and slow, obvious references."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvpvnet.eval import (
    PoseRecord,
    add_error_m,
    adds_error_m,
    auc,
    evaluate_pose,
    keypoint_errors_m,
    mask_correct,
    mask_iou,
    projection_error_px,
    rotation_error_deg,
    summarize,
    translation_error_m,
)

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
I3 = np.eye(3)


def rot_z(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def cylinder_points(n=64, radius=0.03, half_height=0.05):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.c_[radius * np.cos(a), radius * np.sin(a)]
    return np.concatenate([np.c_[ring, np.full(n, z)] for z in (-half_height, 0.0, half_height)])


def test_add_hand_computed():
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    t_gt = np.array([0, 0, 1.0])
    assert add_error_m(I3, t_gt + [0, 0.01, 0], I3, t_gt, pts) == pytest.approx(0.01)
    # 180° about z: the origin stays, (0.1,0,0) moves by 0.2 -> mean 0.1
    assert add_error_m(rot_z(180), t_gt, I3, t_gt, pts) == pytest.approx(0.1)
    np.testing.assert_allclose(keypoint_errors_m(rot_z(180), t_gt, I3, t_gt, pts), [0.0, 0.2], atol=1e-12)


def test_adds_of_symmetric_object_turned_about_its_axis_is_zero():
    pts = cylinder_points()
    t = np.array([0.02, -0.01, 0.6])
    R_gt = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    R_est = R_gt @ rot_z(360 / 64 * 5)  # 5 steps of the sampled ring about the model's z axis
    assert adds_error_m(R_est, t, R_gt, t, pts) == pytest.approx(0.0, abs=1e-12)
    assert add_error_m(R_est, t, R_gt, t, pts) > 0.01


def test_adds_matches_brute_force_reference_and_batches():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)) * 0.05
    Rs = Rotation.from_rotvec(rng.normal(size=(4, 3)) * 0.3).as_matrix()
    ts = rng.normal(size=(4, 3)) * 0.01 + [0, 0, 0.5]
    batch = adds_error_m(Rs, ts, I3, np.array([0, 0, 0.5]), pts, chunk=7)
    assert batch.shape == (4,)
    for b in range(4):
        est = pts @ Rs[b].T + ts[b]
        gt = pts + [0, 0, 0.5]
        # for each true point the closest estimated point (Hinterstoisser's ADD-S)
        ref = np.mean([min(np.linalg.norm(g - e) for e in est) for g in gt])
        assert batch[b] == pytest.approx(ref, rel=1e-12)
        assert add_error_m(Rs[b], ts[b], I3, [0, 0, 0.5], pts) == pytest.approx(
            np.mean([np.linalg.norm(e - g) for e, g in zip(est, gt)]))


def test_projection_error():
    pts = np.array([[0.0, 0, 0], [0.01, 0.02, 0]])
    t = np.array([0, 0, 0.6])
    # shift by 1 mm in x at depth 0.6 m: 600 * 0.001 / 0.6 = 1 px
    assert projection_error_px(I3, t + [0.001, 0, 0], I3, t, pts, K) == pytest.approx(1.0)
    assert projection_error_px(I3, [0, 0, -0.6], I3, t, pts, K) == math.inf  # behind the camera
    with pytest.raises(ValueError, match="K"):
        projection_error_px(I3, t, I3, t, pts, np.eye(2))


def test_rotation_and_translation_errors():
    rng = np.random.default_rng(1)
    for _ in range(20):
        A = Rotation.random(random_state=rng)
        B = Rotation.random(random_state=rng)
        ref = np.degrees((A * B.inv()).magnitude())
        assert rotation_error_deg(A.as_matrix(), B.as_matrix()) == pytest.approx(ref, abs=1e-6)
    assert rotation_error_deg(rot_z(1e-4), I3) == pytest.approx(1e-4, rel=1e-6)  # accurate near zero
    assert rotation_error_deg(rot_z(180), I3) == pytest.approx(180.0)
    assert translation_error_m([0.03, 0.04, 0], [0, 0, 0]) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="R_est"):
        rotation_error_deg(np.eye(4), I3)


def test_masks():
    gt = np.zeros((10, 10), bool)
    gt[:, :5] = True
    pred = np.zeros((10, 10), bool)
    pred[:, :4] = True  # IoU = 40/50 = 0.8
    assert mask_iou(pred, gt) == pytest.approx(0.8)
    assert mask_correct(pred, gt) and not mask_correct(pred, gt, min_fraction=0.81)
    pred[:, :3] = False  # IoU = 10/50
    assert not mask_correct(pred, gt)
    assert mask_iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0
    with pytest.raises(ValueError, match="shapes"):
        mask_iou(np.zeros((3, 3)), np.zeros((3, 4)))


def auc_reference(errors, T, steps=100000):
    thresholds = (np.arange(steps) + 0.5) * T / steps
    e = np.asarray(errors)
    return np.mean([np.mean(e < th) for th in thresholds])


def test_auc():
    assert auc(np.zeros(7)) == 1.0
    assert auc([0.2, 0.5]) == 0.0
    assert auc([0.05]) == pytest.approx(0.5)
    errs = np.random.default_rng(2).uniform(0, 0.15, 40)
    assert auc(errs, 0.1) == pytest.approx(auc_reference(errs, 0.1), abs=1e-4)
    assert auc([0.0, np.inf, np.nan]) == pytest.approx(1 / 3)
    assert math.isnan(auc([]))
    with pytest.raises(ValueError, match="max_threshold_m"):
        auc([0.1], 0.0)


def _record(mae, add_s=None, p2d=1.0, rot=1.0, trans=0.01, diameter=0.1, iou_l=0.9, iou_r=0.5, kp=None):
    return PoseRecord(True, p2d, mae, mae if add_s is None else add_s, rot, trans, diameter, False,
                      labelled_errors_m=None if kp is None else np.asarray(kp, float),
                      mask_iou_left=iou_l, mask_iou_right=iou_r)


def test_summarize_hand_computed_and_failure_rule():
    recs = [
        _record(0.005, p2d=3.0, rot=2.0, trans=0.01, kp=[0.01, 0.03]),
        _record(0.015, p2d=6.0, rot=6.0, trans=0.01, kp=[0.001, 0.002]),
        _record(0.030, p2d=5.0, rot=4.0, trans=0.06, iou_l=0.6, iou_r=0.8, kp=[0.05, np.nan]),
        _record(2.5, kp=[3.0, 3.0]),  # MAE > 1 m: failed, excluded
        PoseRecord(False, *([math.inf] * 5), 0.1, False, labelled_errors_m=np.full(2, math.inf),
                   mask_iou_left=0.0, mask_iou_right=0.0),  # no pose: failed
    ]
    s = summarize(recs)
    assert (s.n, s.n_failed) == (5, 2)
    assert s.p2d == pytest.approx(2 / 3)          # 3 and 5 px pass (<= 5)
    assert s.add_s == pytest.approx(1 / 3)        # only 0.005 m is under 10% of the 0.1 m diameter
    assert s.lt_2cm == pytest.approx(2 / 3)
    assert s.cm5_deg5 == pytest.approx(1 / 3)
    assert s.mae_m == pytest.approx((0.005 + 0.015 + 0.030) / 3)
    assert s.auc == pytest.approx(np.mean([0.95, 0.85, 0.70]))
    assert s.mask_ap70_left == pytest.approx(2 / 3) and s.mask_ap70_right == pytest.approx(1 / 3)
    assert s.kp_mae_m == pytest.approx((0.01 + 0.03 + 0.001 + 0.002 + 0.05) / 5)
    assert s.kp_lt_2cm == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert s.kp_auc == pytest.approx(np.mean([0.9, 0.7, 0.99, 0.98, 0.5]))
    assert s.model_add_s is None
    assert summarize(recs, failure_mae_m=3.0).n_failed == 1
    allfail = summarize(recs[3:])
    assert allfail.n_failed == 2 and math.isnan(allfail.mae_m)


def test_evaluate_pose_point_sets():
    pts = cylinder_points(n=16)
    verts = cylinder_points(n=64)
    labelled = np.array([[0, 0, 0.05], [0, 0, -0.05]])
    R_gt, t_gt = I3, np.array([0.0, 0.0, 0.5])
    R_est = rot_z(90)  # a quarter turn about the symmetry axis
    r = evaluate_pose(R_est, t_gt, R_gt, t_gt, points=pts, K=K, diameter_m=0.1, symmetric=True,
                      labelled_points=labelled, model_points=verts)
    assert r.detected and r.add_s_m == pytest.approx(0.0, abs=1e-12) and r.model_add_s_m == pytest.approx(0, abs=1e-12)
    assert r.mae_m == pytest.approx(add_error_m(R_est, t_gt, R_gt, t_gt, pts))
    assert r.rotation_deg == pytest.approx(90.0)
    np.testing.assert_allclose(r.labelled_errors_m, [0, 0], atol=1e-12)
    r2 = evaluate_pose(R_est, t_gt, R_gt, t_gt, points=pts, K=K, diameter_m=0.1, symmetric=False)
    assert r2.add_s_m == pytest.approx(r2.mae_m) and r2.add_s_m > 0.01
    # labelled keypoints against their labelled camera positions, with a permutation that swaps 0 and 1
    lab_cam = labelled[::-1] + t_gt
    r3 = evaluate_pose(I3, t_gt, R_gt, t_gt, points=pts, K=K, diameter_m=0.1, symmetric=False,
                       labelled_points=labelled, labelled_points_cam=lab_cam, labelled_permutations=[(0, 1), (1, 0)])
    np.testing.assert_allclose(r3.labelled_errors_m, [0, 0], atol=1e-12)
    r4 = evaluate_pose(I3, t_gt, R_gt, t_gt, points=pts, K=K, diameter_m=0.1, symmetric=False,
                       labelled_points=labelled, labelled_points_cam=lab_cam)
    np.testing.assert_allclose(r4.labelled_errors_m, [0.1, 0.1], atol=1e-12)
    failed = evaluate_pose(None, None, R_gt, t_gt, points=pts, K=K, diameter_m=0.1, symmetric=True,
                           mask_pred_left=np.zeros((4, 4)), mask_gt_left=np.ones((4, 4)))
    assert not failed.detected and failed.mask_iou_left == 0.0 and failed.mae_m == math.inf
    with pytest.raises(ValueError, match="diameter_m"):
        evaluate_pose(I3, t_gt, R_gt, t_gt, points=pts, K=K, diameter_m=0, symmetric=True)
    with pytest.raises(ValueError, match="mask_gt_left"):
        evaluate_pose(I3, t_gt, R_gt, t_gt, points=pts, K=K, diameter_m=0.1, symmetric=True,
                      mask_pred_left=np.zeros((4, 4)))


def test_keypoint_pixel_errors_are_kept_without_a_pose():
    from mvpvnet.eval.scoring import evaluate_pose, summarize
    X = np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]])
    K = np.array([[300.0, 0, 160], [0, 300, 90], [0, 0, 1]])
    gt = np.array([[10.0, 10], [20, 10], [10, 20], [30, 30]])
    pred = gt + [[3.0, 4.0]] * 4
    pred[3] = np.nan  # a keypoint voting could not place
    common = dict(points=X, K=K, diameter_m=0.1, symmetric=False, keypoints_pred_left=pred, keypoints_gt_left=gt)
    lost = evaluate_pose(None, None, np.eye(3), np.array([0, 0, 0.5]), **common)
    kept = evaluate_pose(np.eye(3), np.array([0, 0, 0.5]), np.eye(3), np.array([0, 0, 0.5]), **common)
    for r in (lost, kept):
        assert np.allclose(r.keypoint_px_left[:3], 5.0) and np.isnan(r.keypoint_px_left[3])
        assert r.keypoint_px_right is None
    s = summarize([lost, kept])  # pooled over both, the failed one included; unplaced = infinitely far
    assert s.n_failed == 1 and s.kp_px_median_left == pytest.approx(5.0) and s.kp_px_p90_left == float("inf")
    assert s.kp_px_median_right is None
