"""TOD reader: tiny TOD-layout folders written from known poses (exact field layout of tod-format.md)."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from mvpvnet.data.tod import THESIS_TABLE_4_1, TODDataset, iter_valid
from mvpvnet.data.tod_labels import (
    SampleError,
    TODWarning,
    canonical_axis_rotation,
    max_pairwise_distance,
    pose_from_keypoints,
    project_mask,
    read_tod_model,
)
from mvpvnet.data.tod_proto import Camera, DataParams, KeyPoint, Target, format_data_params, format_key_targets
from mvpvnet.geometry import project, stereo_right_transform, transform
from mvpvnet.keypoints import axis_keypoints, bbox_center, fps_keypoints

DATA = Path(__file__).parent / "data"
W, H = 640, 360
CAM = Camera(fx=337.8, fy=337.8, cx=318.1, cy=171.2, baseline=0.12, resx=float(W), resy=float(H))
K = CAM.K


# ------------------------------------------------------------------------------------- builders
def write_obj(path, vertices, keypoints, kp_order=None):
    """A TOD-style .obj: `o mesh` then 1 mm cubes `o kp.NNN` (in kp_order, to test sorting)."""
    lines = ["o mesh"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * 0.0005
    for i in (range(len(keypoints)) if kp_order is None else kp_order):
        lines.append(f"o kp.{i:03d}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in keypoints[i] + corners]
    Path(path).write_text("\n".join(lines) + "\n")


def sphere_points(n, radius):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def label_text(model_kp, R, t, unlabelled=(), shift_x=0.0):
    """KeyTargets text of one image: keypoints (u, v, z) of the model keypoints under (R, t)."""
    cam = transform(model_kp, R, t) + np.array([shift_x, 0.0, 0.0])
    uv = project(cam, K)
    kps = []
    for i, ((u, v), z) in enumerate(zip(uv, cam[:, 2])):
        if i in unlabelled:
            kps.append(KeyPoint(-1.0, -1.0, -1.0 / W, -1.0 / H, z, 0.0))
        else:
            kps.append(KeyPoint(u, v, u / W, v / H, z, 1.0))
    world = np.eye(4)
    world[:3, 3] = (0.01, -0.02, 0.6)  # camera <- world (tag board); not used for the pose
    world[0, 3] += shift_x
    return format_key_targets(Target(world, CAM, kps))


def write_frame(folder, frame, model, R, t, *, unlabelled=(), mask=None, alpha_mask=None, mask_right=None,
                left_bgr=None, skip=()):
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"{frame:06d}"
    rng = np.random.default_rng(frame)
    left = rng.integers(0, 255, (H, W, 3), dtype=np.uint8) if left_bgr is None else left_bgr
    if alpha_mask is not None:
        left = np.dstack([left, np.where(alpha_mask, 255, 0).astype(np.uint8)])
    if "L.png" not in skip:
        cv2.imwrite(f"{stem}_L.png", left)
    if "R.png" not in skip:
        cv2.imwrite(f"{stem}_R.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    if "L.pbtxt" not in skip:
        Path(f"{stem}_L.pbtxt").write_text(label_text(model.keypoints, R, t, unlabelled))
    Path(f"{stem}_R.pbtxt").write_text(label_text(model.keypoints, R, t, unlabelled, shift_x=-CAM.baseline))
    if mask is not None:
        cv2.imwrite(f"{stem}_mask.png", np.where(mask, 255, 0).astype(np.uint8))
        cv2.imwrite(f"{stem}_border.png", np.zeros((H, W), np.uint8))
    if mask_right is not None:
        cv2.imwrite(f"{stem}_mask_R.png", np.where(mask_right, 255, 0).astype(np.uint8))


def write_params(folder, num_kp):
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / "data_params.pbtxt").write_text(format_data_params(DataParams(W, H, num_kp, CAM)))


def random_pose(rng, depth=0.5):
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.8).as_matrix()
    t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.03, 0.03), depth + rng.uniform(-0.05, 0.05)])
    return R, t


def rect_mask(x0, y0, x1, y1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def sphere_silhouette(centre_cam, radius):
    """Exact mask of a sphere: pixels (integer coordinates = centres) whose ray meets it."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    along = rays @ centre_cam
    return (centre_cam @ centre_cam - along ** 2 < radius ** 2) & (along > 0)


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


