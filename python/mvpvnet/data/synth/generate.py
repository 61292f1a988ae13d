"""Write a synthetic stereo dataset of glass objects in exactly the TOD layout (docs/tod-format.md).

    OUT/<object>/texture_<T>_pose_<P>/NNNNNN_{L,R}.png, NNNNNN_{L,R}.pbtxt, NNNNNN_mask.png,
        NNNNNN_mask_R.png, data_params.pbtxt [, NNNNNN_Dt.exr, NNNNNN_Do.exr]
    OUT/objects/<object>.obj [, OUT/objects/<object>.json for a model of one's own]

``rig="trinocular"`` adds a third camera 0.08 m above the left one (same K, same orientation) as extra
files of every frame, NNNNNN_T.png, NNNNNN_T.pbtxt, NNNNNN_mask_T.png, and its camera <- left
transform in the sequence folder's ``rig.json``; the TOD files of the pair do not change.

``scene="tod"`` (or a :class:`SceneOptions`) renders TOD-like capture scenes (:mod:`.capture`: walls, board
with tags, lamp, clutter, distractors, a real rig's camera effects) with the same files and the same labels
as the default ``scene="plain"``.

Labels: ``transform`` = camera <- world (world = table frame, z up), right = left shifted by -b along
x; keypoints u, v (px), x = u/resx, y = v/resy, z (camera depth, m), visible (1 inside the image).
The object's pose (R, t) (model -> left camera) equals Kabsch of the model keypoints onto the
labelled camera-frame keypoints.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ...config import check_range
from ...geometry import stereo_right_transform, transform
from ..tod_proto import Camera, DataParams, KeyPoint, Target, format_data_params, format_key_targets
from ...io.files import atomic_write_bytes
from .io import encode_exr_depth, encode_png
from ..tod_objects import OBJECT_NAMES
from .objects import ObjectSource, load_object, object_for, sidecar_json, tod_obj_text
from .camera import add_sensor_noise, apply_camera_effects, draw_camera_effects
from .capture import SceneOptions, capture_layout, scene_options
from .capture_scene import CaptureScene
from .render import GlassScene, render_view
from .scenes import NUM_TEXTURES, camera_for_frame, rng_for, sequence_params, texture_pyramid

__all__ = ["TOD_CAMERA", "rig_camera", "texture_seed", "StereoFrame", "ExtraView", "render_stereo_frame", "frame_files",
           "generate", "GenerateReport", "RIGS", "TRINOCULAR_OFFSET_M", "rig_transforms", "rig_json", "SceneOptions"]

# TOD's rectified rig at full resolution (1280 x 720)
TOD_CAMERA = Camera(fx=675.617, fy=675.617, cx=632.118, cy=338.285, baseline=0.120, resx=1280.0, resy=720.0)

RIGS = ("stereo", "trinocular")
TRINOCULAR_OFFSET_M = 0.08  # the third camera's centre, above the left one (-y of the left camera)


def rig_transforms(rig: str, baseline_m: float) -> dict:
    """4x4 camera <- left camera of every view of a rig: "L", "R" (rectified pair) [, "T"]."""
    if rig not in RIGS:
        raise ValueError(f"rig: expected one of {', '.join(RIGS)}, got {rig!r}")
    views = {"L": np.eye(4), "R": stereo_right_transform(baseline_m)}
    if rig == "trinocular":
        T = np.eye(4)
        T[1, 3] = TRINOCULAR_OFFSET_M  # centre at y = -0.08 m in the left camera: x_T = x_L + (0, 0.08, 0)
        views["T"] = T
    return views


def rig_json(rig: str, cam: Camera) -> str:
    """``rig.json`` of a sequence folder: per view its files' suffix, K and camera <- left transform."""
    views = rig_transforms(rig, cam.baseline)
    d = {"reference": "L", "image_size": [int(cam.resx), int(cam.resy)],
         "views": {v: {"image": f"NNNNNN_{v}.png", "label": f"NNNNNN_{v}.pbtxt",
                       "mask": "NNNNNN_mask.png" if v == "L" else f"NNNNNN_mask_{v}.png",
                       "K": np.asarray(cam.K, float).tolist(), "T_cam_left": T.tolist()} for v, T in views.items()}}
    return json.dumps(d, indent=2) + "\n"


