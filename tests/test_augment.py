import numpy as np
import pytest

from mvpvnet.train.augment import (AugmentParams, Augmenter, BackgroundBank, apply_augmentation, color_jitter,
                             procedural_background, replace_background, sample_params, similarity_matrix,
                             warp_views)
from mvpvnet.config import default_config


def _disc_views(points_px, H=96, W=128, r=4):
    """Views whose mask is a disc at each given point: the disc centroid is an independent witness."""
    import cv2
    V = len(points_px)
    images = np.full((V, H, W, 3), 90, np.uint8)
    masks = np.zeros((V, H, W), bool)
    for v, p in enumerate(points_px):
        m = np.zeros((H, W), np.uint8)
        cv2.circle(m, (int(p[0]), int(p[1])), r, 1, -1)
        masks[v] = m > 0
        images[v][masks[v]] = (255, 0, 0)
    kp = np.asarray(points_px, float)[:, None, :]
    return images, masks, kp


@pytest.mark.parametrize("scale,angle", [(1.2, 0.0), (0.8, 25.0), (1.0, -30.0)])
def test_warp_moves_keypoints_with_mask(scale, angle):
    images, masks, kp = _disc_views([(40, 30)])
    A = similarity_matrix(scale, angle, (64, 48))
    out = warp_views(images, masks, kp, A)
    ys, xs = np.nonzero(out.masks[0])
    centroid = np.array([xs.mean(), ys.mean()])
    assert np.linalg.norm(centroid - out.keypoints_px[0, 0]) < 0.75
    # the red disc in the image follows too
    red = (out.images[0][..., 0] > 200) & (out.images[0][..., 1] < 60)
    ys, xs = np.nonzero(red)
    assert np.linalg.norm(np.array([xs.mean(), ys.mean()]) - out.keypoints_px[0, 0]) < 0.75


def test_stereo_pair_stays_rectified():
    cfg = default_config()["augment"]
    rng = np.random.default_rng(3)
    aug = Augmenter(cfg, allow_rotation=False)
    for _ in range(5):
        # right keypoint: same row, shifted by a disparity
        images, masks, kp = _disc_views([(70, 40), (52, 40)])
        out = aug(images, masks, kp, rng, center_px=(63.5, 47.5), max_background_shift_px=10)
        assert abs(out.keypoints_px[0, 0, 1] - out.keypoints_px[1, 0, 1]) < 1e-9
        d0 = 70 - 52
        d1 = out.keypoints_px[0, 0, 0] - out.keypoints_px[1, 0, 0]
        s = d1 / d0  # disparity scales like the focal length
        assert 0.8 - 1e-9 <= s <= 1.2 + 1e-9
    p = sample_params(rng, cfg, allow_rotation=False, num_backgrounds=3)
    assert p.angle_deg == 0.0


def test_rotation_drawn_within_limit_for_mono():
    cfg = default_config()["augment"]
    rng = np.random.default_rng(0)
    angles = [sample_params(rng, cfg, allow_rotation=True, num_backgrounds=0).angle_deg for _ in range(200)]
    assert max(abs(a) for a in angles) <= 30.0 and max(abs(a) for a in angles) > 20.0
    bgs = [sample_params(rng, cfg, allow_rotation=True, num_backgrounds=4).background for _ in range(400)]
    share = np.mean([b >= 0 for b in bgs])
    assert 0.4 < share < 0.6


def test_background_replacement_keeps_object_pixels():
    images, masks, kp = _disc_views([(64, 48)])
    bg = procedural_background(np.random.default_rng(0), 96, 128)
    out = replace_background(images[0], masks[0], bg)
    assert np.array_equal(out[masks[0]], images[0][masks[0]])
    far = np.zeros_like(masks[0]); far[:20, :20] = True
    assert np.array_equal(out[far], bg[far])


def test_color_jitter_identity_and_hue():
    img = np.random.default_rng(0).integers(0, 256, (8, 8, 3)).astype(np.uint8)
    assert np.array_equal(color_jitter(img), img)
    dark = color_jitter(img, brightness=0.5)
    assert abs(dark.astype(float).mean() - img.astype(float).mean() * 0.5) < 1.0