@pytest.fixture(scope="module")
def mug_root(tmp_path_factory):
    """mug_0 (3 keypoints) over three sequences that do not fill a grid, with known poses."""
    root = tmp_path_factory.mktemp("tod")
    (root / "objects").mkdir()
    (root / "objects" / "mug_0.obj").write_text((DATA / "mug_0.obj").read_text())
    model = read_tod_model(root / "objects" / "mug_0.obj")
    rng = np.random.default_rng(0)
    poses = {}
    for tex, seq in ((0, 0), (0, 3), (2, 1), (5, 0)):
        folder = root / "mug_0" / f"texture_{tex}_pose_{seq}"
        write_params(folder, 3)
        for frame in range(3):
            R, t = random_pose(rng)
            poses[(tex, seq, frame)] = (R, t)
            write_frame(folder, frame, model, R, t, mask=rect_mask(10 + frame, 20, 200, 150))
    return root, model, poses


# --------------------------------------------------------------------------------------- models
def test_read_tod_model_sorts_keypoints_and_measures_diameter():
    m = read_tod_model(DATA / "bottle_1.obj")  # lists kp.001 before kp.000
    assert m.vertices.shape == (1000, 3)
    np.testing.assert_allclose(m.keypoints, [[0, 0.08, 0], [0, -0.073, 0]], atol=1e-6)
    assert m.diameter_m == pytest.approx(pdist(m.vertices).max())
    assert m.diameter_m == pytest.approx(0.1592, abs=1e-4)  # tod_objects/SUMMARY.md
    assert m.bbox_diagonal_m == pytest.approx(0.1719, abs=1e-4)


def test_read_tod_model_bad_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text("o mesh\nv 0 0 0\nv 1 x 2\n")
    with pytest.raises(ValueError, match=r"bad\.obj:3"):
        read_tod_model(p)
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        read_tod_model(tmp_path / "nope.obj")


def test_max_pairwise_distance_matches_brute_force():
    pts = np.random.default_rng(1).normal(size=(1500, 3)) * [0.05, 0.02, 0.1]
    assert max_pairwise_distance(pts) == pytest.approx(pdist(pts).max(), rel=1e-12)


def fps_reference(v, n):
    """Slow, obvious FPS: recompute every distance to the chosen set from scratch."""
    c = 0.5 * (v.min(0) + v.max(0))
    chosen = [int(np.argmax([np.linalg.norm(p - c) for p in v]))]
    while len(chosen) < n:
        best, best_d = None, -1.0
        for j, p in enumerate(v):
            d = min(np.linalg.norm(p - v[k]) for k in chosen)
            if d > best_d:
                best, best_d = j, d
        chosen.append(best)
    return v[chosen]


def test_fps_keypoints_match_reference_and_end_with_centre():
    v = read_tod_model(DATA / "mug_0.obj").vertices
    kp = fps_keypoints(v, 8)
    assert kp.shape == (9, 3)
    np.testing.assert_array_equal(kp[:8], fps_reference(v, 8))
    np.testing.assert_allclose(kp[8], bbox_center(v))
    np.testing.assert_array_equal(fps_keypoints(v, 8), kp)  # deterministic
    with pytest.raises(ValueError, match="vertices"):
        fps_keypoints(v[:5], 8)


