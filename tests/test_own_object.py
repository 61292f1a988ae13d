"""Meshes of one's own (`mvpvnet-synth --model`), the opaque material and the trinocular rig: labels
against the rendered pose and masks, the TOD reader and a two-step training run on the result."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from mvpvnet.cli.synth import main as synth_main
from mvpvnet.data.synth import ObjectSource, generate, load_object, render_stereo_frame
from mvpvnet.data.tod import TODDataset
from mvpvnet.data.tod_labels import read_tod_model
from mvpvnet.data.tod_proto import parse_key_targets
from mvpvnet.geometry import kabsch, project, transform
from mvpvnet.keypoints import fps_keypoints


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    trimesh.creation.torus(0.04, 0.012).export(d / "ring.stl")
    # a capsule in mm, on its side in the file (axis along x)
    cap = trimesh.creation.capsule(height=60.0, radius=18.0)
    cap.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cap.export(d / "pill.ply")
    holed = trimesh.creation.icosphere(3, 0.03)
    holed.update_faces(np.arange(1, len(holed.faces)))  # one triangle missing: repairable
    holed.export(d / "holed.obj")
    tube = trimesh.creation.cylinder(0.02, 0.08)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # both caps missing: not repairable
    tube.export(d / "tube.obj")
    return d


@pytest.fixture(scope="module")
def ring_set(meshes, tmp_path_factory):
    root = tmp_path_factory.mktemp("own")
    rc = synth_main([str(root), "--model", str(meshes / "ring.stl"), "--name", "ring", "--textures", "0", "--poses",
                     "1", "--frames", "2", "--rig", "trinocular", "--quiet"])
    assert rc == 0
    return root


def _cam_points(target):
    c = target.camera
    kp = np.array([[k.u, k.v, k.z] for k in target.keypoints], np.float64)
    return np.stack([(kp[:, 0] - c.cx) * kp[:, 2] / c.fx, (kp[:, 1] - c.cy) * kp[:, 2] / c.fy, kp[:, 2]], 1)


def _inside(mask, uv):
    m = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # 1 px for rounding
    ij = np.rint(uv).astype(int)
    return m[ij[:, 1], ij[:, 0]]


def test_ring_labels_reproject_onto_the_masks_and_fix_the_pose(ring_set, meshes):
    seq = ring_set / "ring" / "texture_0_pose_0"
    model = read_tod_model(ring_set / "objects" / "ring.obj")
    assert model.keypoints.shape == (9, 3)
    # the labelled keypoints are the reader's own FPS keypoints of the written samples
    np.testing.assert_allclose(model.keypoints, fps_keypoints(model.vertices, 8), atol=2e-6)
    src = ObjectSource("ring", str(meshes / "ring.stl"))
    for frame in range(2):
        f = render_stereo_frame(src, 0, 0, frame, rig="trinocular")
        for view, mask_file, T in (("L", "mask", np.eye(4)), ("R", "mask_R", None), ("T", "mask_T", None)):
            target = parse_key_targets(seq / f"{frame:06d}_{view}.pbtxt")
            mask = cv2.imread(str(seq / f"{frame:06d}_{mask_file}.png"), cv2.IMREAD_GRAYSCALE) > 127
            cam = _cam_points(target)
            # Kabsch of the written keypoints recovers the rendered pose in this view
            T_view = {"L": np.eye(4), "R": np.array([[1, 0, 0, -0.12], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
                      "T": f.extra[0].T_cam_left}[view]
            R_true, t_true = T_view[:3, :3] @ f.R, T_view[:3, :3] @ f.t + T_view[:3, 3]
            R, t = kabsch(model.keypoints, cam)
            assert np.abs(R - R_true).max() < 1e-4 and np.linalg.norm(t - t_true) < 1e-5
            uv = np.array([[k.u, k.v] for k in target.keypoints])
            vis = np.array([k.visible for k in target.keypoints]) > 0
            assert vis.all()
            # the 8 FPS keypoints lie on the surface: inside the mask (the 9th, the centre, is in the hole)
            assert _inside(mask, uv[:8]).all(), view
            assert not _inside(mask, uv[8:])[0]
            np.testing.assert_array_equal(mask, f.mask_left if view == "L" else
                                          (f.mask_right if view == "R" else f.extra[0].mask))


def test_trinocular_rig_adds_a_view_and_keeps_the_pair(ring_set, meshes):
    seq = ring_set / "ring" / "texture_0_pose_0"
    rig = json.loads((seq / "rig.json").read_text())
    T = np.array(rig["views"]["T"]["T_cam_left"])
    np.testing.assert_allclose(T, [[1, 0, 0, 0], [0, 1, 0, 0.08], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(rig["views"]["R"]["T_cam_left"][0][3], -0.12)
    src = ObjectSource("ring", str(meshes / "ring.stl"))
    a, b = render_stereo_frame(src, 0, 0, 1, rig="stereo"), render_stereo_frame(src, 0, 0, 1, rig="trinocular")
    assert a.extra == () and len(b.extra) == 1
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.right, b.right)
    # the third camera's labels are the model keypoints seen 0.08 m higher up: v grows, u stays
    lab_L = parse_key_targets(seq / "000001_L.pbtxt")
    lab_T = parse_key_targets(seq / "000001_T.pbtxt")
    kp = read_tod_model(ring_set / "objects" / "ring.obj").keypoints
    K = lab_T.camera.K
    np.testing.assert_allclose([[k.u, k.v] for k in lab_T.keypoints],
                               project(transform(kp, b.R, b.t) + [0, 0.08, 0], K), atol=1e-3)
    assert all(kt.v > kl.v for kt, kl in zip(lab_T.keypoints, lab_L.keypoints))
    # the TOD reader reads the pair as always, and the third camera from rig.json
    ds = TODDataset(ring_set, "ring")
    assert len(ds) == 2 and not ds.symmetric and ds.keypoints_3d.shape == (9, 3)
    assert ds[1].extra_views == ()  # the pair only, unless asked for
    s = ds.load(1, extra_views=True)
    np.testing.assert_allclose(s.R, b.R, atol=1e-4)
    np.testing.assert_allclose(s.t, b.t, atol=1e-5)
    assert _inside(s.mask_left, s.keypoints_left[:8]).all() and _inside(s.mask_right, s.keypoints_right[:8]).all()
    assert [c.name for c in ds.rig_cameras(1)] == ["T"] and len(s.extra_views) == 1
    top = s.extra_views[0]
    np.testing.assert_array_equal(top.image, b.extra[0].image)
    np.testing.assert_array_equal(top.mask, b.extra[0].mask)
    np.testing.assert_allclose(top.T_cam_left, T)
    # its keypoints: the network's keypoints projected into the third camera, on its mask
    np.testing.assert_allclose(top.keypoints, project(transform(ds.keypoints_3d, b.R, b.t) + [0, 0.08, 0], K),
                               atol=1e-3)
    assert _inside(top.mask, top.keypoints[:8]).all()


def test_a_broken_rig_json_names_the_file_and_field(ring_set, tmp_path):
    import shutil
    from mvpvnet.data.tod_labels import SampleError
    root = tmp_path / "copy"
    shutil.copytree(ring_set, root)
    rig_path = root / "ring" / "texture_0_pose_0" / "rig.json"
    rig = json.loads(rig_path.read_text())
    rig["views"]["T"]["K"] = [[1, 0], [0, 1]]
    rig_path.write_text(json.dumps(rig))
    ds = TODDataset(root, "ring")
    with pytest.raises(ValueError, match=r"rig.json: views.T.K: expected a finite 3x3"):
        ds.rig_cameras(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SampleError, match="views.T.K"):
            ds.load(0, extra_views=True)
    assert any("rig.json" in p for p, _ in ds.skipped)


def test_axis_symmetric_opaque_capsule_in_mm(meshes, tmp_path):
    generate(tmp_path, model=meshes / "pill.ply", units="mm", symmetry="axis", material="opaque", textures=[2],
             poses=1, frames=1, progress=False)
    side = json.loads((tmp_path / "objects" / "pill.json").read_text())
    assert side["symmetric"] and side["symmetry"] == "axis" and side["material"] == "opaque"
    ds = TODDataset(tmp_path, "pill")
    assert ds.symmetric and ds.model.keypoints.shape == (2, 3)
    # the axis ends are the capsule's tips (file axis x, 96 mm long), in metres
    np.testing.assert_allclose(np.sort(np.abs(ds.model.keypoints[:, 0])), [0.048, 0.048], atol=2e-4)
    np.testing.assert_allclose(ds.model.keypoints[:, 1:], 0, atol=2e-4)
    assert abs(ds.diameter_m - 0.096) < 2e-3
    f = render_stereo_frame(ObjectSource("pill", str(meshes / "pill.ply"), "mm", "axis", "opaque"), 2, 0, 0)
    # the reader's pose agrees with the rendered one up to the free spin about the axis
    a = np.array([1.0, 0, 0])
    s = ds[0]
    np.testing.assert_allclose(s.R @ a, f.R @ a, atol=1e-4)
    np.testing.assert_allclose(s.t, f.t, atol=1e-5)
    uv = project(transform(ds.model.keypoints, f.R, f.t), s.K)
    assert _inside(f.mask_left, uv).all()
    # opaque: diffuse colour, no view of the table through it
    assert f.left[f.mask_left].std(0).mean() > 3


def test_repair_refusal_units_and_bad_arguments(meshes, tmp_path, capsys):
    holed = load_object(str(meshes / "holed.obj"), symmetry="sphere")
    assert holed.mesh.is_watertight and holed.mesh.volume > 0 and holed.up_m is None
    np.testing.assert_allclose(holed.keypoints_m, [[0, 0, 0]], atol=1e-3)
    with pytest.raises(ValueError, match=r"^model: .*tube\.obj is not watertight"):
        load_object(str(meshes / "tube.obj"))
    assert synth_main([str(tmp_path / "x"), "--model", str(meshes / "tube.obj"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not watertight" in err[0]
    with pytest.warns(UserWarning, match="units"):
        load_object(str(meshes / "ring.stl"), units="mm", name="tiny_ring")  # 0.1 mm across
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_object(str(meshes / "ring.stl"), name="ring_ok")
    for kwargs, arg in ((dict(symmetry="cone"), "symmetry"), (dict(material="metal"), "material"),
                        (dict(units="cm"), "units"), (dict(name="mug_0"), "name"), (dict(name="a b"), "name")):
        with pytest.raises(ValueError, match=f"^{arg}:"):
            load_object(str(meshes / "ring.stl"), **kwargs)
    with pytest.raises(ValueError, match="^model:.*not found"):
        load_object(str(meshes / "nope.stl"))
    with pytest.raises(ValueError, match="^objects:"):
        generate(tmp_path, ["mug_0"], model=meshes / "ring.stl", frames=0, progress=False)
    with pytest.raises(ValueError, match="^rig:"):
        generate(tmp_path, rig="quad", frames=0, progress=False)


def test_training_runs_on_a_model_of_ones_own(meshes, tmp_path):
    from mvpvnet.config import load_config
    from mvpvnet.train.trainer import train

    root = tmp_path / "data"
    generate(root, model=meshes / "ring.stl", name="ring", textures=[0, 1], poses=1, frames=2, scale=0.1,
             progress=False)
    demo = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
    cfg = load_config(demo, [f"data.root={root}", "data.object=ring", f"train.out_dir={tmp_path / 'runs'}",
                             "data.test_texture=1", "train.batch_size=2", "data.max_val_samples=2",
                             "train.max_minutes=null", "train.threads=1", "train.max_steps=2", "name=ring",
                             "augment.crop_px=[48, 64]"])
    res = train(cfg)[0]
    assert res.steps_done == 2
    import torch

    ck = torch.load(res.last_checkpoint, weights_only=False)
    assert ck["object_name"] == "ring" and ck["symmetric"] is False
    np.testing.assert_allclose(ck["keypoints_3d"], read_tod_model(root / "objects" / "ring.obj").keypoints, atol=2e-6)
