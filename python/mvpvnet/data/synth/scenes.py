"""Scenes of the synthetic TOD data: table textures, environment, light, object placement, camera paths.

World = the table frame (z up, table plane z = 0, metres). Every random choice comes from a
generator seeded by (seed, object, texture, pose[, frame]), so a frame never depends on which other
frames were made, nor on how many.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .objects import SynthObject

__all__ = ["TEXTURE_NAMES", "NUM_TEXTURES", "TEXTURE_TILE_M", "rng_for", "make_texture", "texture_pyramid", "make_environment",
           "Lighting", "SequenceParams", "sequence_params", "camera_for_frame", "look_at"]

# 0-9 mirror TOD's ten tables; 10 (a photograph as the table) exists for training variety only
TEXTURE_NAMES = ("wood", "fabric", "checker", "print", "noise", "stripes", "marble", "tiles", "blobs", "plain",
                 "photo")
NUM_TEXTURES = len(TEXTURE_NAMES)
TEXTURE_TILE_M = 1.0  # one texture image covers 1 m x 1 m of table and repeats
_TEXTURE_PX = 1024
_FRAMES_PER_TURN = 80  # the camera path's speed is set per frame index, independent of --frames


def rng_for(seed: int, *keys) -> np.random.Generator:
    """A generator seeded by ``seed`` and any strings / ints (stable across runs and machines)."""
    words = [int(seed) & 0xFFFFFFFF]
    for k in keys:
        words.append(zlib.crc32(str(k).encode()) if isinstance(k, str) else int(k) & 0xFFFFFFFF)
    return np.random.default_rng(np.random.SeedSequence(words))


# ----------------------------------------------------------------------------- textures


def _tileable_noise(rng, size: int, cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1] that wraps around (size x size), ``cells`` lattice cells a side."""
    g = rng.random((cells, cells)).astype(np.float32)
    big = np.tile(g, (3, 3))
    up = cv2.resize(big, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
    return np.clip(up[size:2 * size, size:2 * size], 0, 1)


def _fbm(rng, size, base_cells=4, octaves=5):
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * _tileable_noise(rng, size, base_cells * 2 ** o)
        total += amp
        amp *= 0.5
    return out / total


def _palette(rng, n, sat=(0.3, 0.9), val=(0.3, 0.95)):
    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(*sat, n) * 255, rng.uniform(*val, n) * 255], 1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    return rgb.astype(np.float32) / 255.0


def _lerp(c0, c1, t):
    return c0[None, None] * (1 - t[..., None]) + c1[None, None] * t[..., None]


