"""Procedural, watertight glass meshes of the 15 TOD objects, in the real models' frames (metres).

Each object is rebuilt from a few numbers measured on the real KeyPose/TOD model point clouds
(radius profiles along the symmetry axis, handle reach, outline of the heart and the tree) and
carries the real labelled keypoints (embedded below, not read at run time). Vessels (mugs, cups)
are open and hollow with a rounded rim; bottles are closed hollow shells; ball, heart and tree are
solid glass. A mug is two watertight shells (body, handle) that overlap inside the wall: the
renderer counts nested shells, so only the outer boundary of the union refracts.
"""
from __future__ import annotations

import numpy as np
import trimesh

from ..tod_objects import KEYPOINTS_M

__all__ = ["build_vessel", "build_heart", "build_tree"]



# Outer radius (m) in 14 equal bins from the bottom keypoint (h = 0) to the top keypoint (h = H),
# the 92nd percentile of the real samples' distance to the axis in each bin (handle side excluded).
_PROFILES = {
    "bottle_0": "0.0200 0.0202 0.0202 0.0202 0.0202 0.0202 0.0203 0.0203 0.0203 0.0203 0.0196 0.0151 0.0097 0.0096",
    "bottle_1": "0.0258 0.0258 0.0257 0.0257 0.0256 0.0256 0.0256 0.0257 0.0257 0.0256 0.0256 0.0256 0.0254 0.0118",
    "bottle_2": "0.0350 0.0369 0.0369 0.0366 0.0367 0.0367 0.0368 0.0368 0.0369 0.0366 0.0364 0.0346 0.0278 0.0182",
    "cup_0": "0.0279 0.0307 0.0317 0.0326 0.0337 0.0346 0.0353 0.0368 0.0379 0.0388 0.0400 0.0409 0.0420 0.0429",
    "cup_1": "0.0240 0.0275 0.0307 0.0309 0.0301 0.0291 0.0283 0.0275 0.0267 0.0256 0.0248 0.0242 0.0233 0.0224",
    "mug_0": "0.0289 0.0301 0.0331 0.0332 0.0334 0.0350 0.0353 0.0354 0.0352 0.0358 0.0360 0.0362 0.0364 0.0368",
    "mug_1": "0.0278 0.0292 0.0300 0.0308 0.0309 0.0308 0.0323 0.0332 0.0337 0.0344 0.0351 0.0358 0.0364 0.0374",
    "mug_2": "0.0379 0.0404 0.0405 0.0406 0.0406 0.0407 0.0405 0.0407 0.0409 0.0410 0.0411 0.0413 0.0415 0.0416",
    "mug_3": "0.0342 0.0371 0.0390 0.0406 0.0421 0.0434 0.0445 0.0453 0.0465 0.0474 0.0476 0.0484 0.0487 0.0489",
    "mug_4": "0.0361 0.0384 0.0407 0.0424 0.0440 0.0456 0.0469 0.0479 0.0486 0.0493 0.0497 0.0500 0.0502 0.0503",
    "mug_5": "0.0411 0.0412 0.0420 0.0422 0.0426 0.0429 0.0432 0.0433 0.0427 0.0440 0.0440 0.0445 0.0449 0.0450",
    "mug_6": "0.0351 0.0386 0.0407 0.0419 0.0430 0.0436 0.0440 0.0443 0.0443 0.0444 0.0442 0.0439 0.0435 0.0429",
}
# Mug handles: (lowest and highest height of the handle on the body, largest distance from the axis), m.
_HANDLES = {
    "mug_0": (0.0306, 0.0792, 0.0590), "mug_1": (0.0317, 0.0824, 0.0568), "mug_2": (0.0171, 0.0703, 0.0684),
    "mug_3": (0.0114, 0.0948, 0.0750), "mug_4": (0.0165, 0.1065, 0.0840), "mug_5": (0.0298, 0.1239, 0.0819),
    "mug_6": (0.0192, 0.1333, 0.0827),
}
# Tree: per height z (m): y extent (min, max) and x extent (min, max) of the real samples.
_TREE = np.array([
    [-0.0643, 0.0079, 0.0144, -0.0036, -0.0004], [-0.0593, 0.0050, 0.0143, -0.0092, 0.0033],
    [-0.0543, 0.0026, 0.0156, -0.0109, 0.0072], [-0.0493, -0.0050, 0.0178, -0.0121, 0.0090],
    [-0.0443, -0.0161, 0.0196, -0.0135, 0.0122], [-0.0393, -0.0182, 0.0249, -0.0156, 0.0135],
    [-0.0343, -0.0175, 0.0295, -0.0170, 0.0144], [-0.0293, -0.0118, 0.0299, -0.0181, 0.0159],
    [-0.0243, -0.0173, 0.0265, -0.0188, 0.0181], [-0.0194, -0.0236, 0.0221, -0.0201, 0.0196],
    [-0.0144, -0.0316, 0.0263, -0.0207, 0.0207], [-0.0094, -0.0329, 0.0287, -0.0214, 0.0222],
    [-0.0044, -0.0281, 0.0346, -0.0221, 0.0227], [0.0006, -0.0295, 0.0351, -0.0228, 0.0240],
    [0.0056, -0.0350, 0.0310, -0.0231, 0.0246], [0.0106, -0.0467, 0.0276, -0.0233, 0.0253],
    [0.0156, -0.0477, 0.0307, -0.0236, 0.0258], [0.0206, -0.0454, 0.0341, -0.0237, 0.0263],
    [0.0256, -0.0376, 0.0391, -0.0237, 0.0261], [0.0306, -0.0241, 0.0402, -0.0235, 0.0244],
    [0.0356, -0.0205, 0.0372, -0.0213, 0.0174], [0.0405, -0.0197, 0.0077, -0.0122, 0.0165],
])
_TREE_Z = (-0.0668, 0.0430)
_HEART_HALF_THICKNESS_M = 0.0153

