"""StereoRig: calibration files, rectification, and the closed loop raw distorted images -> pose.

A synthetic rectified pair (render_stereo_frame) is warped into the raw, distorted images of a known
calibration (distortion, small camera rotations); the calibration is written as OpenCV's FileStorage
writes it; StereoRig rectifies the raw pair again, and an oracle network (ideal masks read from the
images, ideal vector fields) feeds the Predictor through predict_folder.
"""
import json

import cv2
import numpy as np
import pytest
import torch

from mvpvnet.data.synth.generate import render_stereo_frame, rig_camera
from mvpvnet.data.synth.objects import make_object
from mvpvnet.geometry import project
from mvpvnet.keypoints import fps_keypoints
from mvpvnet.nets.losses import vector_field_target
from mvpvnet.nets.pvnet import IMAGENET_MEAN, IMAGENET_STD, PVNet, PVNetOutput
from mvpvnet.predict.folder import predict_folder
from mvpvnet.predict.sources import Frame, FrameSource
from mvpvnet.io.calibration import CalibrationError
from mvpvnet.predict.rig import StereoRig

CAM = rig_camera(0.25)  # the synthetic rectified rig: 320 x 180, f = 168.9 px, b = 0.12 m
K_SYN = CAM.K
B = CAM.baseline
W, H = int(CAM.resx), int(CAM.resy)
Q1 = cv2.Rodrigues(np.array([0.012, -0.015, 0.006]))[0]  # raw camera 1 <- synthetic rectified frame
Q2 = cv2.Rodrigues(np.array([-0.01, 0.02, -0.008]))[0]   # raw camera 2 <- synthetic rectified frame
K1 = np.array([[172.0, 0.0, 161.5], [0.0, 172.5, 91.0], [0.0, 0.0, 1.0]])
K2 = np.array([[170.0, 0.0, 158.0], [0.0, 170.4, 88.5], [0.0, 0.0, 1.0]])
D1 = np.array([-0.12, 0.03, 0.0005, -0.0004, 0.0])
D2 = np.array([-0.10, 0.02, -0.0003, 0.0002, 0.0])
R12 = Q2 @ Q1.T                         # camera 2 <- camera 1
T12 = Q2 @ np.array([-B, 0.0, 0.0])     # m