def test_axis_keypoints_lie_on_the_mugs_axis_and_handle():
    model = read_tod_model(DATA / "mug_0.obj")
    top, bottom, handle = model.keypoints
    kp = axis_keypoints(model.vertices, model.keypoints)
    assert kp.shape == (9, 3)
    u = (top - bottom) / np.linalg.norm(top - bottom)
    rel = kp - bottom
    from_axis = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    np.testing.assert_allclose(kp[[0, 1, 4]], [top, bottom, handle])
    np.testing.assert_allclose(from_axis[[0, 1, 2, 3, 8]], 0.0, atol=1e-12)  # the axis, its midpoint last
    np.testing.assert_allclose(kp[8], 0.5 * (top + bottom))
    np.testing.assert_allclose(rel[[2, 3]] @ u, np.linalg.norm(top - bottom) * np.array([1 / 3, 2 / 3]))
    # the handle's points: mesh vertices beyond the body, on the handle's side (+y), apart from each other
    rel_v = model.vertices - bottom
    body = np.median(np.linalg.norm(rel_v - np.outer(rel_v @ u, u), axis=1))
    assert all(any(np.allclose(p, q) for q in model.vertices) for p in kp[5:8])
    assert np.all(from_axis[5:8] > body + 0.005) and np.all(kp[5:8, 1] > 0.04)
    assert np.min([np.linalg.norm(a - b) for i, a in enumerate(kp[4:8]) for b in kp[4 + i + 1:8]]) > 0.01
    with pytest.raises(ValueError, match="labelled"):
        axis_keypoints(model.vertices, model.keypoints[:2])
    with pytest.raises(ValueError, match="count"):
        axis_keypoints(model.vertices, model.keypoints, count=5)


# ----------------------------------------------------------------------------------------- pose
def test_pose_recovered_from_exact_labels(mug_root):
    root, model, poses = mug_root
    ds = TODDataset(root, "mug_0")
    assert len(ds) == 12 and ds.skipped == []
    assert ds.textures == [0, 2, 5]
    assert [(e[0], e[1], e[2]) for e in ds.entries] == sorted(poses)
    assert not ds.symmetric and ds.diameter_m == pytest.approx(model.diameter_m)
    for i, (tex, seq, frame, folder) in enumerate(ds.entries):
        R_true, t_true = poses[(tex, seq, frame)]
        s = ds[i]
        assert (s.texture, s.pose, s.frame, s.object_name) == (tex, seq, frame, "mug_0")
        assert s.path.endswith(f"texture_{tex}_pose_{seq}/{frame:06d}_L.png")
        assert s.R.dtype == np.float64 and s.t.dtype == np.float64
        np.testing.assert_allclose(s.R, R_true, atol=1e-4)
        np.testing.assert_allclose(s.t, t_true, atol=1e-5)
        # reprojection of the labelled keypoints within 0.5 px, in both images
        label = ds.label(i)
        uv_label = project(s.labelled_keypoints_cam, s.K)
        assert np.abs(project(model.keypoints, s.K, s.R, s.t) - uv_label).max() < 0.5
        d = s.K[0, 0] * s.baseline / transform(model.keypoints, s.R, s.t)[:, 2]
        uv_right_true = project(transform(model.keypoints, R_true, t_true), K) - np.c_[d, 0 * d]
        uv_right = project(transform(model.keypoints, s.R, s.t) + stereo_right_transform(s.baseline)[:3, 3], s.K)
        assert np.abs(uv_right - uv_right_true).max() < 0.5
        # network keypoints: fps9 and their projections
        assert s.keypoints_3d.shape == (9, 3)
        cam = transform(s.keypoints_3d, R_true, t_true)
        np.testing.assert_allclose(s.keypoints_left, project(cam, K), atol=0.05)
        np.testing.assert_allclose(s.keypoints_right[:, 0], s.keypoints_left[:, 0] - CAM.fx * CAM.baseline / cam[:, 2],
                                   atol=1e-6)
        np.testing.assert_allclose(s.keypoints_right[:, 1], s.keypoints_left[:, 1], atol=1e-9)
        np.testing.assert_allclose(label.R, s.R)
        assert s.left.shape == (H, W, 3) and s.left.dtype == np.uint8
        assert s.mask_left.dtype == bool and s.mask_left.shape == (H, W)
        np.testing.assert_array_equal(s.mask_left, rect_mask(10 + frame, 20, 200, 150))
        assert s.baseline == pytest.approx(0.12) and s.depth_transparent is None