def rig_camera(scale: float = 0.25) -> Camera:
    """TOD's camera with intrinsics and image size scaled by ``scale`` (0.25 -> 320 x 180)."""
    check_range("synth.scale", scale, "scale")
    s = float(scale)
    c = TOD_CAMERA
    return Camera(c.fx * s, c.fy * s, c.cx * s, c.cy * s, c.baseline, float(round(c.resx * s)),
                  float(round(c.resy * s)))


@dataclass(frozen=True)
class StereoFrame:
    """One rendered stereo frame.

    left, right: (H, W, 3) uint8 RGB. mask_left, mask_right: (H, W) bool.
    targets: (left Target, right Target) as written. R, t: pose model -> left camera (x = R X + t).
    depth_opaque_m / depth_transparent_m: left-view depth maps (H, W) float32.
    extra: views beyond the pair (the trinocular rig's "T"), as :class:`ExtraView`.
    """
    left: np.ndarray
    right: np.ndarray
    mask_left: np.ndarray
    mask_right: np.ndarray
    targets: tuple
    R: np.ndarray
    t: np.ndarray
    depth_opaque_m: np.ndarray
    depth_transparent_m: np.ndarray
    extra: tuple = ()


@dataclass(frozen=True)
class ExtraView:
    """A view beyond the stereo pair: name ("T"), image (H, W, 3) uint8, mask (H, W) bool, its Target,
    and T_cam_left (4, 4) camera <- left camera."""
    name: str
    image: np.ndarray
    mask: np.ndarray
    target: object
    T_cam_left: np.ndarray


def texture_seed(texture: int, pose: int, seed: int, texture_per_pose: bool) -> int:
    """Seed of the table image of sequence (texture, pose): one image per texture id, as on TOD's
    real tables, or (``texture_per_pose``) a new instance of the texture's family for every pose."""
    if not texture_per_pose:
        return int(seed)
    return int(rng_for(seed, "texture-instance", int(texture), int(pose)).integers(0, 2 ** 31 - 1))


@lru_cache(maxsize=4)
def _scene(source, texture: int, pose: int, seed: int, texture_per_pose: bool = False,
           options: SceneOptions | None = None):
    obj = object_for(source)
    seq = sequence_params(obj, texture, pose, seed)
    tex_seed = texture_seed(texture, pose, seed, texture_per_pose)
    if options is None or options.plain:
        return obj, seq, GlassScene(obj.mesh, seq, texture, tex_seed, material=obj.material, albedo=obj.albedo)
    layout = capture_layout(obj, seq, texture, pose, seed, options)
    return obj, seq, CaptureScene(obj.mesh, seq, texture, tex_seed, layout, material=obj.material, albedo=obj.albedo)


def _target(obj, cam: Camera, T_cam_world: np.ndarray, T_world_model: np.ndarray) -> Target:
    T_cm = T_cam_world @ T_world_model
    X = transform(obj.keypoints_m, T_cm[:3, :3], T_cm[:3, 3])
    kps = []
    for x, y, z in X:
        # x = u / resx exactly for the stored float32 values
        u, v = float(np.float32(cam.fx * x / z + cam.cx)), float(np.float32(cam.fy * y / z + cam.cy))
        inside = z > 0 and 0 <= u <= cam.resx - 1 and 0 <= v <= cam.resy - 1
        kps.append(KeyPoint(u, v, u / cam.resx, v / cam.resy, z, 1.0 if inside else 0.0))
    return Target(T_cam_world, cam, kps)