def write_opencv_calibration(path, K1=K1, D1=D1, K2=K2, D2=D2, R=R12, T=T12, size=(W, H), skip=()):
    """As a cv2.stereoCalibrate user saves it."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("image_width", size[0]), ("image_height", size[1]), ("K1", K1), ("D1", D1), ("K2", K2),
                       ("D2", D2), ("R", R), ("T", T)):
        if key in skip:
            continue
        fs.write(key, np.asarray(value, np.float64) if not isinstance(value, int) else value)
    fs.release()
    return path


def to_raw(img_syn, K, D, Q):
    """Synthetic rectified image -> the raw distorted image of a camera (K, D) rotated by Q from it."""
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    raw = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
    syn = cv2.undistortPoints(raw, K, D, R=Q.T, P=K_SYN).reshape(H, W, 2).astype(np.float32)
    return cv2.remap(img_syn, syn[..., 0], syn[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@pytest.fixture(scope="module")
def scene():
    f = render_stereo_frame("mug_0", 0, 0, 0, scale=0.25)
    kp3 = fps_keypoints(make_object("mug_0").mesh.vertices)
    return f, kp3


def _dots(uv, sigma=1.0):
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.zeros((H, W), np.float64)
    for u, v in uv:
        img += np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2))
    return np.repeat(np.clip(img * 255, 0, 255).astype(np.uint8)[..., None], 3, 2)


def test_rectified_keypoints_land_where_they_should(tmp_path, scene):
    f, kp3 = scene
    rig = StereoRig.from_file(write_opencv_calibration(tmp_path / "calib.yaml"))
    assert rig.layout == "horizontal" and abs(rig.baseline - B) < 1e-9
    np.testing.assert_allclose(rig.T_right[:3, 3], [-B, 0, 0], atol=1e-9)
    # the object's keypoints and a grid of points across the view, in the synthetic (left) rectified frame
    gu, gv = np.meshgrid(np.linspace(30, W - 30, 6), np.linspace(25, H - 25, 4))
    grid = np.stack([(gu.ravel() - K_SYN[0, 2]) / K_SYN[0, 0], (gv.ravel() - K_SYN[1, 2]) / K_SYN[1, 1],
                     np.ones(gu.size)], 1) * 0.6
    X_syn = np.vstack([kp3 @ f.R.T + f.t, grid])
    for view, (K, D, Q) in enumerate(((K1, D1, Q1), (K2, D2, Q2))):
        X_s = X_syn + ([0, 0, 0] if view == 0 else [-B, 0, 0])
        uv_syn = project(X_s, K_SYN)
        raw = to_raw(_dots(uv_syn), K, D, Q)
        rect = rig.rectify(raw, raw)[view].astype(np.float64)[..., 0]
        # where the rig's rectification must put them: raw camera -> the rig's rectified frame
        Rr = rig.R1 if view == 0 else rig.R2
        expected = project((X_s @ Q.T) @ Rr.T, rig.K)
        # and the same through the point API: distort with OpenCV's model, then rectify_points
        raw_uv = cv2.projectPoints((X_s @ Q.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)
        np.testing.assert_allclose(rig.rectify_points(raw_uv, view), expected, atol=1e-3)
        np.testing.assert_allclose(rig.raw_points(expected, view), raw_uv, atol=1e-3)
        checked = 0
        for k, (u, v) in enumerate(expected):
            others = np.delete(expected, k, 0)
            if np.min(np.linalg.norm(others - (u, v), axis=1)) < 9 or not (6 < u < W - 7 and 6 < v < H - 7):
                continue
            u0, v0 = int(round(u)), int(round(v))
            win = rect[v0 - 4:v0 + 5, u0 - 4:u0 + 5]
            vv, uu = np.mgrid[v0 - 4:v0 + 5, u0 - 4:u0 + 5]
            c = np.array([(win * uu).sum(), (win * vv).sum()]) / win.sum()
            assert np.linalg.norm(c - (u, v)) < 0.5, (view, k, c, (u, v))
            checked += 1
        assert checked >= 15


class OracleNet(torch.nn.Module):
    """Ideal outputs: the object mask read from the (red-painted) images, unit vectors to the known
    keypoints of each view in the network's images."""

    def __init__(self, views, kp_left, kp_right):
        super().__init__()
        self.views, self.num_keypoints, self.backbone_name = views, len(kp_left), "oracle"
        self.kp = [torch.as_tensor(kp_left, dtype=torch.float32), torch.as_tensor(kp_right, dtype=torch.float32)]
        self.anchor = torch.nn.Parameter(torch.zeros(1))

    def _view(self, x, v):
        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        rgb = x * std + mean
        mask = (rgb[0] > 0.5) & (rgb[1] < 0.3) & (rgb[2] < 0.3)
        field = vector_field_target(mask[None, None], self.kp[v][None, None])[0, 0]
        s = torch.where(mask, torch.tensor(8.0), torch.tensor(-8.0))
        return torch.stack([-s, s]), field

    def forward(self, x):
        if self.views == 1:  # parallel: one frame, the batch is [left, right]
            outs = [self._view(x[b], b) for b in range(x.shape[0])]
            return PVNetOutput(torch.stack([o[0] for o in outs])[:, None], torch.stack([o[1] for o in outs])[:, None])
        outs = [self._view(x[0, 3 * v:3 * v + 3], v) for v in range(2)]
        return PVNetOutput(torch.stack([o[0] for o in outs])[None], torch.stack([o[1] for o in outs])[None])


def _checkpoint(path, kp3, views):
    net = PVNet(num_keypoints=len(kp3), views=views, width=0.125, output_stride=16)
    torch.save({"model_config": net.config, "model_state": net.state_dict(), "keypoints_3d": kp3, "K": K_SYN,
                "baseline": B, "image_scale": 1.0, "min_mask_pixels": 20}, path)
    return path