def test_tod_keypoints_option_and_texture_filter(mug_root):
    root, model, _ = mug_root
    ds = TODDataset(root, "mug_0", textures=[2, 5], keypoints="tod")
    assert ds.textures == [2, 5] and len(ds) == 6
    np.testing.assert_allclose(ds.keypoints_3d, model.keypoints)
    s = ds[-1]
    np.testing.assert_allclose(project(s.labelled_keypoints_cam, K), s.keypoints_left, atol=0.05)
    axis = TODDataset(root, "mug_0", keypoints="axis9")
    np.testing.assert_allclose(axis.keypoints_3d, axis_keypoints(model.vertices, model.keypoints))
    with pytest.raises(ValueError, match="keypoints"):
        TODDataset(root, "mug_0", keypoints="fps8")
    with pytest.raises(IndexError):
        ds[6]


def test_missing_model_and_object_named(tmp_path):
    (tmp_path / "mug_0").mkdir()
    with pytest.raises(FileNotFoundError, match="model_path"):
        TODDataset(tmp_path, "mug_0")
    with pytest.raises(FileNotFoundError, match="cup_0"):
        TODDataset(tmp_path, "cup_0")


def test_images_are_rgb(tmp_path):
    model_path = DATA / "mug_0.obj"
    model = read_tod_model(model_path)
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[..., 0] = 200  # blue in OpenCV order
    R, t = random_pose(np.random.default_rng(3))
    write_frame(tmp_path / "mug_0" / "texture_1_pose_0", 0, model, R, t, left_bgr=bgr, mask=rect_mask(0, 0, 5, 5))
    s = TODDataset(tmp_path, "mug_0", model_path=model_path)[0]
    assert s.left[0, 0].tolist() == [0, 0, 200]


def test_two_keypoint_axis_gets_canonical_rotation(tmp_path):
    """bottle_1: 2 keypoints on the y axis; the pose's free spin is the one closest to camera x."""
    model_path = DATA / "bottle_1.obj"
    model = read_tod_model(model_path)
    rng = np.random.default_rng(5)
    folder = tmp_path / "bottle_1" / "texture_3_pose_0"
    truths = []
    for frame in range(4):
        R, t = random_pose(rng)
        truths.append((R, t))
        write_frame(folder, frame, model, R, t, mask=rect_mask(0, 0, 10, 10))
    ds = TODDataset(tmp_path, "bottle_1", model_path=model_path)
    assert ds.symmetric and len(ds) == 4
    for i, (R_true, t_true) in enumerate(truths):
        lab = ds.label(i)
        R, t = lab.R, lab.t
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # the labelled (axis) keypoints land where they were labelled
        np.testing.assert_allclose(transform(model.keypoints, R, t), transform(model.keypoints, R_true, t_true),
                                   atol=1e-5)
        # no other spin about the axis brings model x closer to camera x
        axis = R @ np.array([0.0, 1.0, 0.0])
        best = max((Rotation.from_rotvec(axis * a).as_matrix() @ R)[0, 0] for a in np.linspace(-np.pi, np.pi, 721))
        assert R[0, 0] >= best - 1e-9


def test_pose_from_keypoints_edge_cases():
    R = canonical_axis_rotation(np.array([0, 0, 1.0]), np.array([1.0, 0, 0]))
    np.testing.assert_allclose(R @ [0, 0, 1.0], [1, 0, 0], atol=1e-12)  # camera x along the axis: falls back
    R1, t1 = pose_from_keypoints(np.zeros((1, 3)), np.array([[0.1, 0.2, 0.5]]))
    np.testing.assert_array_equal(R1, np.eye(3))
    np.testing.assert_allclose(t1, [0.1, 0.2, 0.5])
    with pytest.raises(ValueError, match="undetermined"):
        pose_from_keypoints(np.eye(3), np.array([[0, 0, 1.0], [np.nan] * 3, [1, 0, 1.0]]))
    with pytest.raises(ValueError, match="collinear"):
        pose_from_keypoints(np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]]), np.array([[0, 0, 1], [0, 0, 2], [0, 0, 3.0]]))