_SEGMENTS = 48  # around the axis


# ----------------------------------------------------------------------------- mesh building


def _loft(rings: list, start_point=None, end_point=None) -> trimesh.Trimesh:
    """Watertight tube through closed rings (each (M,3), same M), capped by fans to the end points.

    ``start_point`` / ``end_point`` default to the ring centroids. Outward orientation is fixed after.
    """
    rings = [np.asarray(r, np.float64) for r in rings]
    m = len(rings[0])
    verts = [start_point if start_point is not None else rings[0].mean(0)]
    verts += list(np.concatenate(rings))
    verts.append(end_point if end_point is not None else rings[-1].mean(0))
    verts = np.asarray(verts)
    n_r = len(rings)
    j = np.arange(m)
    jn = (j + 1) % m
    faces = [np.stack([np.zeros(m, int), 1 + jn, 1 + j], 1)]
    for i in range(n_r - 1):
        a, b = 1 + i * m, 1 + (i + 1) * m
        faces.append(np.stack([a + j, a + jn, b + jn], 1))
        faces.append(np.stack([a + j, b + jn, b + j], 1))
    last = 1 + (n_r - 1) * m
    faces.append(np.stack([np.full(m, len(verts) - 1), last + j, last + jn], 1))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _revolve(profile_rh: np.ndarray, superellipse_p: float = 2.0) -> trimesh.Trimesh:
    """Surface of revolution about +z of a profile path (r, h) whose first and last points lie on the axis.

    A cross-section exponent p > 2 gives a rounded square (|x|^p + |y|^p = r^p).
    """
    prof = np.asarray(profile_rh, np.float64)
    th = np.linspace(0.0, 2 * np.pi, _SEGMENTS, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    scale = (np.abs(c) ** superellipse_p + np.abs(s) ** superellipse_p) ** (-1.0 / superellipse_p)
    rings = [np.stack([r * c * scale, r * s * scale, np.full_like(th, h)], 1) for r, h in prof[1:-1]]
    return _loft(rings, np.array([0.0, 0.0, prof[0, 1]]), np.array([0.0, 0.0, prof[-1, 1]]))


def _arc(center, radius, a0, a1, n):
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], 1)