@pytest.mark.parametrize("mode,fmt", [("parallel", "yaml"), ("stereo", "json")])
def test_raw_distorted_pair_gives_the_pose(tmp_path, scene, mode, fmt):
    f, kp3 = scene
    red = []
    for img, mask in ((f.left, f.mask_left), (f.right, f.mask_right)):
        im = img.copy()
        im[mask] = (255, 0, 0)
        red.append(im)
    raw_l, raw_r = to_raw(red[0], K1, D1, Q1), to_raw(red[1], K2, D2, Q2)
    calib = write_opencv_calibration(tmp_path / f"calib.{fmt}")
    rig_net = StereoRig.from_file(calib).for_network(K_SYN)
    # the truth in the rig's rectified frame (what the oracle must show) and in the raw left camera
    R_raw, t_raw = Q1 @ f.R, Q1 @ f.t
    R_r, t_r = rig_net.R1 @ R_raw, rig_net.R1 @ t_raw
    kp_l = project(kp3, rig_net.K, R_r, t_r)
    kp_r = project(kp3, rig_net.K, R_r, t_r + rig_net.T_right[:3, 3])
    views = 2 if mode == "stereo" else 1
    ck = _checkpoint(tmp_path / "ck.pt", kp3, views)
    src = FrameSource([Frame(0, "f0", raw_l, raw_r)], 1, "test")
    run = predict_folder(ck, src, tmp_path / "out", mode=mode, calibration=calib,
                         network=OracleNet(views, kp_l, kp_r), progress=False, overlays=True)
    rec = run.records[0]
    assert rec["valid"], rec["reason"]
    assert np.linalg.norm(np.asarray(rec["t"]) - t_raw) < 2e-3
    dR = np.asarray(rec["R"]).T @ R_raw
    assert np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.5
    # keypoints are reported in the rig's rectified images at its native size
    rig = StereoRig.from_file(calib)
    np.testing.assert_allclose(np.asarray(rec["keypoints_px"][0]), project(kp3, rig.K, R_r, t_r), atol=0.5)
    assert rec["views_used"] == [True, True]
    meta = json.loads((tmp_path / "out" / "run.json").read_text())
    assert meta["geometry"]["layout"] == "horizontal" and abs(meta["geometry"]["baseline_m"] - B) < 1e-9
    assert (tmp_path / "out" / "overlays" / "f0_L.png").is_file() and (tmp_path / "out" / "overlays" / "f0_R.png").is_file()


def test_ros_camera_info_pair_matches_the_opencv_file(tmp_path):
    rig = StereoRig(K1, D1, K2, D2, R12, T12, (W, H))
    for name, K, D, Rr, P in (("left", K1, D1, rig.R1, rig.P1), ("right", K2, D2, rig.R2, rig.P2)):
        info = {"image_width": W, "image_height": H, "camera_name": name, "distortion_model": "plumb_bob",
                "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
                "distortion_coefficients": {"rows": 1, "cols": 5, "data": D.ravel().tolist()},
                "rectification_matrix": {"rows": 3, "cols": 3, "data": Rr.ravel().tolist()},
                "projection_matrix": {"rows": 3, "cols": 4, "data": P.ravel().tolist()}}
        import yaml
        (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump(info))
    ros = StereoRig.from_file(tmp_path / "left.yaml", tmp_path / "right.yaml")
    np.testing.assert_allclose(ros.R, R12, atol=1e-9)
    np.testing.assert_allclose(ros.T, T12, atol=1e-9)
    np.testing.assert_allclose(ros.K, rig.K, atol=1e-6)


def test_units_vertical_rig_and_bad_calibrations(tmp_path):
    mm = StereoRig.from_file(write_opencv_calibration(tmp_path / "mm.yaml", T=T12 * 1000), units="mm")
    assert abs(mm.baseline - B) < 1e-9
    with pytest.raises(CalibrationError, match="millimetres"):
        StereoRig.from_file(tmp_path / "mm.yaml")
    vert = StereoRig(K1, D1, K2, D2, R12, Q2 @ np.array([0.0, -B, 0.0]), (W, H))
    assert vert.layout == "vertical" and abs(vert.T_right[1, 3] + B) < 1e-9
    cases = [
        (dict(skip=("K2",)), "missing key 'K2'"),
        (dict(skip=("image_height",)), "image_height"),
        (dict(K1=np.diag([-172.0, 172.0, 1.0])), "K1: focal length must be positive"),
        (dict(R=np.diag([1.0, 1.0, 1.2])), "R: not a rotation"),
        (dict(D2=np.zeros(3)), "D2"),
    ]
    for i, (kw, msg) in enumerate(cases):
        with pytest.raises(CalibrationError, match=msg):
            StereoRig.from_file(write_opencv_calibration(tmp_path / f"bad{i}.yaml", **kw))
    rig = StereoRig.from_file(write_opencv_calibration(tmp_path / "ok.yaml"))
    with pytest.raises(ValueError, match="image_width x image_height 320x180"):
        rig.rectify(np.zeros((100, 200, 3), np.uint8))
    (tmp_path / "broken.yaml").write_text("K1: [1, 2\n")
    with pytest.raises(CalibrationError, match="broken.yaml"):
        StereoRig.from_file(tmp_path / "broken.yaml")