def test_unlabelled_keypoint(tmp_path):
    """u = v = -1: ignored by the fit when enough remain (4-keypoint model), skips the frame otherwise."""
    rng = np.random.default_rng(7)
    verts = rng.normal(size=(300, 3)) * 0.03
    kps = np.array([[0.004, 0.021, -0.001], [-0.008, -0.032, 0.0], [0.034, 0.0, 0.001], [-0.031, 0.013, 0.012]])
    (tmp_path / "objects").mkdir()
    write_obj(tmp_path / "objects" / "heart_0.obj", verts, kps, kp_order=(2, 0, 3, 1))
    model = read_tod_model(tmp_path / "objects" / "heart_0.obj")
    np.testing.assert_allclose(model.keypoints, kps, atol=1e-6)
    R, t = random_pose(rng)
    write_frame(tmp_path / "heart_0" / "texture_0_pose_0", 0, model, R, t, unlabelled=(1,), mask=rect_mask(0, 0, 9, 9))
    s = TODDataset(tmp_path, "heart_0")[0]
    assert np.isnan(s.labelled_keypoints_cam[1]).all() and np.isfinite(s.labelled_keypoints_cam[[0, 2, 3]]).all()
    np.testing.assert_allclose(s.R, R, atol=1e-4)
    np.testing.assert_allclose(s.t, t, atol=1e-5)

    mug = read_tod_model(DATA / "mug_0.obj")
    folder = tmp_path / "mug_0" / "texture_0_pose_0"
    write_frame(folder, 0, mug, R, t, unlabelled=(2,), mask=rect_mask(0, 0, 9, 9))
    write_frame(folder, 1, mug, R, t, mask=rect_mask(0, 0, 9, 9))
    with pytest.warns(TODWarning, match="000000_L.pbtxt"):
        ds = TODDataset(tmp_path, "mug_0", model_path=DATA / "mug_0.obj")
    assert [e[2] for e in ds.entries] == [1]
    assert ds.skipped[0][0].endswith("000000_L.pbtxt") and "undetermined" in ds.skipped[0][1]


# ---------------------------------------------------------------------------------------- masks
def test_masks_of_object_without_mask_files(tmp_path):
    """ball-like sphere (1 keypoint, no mask files): both masks from projected vertices."""
    radius = 0.03
    verts = sphere_points(1000, radius)
    (tmp_path / "objects").mkdir()
    write_obj(tmp_path / "objects" / "ball_0.obj", verts, np.zeros((1, 3)))
    model = read_tod_model(tmp_path / "objects" / "ball_0.obj")
    rng = np.random.default_rng(11)
    R, t = random_pose(rng, depth=0.4)
    write_frame(tmp_path / "ball_0" / "texture_4_pose_2", 7, model, R, t)
    ds = TODDataset(tmp_path, "ball_0")
    s = ds[0]
    np.testing.assert_array_equal(s.R, np.eye(3))  # 1 keypoint: canonical R = I
    np.testing.assert_allclose(s.t, t, atol=1e-5)
    truth_left = sphere_silhouette(t, radius)
    truth_right = sphere_silhouette(t + stereo_right_transform(CAM.baseline)[:3, 3], radius)
    assert iou(s.mask_left, truth_left) > 0.93
    assert iou(s.mask_right, truth_right) > 0.93
    assert iou(s.mask_right, truth_left) < 0.5  # really the right view (disparity ~100 px)


