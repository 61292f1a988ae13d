"""Two-stage inference (coarse pass, then full-scale windows): the same pose as one stage, on windows that hold
the object, with the whole image when the coarse pass finds nothing."""
import numpy as np
import pytest
import torch

from mvpvnet import checkpoint as ckpt
from mvpvnet.geometry import project
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.nets.pvnet import IMAGENET_MEAN, IMAGENET_STD, PVNetOutput
from mvpvnet.predict.predictor import Predictor
from mvpvnet.geometry import stereo_right_transform
from mvpvnet.predict.windows import ALIGN_PX, CONTEXT, check_two_stage, epipolar_windows, object_box, object_windows

H, W = 176, 240
K = np.array([[300.0, 0.0, 119.5], [0.0, 300.0, 87.5], [0.0, 0.0, 1.0]])
BASELINE = 0.08
KP3 = np.vstack([np.random.default_rng(3).uniform(-0.03, 0.03, (8, 3)), np.zeros((1, 3))])
R_GT = np.eye(3)
T_GT = np.array([0.05, -0.03, 0.6])


def _ideal(t_view):
    kp = project(KP3, K, R_GT, t_view)
    vv, uu = np.mgrid[0:H, 0:W]
    m = torch.from_numpy((uu - kp[-1, 0]) ** 2 + (vv - kp[-1, 1]) ** 2 < 16.0 ** 2)
    field = vector_field_target(m[None, None], torch.from_numpy(kp).float()[None, None])[0, 0]
    seg = torch.where(m, torch.tensor(8.0), torch.tensor(-8.0))
    return torch.stack([-seg, seg]), field


OUTS = [_ideal(T_GT), _ideal(T_GT + np.array([-BASELINE, 0.0, 0.0]))]


def _image(view):
    """Each pixel says where it is: red = column, green = row, blue = which view."""
    vv, uu = np.mgrid[0:H, 0:W]
    return np.stack([uu, vv, np.full_like(uu, 255 * view)], -1).astype(np.uint8)


class WhereNet(torch.nn.Module):
    """Stands in for a trained, translation-equivariant PVNet: reads from each input pixel where in the whole
    image it is (and which view) and returns the ideal outputs there, so a window or a coarse image gets what a
    perfect network would give it. ``blind_coarse``: nothing found on a downscaled input."""

    def __init__(self, blind_coarse=False, decoy_coarse=False):
        super().__init__()
        self.views, self.num_keypoints, self.backbone_name = 1, len(KP3), "where"
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        self.blind_coarse, self.decoy_coarse, self.sizes, self.batches = blind_coarse, decoy_coarse, [], []

    def forward(self, x):
        rgb = (x * torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) + torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) * 255
        self.sizes.append(tuple(x.shape[2:]))
        self.batches.append(x.shape[0])
        segs, fields = [], []
        for img in rgb:
            u = img[0].round().long().clamp(0, W - 1)
            v = img[1].round().long().clamp(0, H - 1)
            seg, field = OUTS[int(img[2].mean() > 127)]
            s, f = seg[:, v, u], field[:, :, v, u]
            coarse = x.shape[3] > 1 and float((img[0, :, 1] - img[0, :, 0]).abs().mean()) > 1.5
            if coarse and (self.blind_coarse or self.decoy_coarse):
                s = torch.stack([s[0].abs(), -s[0].abs()])
                if self.decoy_coarse:  # a false positive in a corner, nothing where the object is
                    s[:, -10:, :15] = torch.tensor([-8.0, 8.0]).view(2, 1, 1)
            segs.append(s)
            fields.append(f)
        return PVNetOutput(torch.stack(segs)[:, None], torch.stack(fields)[:, None])


