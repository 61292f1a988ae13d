"""Synthetic TOD generator: labels against geometry, masks against an independent rasteriser,
determinism, resumability, atomic writes, the .obj form, depth files, the CLI and the TOD reader."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from mvpvnet.data.synth import frame_files, generate, make_object, render_stereo_frame, rig_camera
from mvpvnet.data.tod_objects import KEYPOINTS_M, OBJECT_NAMES, REAL_DIAMETER_M
from mvpvnet.io.files import atomic_write_bytes
from mvpvnet.data.synth.optics import fresnel_dielectric, refract
from mvpvnet.data.tod_proto import parse_data_params, parse_key_targets
from mvpvnet.geometry import kabsch, stereo_right_transform

OBJS = ("mug_0", "heart_0", "bottle_0")
TEXTURES = (0, 3)
FRAMES = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    rep = generate(root, OBJS, TEXTURES, poses=1, frames=FRAMES, seed=3, progress=False)
    assert rep.written == len(OBJS) * len(TEXTURES) * FRAMES and rep.skipped == 0
    return root


def _frames(root):
    for name in OBJS:
        for t in TEXTURES:
            for f in range(FRAMES):
                yield name, t, f, root / name / f"texture_{t}_pose_0"


def _cam_points(target):
    c = target.camera
    kp = np.array([[k.u, k.v, k.z] for k in target.keypoints], np.float64)
    return np.stack([(kp[:, 0] - c.cx) * kp[:, 2] / c.fx, (kp[:, 1] - c.cy) * kp[:, 2] / c.fy, kp[:, 2]], 1)


# ------------------------------------------------------------------ objects


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_objects_watertight_sized_and_keypoints_on_object(name):
    obj = make_object(name)
    assert all(s.is_watertight and s.volume > 0 for s in obj.shells)
    np.testing.assert_allclose(obj.keypoints_m, np.asarray(KEYPOINTS_M[name]))
    if name == "ball_0":
        # the real ball's largest distance (0.0594) comes from one stray sample; its bbox is 5 cm a side
        assert abs(obj.diameter_m - 0.050) < 1e-3
    elif name == "heart_0":
        assert abs(obj.diameter_m - REAL_DIAMETER_M[name]) / REAL_DIAMETER_M[name] < 0.15
    else:
        assert abs(obj.diameter_m - REAL_DIAMETER_M[name]) / REAL_DIAMETER_M[name] < 0.05
    # every keypoint lies within the object's convex hull (so it projects onto the object's image region)
    hull = obj.mesh.convex_hull
    outside_m = np.max(np.einsum("fj,kfj->kf", hull.face_normals,
                                 obj.keypoints_m[:, None] - hull.triangles[None, :, 0]), axis=1)
    assert np.all(outside_m < 1e-3), outside_m


def test_fresnel_and_snell():
    n = np.array([[0.0, 0.0, 1.0]])
    for angle in np.radians([0.0, 20.0, 45.0, 70.0]):
        d = np.array([[np.sin(angle), 0.0, -np.cos(angle)]])
        refl, refr, F, tir = refract(d, n, 1.0, 1.5)
        assert not tir[0]
        np.testing.assert_allclose(np.sin(angle), 1.5 * np.hypot(refr[0, 0], refr[0, 1]), atol=1e-12)
        np.testing.assert_allclose(refl[0], [np.sin(angle), 0, np.cos(angle)], atol=1e-12)
    np.testing.assert_allclose(fresnel_dielectric(np.array([1.0]), 1.0, 1.5), (0.5 / 2.5) ** 2, rtol=1e-12)
    # from glass beyond the critical angle asin(1/1.5) = 41.8 deg: total internal reflection
    d = np.array([[np.sin(np.radians(45)), 0.0, -np.cos(np.radians(45))]])
    _, refr, F, tir = refract(d, n, 1.5, 1.0)
    assert tir[0] and F[0] == 1.0
    d = np.array([[np.sin(np.radians(40)), 0.0, -np.cos(np.radians(40))]])
    assert not refract(d, n, 1.5, 1.0)[3][0]


def test_embree_first_hits_match_the_numpy_twin():
    from mvpvnet.data.synth.raycast import Intersector, has_embree

    if not has_embree():
        pytest.skip("embreex not installed")
    mesh = make_object("mug_3").mesh
    rng = np.random.default_rng(0)
    origins = rng.normal(0, 0.02, (400, 3)) + np.array([0.0, -0.3, 0.05])
    target = rng.uniform(mesh.bounds[0], mesh.bounds[1], (400, 3))
    dirs = (target - origins) / np.linalg.norm(target - origins, axis=1, keepdims=True)
    fast = Intersector(mesh, use_embree=True).first_hit(origins, dirs)
    slow = Intersector(mesh, use_embree=False).first_hit(origins, dirs)
    hit = slow[0] >= 0
    assert hit.sum() > 100 and np.mean((fast[0] >= 0) == hit) > 0.99
    both = hit & (fast[0] >= 0)
    assert np.mean(fast[0][both] == slow[0][both]) > 0.98
    np.testing.assert_allclose(fast[1][both], slow[1][both], atol=1e-6)


def test_render_without_embree_matches(monkeypatch):
    from mvpvnet.data.synth import raycast

    fast = render_stereo_frame("ball_0", 2, 0, 0, scale=0.125, antialias=1)
    monkeypatch.setattr(raycast, "has_embree", lambda: False)
    import importlib

    gen_mod = importlib.import_module("mvpvnet.data.synth.generate")
    gen_mod._scene.cache_clear()
    slow = render_stereo_frame("ball_0", 2, 0, 0, scale=0.125, antialias=1)
    gen_mod._scene.cache_clear()
    assert np.mean(fast.mask_left == slow.mask_left) > 0.995
    assert np.mean(np.abs(fast.left.astype(int) - slow.left.astype(int)) <= 2) > 0.98


# ------------------------------------------------------------------ layout and labels


def test_layout_and_data_params(dataset):
    cam = rig_camera(0.25)
    assert (cam.resx, cam.resy) == (320, 180)
    for name in OBJS:
        assert (dataset / "objects" / f"{name}.obj").is_file()
        for t in TEXTURES:
            dp = parse_data_params(dataset / name / f"texture_{t}_pose_0" / "data_params.pbtxt")
            assert (dp.resx, dp.resy, dp.num_kp) == (320, 180, len(KEYPOINTS_M[name]))
            np.testing.assert_allclose([dp.camera.fx, dp.camera.fy, dp.camera.cx, dp.camera.cy, dp.camera.baseline],
                                       [675.617 / 4, 675.617 / 4, 632.118 / 4, 338.285 / 4, 0.12], rtol=1e-6)
    for name, t, f, d in _frames(dataset):
        for p in frame_files(d, f).values():
            assert p.is_file(), p
    leftovers = [p for p in dataset.rglob("*") if p.name.startswith(".")]
    assert leftovers == []


def test_labels_agree_with_geometry(dataset):
    for name, t, f, d in _frames(dataset):
        L = parse_key_targets(d / f"{f:06d}_L.pbtxt")
        R = parse_key_targets(d / f"{f:06d}_R.pbtxt")
        c = L.camera
        f32 = lambda x: float(np.float32(x))  # noqa: E731 - the stored precision
        np.testing.assert_allclose(R.transform, stereo_right_transform(c.baseline) @ L.transform, atol=2e-7)
        assert len(L.keypoints) == len(KEYPOINTS_M[name])
        for kl, kr in zip(L.keypoints, R.keypoints):
            assert kr.v == kl.v and kr.z == kl.z
            assert abs(kr.u - f32(kl.u - c.fx * c.baseline / kl.z)) <= 2e-5 * abs(kl.u)
            assert kl.x == f32(kl.u / c.resx) and kl.y == f32(kl.v / c.resy)
            assert kr.x == f32(kr.u / c.resx) and kr.y == f32(kr.v / c.resy)
            assert 0.3 < kl.z < 1.1


def test_kabsch_of_written_keypoints_recovers_rendered_pose(dataset):
    for name, t, f, d in _frames(dataset):
        if len(KEYPOINTS_M[name]) < 3:
            continue
        frame = render_stereo_frame(name, t, 0, f, seed=3)
        L = parse_key_targets(d / f"{f:06d}_L.pbtxt")
        R, tr = kabsch(np.asarray(KEYPOINTS_M[name]), _cam_points(L))
        assert np.abs(tr - frame.t).max() < 1e-6
        assert np.abs(R - frame.R).max() < 1e-5
        # and the keypoints are the model keypoints moved by that pose
        X = np.asarray(KEYPOINTS_M[name]) @ frame.R.T + frame.t
        np.testing.assert_allclose(_cam_points(L), X, atol=1e-6)


def test_visible_keypoints_inside_masks(dataset):
    kernel = np.ones((5, 5), np.uint8)  # 2 px dilation
    n_checked = 0
    for name, t, f, d in _frames(dataset):
        for side, mask_name in (("L", "mask"), ("R", "mask_R")):
            tgt = parse_key_targets(d / f"{f:06d}_{side}.pbtxt")
            mask = cv2.imread(str(d / f"{f:06d}_{mask_name}.png"), cv2.IMREAD_UNCHANGED)
            assert mask.dtype == np.uint8 and mask.ndim == 2 and set(np.unique(mask)) <= {0, 255}
            assert (mask > 0).sum() > 50
            grown = cv2.dilate(mask, kernel)
            for k in tgt.keypoints:
                if k.visible:
                    n_checked += 1
                    assert grown[int(round(k.v)), int(round(k.u))] == 255, (name, t, f, side)
    assert n_checked > 0


def _rasterise_centres(tris_px: np.ndarray, shape) -> np.ndarray:
    """Pixels whose centre (integer u, v) lies in any of the (F,3,2) triangles: the slow, obvious twin."""
    H, W = shape
    out = np.zeros((H, W), bool)
    for a, b, c in tris_px:
        lo = np.maximum(np.ceil(np.minimum(np.minimum(a, b), c)).astype(int), 0)
        hi = np.minimum(np.floor(np.maximum(np.maximum(a, b), c)).astype(int), [W - 1, H - 1])
        if np.any(hi < lo):
            continue
        v, u = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        e = [(q1[0] - q0[0]) * (v - q0[1]) - (q1[1] - q0[1]) * (u - q0[0]) for q0, q1 in ((a, b), (b, c), (c, a))]
        inside = ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))
        out[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] |= inside
    return out


def test_masks_match_rasterised_silhouette():
    name = "mug_0"
    obj = make_object(name)
    cam = rig_camera(0.5)
    frame = render_stereo_frame(name, 5, 2, 7, scale=0.5, seed=1, antialias=1)
    W, H = int(cam.resx), int(cam.resy)
    for T_off, mask in ((np.zeros(3), frame.mask_left), (np.array([-cam.baseline, 0, 0]), frame.mask_right)):
        X = obj.mesh.vertices @ frame.R.T + frame.t + T_off
        uv = X[:, :2] / X[:, 2:] * cam.fx + np.array([cam.cx, cam.cy])
        exact = _rasterise_centres(uv[obj.mesh.faces], (H, W))
        assert exact.sum() > 500
        assert np.logical_and(exact, mask).sum() / np.logical_or(exact, mask).sum() > 0.99
        # cv2.fillPoly also fills pixels that an edge only grazes, hence a looser bound
        sil = np.zeros((H, W), np.uint8)
        cv2.fillPoly(sil, list(np.round(uv[obj.mesh.faces] * 16).astype(np.int32)), 1, shift=4)
        assert np.logical_and(sil > 0, mask).sum() / np.logical_or(sil > 0, mask).sum() > 0.9


# ------------------------------------------------------------------ determinism, resume, atomicity


def test_same_seed_same_bytes_other_seed_differs(dataset, tmp_path):
    generate(tmp_path, ["heart_0"], [3], poses=1, frames=FRAMES, seed=3, progress=False)
    for p in sorted((tmp_path / "heart_0").rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (dataset / p.relative_to(tmp_path)).read_bytes(), p
    assert (tmp_path / "objects/heart_0.obj").read_bytes() == (dataset / "objects/heart_0.obj").read_bytes()
    other = tmp_path / "other"
    generate(other, ["heart_0"], [3], poses=1, frames=1, seed=4, progress=False)
    assert (other / "heart_0/texture_3_pose_0/000000_L.png").read_bytes() != \
        (dataset / "heart_0/texture_3_pose_0/000000_L.png").read_bytes()


def test_workers_do_not_change_the_output(dataset, tmp_path):
    generate(tmp_path, ["mug_0"], [0], poses=1, frames=FRAMES, seed=3, progress=False, workers=2)
    for p in sorted((tmp_path / "mug_0").rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (dataset / p.relative_to(tmp_path)).read_bytes(), p


def test_resume_skips_finished_frames(tmp_path):
    rep = generate(tmp_path, ["mug_0"], [1], poses=1, frames=3, progress=False, antialias=1)
    assert (rep.written, rep.skipped) == (3, 0)
    d = tmp_path / "mug_0/texture_1_pose_0"
    before = {p.name: p.stat().st_mtime_ns for p in d.iterdir()}
    (d / "000001_mask_R.png").unlink()
    rep = generate(tmp_path, ["mug_0"], [1], poses=1, frames=3, progress=False, antialias=1)
    assert (rep.written, rep.skipped) == (1, 2)
    after = {p.name: p.stat().st_mtime_ns for p in d.iterdir()}
    assert set(after) == set(before)
    for n in before:
        if n.startswith(("000000", "000002")) or n == "data_params.pbtxt":
            assert after[n] == before[n], n


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "x.png"
    atomic_write_bytes(target, b"old")

    def boom(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        atomic_write_bytes(target, b"new content")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.png"]


def test_bad_arguments_name_the_argument(tmp_path):
    with pytest.raises(ValueError, match="objects"):
        generate(tmp_path, ["teapot"], [0], 1, 1, progress=False)
    with pytest.raises(ValueError, match="textures"):
        generate(tmp_path, ["mug_0"], [11], 1, 1, progress=False)  # 0..9 TOD's tables, 10 the photo family
    with pytest.raises(ValueError, match="scale"):
        generate(tmp_path, ["mug_0"], [0], 1, 1, scale=0, progress=False)


# ------------------------------------------------------------------ model file, depth, CLI, reader


def _read_obj(path):
    sections, cur = {}, None
    for line in Path(path).read_text().splitlines():
        if line.startswith("o "):
            cur = line.split()[1]
            sections[cur] = []
        elif line.startswith("v "):
            sections[cur].append([float(x) for x in line.split()[1:4]])
        else:
            assert line.strip() == "", line
    return {k: np.array(v) for k, v in sections.items()}


def test_obj_is_tod_form_and_mesh_points_are_on_the_surface(dataset):
    for name in OBJS:
        s = _read_obj(dataset / "objects" / f"{name}.obj")
        kp = np.asarray(KEYPOINTS_M[name])
        assert list(s) == ["mesh"] + [f"kp.{i:03d}" for i in range(len(kp))]
        assert 1000 <= len(s["mesh"]) <= 2000
        for i, k in enumerate(kp):
            cube = s[f"kp.{i:03d}"]
            assert cube.shape == (8, 3)
            np.testing.assert_allclose(cube.mean(0), k, atol=1e-6)
            np.testing.assert_allclose(cube.max(0) - cube.min(0), 0.002, atol=2e-6)
        # the points lie on the rendered mesh: exact point-triangle distance to every triangle
        mesh = make_object(name).mesh
        pts = s["mesh"][::25]
        F = len(mesh.faces)
        closest = trimesh.triangles.closest_point(np.tile(mesh.triangles, (len(pts), 1, 1)), np.repeat(pts, F, 0))
        dist = np.linalg.norm(closest - np.repeat(pts, F, 0), axis=1).reshape(len(pts), F).min(1)
        assert dist.max() < 2e-6, dist.max()  # the file stores micrometres


def test_depth_maps(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    generate(tmp_path, ["cup_0"], [2], poses=1, frames=1, depth=True, progress=False, antialias=1)
    d = tmp_path / "cup_0/texture_2_pose_0"
    with OpenEXR.File(str(d / "000000_Do.exr")) as f:
        do = np.asarray(f.channels()["D"].pixels)
    with OpenEXR.File(str(d / "000000_Dt.exr")) as f:
        dt = np.asarray(f.channels()["D"].pixels)
    mask = cv2.imread(str(d / "000000_mask.png"), 0) > 0
    assert do.shape == dt.shape == (180, 320) and do.dtype == np.float32
    assert np.all(do[mask] < dt[mask]) and np.array_equal(do[~mask], dt[~mask])
    lab = parse_key_targets(d / "000000_L.pbtxt")
    z = [k.z for k in lab.keypoints]
    assert do[mask].min() > min(z) - 0.06 and do[mask].max() < max(z) + 0.06


def test_cli(tmp_path, capsys):
    from mvpvnet.cli.synth import main

    assert main([str(tmp_path), "--objects", "ball_0", "--textures", "9", "--poses", "1", "--frames", "1",
                 "--quiet", "--antialias", "1"]) == 0
    assert (tmp_path / "ball_0/texture_9_pose_0/000000_L.png").is_file()
    assert "wrote 1 frames" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--objects", "teapot"])


def test_tod_reader_loads_output(dataset):
    tod = pytest.importorskip("mvpvnet.data.tod")
    ds = tod.TODDataset(dataset, "mug_0", keypoints="tod")
    assert len(ds) == len(TEXTURES) * FRAMES and ds.textures == list(TEXTURES)
    for i in range(len(ds)):
        s = ds[i]
        frame = render_stereo_frame("mug_0", s.texture, s.pose, s.frame, seed=3)
        assert np.abs(s.t - frame.t).max() < 1e-6 and np.abs(s.R - frame.R).max() < 1e-5
        assert np.array_equal(s.left, frame.left) and np.array_equal(s.right, frame.right)
        assert np.array_equal(s.mask_left, frame.mask_left) and np.array_equal(s.mask_right, frame.mask_right)


def test_texture_per_pose_gives_each_sequence_its_own_table():
    from mvpvnet.data.synth.generate import texture_seed
    assert texture_seed(3, 0, 7, False) == texture_seed(3, 5, 7, False) == 7
    seeds = {texture_seed(3, p, 7, True) for p in range(6)}
    assert len(seeds) == 6 and texture_seed(3, 1, 7, True) == texture_seed(3, 1, 7, True)
    a = render_stereo_frame("ball_0", 4, 0, 0, scale=0.125, antialias=1, texture_per_pose=True)
    b = render_stereo_frame("ball_0", 4, 1, 0, scale=0.125, antialias=1, texture_per_pose=True)
    c = render_stereo_frame("ball_0", 4, 1, 0, scale=0.125, antialias=1, texture_per_pose=False)
    same = render_stereo_frame("ball_0", 4, 1, 0, scale=0.125, antialias=1, texture_per_pose=True)
    assert np.array_equal(b.left, same.left)  # deterministic
    # same object placement and camera as without the option; only the table differs
    assert np.allclose(b.t, c.t) and np.array_equal(b.mask_left, c.mask_left)
    bg = ~c.mask_left
    assert np.abs(b.left[bg].astype(int) - c.left[bg].astype(int)).mean() > 10
    assert not np.allclose(a.t, b.t)


def test_photo_texture_family_is_seamless_and_seeded():
    from mvpvnet.data.synth.scenes import TEXTURE_NAMES, make_texture
    assert TEXTURE_NAMES[10] == "photo"
    a, b, c = make_texture(10, 1, 256), make_texture(10, 1, 256), make_texture(10, 2, 256)
    assert a.shape == (256, 256, 3) and a.dtype == np.float32 and 0 <= a.min() and a.max() <= 1
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # mirror tiling: the wrapped edges match, so the table shows no seam
    assert np.allclose(a[:, 0], a[:, -1], atol=1e-5) and np.allclose(a[0], a[-1], atol=1e-5)


# ------------------------------------------------------------------ TOD-like capture scenes

# sha256 of render_stereo_frame("mug_0", 0, 0, 0, scale=0.1) (images, masks, depths, R, t) as rendered before
# capture scenes existed, on the development machine with embree: scene="plain" must stay byte for byte
PLAIN_MUG_SHA256 = "828f70daddd4628473482a4e9773e73b3505ea0c64a3721a39536b40ffaf4057"


def _frame_sha256(f):
    import hashlib

    h = hashlib.sha256()
    for a in (f.left, f.right, f.mask_left, f.mask_right, f.depth_opaque_m, f.depth_transparent_m, f.R, f.t):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_plain_scene_is_unchanged():
    from mvpvnet.data.synth import SCENE_PARTS, SceneOptions
    from mvpvnet.data.synth.raycast import has_embree

    f = render_stereo_frame("mug_0", 0, 0, 0, scale=0.1, scene="plain")
    if has_embree():
        assert _frame_sha256(f) == PLAIN_MUG_SHA256, "scene='plain' no longer renders what it rendered before"
    all_off = SceneOptions(**{p: False for p in SCENE_PARTS})
    for other in (render_stereo_frame("mug_0", 0, 0, 0, scale=0.1),
                  render_stereo_frame("mug_0", 0, 0, 0, scale=0.1, scene=all_off)):
        assert _frame_sha256(other) == _frame_sha256(f)


@pytest.mark.parametrize("name,texture,pose,frame,rig", [("mug_0", 1, 0, 0, "trinocular"),
                                                         ("heart_0", 2, 0, 1, "stereo"), ("cup_0", 3, 2, 40, "stereo")])
def test_tod_scene_keeps_the_labels_exact(name, texture, pose, frame, rig):
    plain = render_stereo_frame(name, texture, pose, frame, scale=0.25, rig=rig)
    tod = render_stereo_frame(name, texture, pose, frame, scale=0.25, rig=rig, scene="tod")
    assert not np.array_equal(plain.left, tod.left)
    np.testing.assert_array_equal(plain.R, tod.R)
    np.testing.assert_array_equal(plain.t, tod.t)
    views = [(plain.mask_left, tod.mask_left), (plain.mask_right, tod.mask_right)]
    views += [(a.mask, b.mask) for a, b in zip(plain.extra, tod.extra)]
    for a, b in views:
        assert a.any() and np.array_equal(a, b)
    targets = list(zip(plain.targets, tod.targets)) + [(a.target, b.target) for a, b in zip(plain.extra, tod.extra)]
    for a, b in targets:
        np.testing.assert_array_equal(a.transform, b.transform)
        assert a.keypoints == b.keypoints
    np.testing.assert_array_equal(plain.depth_opaque_m[plain.mask_left], tod.depth_opaque_m[tod.mask_left])


def test_tod_scene_puts_nothing_in_front_of_the_object():
    """Along every ray that meets the object, no wall, clutter or distractor comes before it (so the mask is
    where the object is seen), for the views of many frames."""
    from mvpvnet.data.synth import SceneOptions
    from mvpvnet.data.synth.camera import pixel_rays
    from mvpvnet.data.synth.generate import _scene
    from mvpvnet.data.synth.scenes import camera_for_frame, rng_for

    cam = rig_camera(0.1)
    W, H = int(cam.resx), int(cam.resy)
    vv, uu = np.mgrid[0:H, 0:W]
    n_prims = 0
    for name, texture, pose in (("heart_0", 2, 0), ("cup_0", 3, 2), ("bottle_0", 0, 1)):
        obj, seq, world = _scene(name, texture, pose, 0, False, SceneOptions())
        n_prims += len(world.prims)
        for frame in range(0, 80, 4):
            T = camera_for_frame(seq, obj, frame, cam.baseline, rng_for(0, "frame", name, texture, pose, frame))
            views = [T, stereo_right_transform(cam.baseline) @ T]
            seen = world.for_views(cam.K, views, W, H)
            for Tv in views:
                o, d, _ = pixel_rays(cam.K, Tv, uu.ravel().astype(float), vv.ravel().astype(float))
                tri, t_obj, _ = seen.hit.first_hit(o, d)
                hit = tri >= 0
                t_bg, code = seen._first_surface(o[hit], d[hit])
                assert np.all(t_bg > t_obj[hit]), (name, frame)
    assert n_prims >= 6  # the check had primitives to hide


def test_each_scene_part_changes_the_image():
    from dataclasses import replace

    from mvpvnet.data.synth import SCENE_PARTS, SceneOptions

    tod = render_stereo_frame("heart_0", 2, 0, 1, scale=0.25, scene="tod").left.astype(int)
    for part in SCENE_PARTS:
        img = render_stereo_frame("heart_0", 2, 0, 1, scale=0.25, scene=replace(SceneOptions(), **{part: False}))
        changed = (np.abs(img.left.astype(int) - tod).max(2) > 30).sum()
        assert changed > (20 if part != "camera_effects" else 0), part


def test_tod_scene_is_deterministic_and_keeps_the_layout(tmp_path):
    from mvpvnet.data.synth.generate import _scene

    a = generate(tmp_path / "a", ["bottle_0"], [0], poses=1, frames=2, scale=0.1, seed=5, progress=False, scene="tod")
    _scene.cache_clear()
    b = generate(tmp_path / "b", ["bottle_0"], [0], poses=1, frames=2, scale=0.1, seed=5, progress=False, scene="tod",
                 workers=2)
    c = generate(tmp_path / "c", ["bottle_0"], [0], poses=1, frames=2, scale=0.1, seed=5, progress=False)
    assert a.written == b.written == c.written == 2
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "c") for p in (tmp_path / "c").rglob("*") if p.is_file())
    for p in files:
        assert (tmp_path / "a" / p).read_bytes() == (tmp_path / "b" / p).read_bytes(), p
        if p.suffix == ".pbtxt" or p.name.startswith(("000000_mask", "000001_mask")) or p.suffix == ".obj":
            assert (tmp_path / "a" / p).read_bytes() == (tmp_path / "c" / p).read_bytes(), p
    seq = Path("bottle_0/texture_0_pose_0/000000_L.png")
    assert (tmp_path / "a" / seq).read_bytes() != (tmp_path / "c" / seq).read_bytes()
    d = generate(tmp_path / "d", ["bottle_0"], [0], poses=1, frames=1, scale=0.1, seed=6, progress=False, scene="tod")
    assert d.written == 1 and (tmp_path / "d" / seq).read_bytes() != (tmp_path / "a" / seq).read_bytes()


def test_scene_arguments_and_cli(tmp_path, capsys):
    from mvpvnet.cli.synth import main
    from mvpvnet.data.synth import SceneOptions, scene_options

    assert scene_options("tod", ["lamp", "clutter"]) == SceneOptions(lamp=False, clutter=False)
    assert scene_options("plain").plain and not scene_options("tod").plain
    with pytest.raises(ValueError, match="^scene: expected 'plain', 'tod'"):
        render_stereo_frame("mug_0", 0, 0, 0, scene="fancy")
    with pytest.raises(ValueError, match="^scene: expected"):
        generate(tmp_path / "x", ["mug_0"], [0], poses=1, frames=1, progress=False, scene=3)
    with pytest.raises(ValueError, match="^scene_off: unknown part"):
        scene_options("tod", ["windows"])
    assert main([str(tmp_path / "cli"), "--objects", "mug_0", "--textures", "1", "--poses", "1", "--frames", "1",
                 "--scale", "0.1", "--quiet", "--scene", "tod", "--scene-off", "clutter", "distractors"]) == 0
    assert (tmp_path / "cli/mug_0/texture_1_pose_0/000000_L.png").is_file()
    capsys.readouterr()
    assert main([str(tmp_path / "cli"), "--scene-off", "lamp", "--quiet"]) == 2
    assert "--scene-off applies to --scene tod only" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tmp_path / "cli"), "--scene", "fancy"])