def test_right_mask_of_real_model_and_mask_r_file(tmp_path, mug_root):
    root, model, poses = mug_root
    ds = TODDataset(root, "mug_0", textures=[0])
    R, t = ds.label(0).R, ds.label(0).t
    s = ds[0]
    m = project_mask(model.vertices, K, R, t, (H, W), stereo_right_transform(CAM.baseline))
    np.testing.assert_array_equal(s.mask_right, m)
    # the right mask covers the projected vertices, and is one connected blob
    cam = transform(model.vertices, R, t) + [-CAM.baseline, 0, 0]
    px = np.rint(project(cam, K)).astype(int)
    assert s.mask_right[px[:, 1], px[:, 0]].mean() == 1.0
    n_labels, _ = cv2.connectedComponents(s.mask_right.astype(np.uint8))
    assert n_labels == 2
    # a shipped _mask_R.png is used as is
    mr = rect_mask(100, 100, 140, 130)
    write_frame(tmp_path / "mug_0" / "texture_0_pose_0", 0, model, R, t, mask=rect_mask(0, 0, 9, 9), mask_right=mr)
    s2 = TODDataset(tmp_path, "mug_0", model_path=DATA / "mug_0.obj")[0]
    np.testing.assert_array_equal(s2.mask_right, mr)


def test_alpha_mask_and_missing_mask(tmp_path):
    model = read_tod_model(DATA / "mug_0.obj")
    R, t = random_pose(np.random.default_rng(2))
    folder = tmp_path / "mug_0" / "texture_0_pose_0"
    alpha = rect_mask(30, 40, 90, 120)
    write_frame(folder, 0, model, R, t, alpha_mask=alpha)
    write_frame(folder, 1, model, R, t, mask=rect_mask(0, 0, 9, 9))
    write_frame(folder, 2, model, R, t)  # mask missing while the object ships masks
    ds = TODDataset(tmp_path, "mug_0", model_path=DATA / "mug_0.obj")
    np.testing.assert_array_equal(ds[0].mask_left, alpha)
    with pytest.warns(TODWarning, match="000002_mask.png"):
        s = ds[2]
    np.testing.assert_array_equal(s.mask_left, project_mask(model.vertices, K, s.R, s.t, (H, W)))
    assert ds.skipped == []