def render_stereo_frame(obj_name, texture: int, pose: int, frame: int, scale: float = 0.25, seed: int = 0,
                        antialias: int = 2, texture_per_pose: bool = False, rig: str = "stereo",
                        with_object: bool = True, scene="plain") -> StereoFrame:
    """Render frame ``frame`` of sequence (object, texture, pose) (deterministic for the arguments).

    obj_name: a TOD object name, or an :class:`ObjectSource` (a mesh of one's own, or another material).
    texture_per_pose: each pose sequence gets its own instance of the texture family (see :func:`texture_seed`).
    rig: "stereo", or "trinocular" (also renders the camera above the left one into ``extra``; the
    pair's images and labels are the same as with "stereo"). with_object: False renders the same frame with
    the object taken away (empty masks; the labels still say where it would be): background-only images.
    scene: "plain" (a textured table under an environment), "tod" (TOD-like capture scenes: walls, board
    with tags, lamp, clutter, distractors, camera effects) or a :class:`SceneOptions` choosing the parts; the
    object's pose, masks and labels are the same for every scene.
    """
    opts = scene_options(scene)
    if isinstance(obj_name, str) and obj_name not in OBJECT_NAMES:
        raise ValueError(f"obj_name: unknown object {obj_name!r}; expected one of {', '.join(OBJECT_NAMES)}")
    if isinstance(obj_name, ObjectSource) and obj_name.model is None and obj_name.name not in OBJECT_NAMES:
        raise ValueError(f"obj_name: unknown object {obj_name.name!r}; expected one of {', '.join(OBJECT_NAMES)}")
    views_T = rig_transforms(rig, TOD_CAMERA.baseline)
    if not 0 <= int(texture) < NUM_TEXTURES:
        raise ValueError(f"texture: expected 0..{NUM_TEXTURES - 1}, got {texture}")
    if int(pose) < 0 or int(frame) < 0:
        raise ValueError(f"pose and frame must be >= 0, got {pose}, {frame}")
    cam = rig_camera(scale)
    obj, seq, world = _scene(obj_name, int(texture), int(pose), int(seed), bool(texture_per_pose),
                             None if opts.plain else opts)
    rng = rng_for(seed, "frame", obj.name, texture, pose, frame)
    T_left = camera_for_frame(seq, obj, int(frame), cam.baseline, rng)
    T_right = stereo_right_transform(cam.baseline) @ T_left
    W, H = int(cam.resx), int(cam.resy)
    sensor = add_sensor_noise
    if not opts.plain:
        # no clutter or distractor in front of the object in any view of the frame: the labels stay exact
        world = world.for_views(cam.K, [T_cl @ T_left for T_cl in views_T.values()], W, H)
        if opts.camera_effects:
            fx = draw_camera_effects(rng_for(seed, "capture-camera", obj.name, texture, pose, frame), W)
            sensor = lambda img, rng_, g, s: apply_camera_effects(img, fx, rng_, g, s)  # noqa: E731
    views = [render_view(world, cam.K, T, W, H, antialias, with_object) for T in (T_left, T_right)]
    gain = float(rng.uniform(0.85, 1.15))
    sigma = float(rng.uniform(0.006, 0.016))
    imgs = [sensor(v.image, rng, gain, sigma) for v in views]
    T_cm = T_left @ seq.world_from_model
    targets = (_target(obj, cam, T_left, seq.world_from_model), _target(obj, cam, T_right, seq.world_from_model))
    extra = []
    for name, T_cl in views_T.items():
        if name in ("L", "R"):
            continue
        T_view = T_cl @ T_left
        vr = render_view(world, cam.K, T_view, W, H, antialias, with_object)
        # its noise is drawn after the pair's, so the pair is the same as without this view
        extra.append(ExtraView(name, sensor(vr.image, rng, gain, sigma), vr.mask,
                               _target(obj, cam, T_view, seq.world_from_model), T_cl.copy()))
    return StereoFrame(imgs[0], imgs[1], views[0].mask, views[1].mask, targets, T_cm[:3, :3].copy(),
                       T_cm[:3, 3].copy(), views[0].depth_opaque_m, views[0].depth_transparent_m, tuple(extra))


