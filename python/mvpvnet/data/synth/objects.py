"""Objects the synthetic generator renders (:class:`SynthObject`): the procedural glass models of the
15 TOD objects (built in :mod:`.tod_shapes`), or a mesh file of one's own (:func:`load_object`), and
TOD's vertex-only ``.obj`` text written for either.
"""
from __future__ import annotations

import io
import os
import re
import warnings
import zlib
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh

from ..tod_objects import KEYPOINTS_M, OBJECT_NAMES, REAL_DIAMETER_M, SYMMETRIC
from .tod_shapes import build_heart, build_tree, build_vessel

__all__ = ["SynthObject", "make_object",
           "tod_obj_text", "write_tod_obj", "ObjectSource", "load_object", "object_for", "SYMMETRIES", "MATERIALS",
           "UNITS", "OBJ_SAMPLES"]


@dataclass(frozen=True)
class SynthObject:
    """A procedural glass object.

    mesh: watertight trimesh (union of ``shells``) in the model frame, metres.
    shells: the watertight parts (one, or body + handle for mugs); their normals point out of glass.
    keypoints_m: (K, 3) labelled keypoints, model frame (the real TOD ones).
    up_m: (3,) unit vector of the model frame that points up when the object stands on the table
        (``None`` = any orientation, the ball).
    material: "glass" (refracting) or "opaque" (diffuse, coloured ``albedo``, linear RGB).
    symmetry: "none", "axis" or "sphere" (what the labels assume, see :func:`load_object`).
    view_distance_scale: the camera path's distances are multiplied by it (1 for TOD's objects;
        larger objects of one's own are filmed from farther away).
    """
    name: str
    mesh: trimesh.Trimesh
    shells: tuple
    keypoints_m: np.ndarray
    up_m: np.ndarray | None
    symmetric: bool
    real_diameter_m: float
    material: str = "glass"
    symmetry: str = "none"
    albedo: tuple = (0.8, 0.35, 0.15)
    view_distance_scale: float = 1.0

    @property
    def diameter_m(self) -> float:
        """Largest distance between two vertices of the procedural mesh (m)."""
        from scipy.spatial.distance import pdist

        return float(pdist(self.mesh.convex_hull.vertices).max())



@lru_cache(maxsize=None)
def make_object(name: str) -> SynthObject:
    """The procedural glass model of TOD object ``name`` (one of OBJECT_NAMES), cached."""
    if name not in KEYPOINTS_M:
        raise ValueError(f"name: unknown object {name!r}; expected one of {', '.join(OBJECT_NAMES)}")
    kp = np.asarray(KEYPOINTS_M[name], np.float64)
    if name == "ball_0":
        shells, up = (trimesh.creation.icosphere(subdivisions=4, radius=0.025),), None
    elif name == "heart_0":
        shells, up = build_heart(), np.array([0.0, 0.0, 1.0])
    elif name == "tree_0":
        shells, up = build_tree(), np.array([1.0, 0.0, 0.0])  # lies on its flat side
    else:
        shells = build_vessel(name)
        up = (kp[0] - kp[1]) / np.linalg.norm(kp[0] - kp[1])
    mesh = trimesh.util.concatenate(list(shells)) if len(shells) > 1 else shells[0]
    for s in shells:
        if not s.is_watertight:  # pragma: no cover - construction bug
            raise RuntimeError(f"{name}: procedural shell is not watertight")
    symmetry = "sphere" if name == "ball_0" else ("axis" if name in SYMMETRIC else "none")
    return SynthObject(name, mesh, tuple(shells), kp, up, name in SYMMETRIC, REAL_DIAMETER_M[name], symmetry=symmetry)


def surface_points(obj: SynthObject, count: int = 2000, seed: int = 0) -> np.ndarray:
    """(N, 3) points, N <= count, uniformly on the outer surface of ``obj`` (model frame, metres).

    Samples of one shell that lie inside another shell (a handle's root inside the mug wall) are dropped.
    """
    rng = np.random.default_rng(seed)
    areas = np.array([s.area for s in obj.shells])
    counts = np.floor(count * areas / areas.sum()).astype(int)
    out = []
    for i, (s, n) in enumerate(zip(obj.shells, counts)):
        pts, _ = trimesh.sample.sample_surface(s, int(n), seed=rng)
        for j, other in enumerate(obj.shells):
            if j != i:
                pts = pts[~other.contains(pts)]
        out.append(pts)
    return np.concatenate(out).astype(np.float64)