def _outer_profile(name: str, H: float):
    r = np.array([float(x) for x in _PROFILES[name].split()])
    h = (np.arange(len(r)) + 0.5) * H / len(r)
    return lambda hq: np.interp(hq, h, r)


def _vessel_profile(radius_at, H: float, wall: float, base: float, fillet: float) -> np.ndarray:
    """Open vessel: outer wall up, rounded rim at h = H, inner wall down to a floor at h = base."""
    pts = [(0.0, 0.0)]
    r0 = radius_at(fillet)
    pts += list(_arc((r0 - fillet, fillet), fillet, -np.pi / 2, 0.0, 5))
    hs = np.linspace(2 * fillet, H - wall / 2, 16)
    pts += [(radius_at(h), h) for h in hs]
    rt = radius_at(H - wall / 2)
    pts += list(_arc((rt - wall / 2, H - wall / 2), wall / 2, np.pi / 6, np.pi, 5))
    hs = np.linspace(H - wall, base + fillet, 14)
    pts += [(radius_at(h) - wall, h) for h in hs]
    rb = radius_at(base + fillet) - wall
    pts += list(_arc((rb - fillet, base + fillet), fillet, 0.0, -np.pi / 2, 5))[1:]
    pts.append((0.0, base))
    return np.asarray(pts)


def _closed_profile(radius_at, H: float, fillet: float, inset: float = 0.0) -> np.ndarray:
    """Closed bottle shell from h = inset to h = H - inset, radius reduced by ``inset``."""
    lo, hi = inset, H - inset
    pts = [(0.0, lo)]
    r0 = radius_at(lo + fillet) - inset
    pts += list(_arc((r0 - fillet, lo + fillet), fillet, -np.pi / 2, 0.0, 5))[:-1]
    hs = np.linspace(lo + fillet, hi - fillet, 24)
    pts += [(radius_at(h) - inset, h) for h in hs]
    rt = radius_at(hi - fillet) - inset
    pts += list(_arc((rt - fillet, hi - fillet), fillet, 0.0, np.pi / 2, 5))[1:]
    pts.append((0.0, hi))
    return np.asarray(pts)


def _catmull_rom(points: np.ndarray, n_per: int = 10) -> np.ndarray:
    p = np.asarray(points, np.float64)
    p = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
    out = []
    t = np.linspace(0, 1, n_per, endpoint=False)[:, None]
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    out.append(p[-2:-1])
    return np.concatenate(out)


def _sweep_tube(path_xyz: np.ndarray, half_width_b: float, half_width_n: float, binormal: np.ndarray,
                n_around: int = 16) -> trimesh.Trimesh:
    """Tube of elliptical cross-section along a planar path; ``binormal`` is the plane's normal."""
    T = np.gradient(path_xyz, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    B = np.broadcast_to(binormal / np.linalg.norm(binormal), T.shape)
    N = np.cross(B, T)
    a = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    rings = [p + np.outer(np.cos(a), half_width_n * n) + np.outer(np.sin(a), half_width_b * b)
             for p, n, b in zip(path_xyz, N, B)]
    return _loft(rings)


def _canonical_to_model(top, bottom, side=None):
    """Rotation and origin taking the canonical frame (bottom keypoint at 0, axis +z, ``side`` on +x)."""
    top, bottom = np.asarray(top, float), np.asarray(bottom, float)
    z = (top - bottom) / np.linalg.norm(top - bottom)
    if side is None:
        side = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.asarray(side, float) - bottom
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1), bottom