def frame_files(seq_dir, frame: int, depth: bool = False, rig: str = "stereo") -> dict:
    """Paths of one frame's files, by role (with rig "trinocular" also "T", "T_pbtxt", "mask_T")."""
    d = Path(seq_dir)
    s = f"{int(frame):06d}"
    files = {"L": d / f"{s}_L.png", "R": d / f"{s}_R.png", "L_pbtxt": d / f"{s}_L.pbtxt",
             "R_pbtxt": d / f"{s}_R.pbtxt", "mask": d / f"{s}_mask.png", "mask_R": d / f"{s}_mask_R.png"}
    if depth:
        files["Dt"] = d / f"{s}_Dt.exr"
        files["Do"] = d / f"{s}_Do.exr"
    for v in rig_transforms(rig, TOD_CAMERA.baseline):
        if v not in ("L", "R"):
            files[v] = d / f"{s}_{v}.png"
            files[f"{v}_pbtxt"] = d / f"{s}_{v}.pbtxt"
            files[f"mask_{v}"] = d / f"{s}_mask_{v}.png"
    return files


def _write_frame(job) -> bool:
    """Render and write one frame unless all its files exist. Returns True when it wrote."""
    out, source, obj_name, texture, pose, frame, scale, seed, depth, antialias, per_pose, rig, scene = job
    seq_dir = Path(out) / obj_name / f"texture_{texture}_pose_{pose}"
    files = frame_files(seq_dir, frame, depth, rig)
    if all(p.exists() for p in files.values()):
        return False
    f = render_stereo_frame(source, texture, pose, frame, scale, seed, antialias, per_pose, rig, scene=scene)
    blobs = {"L": encode_png(f.left), "R": encode_png(f.right),
             "L_pbtxt": format_key_targets(f.targets[0]).encode(), "R_pbtxt": format_key_targets(f.targets[1]).encode(),
             "mask": encode_png(f.mask_left.astype(np.uint8) * 255),
             "mask_R": encode_png(f.mask_right.astype(np.uint8) * 255)}
    if depth:
        blobs["Dt"] = encode_exr_depth(f.depth_transparent_m)
        blobs["Do"] = encode_exr_depth(f.depth_opaque_m)
    for ev in f.extra:
        blobs[ev.name] = encode_png(ev.image)
        blobs[f"{ev.name}_pbtxt"] = format_key_targets(ev.target).encode()
        blobs[f"mask_{ev.name}"] = encode_png(ev.mask.astype(np.uint8) * 255)
    for role, data in blobs.items():
        atomic_write_bytes(files[role], data)
    return True