def tod_obj_text(obj: SynthObject, count: int = 2000, seed: int = 0, cube_side_m: float = 0.002) -> str:
    """TOD's vertex-only model text: ``o mesh`` surface points, then an 8-vertex ``o kp.NNN`` cube per keypoint."""
    lines = ["o mesh"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in surface_points(obj, count, seed)]
    h = cube_side_m / 2
    corners = np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
    for i, k in enumerate(obj.keypoints_m):
        lines.append(f"o kp.{i:03d}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in k + corners]
    return "\n".join(lines) + "\n"


def write_tod_obj(path, obj: SynthObject, count: int = 2000, seed: int = 0) -> None:
    """Write :func:`tod_obj_text` to ``path`` (atomically)."""
    from ...io.files import atomic_write_bytes

    atomic_write_bytes(path, tod_obj_text(obj, count, seed).encode())


# ----------------------------------------------------------------------------- objects of one's own

SYMMETRIES = ("none", "axis", "sphere")
MATERIALS = ("glass", "opaque")
UNITS = {"m": 1.0, "mm": 1e-3}
OBJ_SAMPLES = 2000  # surface samples written to objects/<name>.obj (the reader's FPS keypoints come from them)
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_TYPICAL_DIAMETER_M = 0.12  # the camera path was designed for TOD's 5-18 cm objects


@dataclass(frozen=True)
class ObjectSource:
    """What to render: a TOD object by name, or (``model`` set) a mesh file of one's own.

    model: path of a mesh trimesh reads (.obj, .ply, .stl, .glb, ...). units: of the file's
    coordinates, "m" or "mm". symmetry: "none", "axis" or "sphere". material: "glass" or "opaque".
    name: the dataset's object name (default the file's stem; for TOD objects the TOD name).
    """
    name: str | None = None
    model: str | None = None
    units: str = "m"
    symmetry: str = "none"
    material: str = "glass"


def _tod_rounded(points: np.ndarray) -> np.ndarray:
    """The values a reader parses back from the ``%.6f`` vertex lines of :func:`tod_obj_text`."""
    return np.array([[float(f"{c:.6f}") for c in p] for p in points], np.float64).reshape(-1, 3)


def _unique_inertia_axis(mesh: trimesh.Trimesh) -> np.ndarray:
    """The principal axis whose moment of inertia differs most from the other two (a symmetry axis)."""
    lam = np.asarray(mesh.principal_inertia_components, np.float64)
    vec = np.asarray(mesh.principal_inertia_vectors, np.float64)
    gap = [min(abs(lam[i] - lam[j]) for j in range(3) if j != i) for i in range(3)]
    a = vec[int(np.argmax(gap))]
    return a / np.linalg.norm(a)


def _repair(mesh: trimesh.Trimesh, what: str, material: str) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise ValueError(f"model: {what} has no triangles")
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    trimesh.repair.fix_normals(mesh)
    if not mesh.is_watertight:
        from trimesh.grouping import group_rows

        open_edges = len(group_rows(mesh.edges_sorted, require_count=1))
        msg = (f"{what} is not watertight ({open_edges} open edges after filling holes); glass needs a closed "
               f"surface: close the mesh in a mesh editor, or render it with material 'opaque'")
        if material == "glass":
            raise ValueError(f"model: {msg}")
        warnings.warn(f"model: {msg}; rendering it opaque as it is", UserWarning, stacklevel=3)
    elif mesh.volume < 0:
        mesh.invert()
    return mesh


def _obj_text(data: bytes) -> str:
    """An OBJ file's text: UTF-8, else Latin-1 (every byte is a Latin-1 character). OBJ's own syntax is
    ASCII; other bytes appear in comments and names only."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


@lru_cache(maxsize=8)
def load_object(model, units: str = "m", symmetry: str = "none", material: str = "glass",
                name: str | None = None) -> SynthObject:
    """A mesh file of one's own as a :class:`SynthObject` (model frame = the file's, scaled to metres).

    The mesh is cleaned (duplicate and degenerate faces), holes are filled and normals made
    consistent and outward; a mesh that stays open is refused for glass (ValueError) and rendered
    as it is (with a warning) when opaque. A diameter above 1 m or below 5 mm warns about units.
    It rests on the table in its most probable stable pose (trimesh's quasi-static estimate) with a
    random yaw, in any orientation with symmetry "sphere".

    Labelled keypoints (``keypoints_m``, written as ``o kp.NNN`` and in every label) follow TOD's
    conventions so that a network can learn them from images: symmetry "none": the network's own
    keypoints, 8 FPS points of the written surface samples and their bounding-box centre
    (:func:`mvpvnet.keypoints.fps_keypoints`), so the TOD reader's ``fps9`` keypoints equal them;
    "axis": the two ends of the symmetry axis (the hull's principal axis of inertia whose moment
    differs most from the other two) on the object's extent, as TOD's bottles and cups; "sphere":
    the centre (of mass of the hull), as TOD's ball.
    """
    from ...keypoints import fps_keypoints

    path = Path(model)
    if units not in UNITS:
        raise ValueError(f"units: expected one of {', '.join(UNITS)}, got {units!r}")
    if symmetry not in SYMMETRIES:
        raise ValueError(f"symmetry: expected one of {', '.join(SYMMETRIES)}, got {symmetry!r}")
    if material not in MATERIALS:
        raise ValueError(f"material: expected one of {', '.join(MATERIALS)}, got {material!r}")
    name = path.stem if name is None else str(name)
    if not _NAME_RE.fullmatch(name):
        raise ValueError(f"name: {name!r} is not usable as a folder name (letters, digits, '_', '.', '-'); "
                         f"pass name='my_object'")
    if name in KEYPOINTS_M:
        raise ValueError(f"name: {name!r} is a TOD object; choose another name for a model of one's own")
    if not path.is_file():
        raise ValueError(f"model: {path}: file not found")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"model: cannot read {path} ({exc.strerror or exc})") from None
    file_type = path.suffix.lower().lstrip(".")
    if file_type == "obj":
        data = _obj_text(data).encode("utf-8")
    # from the bytes, not the path, and with the folder (for files the mesh refers to) as the resolver's
    # root: trimesh encodes the file's name as UTF-8, which a non-UTF-8 name is not
    resolver = trimesh.resolvers.FilePathResolver(os.path.join(os.fspath(path.parent), ""))
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh", resolver=resolver)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise ValueError(f"model: cannot read {path} as a mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"model: {path} holds no triangle mesh")
    mesh = loaded.copy()
    mesh.apply_scale(UNITS[units])
    mesh = _repair(mesh, str(path), material)
    hull = mesh.convex_hull
    from scipy.spatial.distance import pdist

    diameter = float(pdist(hull.vertices).max())
    if diameter > 1.0 or diameter < 0.005:
        warnings.warn(f"model: {path} is {diameter * 1e3:.1f} mm across; is units={units!r} right? "
                      f"(TOD's objects are 5-18 cm)", UserWarning, stacklevel=2)
    if symmetry == "sphere":
        up = None
    else:
        T, _ = trimesh.poses.compute_stable_poses(mesh, center_mass=hull.center_mass, sigma=0.0, n_samples=1)
        up = np.asarray(T[0], np.float64)[2, :3]  # model-frame direction that the resting pose turns to +z
        up = up / np.linalg.norm(up)
    shells = (mesh,)
    albedo = tuple(float(c) for c in 0.25 + 0.6 * np.random.default_rng(zlib.crc32(name.encode())).random(3))
    obj = SynthObject(name, mesh, shells, np.zeros((1, 3)), up, symmetry != "none", diameter, material, symmetry,
                      albedo, max(1.0, diameter / _TYPICAL_DIAMETER_M))
    if symmetry == "none":
        kp = fps_keypoints(_tod_rounded(surface_points(obj, OBJ_SAMPLES, seed=0)), 8)
    elif symmetry == "axis":
        a = _unique_inertia_axis(hull)
        c = np.asarray(hull.center_mass, np.float64)
        s = (np.asarray(mesh.vertices) - c) @ a
        kp = np.stack([c + a * s.max(), c + a * s.min()])
    else:
        kp = np.asarray(hull.center_mass, np.float64)[None]
    return replace(obj, keypoints_m=kp)


def object_for(source) -> SynthObject:
    """A TOD name or an :class:`ObjectSource` -> its :class:`SynthObject` (cached)."""
    if isinstance(source, str):
        return make_object(source)
    if not isinstance(source, ObjectSource):
        raise ValueError(f"obj: expected a TOD object name or an ObjectSource, got {type(source).__name__}")
    if source.model is None:
        obj = make_object(source.name)
        if source.material not in MATERIALS:
            raise ValueError(f"material: expected one of {', '.join(MATERIALS)}, got {source.material!r}")
        return obj if source.material == obj.material else replace(obj, material=source.material)
    return load_object(source.model, source.units, source.symmetry, source.material, source.name)


def sidecar_json(obj: SynthObject, source: ObjectSource | None = None) -> str:
    """``objects/<name>.json`` of a model of one's own: the symmetry the TOD reader honours (ADD-S)."""
    import json

    d = {"name": obj.name, "symmetry": obj.symmetry, "symmetric": bool(obj.symmetric), "material": obj.material,
         "diameter_m": round(obj.real_diameter_m, 6),
         "labelled_keypoints": {"none": "fps9", "axis": "axis ends", "sphere": "centre"}[obj.symmetry]}
    if source is not None and source.model is not None:
        d["source"] = {"file": Path(source.model).name, "units": source.units}
    return json.dumps(d, indent=2) + "\n"