def _texture(texture_id: int, seed: int, size: int) -> np.ndarray:
    rng = rng_for(seed, "texture", texture_id)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size  # tile coordinates in [0, 1)
    if texture_id == 0:  # wood: planks with warped rings and fine grain
        planks = int(rng.integers(6, 10))
        plank = np.floor(y * planks)
        shift = (plank * 0.618) % 1.0
        n = _fbm(rng, size, 4, 5)
        k = rng.uniform(25, 45)
        rings = np.sin(2 * np.pi * (k * (y + 0.08 * np.sin(2 * np.pi * (x + shift))) + 3.0 * n)) * 0.5 + 0.5
        grain = cv2.resize(rng.random((size, 32)).astype(np.float32), (size, size))  # streaks along x
        dark = np.array([0.33, 0.18, 0.08]) * rng.uniform(0.7, 1.2)
        light = np.array([0.78, 0.56, 0.34]) * rng.uniform(0.8, 1.1)
        img = _lerp(dark, light, 0.7 * rings ** 2 + 0.3 * grain.T)
        img *= (0.85 + 0.3 * ((plank * 0.37) % 1.0))[..., None]
        seam = ((y * planks) % 1.0 < 0.012)
        img[seam] *= 0.35
    elif texture_id == 1:  # fabric: a plaid of coloured bands, woven
        c = _palette(rng, 3, (0.3, 0.8), (0.25, 0.85))
        k = int(rng.integers(6, 12))
        band_x = np.floor(((k * x) % 1.0) * 4).astype(int) % 3
        band_y = np.floor(((k * y) % 1.0) * 4).astype(int) % 3
        p = 256
        over = ((np.floor(p * x) + np.floor(p * y)) % 2)[..., None]
        warp_, weft = c[band_x], c[band_y]
        img = (over * warp_ + (1 - over) * weft) * (0.75 + 0.25 * _fbm(rng, size, 8, 4)[..., None])
    elif texture_id == 2:  # checker
        c = _palette(rng, 2, (0.0, 0.7), (0.1, 0.95))
        if abs(float(c[0].mean() - c[1].mean())) < 0.3:
            c[1] = 1.0 - c[0]
        k = int(rng.integers(14, 30))
        t = ((np.floor(k * x) + np.floor(k * y)) % 2).astype(np.float32)
        img = _lerp(c[0], c[1], t)
    elif texture_id == 3:  # printed text and clutter on paper
        img8 = np.full((size, size, 3), rng.integers(225, 250), np.uint8)
        letters = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789  "
        for _ in range(int(rng.integers(50, 80))):
            col = tuple(int(v) for v in rng.integers(0, 200, 3))
            kind = rng.random()
            p0 = tuple(int(v) for v in rng.integers(0, size, 2))
            if kind < 0.6:
                s = "".join(rng.choice(list(letters), int(rng.integers(3, 12))))
                cv2.putText(img8, s, p0, int(rng.integers(0, 8)), float(rng.uniform(0.8, 3.5)), col,
                            int(rng.integers(1, 5)), cv2.LINE_AA)
            elif kind < 0.8:
                p1 = tuple(int(v) for v in rng.integers(0, size, 2))
                cv2.rectangle(img8, p0, p1, col, int(rng.choice([-1, 2, 4])))
            else:
                cv2.circle(img8, p0, int(rng.integers(10, 80)), col, int(rng.choice([-1, 3])), cv2.LINE_AA)
        img = img8.astype(np.float32) / 255.0
    elif texture_id == 4:  # coloured multi-scale noise
        img = np.stack([_fbm(rng, size, 16, 4) for _ in range(3)], -1)
        img = np.clip((img - 0.5) * 2.6 + 0.5, 0, 1)
    elif texture_id == 5:  # stripes of several colours and widths
        c = _palette(rng, 5)
        widths = rng.uniform(0.5, 2.0, 24)
        edges = np.cumsum(widths) / widths.sum()
        k = int(rng.integers(2, 5))
        u = (k * (x + (y if rng.random() < 0.5 else 0))) % 1.0
        idx = np.searchsorted(edges, u) % 24
        img = c[idx % 5]
    elif texture_id == 6:  # marble veins
        n = _fbm(rng, size, 4, 6)
        veins = np.abs(np.sin(2 * np.pi * (3 * x + 2 * y + 4.0 * n)))
        base = np.array([0.92, 0.9, 0.87]) * rng.uniform(0.85, 1.0)
        vein = _palette(rng, 1, (0.0, 0.3), (0.2, 0.5))[0]
        img = _lerp(vein, base, veins ** 0.35)
    elif texture_id == 7:  # tiles with grout
        k = int(rng.integers(8, 13))
        c = _palette(rng, 3, (0.1, 0.6), (0.4, 0.9))
        cell = rng.integers(0, 3, (k, k))[np.floor(k * y).astype(int) % k, np.floor(k * x).astype(int) % k]
        fx, fy = (k * x) % 1.0, (k * y) % 1.0
        grout = (np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) < 0.04).astype(np.float32)
        img = c[cell] * (0.9 + 0.1 * _fbm(rng, size, 8, 3)[..., None])
        img = _lerp(np.array([0.25, 0.25, 0.25]), np.array([1.0, 1.0, 1.0]), 1 - grout) * img + \
            grout[..., None] * 0.3
    elif texture_id == 8:  # photo-like blobs of colour with some hard edges
        img = np.zeros((size, size, 3), np.float32) + _palette(rng, 1)[0]
        for _ in range(60):
            cx_, cy_ = rng.random(2) * size
            r = rng.uniform(0.02, 0.15) * size
            col = _palette(rng, 1)[0].astype(np.float32)
            soft = rng.random() < 0.6
            # only the blob's box: beyond 3.5 radii a soft blob's weight is < 5e-6
            reach = 3.5 * r if soft else r + 1
            y0, y1 = max(0, int(cy_ - reach)), min(size, int(cy_ + reach) + 1)
            x0, x1 = max(0, int(cx_ - reach)), min(size, int(cx_ + reach) + 1)
            gy, gx = np.ogrid[y0:y1, x0:x1]
            d2 = ((gx.astype(np.float32) - cx_) ** 2 + (gy.astype(np.float32) - cy_) ** 2) / np.float32(r * r)
            a = (np.exp(-d2) if soft else (d2 < 1).astype(np.float32))[..., None]
            box = img[y0:y1, x0:x1]
            box += a * (col - box)
        img = cv2.GaussianBlur(img, (0, 0), 2.0)
    elif texture_id == 9:  # plain
        c = _palette(rng, 1, (0.0, 0.5), (0.3, 0.9))[0]
        img = c[None, None] * (0.96 + 0.04 * _fbm(rng, size, 4, 3)[..., None])
    elif texture_id == 10:  # one of scikit-image's photographs, rescaled, hue-shifted and mirror-tiled
        img = _photo_texture(rng, size)
    else:
        raise ValueError(f"texture_id: expected 0..{NUM_TEXTURES - 1}, got {texture_id}")
    return np.clip(img, 0, 1).astype(np.float32)