@dataclass(frozen=True)
class GenerateReport:
    written: int  # frames rendered and written
    skipped: int  # frames whose files already existed
    seconds: float

    @property
    def frames_per_s(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else float("nan")


def generate(out, objects=None, textures=tuple(range(10)), poses=4, frames=80, scale: float = 0.25,
             seed: int = 0, depth: bool = False, antialias: int = 2, progress: bool = True,
             workers: int = 1, texture_per_pose: bool = False, *, model=None, units: str = "m",
             symmetry: str = "none", material: str = "glass", name: str | None = None,
             rig: str = "stereo", scene="plain") -> GenerateReport:
    """Write a synthetic TOD-layout dataset under ``out`` (see the module docstring); resumable.

    objects: TOD object names (default mug_0). model: instead, a mesh file of one's own (see
    :func:`mvpvnet.data.synth.objects.load_object` for ``units``, ``symmetry``, ``material`` and
    ``name``); it is written as ``objects/<name>.obj`` with the sidecar ``objects/<name>.json`` that
    the TOD reader takes the object's symmetry from. material: "glass" or "opaque" (also for TOD
    objects). rig: "stereo" or "trinocular" (module docstring). textures: texture ids (0..9 as TOD, 10 a photograph). poses: number of pose sequences per
    texture (ids 0..poses-1) or an explicit list of ids. frames: frames per sequence. scale: image
    scale of TOD's 1280 x 720 rig. antialias: n x n samples per pixel on the object (1 = off).
    workers: processes rendering frames in parallel (the output does not depend on it).
    texture_per_pose: a new instance of each texture family for every pose sequence (more variety for
    training sets; TOD itself has one table per texture id). scene: "plain", "tod" or a
    :class:`SceneOptions` (see :func:`render_stereo_frame`); the files and labels are the same for every scene.
    Frames whose files all exist are skipped; every file is written atomically.
    """
    if rig not in RIGS:
        raise ValueError(f"rig: expected one of {', '.join(RIGS)}, got {rig!r}")
    scene = scene_options(scene)
    if model is not None:
        if objects is not None:
            raise ValueError("objects: give TOD objects or a model of one's own, not both")
        src = ObjectSource(name, os.fspath(model), units, symmetry, material)
        obj = load_object(src.model, units, symmetry, material, name)  # validates, may warn
        src = ObjectSource(obj.name, src.model, units, symmetry, material)
        sources = {obj.name: src}
    else:
        objects = ["mug_0"] if objects is None else ([objects] if isinstance(objects, str) else list(objects))
        for obj_name in objects:
            if obj_name not in OBJECT_NAMES:
                raise ValueError(f"objects: unknown object {obj_name!r}; expected some of {', '.join(OBJECT_NAMES)}")
        if material not in ("glass", "opaque"):
            raise ValueError(f"material: expected 'glass' or 'opaque', got {material!r}")
        sources = {n: (n if material == "glass" else ObjectSource(n, material=material)) for n in objects}
    textures = [int(t) for t in ([textures] if isinstance(textures, int) else textures)]
    for t in textures:
        if not 0 <= t < NUM_TEXTURES:
            raise ValueError(f"textures: expected ids in 0..{NUM_TEXTURES - 1}, got {t}")
    pose_ids = list(range(int(poses))) if isinstance(poses, (int, np.integer)) else [int(p) for p in poses]
    if any(p < 0 for p in pose_ids):
        raise ValueError(f"poses: expected ids >= 0, got {pose_ids}")
    if int(frames) < 0:
        raise ValueError(f"frames: expected >= 0, got {frames}")
    if int(antialias) < 1:
        raise ValueError(f"antialias: expected >= 1, got {antialias}")
    if int(workers) < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    check_range("seed", seed, "seed")
    cam = rig_camera(scale)
    out = Path(out)
    (out / "objects").mkdir(parents=True, exist_ok=True)
    jobs = []
    for name, source in sources.items():
        obj = object_for(source)
        obj_path = out / "objects" / f"{name}.obj"
        if not obj_path.exists():
            atomic_write_bytes(obj_path, tod_obj_text(obj, seed=0).encode())
        if isinstance(source, ObjectSource) and source.model is not None:
            atomic_write_bytes(out / "objects" / f"{name}.json", sidecar_json(obj, source).encode())
        n_kp = len(obj.keypoints_m)
        for t in textures:
            for p in pose_ids:
                seq_dir = out / name / f"texture_{t}_pose_{p}"
                seq_dir.mkdir(parents=True, exist_ok=True)
                dp = seq_dir / "data_params.pbtxt"
                if not dp.exists():
                    atomic_write_bytes(dp, format_data_params(
                        DataParams(int(cam.resx), int(cam.resy), n_kp, cam)).encode())
                if rig != "stereo" and not (seq_dir / "rig.json").exists():
                    atomic_write_bytes(seq_dir / "rig.json", rig_json(rig, cam).encode())
                jobs += [(os.fspath(out), source, name, t, p, f, float(scale), int(seed), bool(depth), int(antialias),
                          bool(texture_per_pose), rig, scene) for f in range(int(frames))]
    start = time.perf_counter()
    written = skipped = 0
    bar = tqdm(total=len(jobs), desc="mvpvnet-synth", unit="frame", disable=not progress)
    if int(workers) == 1:
        results = map(_write_frame, jobs)
        pool = None
    else:
        import multiprocessing as mp

        # fork shares the textures built here; each worker builds its own ray-tracing scenes
        for t in textures:
            if not texture_per_pose:
                texture_pyramid(t, int(seed))
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        pool = mp.get_context(method).Pool(int(workers), initializer=_scene.cache_clear)
        results = pool.imap(_write_frame, jobs, chunksize=max(1, min(8, len(jobs) // (4 * int(workers)) or 1)))
    try:
        for wrote in results:
            written += bool(wrote)
            skipped += not wrote
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    return GenerateReport(written, skipped, time.perf_counter() - start)