def test_background_bank_folder_and_errors(tmp_path):
    import cv2
    with pytest.raises(ValueError, match="background_dir"):
        BackgroundBank(tmp_path / "nope")
    with pytest.raises(ValueError, match="no readable images"):
        BackgroundBank(tmp_path)
    cv2.imwrite(str(tmp_path / "a.png"), np.full((50, 60, 3), 7, np.uint8))
    bank = BackgroundBank(tmp_path)
    assert len(bank) == 1
    assert bank.get(0, np.random.default_rng(0), 30, 40).shape == (30, 40, 3)
    default = BackgroundBank(None, procedural_count=5)
    a = default.get(len(default) - 1, np.random.default_rng(0), 20, 30)
    b = default.get(len(default) - 1, np.random.default_rng(1), 20, 30)
    assert np.array_equal(a, b)  # procedural entries are fixed by their index


def test_disabled_is_identity():
    cfg = dict(default_config()["augment"], enabled=False)
    images, masks, kp = _disc_views([(40, 30)])
    out = Augmenter(cfg, allow_rotation=True)(images, masks, kp, np.random.default_rng(0))
    assert np.array_equal(out.images, images) and np.array_equal(out.masks, masks)
    assert np.allclose(out.keypoints_px, kp)


def test_bad_shapes_raise():
    images, masks, kp = _disc_views([(40, 30)])
    with pytest.raises(ValueError, match="keypoints_px"):
        warp_views(images, masks, kp[0], similarity_matrix(1, 0, (0, 0)))
    with pytest.raises(ValueError, match="masks"):
        apply_augmentation(images, masks[:, :5], kp, AugmentParams(1, 0, 1, 1, 1, 0, 0, -1, 0))


def test_object_crop_keeps_keypoints_on_the_object_and_rows_aligned():
    from mvpvnet.train.augment import object_crop
    images, masks, kp = _disc_views([(100, 60), (80, 60)])
    rng = np.random.default_rng(0)
    for _ in range(10):
        out = object_crop(images, masks, kp, (32, 48), rng)
        assert out.images.shape == (2, 32, 48, 3) and out.masks.shape == (2, 32, 48)
        seen = 0
        for v in range(2):
            u, y = out.keypoints_px[v, 0]
            if not (4 <= u <= 48 - 5 and 4 <= y <= 32 - 5):
                continue  # a view's object may lie partly outside the window
            seen += 1
            ys, xs = np.nonzero(out.masks[v])
            assert np.linalg.norm([xs.mean() - u, ys.mean() - y]) < 0.5
        assert seen >= 1
        assert out.keypoints_px[0, 0, 1] == out.keypoints_px[1, 0, 1]  # same rows in both views
        # one window for both views: the disparity the stereo network sees at test time is kept
        assert out.keypoints_px[0, 0, 0] - out.keypoints_px[1, 0, 0] == 20.0


def test_object_crop_keeps_a_wide_disparity_and_no_place_for_either_object():
    from mvpvnet.train.augment import object_crop
    images, masks, kp = _disc_views([(100, 50), (30, 50)], W=160)
    w = 96
    inside = [[], []]
    for seed in range(300):
        out = object_crop(images, masks, kp, (32, w), np.random.default_rng(seed))
        u = out.keypoints_px[:, 0, 0]
        assert u[0] - u[1] == 70.0
        ok = (u >= 0.1 * w - 0.5) & (u <= 0.9 * w + 0.5)
        assert ok.any()  # at least one object centre in the range
        for v in range(2):
            if ok[v]:
                inside[v].append(u[v])
    for v in range(2):  # each view's object visits both halves of the window
        u = np.asarray(inside[v])
        assert (u < 0.4 * w).sum() > 20 and (u > 0.6 * w).sum() > 20, (v, np.percentile(u, [5, 50, 95]))