_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "retina", "colorwheel",
           "hubble_deep_field", "cat", "camera", "brick", "grass", "gravel", "moon", "coins")  # all ship with the package


def _photo_texture(rng, size: int) -> np.ndarray:
    import skimage.data as skd
    name = _PHOTOS[int(rng.integers(len(_PHOTOS)))]
    photo = np.asarray(getattr(skd, name)())
    if photo.ndim == 2:
        photo = np.repeat(photo[..., None], 3, axis=2)
    photo = photo[..., :3].astype(np.float32) / (255.0 if photo.dtype == np.uint8 else max(float(photo.max()), 1e-6))
    h, w = photo.shape[:2]
    side = int(min(h, w) * rng.uniform(0.4, 1.0))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    tile = cv2.resize(photo[y0:y0 + side, x0:x0 + side], (size // 2, size // 2), interpolation=cv2.INTER_AREA)
    tile = np.concatenate([tile, tile[:, ::-1]], 1)
    tile = np.concatenate([tile, tile[::-1]], 0)  # mirrored 2x2: the tile wraps without a seam
    hsv = cv2.cvtColor(tile, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(0, 360)) % 360
    hsv[..., 1] *= rng.uniform(0.5, 1.2)
    return cv2.cvtColor(np.clip(hsv, [0, 0, 0], [360, 1, 1]).astype(np.float32), cv2.COLOR_HSV2RGB)


@lru_cache(maxsize=12)
def make_texture(texture_id: int, seed: int = 0, size: int = _TEXTURE_PX) -> np.ndarray:
    """Procedural table texture ``texture_id`` (0..10, see TEXTURE_NAMES): (size, size, 3) float32 RGB in [0, 1].

    The image tiles (wraps) and covers TEXTURE_TILE_M x TEXTURE_TILE_M metres of table.
    """
    if not 0 <= int(texture_id) < NUM_TEXTURES:
        raise ValueError(f"texture_id: expected 0..{NUM_TEXTURES - 1}, got {texture_id}")
    return _texture(int(texture_id), int(seed), int(size))


@lru_cache(maxsize=12)
def texture_pyramid(texture_id: int, seed: int = 0) -> tuple:
    """Mip levels of :func:`make_texture` (level l has 2^-l the resolution), for alias-free lookups."""
    levels = [make_texture(texture_id, seed)]
    while levels[-1].shape[0] > 32:
        # wrap-pad before blurring so the tile stays seamless
        t = levels[-1]
        p = cv2.copyMakeBorder(t, 2, 2, 2, 2, cv2.BORDER_WRAP)
        levels.append(cv2.pyrDown(p)[1:-1, 1:-1].copy())
    return tuple(levels)


# ----------------------------------------------------------------------------- environment and light


@dataclass(frozen=True)
class Lighting:
    """A point light over the table plus ambient light; colours are linear RGB multipliers."""
    position_w: np.ndarray  # (3,) m, world
    color: np.ndarray  # (3,)
    intensity: float  # irradiance factor at 1 m
    ambient: float


def make_environment(rng: np.random.Generator, light: Lighting, height: int = 64) -> np.ndarray:
    """Equirectangular environment (height, 2*height, 3) float32: a room with windows and the light.

    Row 0 is straight up (+z), the last row straight down; column 0 is azimuth -pi.
    """
    h, w = height, 2 * height
    el = (0.5 - (np.arange(h) + 0.5) / h) * np.pi  # +pi/2 .. -pi/2
    az = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    AZ, EL = np.meshgrid(az, el)
    wall = _palette(rng, 1, (0.0, 0.25), (0.35, 0.7))[0]
    ceiling = np.array([0.9, 0.9, 0.92]) * rng.uniform(0.8, 1.1)
    floor = wall * 0.4
    t = np.clip(EL / (np.pi / 2), -1, 1)
    env = np.where(t[..., None] > 0, _lerp(wall, ceiling, np.sqrt(np.clip(t, 0, 1))),
                   _lerp(wall, floor, np.clip(-t, 0, 1)))
    for _ in range(int(rng.integers(2, 5))):  # windows / softboxes
        a0, e0 = rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.9)
        wa, we = rng.uniform(0.15, 0.5), rng.uniform(0.1, 0.35)
        d_az = np.angle(np.exp(1j * (AZ - a0)))
        inside = (np.abs(d_az) < wa) & (np.abs(EL - e0) < we)
        env = np.where(inside[..., None], rng.uniform(1.6, 3.0) * np.array([1.0, 0.98, 0.95]), env)
    # the scene light as a small bright disk
    d = light.position_w / np.linalg.norm(light.position_w)
    dirs = np.stack([np.cos(EL) * np.cos(AZ), np.cos(EL) * np.sin(AZ), np.sin(EL)], -1)
    env = env + (dirs @ d > np.cos(0.12))[..., None] * 6.0 * light.color
    env = cv2.GaussianBlur(env.astype(np.float32), (0, 0), 0.7)
    return env.astype(np.float32)


# ----------------------------------------------------------------------------- poses


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _align(a, b):
    """Rotation taking unit vector a onto unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:
        p = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        p = p - (p @ a) * a
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def look_at(eye_w: np.ndarray, target_w: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """4x4 camera <- world of a camera at ``eye_w`` looking at ``target_w`` (x right, y down, z forward)."""
    z = target_w - eye_w
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye_w
    return T


@dataclass(frozen=True)
class SequenceParams:
    """What stays fixed in one ``texture_T_pose_P`` sequence (a static scene filmed by a moving rig)."""
    world_from_model: np.ndarray  # 4x4, the object resting on the table
    ior: float
    absorption_per_m: np.ndarray  # (3,) Beer-Lambert coefficients (tint)
    lighting: Lighting
    environment: np.ndarray  # equirectangular (h, 2h, 3)
    path: dict  # camera path parameters


def sequence_params(obj: SynthObject, texture_id: int, pose_id: int, seed: int = 0) -> SequenceParams:
    """Object placement, glass, light and camera path of one sequence (deterministic)."""
    rng = rng_for(seed, "sequence", obj.name, texture_id, pose_id)
    if obj.up_m is None:
        R = _random_rotation(rng)
    else:
        up = obj.up_m * (-1.0 if (obj.name == "tree_0" and rng.random() < 0.5) else 1.0)
        R = _rot_z(rng.uniform(-np.pi, np.pi)) @ _align(up, np.array([0.0, 0.0, 1.0]))
    v = obj.mesh.vertices @ R.T
    t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), -v[:, 2].min()])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    l_el, l_az, l_d = rng.uniform(np.radians(35), np.radians(80)), rng.uniform(-np.pi, np.pi), rng.uniform(1.2, 2.5)
    tint = 1.0 + rng.uniform(-0.08, 0.08, 3)
    light = Lighting(l_d * np.array([np.cos(l_el) * np.cos(l_az), np.cos(l_el) * np.sin(l_az), np.sin(l_el)]),
                     tint / tint.mean(), float(rng.uniform(0.7, 1.2)) * l_d ** 2, float(rng.uniform(0.3, 0.55)))
    env = make_environment(rng, light)
    absorption = rng.uniform(1.0, 3.0) * np.array([1.0, 0.35, 0.6])[rng.permutation(3)] * \
        (1.0 if rng.random() < 0.7 else 3.0)
    path = dict(az0=rng.uniform(-np.pi, np.pi), az_step=rng.choice([-1, 1]) * rng.uniform(0.6, 1.3) * 2 * np.pi
                / _FRAMES_PER_TURN, el_mid=rng.uniform(np.radians(38), np.radians(62)),
                el_amp=rng.uniform(np.radians(5), np.radians(13)), el_phase=rng.uniform(0, 2 * np.pi),
                d_mid=rng.uniform(0.5, 0.72), d_amp=rng.uniform(0.04, 0.12), d_phase=rng.uniform(0, 2 * np.pi))
    return SequenceParams(T, float(rng.uniform(1.45, 1.55)), absorption, light, env, path)


def camera_for_frame(seq: SequenceParams, obj: SynthObject, frame: int, baseline_m: float,
                     rng: np.random.Generator) -> np.ndarray:
    """4x4 left camera <- world of frame ``frame``: on the sequence's path, aimed (jittered) at the object.

    The rig's midpoint is aimed at the object so both views hold it; distance 0.45-1.0 m (times
    ``obj.view_distance_scale``), elevation 25-75 deg.
    """
    p = seq.path
    ph = 2 * np.pi * frame / _FRAMES_PER_TURN
    az = p["az0"] + p["az_step"] * frame
    el = np.clip(p["el_mid"] + p["el_amp"] * np.sin(1.3 * ph + p["el_phase"]) + rng.normal(0, 0.02),
                 np.radians(25), np.radians(75))
    d = np.clip(p["d_mid"] + p["d_amp"] * np.sin(0.9 * ph + p["d_phase"]) + rng.normal(0, 0.01), 0.45, 1.0)
    if obj.view_distance_scale != 1.0:  # a large object of one's own is filmed from farther away
        d = d * obj.view_distance_scale
    centre = seq.world_from_model[:3, :3] @ obj.mesh.bounding_box.centroid + seq.world_from_model[:3, 3]
    target = centre + rng.normal(0, 0.01, 3)
    eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    T = look_at(eye, target, rng.normal(0, np.radians(3)))
    # shift the rig left by b/2 so that its midpoint, not the left camera, looks at the target
    T[0, 3] += baseline_m / 2
    return T
