"""The validity rule as a pure function: each of its tests refuses what it should, and the true pose of
ideal keypoints passes."""
import numpy as np
import pytest
from scipy.stats import chi2

from mvpvnet.geometry import project, stereo_right_transform
from mvpvnet.predict.validity import ValidityRule, chi2_quantile, evidence_error

K1 = np.array([[600.0, 0, 160], [0, 600.0, 90], [0, 0, 1]])


def _frame(noise_px=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-0.04, 0.04, (9, 3))
    R, t = np.eye(3), np.array([0.01, -0.02, 0.6])
    T = [np.eye(4), stereo_right_transform(0.12)]
    uv = np.stack([project(X, K1, Tv[:3, :3] @ R, Tv[:3, :3] @ t + Tv[:3, 3]) for Tv in T])
    uv = uv + rng.normal(0, noise_px, uv.shape)
    masks = np.zeros((2, 180, 320), bool)
    masks[:, 60:120, 100:200] = True
    return dict(R=R, t=t, keypoints_3d=X, K=np.stack([K1, K1]), T_cam_ref=T, keypoints_px=uv,
                keypoint_cov_px2=np.tile(np.eye(2), (2, 9, 1, 1)), keypoint_valid=np.ones((2, 9), bool),
                masks=masks, views_used=np.array([True, True]), inlier_ratio=np.full((2, 9), 0.8))


def _error(rule=ValidityRule(), **change):
    f = dict(_frame(), **change)
    R, t = f.pop("R"), f.pop("t")
    return evidence_error(R, t, rule=rule, **f)


def test_the_true_pose_of_ideal_keypoints_is_supported():
    assert _error() is None
    f = _frame(noise_px=1.0)  # unit-covariance noise: chi^2(36) stays below its 99.9 % quantile
    R, t = f.pop("R"), f.pop("t")
    assert evidence_error(R, t, rule=ValidityRule(), **f) is None


def test_each_test_refuses_what_it_should():
    f = _frame()
    small = f["masks"].copy()
    small[1] = False
    small[1, :3, :3] = True
    assert _error(masks=small).startswith("view right: mask of 9 px, fewer than the 13 a view used beside another "
                                               "needs")
    # beside a view that holds N_min (50 px), a partial mask of a quarter of it is enough; alone it is not
    small[1, :5, :5] = True
    assert _error(masks=small) is None
    assert _error(masks=small, views_used=np.array([False, True])).startswith("view right: mask of 25 px, fewer "
                                                                             "than the detection prior's 50")
    big = np.ones_like(f["masks"])
    assert "no single object" in _error(masks=big)
    assert "inlier ratio 0.10 < 0.20" in _error(inlier_ratio=np.full((2, 9), 0.1))
    assert "behind the camera" in _error(t=np.array([0.01, -0.02, -0.6]))
    shifted = f["keypoints_px"] + np.array([8.0, 0.0])
    assert _error(keypoints_px=shifted).startswith("reprojection test failed")
    singular = np.zeros((2, 9, 2, 2))
    assert "singular keypoint covariance" in _error(keypoint_cov_px2=singular)
    far = f["keypoints_px"].copy()
    far[1, 3] = [-400.0, 90.0]  # more than an image width left of a 320-px image
    assert "more than an image size outside the 320x180 image" in _error(keypoints_px=far)
    # votes that agree on nothing: covariances as large as the image would let the chi^2 test pass anything
    huge = np.tile(np.eye(2) * 1e6, (2, 9, 1, 1))
    assert "median keypoint standard deviation 1414 px" in _error(keypoint_cov_px2=huge)
    assert _error(keypoint_cov_px2=huge, rule=ValidityRule(max_keypoint_std_fraction=10.0)) is None
    # the training depths (0.4-0.5 m here), widened by the margin (x/÷ 1.1): the pose at 0.6 m is outside
    assert "depth 0.60 m lies outside the depths the network was trained at (0.40-0.50 m" in \
        _error(rule=ValidityRule(depth_range_m=(0.4, 0.5)))
    assert _error(rule=ValidityRule(depth_range_m=(0.4, 0.5), depth_margin=1.21)) is None
    assert _error(rule=ValidityRule(depth_range_m=(0.67, 0.9))) is not None  # 0.6 < 0.67 / 1.1
    assert _error(rule=ValidityRule(depth_range_m=(0.65, 0.9))) is None


def test_only_used_views_are_tested_and_thresholds_come_from_the_rule():
    f = _frame()
    bad_right = f["keypoints_px"].copy()
    bad_right[1] += 50.0
    assert _error(keypoints_px=bad_right) is not None
    assert _error(keypoints_px=bad_right, views_used=np.array([True, False])) is None
    shifted = f["keypoints_px"] + np.array([8.0, 0.0])
    assert _error(rule=ValidityRule(chi2_quantile=False), keypoints_px=shifted) is None
    assert _error(rule=ValidityRule(min_inlier_ratio=0.9)) is not None
    assert _error(rule=ValidityRule(min_mask_pixels=10 ** 5)) is not None
    assert _error(inlier_ratio=None, rule=ValidityRule(min_inlier_ratio=0.9)) is None


@pytest.mark.parametrize("dof, rel", [(4, 0.015), (18, 0.004), (36, 0.0015), (200, 0.0002)])
def test_chi2_quantile_matches_scipy(dof, rel):
    for q in (0.5, 0.99, 0.999):
        assert chi2_quantile(q, dof) == pytest.approx(chi2.ppf(q, dof), rel=rel)


def test_the_mask_must_match_the_models_outline_at_the_pose():
    import cv2

    from mvpvnet.keypoints import hull_points
    from mvpvnet.predict.validity import silhouette_iou
    f = _frame()
    R, t, T = f["R"], f["t"], f["T_cam_ref"]
    box = np.array(np.meshgrid(*[[-0.03, 0.03]] * 3)).reshape(3, -1).T
    hull = hull_points(np.concatenate([box, np.random.default_rng(1).uniform(-0.03, 0.03, (200, 3))]))
    assert len(hull) == 8 and np.allclose(np.sort(np.abs(hull), 0), 0.03)  # the inner points outline nothing
    masks = np.zeros((2, 180, 320), bool)
    for v in range(2):  # the box's silhouette, drawn independently of silhouette_iou: its 8 corners' hull
        uv = project(box, K1, T[v][:3, :3] @ R, T[v][:3, :3] @ t + T[v][:3, 3])
        m = np.zeros((180, 320), np.uint8)
        cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
        masks[v] = m.astype(bool)
        assert silhouette_iou(R, t, hull, K1, T[v], masks[v]) == pytest.approx(1.0)
    assert _error(masks=masks, hull_points_3d=hull) is None
    moved = np.roll(masks, 40, axis=2)  # 40 px right of where the pose puts the ~65-px box: IoU ~ 0.23
    assert "the mask and the model's outline at the pose overlap by IoU 0.2" in _error(masks=moved, hull_points_3d=hull)
    assert _error(masks=moved, hull_points_3d=hull, rule=ValidityRule(min_silhouette_iou=0.2)) is None
    one_moved = masks.copy()
    one_moved[1] = moved[1]  # one view's mask off (partial, or another blob): the other view's fits
    assert _error(masks=one_moved, hull_points_3d=hull) is None
    assert "view right: the mask" in _error(masks=one_moved, hull_points_3d=hull, views_used=np.array([False, True]))
    assert _error(masks=moved) is None  # no outline given: not tested
    assert silhouette_iou(R, -t, hull, K1, T[0], masks[0]) == 0.0  # behind the camera