def test_random_window_moves_keypoints_with_pixels():
    from mvpvnet.train.augment import random_window
    images, masks, kp = _disc_views([(100, 60)])
    hits = 0
    for seed in range(40):
        out = random_window(images, masks, kp, (40, 50), np.random.default_rng(seed))
        assert out.images.shape == (1, 40, 50, 3)
        ys, xs = np.nonzero(out.masks[0])
        u, v = out.keypoints_px[0, 0]
        if 5 <= u <= 44 and 5 <= v <= 34:  # the whole disc is inside: its centre is the moved keypoint
            hits += 1
            assert np.linalg.norm([xs.mean() - u, ys.mean() - v]) < 0.5
    assert hits > 0


def test_coarse_samples_are_drawn_at_the_coarse_scale_and_off_changes_no_draw():
    from mvpvnet.train.augment import draw_coarse
    cfg = dict(default_config()["augment"], scale_range=[0.8, 1.2])
    rng = np.random.default_rng(5)
    assert not any(draw_coarse(rng, dict(cfg, coarse_p=0.0)) for _ in range(50))
    assert rng.random() == np.random.default_rng(5).random()  # coarse_p = 0 drew nothing: earlier runs unchanged
    coarse = dict(cfg, coarse_p=0.3, coarse_scale=0.5)
    drawn = np.array([draw_coarse(rng, coarse) for _ in range(2000)])
    assert 0.25 < drawn.mean() < 0.35
    scales = np.array([sample_params(rng, coarse, allow_rotation=False, num_backgrounds=0, coarse=True).scale
                       for _ in range(200)])
    assert scales.min() >= 0.4 and scales.max() <= 0.6


def test_a_coarse_crop_is_filled_by_the_shrunken_image():
    H, W, r = 240, 320, 24
    vv, uu = np.mgrid[0:H, 0:W]
    masks = ((uu - 160) ** 2 + (vv - 120) ** 2 < r * r)[None]
    images = np.stack([0.7 * uu, 0.9 * vv, np.full_like(uu, 100)], -1)[None].astype(np.uint8)  # ramps
    kp = np.array([[[160.0, 120.0]]])
    cfg = dict(default_config()["augment"], enabled=True, crop_px=[48, 64], scale_range=[1.0, 1.0], rotation_deg=0.0,
               coarse_p=1.0, coarse_scale=0.5, background_p=0.0, blur_p=0.0, brightness=0.0, contrast=0.0,
               saturation=0.0, hue=0.0)
    aug = Augmenter(cfg, allow_rotation=False)
    aug.negative_crop_p = 0.0
    out = aug(images, masks, kp, np.random.default_rng(1))
    assert out.images.shape == (1, 48, 64, 3)
    assert out.masks.sum() == pytest.approx(np.pi * (r / 2) ** 2, rel=0.15)  # the object at half its size
    # the ramps go on to the crop's edges, shrunk (a border the shrunken image did not fill would be flat)
    img = out.images[0].astype(float)
    assert np.all(np.abs(np.diff(img[:, :, 0], axis=1)) >= 1) and np.all(np.abs(np.diff(img[:, :, 1], axis=0)) >= 1)
    assert np.median(np.diff(img[:, :, 0], axis=1)) == pytest.approx(1.4, abs=0.45)


def test_the_depth_range_takes_in_the_coarse_scale():
    from mvpvnet.train.runs import training_depth_range, two_stage_settings

    class Labels:
        def label(self, i):
            return type("L", (), {"t": np.array([0.0, 0.0, 0.5 + 0.1 * i])})()
    cfg = dict(default_config()["augment"], enabled=True, scale_range=[0.8, 1.25], crop_px=[96, 128])
    assert training_depth_range(Labels(), [0, 1], cfg) == pytest.approx((0.5 / 1.25, 0.6 / 0.8))
    coarse = dict(cfg, coarse_p=0.25, coarse_scale=0.5)
    assert training_depth_range(Labels(), [0, 1], coarse) == pytest.approx((0.5 / 1.25, 0.6 / 0.4))
    assert two_stage_settings(cfg) is None
    assert two_stage_settings(coarse) == {"coarse_scale": 0.5, "window_px": [96, 128]}