# ------------------------------------------------------------------------------- damaged files
def test_damaged_and_missing_files_are_skipped(tmp_path):
    model = read_tod_model(DATA / "mug_0.obj")
    rng = np.random.default_rng(4)
    folder = tmp_path / "mug_0" / "texture_8_pose_3"
    write_params(folder, 3)
    for frame in range(5):
        write_frame(folder, frame, model, *random_pose(rng), mask=rect_mask(0, 0, 9, 9),
                    skip=("R.png",) if frame == 3 else ())
    (folder / "000001_L.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)  # damaged PNG
    text = (folder / "000002_L.pbtxt").read_text()
    (folder / "000002_L.pbtxt").write_text(text[: len(text) // 2])  # truncated label
    with pytest.warns(TODWarning) as record:
        ds = TODDataset(tmp_path, "mug_0", model_path=DATA / "mug_0.obj")
    messages = " ".join(str(w.message) for w in record)
    assert "000002_L.pbtxt" in messages and "000003_R.png" in messages
    assert [e[2] for e in ds.entries] == [0, 1, 4]
    assert {Path(p).name for p, _ in ds.skipped} == {"000002_L.pbtxt", "000003_R.png"}
    with pytest.warns(TODWarning, match="000001_L.png"):
        with pytest.raises(SampleError, match="unreadable"):
            ds[1]
    assert len(ds.skipped) == 3 and ds.skipped[-1][0].endswith("000001_L.png")
    got = [(i, s.frame) for i, s in iter_valid(ds)]
    assert got == [(0, 0), (2, 4)]
    assert len(ds.skipped) == 3  # recorded once


def test_depth_loaded_only_when_asked(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    model = read_tod_model(DATA / "mug_0.obj")
    R, t = random_pose(np.random.default_rng(9))
    folder = tmp_path / "mug_0" / "texture_0_pose_0"
    write_frame(folder, 0, model, R, t, mask=rect_mask(0, 0, 9, 9))
    depth = np.random.default_rng(0).uniform(0.3, 0.9, (H, W)).astype(np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"D": depth}).write(str(folder / "000000_Dt.exr"))
    ds = TODDataset(tmp_path, "mug_0", model_path=DATA / "mug_0.obj")
    assert ds[0].depth_transparent is None
    s = ds.load(0, depth=True)
    np.testing.assert_array_equal(s.depth_transparent, depth)
    assert s.depth_opaque is None  # absent from this copy


def test_thesis_table_4_1():
    for m, (train, test) in THESIS_TABLE_4_1.items():
        assert test == m and train == tuple(t for t in range(10) if t != m)
    assert sorted(THESIS_TABLE_4_1) == list(range(10))


# A label as the real dataset writes it (values of keypose/data/bottle_0/texture_5_pose_0/000001_L.pbtxt,
# kp_target and the first of its proj_targets), with the real camera.
REAL_LABEL = """kp_target {
  transform {
%s  }
  camera {
    fx: 675.61713
    fy: 675.61713
    cx: 632.1181
    cy: 338.28537
    baseline: 0.120007
    resx: 1280.0
    resy: 720.0
  }
  keypoints {
    u: 417.01191
    v: 412.04999
    x: 0.32579056
    y: 0.57229166
    z: 0.75923024
    visible: 1.0
  }
  keypoints {
    u: 417.13662
    v: 479.85671
    x: 0.32588799
    y: 0.66646765
    z: 0.78489091
    visible: 1.0
  }
}
proj_targets {
  camera {
    fx: 675.61713
    fy: 675.61713
    cx: 632.1181
    cy: 338.28537
    baseline: 0.120007
    resx: 1280.0
    resy: 720.0
  }
  keypoints {
    u: 377.10256
    v: 426.49125
    x: 0.29461138
    y: 0.59234896
    z: 0.74395548
    visible: 1.0
  }
}
""" % "".join(f"    element: {x}\n" for x in (-0.75454066, -0.65109288, 0.082136776, 0.35567248, -0.24608562,
                                              0.16468977, -0.95515399, 0.1592131, 0.60836688, -0.7409152,
                                              -0.28448972, 0.99051199, 0.0, 0.0, 0.0, 1.0))


def test_label_in_the_real_format(tmp_path):
    """bottle_0's keypoints (0,0,0.048), (0,0,-0.040) fitted to a real label: mm residuals (label noise)."""
    (tmp_path / "objects").mkdir()
    verts = np.random.default_rng(0).normal(size=(200, 3)) * 0.02
    write_obj(tmp_path / "objects" / "bottle_0.obj", verts, np.array([[0, 0, 0.048], [0, 0, -0.040]]))
    folder = tmp_path / "bottle_0" / "texture_5_pose_0"
    folder.mkdir(parents=True)
    (folder / "data_params.pbtxt").write_text("resx: 1280\nresy: 720\nnum_kp: 2\ncamera {\n  fx: 675.61713\n"
                                              "  fy: 675.61713\n  cx: 632.1181\n  cy: 338.28537\n"
                                              "  baseline: 0.120007\n  resx: 1280.0\n  resy: 720.0\n}\n")
    (folder / "000001_L.pbtxt").write_text(REAL_LABEL)
    img = np.zeros((720, 1280, 3), np.uint8)
    cv2.imwrite(str(folder / "000001_L.png"), img)
    cv2.imwrite(str(folder / "000001_R.png"), img)
    ds = TODDataset(tmp_path, "bottle_0")
    s = ds[0]
    cam = s.labelled_keypoints_cam
    np.testing.assert_allclose(cam[0], [(417.01191 - 632.1181) * 0.75923024 / 675.61713,
                                        (412.04999 - 338.28537) * 0.75923024 / 675.61713, 0.75923024], rtol=1e-6)
    fitted = transform(ds.model.keypoints, s.R, s.t)
    assert np.linalg.norm(fitted - cam, axis=1).max() < 0.003
    assert np.abs(project(fitted, s.K) - project(cam, s.K)).max() < 3.0
    assert s.baseline == pytest.approx(0.120007) and s.K[0, 2] == pytest.approx(632.1181)
    assert s.mask_left.shape == (720, 1280) and s.mask_left.any()  # projected: no mask file shipped here