def _place(mesh: trimesh.Trimesh, R: np.ndarray, origin: np.ndarray) -> trimesh.Trimesh:
    out = mesh.copy()
    out.apply_transform(np.block([[R, origin[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    return out


def build_vessel(name: str):
    kp = np.asarray(KEYPOINTS_M[name])
    H = float(np.linalg.norm(kp[0] - kp[1]))
    radius_at = _outer_profile(name, H)
    R, origin = _canonical_to_model(kp[0], kp[1], kp[2] if name.startswith("mug") else None)
    if name.startswith("bottle"):
        p = 4.0 if name == "bottle_2" else 2.0
        outer = _revolve(_closed_profile(radius_at, H, 0.004), p)
        inner = _revolve(_closed_profile(radius_at, H, 0.004, inset=0.0018), p)
        inner.invert()
        # one shell with two boundary components: the glass lies between them
        shell = trimesh.util.concatenate([outer, inner])
        return (_place(shell, R, origin),)
    wall = 0.0035 if name.startswith("mug") else 0.0025
    base = {"cup_0": 0.008, "cup_1": 0.012}.get(name, 0.007)
    body = _revolve(_vessel_profile(radius_at, H, wall, base, 0.003))
    shells = [body]
    if name.startswith("mug"):
        h_lo, h_hi, r_max = _HANDLES[name]
        kp_c = R.T @ (kp[2] - origin)  # handle keypoint in the canonical frame (on +x)
        kp_r, kp_h = float(np.hypot(kp_c[0], kp_c[1])), float(kp_c[2])
        tube_n, tube_b = 0.0050, 0.0042
        h_top = min(max(h_hi, kp_h), H - tube_n - 0.002)
        h_bot = h_lo + tube_n
        r_in = lambda h: radius_at(h) - wall * 0.6  # noqa: E731 - attachment inside the wall
        r_out = max(r_max - tube_n, kp_r + 0.002)
        h_out = 0.5 * (min(kp_h, h_top) + h_bot)
        ctrl = [(r_in(h_top) - 0.001, h_top), (r_in(h_top) + 0.004, h_top),
                (kp_r, kp_h), (r_out, h_out), (r_in(h_bot) + 0.004, h_bot), (r_in(h_bot) - 0.001, h_bot)]
        if kp_h > h_top - 0.004:  # keypoint at the top: it is the first bend
            ctrl = [ctrl[0], ctrl[2], ctrl[3], ctrl[4], ctrl[5]]
        path = _catmull_rom(np.asarray(ctrl), 10)
        path_xyz = np.stack([path[:, 0], np.zeros(len(path)), path[:, 1]], 1)
        shells.append(_sweep_tube(path_xyz, tube_b, tube_n, np.array([0.0, 1.0, 0.0])))
    return tuple(_place(s, R, origin) for s in shells)


def build_heart():
    kp = np.asarray(KEYPOINTS_M["heart_0"])
    t = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    cx = 16 * np.sin(t) ** 3
    cy = 13 * np.cos(t) - 5 * np.cos(2 * t) - 2 * np.cos(3 * t) - np.cos(4 * t)
    # the real heart is widest lower down (0.28 of notch-to-tip below the notch) and its lobes are flatter
    warp = lambda y: np.interp(y, [-17.0, 4.0, 5.0, 13.0], [-17.0, -1.2, 5.0, 8.6])  # noqa: E731
    cy = warp(cy)
    # canonical notch, tip, right lobe, left lobe -> the real keypoints (least-squares affine)
    tl = np.pi / 2  # lobe keypoints: the widest points
    lobe = (16 * np.sin(tl) ** 3, 13 * np.cos(tl) - 5 * np.cos(2 * tl) - 2 * np.cos(3 * tl) - np.cos(4 * tl))
    lobe = (lobe[0], float(warp(lobe[1])))
    src = np.array([[0, 5], [0, -17], lobe, (-lobe[0], lobe[1])], float)
    A, *_ = np.linalg.lstsq(np.c_[src, np.ones(4)], kp[:, :2], rcond=None)
    outline = np.c_[cx, cy, np.ones_like(cx)] @ A
    centre = np.array([0.0, -5.0, 1.0]) @ A
    # grow about the centre until every keypoint lies inside the outline
    ang = np.arctan2(*(outline - centre).T[::-1])
    rad = np.linalg.norm(outline - centre, axis=1)
    grow = 1.0
    for p in kp[:, :2]:
        a = np.arctan2(p[1] - centre[1], p[0] - centre[0])
        i = np.argmin(np.abs(np.angle(np.exp(1j * (ang - a)))))
        grow = max(grow, (np.linalg.norm(p - centre) + 0.0015) / rad[i])
    outline = centre + (outline - centre) * grow
    T, rho = _HEART_HALF_THICKNESS_M, 0.007
    zs = np.concatenate([-T + rho - rho * np.cos(np.linspace(0.25, np.pi / 2, 5)),
                         np.linspace(-T + rho, T - rho, 4)[1:-1],
                         T - rho + rho * np.cos(np.linspace(np.pi / 2, 0.25, 5))])
    rings = []
    for z in zs:
        inset = rho - np.sqrt(max(rho ** 2 - max(abs(z) - (T - rho), 0.0) ** 2, 0.0))
        f = np.maximum(rad * grow - inset, 1e-4) / (rad * grow)
        xy = centre + (outline - centre) * f[:, None]
        rings.append(np.c_[xy, np.full(len(xy), z)])
    c3 = np.array([centre[0], centre[1]])
    return (_loft(rings, np.r_[c3, -T], np.r_[c3, T]),)


def build_tree():
    kp = np.asarray(KEYPOINTS_M["tree_0"])
    z = _TREE[:, 0]
    y_lo, y_hi, x_lo, x_hi = (_TREE[:, i].copy() for i in range(1, 5))
    # reach the branch-tip keypoints: widen the rows around their heights
    for p in kp[2:]:
        w = np.exp(-0.5 * ((z - p[2]) / 0.004) ** 2)
        if p[1] < 0:
            y_lo = np.minimum(y_lo, y_lo + w * (p[1] - 0.005 - y_lo))
        else:
            y_hi = np.maximum(y_hi, y_hi + w * (p[1] + 0.005 - y_hi))
    zs = np.linspace(_TREE_Z[0] + 0.002, _TREE_Z[1] - 0.001, 40)
    th = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    rings = []
    for zz in zs:
        cy, ay = (np.interp(zz, z, y_lo) + np.interp(zz, z, y_hi)) / 2, (np.interp(zz, z, y_hi) - np.interp(zz, z, y_lo)) / 2
        cx, ax = (np.interp(zz, z, x_lo) + np.interp(zz, z, x_hi)) / 2, (np.interp(zz, z, x_hi) - np.interp(zz, z, x_lo)) / 2
        taper = np.sqrt(np.clip((zz - _TREE_Z[0]) / 0.006, 0.05, 1.0) * np.clip((_TREE_Z[1] - zz) / 0.004, 0.05, 1.0))
        ax, ay = max(ax, 0.002) * taper, max(ay, 0.002) * taper
        c, s_ = np.cos(th), np.sin(th)
        sq = (np.abs(c) ** 2.5 + np.abs(s_) ** 2.5) ** (-1 / 2.5)  # a little boxy, like the real outline
        rings.append(np.stack([cx + ax * c * sq, cy + ay * s_ * sq, np.full_like(th, zz)], 1))
    bottom = np.array([kp[0, 0], kp[0, 1], _TREE_Z[0]])
    top = np.array([rings[-1][:, 0].mean(), rings[-1][:, 1].mean(), _TREE_Z[1]])
    return (_loft(rings, bottom, top),)