@pytest.mark.parametrize("mode", ["mono", "parallel"])
def test_two_stage_gives_the_one_stage_pose_from_windows(mode):
    args = (_image(0),) if mode == "mono" else (_image(0), _image(1))
    one = Predictor(WhereNet(), KP3, K, BASELINE, mode=mode).predict(*args)
    net = WhereNet()
    two = Predictor(net, KP3, K, BASELINE, mode=mode, coarse_scale=0.5, window_px=(48, 64)).predict(*args)
    assert one.valid and two.valid, (one.error, two.error)
    assert np.linalg.norm(two.t - T_GT) < 1e-3 and np.linalg.norm(two.t - one.t) < 1e-3
    np.testing.assert_allclose(two.keypoints_px, one.keypoints_px, atol=0.05)
    # the masks are pasted into the whole image where the window was
    assert two.masks.shape == one.masks.shape and (two.masks == one.masks).mean() > 0.999
    coarse, window = net.sizes
    assert coarse == (H // 2, W // 2)
    assert window[0] < H and window[1] < W and window[0] % ALIGN_PX == 0 and window[1] % ALIGN_PX == 0
    assert window[0] >= 48 and window[1] >= 64 and window[0] >= CONTEXT * 32 and window[1] >= CONTEXT * 32


@pytest.mark.parametrize("coarse_scale", [None, 0.5])
def test_the_right_camera_looks_only_along_the_left_cameras_ray(coarse_scale):
    one = Predictor(WhereNet(), KP3, K, BASELINE, mode="parallel", epipolar_windows=False).predict(_image(0), _image(1))
    net = WhereNet()
    pred = Predictor(net, KP3, K, BASELINE, mode="parallel", coarse_scale=coarse_scale, window_px=(48, 64),
                     depth_range_m=(0.4, 1.2))
    p = pred.predict(_image(0), _image(1))
    assert p.valid and np.linalg.norm(p.t - one.t) < 1e-3, p.error
    np.testing.assert_allclose(p.keypoints_px, one.keypoints_px, atol=0.05)
    left = [(H, W)] if coarse_scale is None else [(H // 2, W // 2), net.sizes[1]]
    assert net.sizes[:-1] == left  # the left camera alone (one input), then the right camera's window
    right = net.sizes[-1]
    assert right[0] < H and right[1] < W
    # the window spans the disparities of the depths 0.4 / 1.1 .. 1.2 * 1.1 m, and the object around them
    span = K[0, 0] * BASELINE * (1.1 / 0.4 - 1 / (1.2 * 1.1))
    assert right[1] >= span + CONTEXT * 2 * 16 * 0.9


def test_epipolar_windows_hold_the_object_at_every_depth_in_range():
    K2 = np.array([[320.0, 0, 150.0], [0, 320.0, 100.0], [0, 0, 1]])
    a = np.deg2rad(10.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [-0.2, 0.03, 0.02]
    box = (100.0, 80.0, 130.0, 120.0)
    wins = epipolar_windows([box, None], K, [K2, K2], [T, T], (0.5, 2.0), (200, 300), (32, 48))
    assert wins[1] is None
    win = wins[0]
    ray = np.linalg.inv(K) @ np.array([115.0, 100.0, 1.0])
    for z in np.linspace(0.5, 2.0, 7):
        Xv = T[:3, :3] @ (z * ray) + T[:3, 3]
        u, v = (K2 @ (Xv / Xv[2]))[:2]
        assert win.x0 <= u <= win.x0 + win.w and win.y0 <= v <= win.y0 + win.h, (z, u, v, win)
    assert win.x0 % ALIGN_PX == 0 or win.x0 + win.w == 300
    # behind the camera: no window, the whole image
    T_back = stereo_right_transform(0.1)
    T_back[:3, :3] = -np.eye(3)
    T_back[1, 1] = 1.0
    assert epipolar_windows([box], K, [K2], [T_back], (0.5, 2.0), (200, 300), (32, 48)) == [None]


def test_nothing_found_coarse_runs_the_whole_image():
    net = WhereNet(blind_coarse=True)
    p = Predictor(net, KP3, K, BASELINE, mode="parallel", coarse_scale=0.5).predict(_image(0), _image(1))
    assert p.valid and np.linalg.norm(p.t - T_GT) < 1e-3, p.error
    assert net.sizes == [(H // 2, W // 2), (H, W)]


@pytest.mark.parametrize("epipolar", [False, True])
def test_windows_that_give_no_valid_pose_are_retried_on_the_whole_image(epipolar):
    net = WhereNet(decoy_coarse=True)
    pred = Predictor(net, KP3, K, BASELINE, mode="parallel", coarse_scale=0.5, window_px=(48, 64),
                     depth_range_m=(0.4, 1.2) if epipolar else None)
    p = pred.predict(_image(0), _image(1))
    assert p.valid and np.linalg.norm(p.t - T_GT) < 1e-3, p.error
    coarse, window, *_, whole = net.sizes
    assert coarse == (H // 2, W // 2) and window[0] < H and whole == (H, W)
    assert net.batches[-1] == 2 and len(net.sizes) == (4 if epipolar else 3)  # the retry: both cameras whole
    assert p.timings_ms["network"] > 0 and set(p.timings_ms) == {"network", "priors", "voting", "pnp", "total"}


def test_object_windows_hold_the_box_inside_the_image():
    prob = np.zeros((3, 60, 80))
    prob[0, 10:20, 30:42] = 0.9        # a box of 10 x 12 coarse px
    prob[0, 50:52, 2:4] = 0.6          # a stray false positive, less probability mass
    prob[1, 0:6, 74:80] = 0.9          # at the image corner
    windows = object_windows(prob, 0.5, (120, 160), (48, 64))
    assert windows[2] is None          # nothing found: the whole image
    assert object_box(prob[0]) == (30.0, 10.0, 42.0, 20.0)
    for win, (x0, y0, x1, y1) in zip(windows[:2], [(60, 20, 84, 40), (148, 0, 160, 12)]):
        assert win.h == windows[0].h and win.w == windows[0].w  # one size: one batch
        assert win.h >= max(48, CONTEXT * 20) and win.w >= max(64, CONTEXT * 24)
        assert 0 <= win.x0 <= x0 and x1 <= win.x0 + win.w <= 160
        assert 0 <= win.y0 <= y0 and y1 <= win.y0 + win.h <= 120


def test_a_stereo_pairs_window_holds_both_views_objects():
    # the largest probability over a rectified pair's views: the left view's object, one disparity right of the
    # right view's (less mass), on the same rows; a false positive on other rows stays out
    prob = np.zeros((1, 60, 80))
    prob[0, 20:30, 50:56] = 0.9        # left view's object
    prob[0, 21:29, 30:36] = 0.7        # right view's object, 20 px to the left
    prob[0, 50:53, 5:8] = 0.8          # elsewhere
    assert object_box(prob[0]) == (50.0, 20.0, 56.0, 30.0)
    assert object_box(prob[0], same_rows=True) == (30.0, 20.0, 56.0, 30.0)
    single, = object_windows(prob, 1.0, (60, 80), (16, 16))
    pair, = object_windows(prob, 1.0, (60, 80), (16, 16), stacked=True)
    assert not single.x0 <= 30 < 36 <= single.x0 + single.w  # one view's box: the other object is cut
    assert pair.x0 <= 30 and 56 <= pair.x0 + pair.w and pair.y0 <= 20 and 30 <= pair.y0 + pair.h
    assert not (pair.y0 <= 50 and 53 <= pair.y0 + pair.h)


@pytest.mark.parametrize("coarse_scale,window_px,name", [(1.0, (96, 128), "coarse_scale"), ("half", (96, 128), "coarse_scale"),
                                                           (0.5, (8, 128), "window_px"), (0.5, (96.5, 128), "window_px"),
                                                           (0.5, 96, "window_px")])
def test_bad_two_stage_arguments_are_refused_by_name(coarse_scale, window_px, name):
    with pytest.raises(ValueError, match=name):
        check_two_stage(coarse_scale, window_px)


def test_a_network_trained_for_the_coarse_pass_runs_in_two_stages_from_its_checkpoint():
    ck = {"two_stage": {"coarse_scale": 0.5, "window_px": [96, 128]}}
    kwargs = ckpt.predictor_kwargs(ck, "mono")
    assert kwargs["coarse_scale"] == 0.5 and kwargs["window_px"] == (96, 128)
    ckpt.check_fields(ck)
    with pytest.raises(ValueError, match="two_stage"):
        ckpt.check_fields({"two_stage": {"coarse_scale": 2.0, "window_px": [96, 128]}})
