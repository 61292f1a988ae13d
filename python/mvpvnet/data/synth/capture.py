"""TOD-like capture scenes: the room corner, the white board with fiducial tags around the texture mat,
the lamp, clutter and distractor shapes (what a real TOD frame shows besides the table texture).

Everything is static per sequence and drawn from generators of its own (``rng_for(seed, "capture-<part>",
object, texture, pose)``), never from the ones the object's pose and the camera come from, so a TOD-like
frame has exactly the labels of the plain one; each part has its own key, so switching one off leaves the
others as they were. The room's walls stand a little beyond the board; a frame leaves out every wall that
has one of its cameras on its outer side (the open side of the corner, where the rig stands), so walls
rise behind the table as in TOD's captures. The clutter stays lower than the path's lowest camera.

World = the table frame (z up, table z = 0, metres). The rendering is in :mod:`.capture_scene`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import cv2
import numpy as np

from .objects import SynthObject
from .render import sample_bilinear
from .scenes import SequenceParams, rng_for

__all__ = ["SceneOptions", "SCENES", "SCENE_PARTS", "scene_options", "Room", "Board", "Lamp", "Primitive",
           "CaptureLayout", "capture_layout", "kelvin_rgb", "MipImage", "hit_primitive", "primitive_normal",
           "primitive_corners"]


@dataclass(frozen=True)
class SceneOptions:
    """Which parts of a TOD-like capture scene are on (all False = today's plain scene)."""
    walls: bool = True  # the room: a corner of two light walls behind the table, closed by two farther ones
    board: bool = True  # the white board with black fiducial tags around a finite texture mat
    lamp: bool = True  # a bright local light near a wall (hotspot, strong falloff), random colour temperature
    clutter: bool = True  # opaque boxes / cylinders beyond the board's edges
    distractors: bool = True  # small opaque or glass primitives on the table, away from the object
    camera_effects: bool = True  # noise, defocus, vignetting, exposure / white balance jitter, JPEG

    @property
    def plain(self) -> bool:
        return not any(getattr(self, f.name) for f in fields(self))


SCENES = ("plain", "tod")
SCENE_PARTS = tuple(f.name for f in fields(SceneOptions))


def scene_options(scene="plain", off=()) -> SceneOptions:
    """``scene``: "plain", "tod" or a :class:`SceneOptions`; ``off``: names of parts to switch off."""
    if isinstance(scene, SceneOptions):
        opts = scene
    elif isinstance(scene, str) and scene in SCENES:
        opts = SceneOptions() if scene == "tod" else SceneOptions(*(False,) * len(SCENE_PARTS))
    else:
        raise ValueError(f"scene: expected 'plain', 'tod' or a SceneOptions, got {scene!r}")
    off = [off] if isinstance(off, str) else list(off)
    bad = [p for p in off if p not in SCENE_PARTS]
    if bad:
        raise ValueError(f"scene_off: unknown part(s) {', '.join(map(str, bad))}; "
                         f"expected some of {', '.join(SCENE_PARTS)}")
    return SceneOptions(**{p: getattr(opts, p) and p not in off for p in SCENE_PARTS})


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB (3,) of a black body at ``kelvin`` (1000-40000 K), normalised to mean 1 (Helland's fit)."""
    t = float(np.clip(kelvin, 1000, 40000)) / 100
    r = 255.0 if t <= 66 else 329.7 * (t - 60) ** -0.1332
    g = 99.47 * np.log(t) - 161.1 if t <= 66 else 288.1 * (t - 60) ** -0.0755
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5 * np.log(t - 10) - 305.0)
    rgb = (np.clip([r, g, b], 1, 255) / 255.0) ** 2.2  # the fit is in sRGB-ish values
    return rgb / rgb.mean()


# ----------------------------------------------------------------------------- parts


@dataclass(frozen=True, eq=False)
class Room:
    """Vertical walls k: the room is {p : normals[k] . (p_xy - centre) <= dist[k]}, up to ``height``.

    normals: (4, 2) outward unit; dist: (4,) m; walls 0 and 1 form the near corner. albedo: (4, 3).
    """
    centre: np.ndarray
    normals: np.ndarray
    dist: np.ndarray
    height: float
    albedo: np.ndarray


@dataclass(frozen=True, eq=False)
class Lamp:
    """A bright point light: position (3,) m, colour (3,) mean 1, intensity (irradiance x m^2)."""
    position_w: np.ndarray
    color: np.ndarray
    intensity: float


class MipImage:
    """A premultiplied RGBA image laid on the table (origin, texel size, yaw), mip-mapped, clamped at its edge."""

    def __init__(self, rgba: np.ndarray, origin_xy, texel_m: float, yaw: float):
        levels = [np.ascontiguousarray(rgba, np.float32)]
        while min(levels[-1].shape[:2]) > 16:
            p = cv2.copyMakeBorder(levels[-1], 2, 2, 2, 2, cv2.BORDER_REPLICATE)
            levels.append(cv2.pyrDown(p)[1:-1, 1:-1].copy())
        self.sizes = np.array([lv.shape[:2] for lv in levels], np.float32)  # (L, 2) rows, cols
        self.offsets = np.concatenate([[0], np.cumsum([lv.shape[1] for lv in levels])[:-1]]).astype(np.float32)
        self.atlas = np.zeros((levels[0].shape[0], int(sum(lv.shape[1] for lv in levels)), 4), np.float32)
        for lv, off in zip(levels, self.offsets):
            self.atlas[:lv.shape[0], int(off):int(off) + lv.shape[1]] = lv
        self.origin = np.asarray(origin_xy, np.float64)
        self.texel = float(texel_m)
        self.cos, self.sin = float(np.cos(yaw)), float(np.sin(yaw))

    def lookup(self, p: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear RGBA (N, 4) at table points p (N, 3) for pixel footprints (N,) m."""
        dx, dy = p[:, 0] - self.origin[0], p[:, 1] - self.origin[1]
        col = (self.cos * dx + self.sin * dy) / self.texel  # level-0 texel coordinates
        row = -(-self.sin * dx + self.cos * dy) / self.texel  # rows along the board's -y
        lod = np.clip(np.log2(np.maximum(footprint_m / self.texel, 1e-6)), 0, len(self.sizes) - 1.001)
        lo = np.floor(lod).astype(np.int64)
        frac = (lod - lo)[:, None].astype(np.float32)
        out = 0.0
        for lv, wgt in ((lo, 1 - frac), (lo + 1, frac)):
            s = 2.0 ** -lv.astype(np.float32)
            h, w = self.sizes[lv, 0], self.sizes[lv, 1]
            x = np.clip((col + 0.5) * s - 0.5, 0, w - 1) + self.offsets[lv]
            y = np.clip((row + 0.5) * s - 0.5, 0, h - 1)
            out = out + wgt * sample_bilinear(self.atlas, x, y)
        return out


@dataclass(frozen=True, eq=False)
class Board:
    """The white board around the texture mat: rectangles in the board frame (centre (2,), yaw), half sizes (2,) m.

    image: premultiplied RGBA over the board and a rim of table (alpha 0 where the mat shows), with the tags.
    tags: number of fiducial tags drawn.
    """
    centre: np.ndarray
    yaw: float
    mat_half: np.ndarray
    board_half: np.ndarray
    image: MipImage | None
    tags: int


@dataclass(frozen=True, eq=False)
class Primitive:
    """An opaque or glass shape resting on the table.

    kind: "box" (half sizes half_xy (2,), yaw), "cylinder" (radius) or "sphere" (radius, centre at z = radius).
    base: (3,) centre of its footprint on the table; height (m); colour (3,) linear albedo; glass: refracts
    (spheres only) with ``ior`` and Beer-Lambert ``absorption`` (3,) 1/m; role: "clutter" or "distractor".
    """
    kind: str
    base: np.ndarray
    height: float
    radius: float
    half_xy: np.ndarray
    yaw: float
    colour: np.ndarray
    role: str
    glass: bool = False
    ior: float = 1.5
    absorption: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def bound_centre(self) -> np.ndarray:
        return self.base + np.array([0.0, 0.0, self.height / 2])

    @property
    def bound_radius(self) -> float:
        foot = float(np.hypot(*self.half_xy)) if self.kind == "box" else self.radius
        return float(np.hypot(foot, self.height / 2))


@dataclass(frozen=True, eq=False)
class CaptureLayout:
    """A sequence's capture scene: its options, room, board, lamp and primitives (clutter + distractors)."""
    options: SceneOptions
    room: Room
    board: Board
    lamp: Lamp
    primitives: tuple


def _colour(rng, sat=(0.1, 0.8), val=(0.15, 0.85)) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]], np.uint8)
    return (cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0) ** 2.2


def _lowest_camera(seq: SequenceParams, obj: SynthObject) -> float:
    """Lowest height (m) of any camera of the path, with margins for the per-frame jitter (4 sigma), the
    baseline and the roll (see scenes.camera_for_frame)."""
    p, s = seq.path, obj.view_distance_scale
    el_lo = max(np.radians(25), p["el_mid"] - p["el_amp"] - 0.08)
    return max(0.45, p["d_mid"] - p["d_amp"] - 0.04) * s * np.sin(el_lo) - 0.06


def _object_footprint(obj: SynthObject, seq: SequenceParams):
    """World xy of the object's vertices (V, 2) and its bounding-box centre (2,)."""
    v = obj.mesh.vertices @ seq.world_from_model[:3, :3].T + seq.world_from_model[:3, 3]
    return v[:, :2], (v[:, :2].min(0) + v[:, :2].max(0)) / 2


def _room(rng, centre, s):
    """A room (its walls' distances still to be set beyond the board, :func:`_fit_room`) and its walls' gaps."""
    yaw = rng.uniform(-np.pi, np.pi)
    normals = np.array([[np.cos(yaw + k * np.pi / 2), np.sin(yaw + k * np.pi / 2)] for k in range(4)])
    gaps = np.concatenate([rng.uniform(0.02, 0.25, 2), rng.uniform(0.05, 0.5, 2)]) * s  # the corner's closer
    base = rng.uniform(0.55, 0.85) * (1 + rng.uniform(-0.04, 0.04, 3))
    albedo = base[None] * (1 + rng.uniform(-0.06, 0.06, 4))[:, None]
    return Room(np.asarray(centre, float), normals, np.zeros(4), float(rng.uniform(1.3, 2.2) * s), albedo), gaps


def _fit_room(room: Room, gaps, board) -> Room:
    """The room with each wall ``gaps`` beyond the board's farthest corner in its direction."""
    c, si = np.cos(board.yaw), np.sin(board.yaw)
    corners = np.array([[x, y] for x in (-1, 1) for y in (-1, 1)]) * board.board_half
    corners = board.centre + corners @ np.array([[c, si], [-si, c]])
    reach = ((corners - room.centre) @ room.normals.T).max(0)
    return Room(room.centre, room.normals, reach + gaps, room.height, room.albedo)


def _lamp(rng, room: Room, s) -> Lamp:
    """A lamp in the corner of walls 0 and 1: a hotspot on both, falling off across the table."""
    off = np.minimum(rng.uniform(0.1, 0.4, 2) * s, 0.6 * (room.dist[:2] + room.dist[2:]))  # from walls 0, 1
    # the point at distances off[k] from walls k (normals 0 and 1 are orthogonal)
    xy = room.centre + room.normals[0] * (room.dist[0] - off[0]) + room.normals[1] * (room.dist[1] - off[1])
    pos = np.array([xy[0], xy[1], rng.uniform(0.4, 1.0) * s])
    colour = kelvin_rgb(rng.uniform(2700, 6500))
    e_wall = rng.uniform(1.5, 4.0)  # irradiance at the nearer wall's closest point: blown out, as on TOD's walls
    return Lamp(pos, colour, float(e_wall * off.min() ** 2))


def _tag_bits(rng, bits: int) -> np.ndarray:
    """(bits + 2)^2 cells of an ArUco-like marker: 1 = white, a black one-cell border."""
    g = np.zeros((bits + 2, bits + 2))
    g[1:-1, 1:-1] = rng.random((bits, bits)) < 0.5
    return g


def _board(rng, centre_obj, yaw_room, foot_xy, s, build_image: bool) -> Board:
    centre = centre_obj + rng.uniform(-0.04, 0.04, 2) * s
    yaw = yaw_room + rng.uniform(-0.3, 0.3)
    c, si = np.cos(yaw), np.sin(yaw)
    rel = foot_xy - centre
    local = np.stack([c * rel[:, 0] + si * rel[:, 1], -si * rel[:, 0] + c * rel[:, 1]], 1)
    # the object stands on the mat, 2 cm from its edge at least
    mat_half = np.maximum(np.array([rng.uniform(0.22, 0.34), rng.uniform(0.17, 0.26)]) * s, np.abs(local).max(0) + 0.02)
    ring = rng.uniform(0.05, 0.08) * s
    board_half = mat_half + ring
    table = rng.uniform(0.3, 0.65) * (1 + rng.uniform(-0.05, 0.05, 3))
    white = rng.uniform(0.75, 0.92) * (1 + rng.uniform(-0.02, 0.02, 3))
    tag_m = rng.uniform(0.04, 0.06) * s
    bits = int(rng.choice([4, 5]))
    spacing = rng.uniform(0.12, 0.25) * s
    slots = []  # tag centres on the ring's centre line, pushed into the mat by a notch
    for ax in (0, 1):
        other = 1 - ax
        n_along = max(2, int(2 * board_half[ax] / spacing) + 1)
        for side in (-1, 1):
            for a in np.linspace(-1, 1, n_along):
                xy = np.zeros(2)
                xy[ax] = a * (board_half[ax] - ring / 2)
                xy[other] = side * (board_half[other] - ring / 2 - rng.uniform(0, 0.5) * tag_m)
                slots.append((xy, rng.random() < 0.7, _tag_bits(rng, bits)))
    texel = 0.0008 * s
    image = None
    if build_image:
        half_img = board_half + 0.03 * s  # a rim of table beyond the board; clamping repeats it outward
        cols, rows = (np.ceil(2 * half_img / texel).astype(int) | 1)
        img = np.zeros((rows, cols, 4), np.float32)
        img[..., :3], img[..., 3] = table, 1.0

        def rect(x0, y0, x1, y1, rgb, alpha=1.0):  # board-frame metres, y up -> rows down
            c0, c1 = int(round((x0 + half_img[0]) / texel)), int(round((x1 + half_img[0]) / texel))
            r0, r1 = int(round((half_img[1] - y1) / texel)), int(round((half_img[1] - y0) / texel))
            img[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = (*(np.asarray(rgb) * alpha), alpha)

        rect(-board_half[0], -board_half[1], board_half[0], board_half[1], white)
        rect(-mat_half[0], -mat_half[1], mat_half[0], mat_half[1], (0, 0, 0), 0.0)  # the mat shows through
        n_tags = 0
        for xy, used, cells in slots:
            if not used:
                continue
            n_tags += 1
            q = tag_m * (bits + 4) / (bits + 2) / 2  # white quiet zone of one cell
            rect(xy[0] - q, xy[1] - q, xy[0] + q, xy[1] + q, white)
            cell = tag_m / (bits + 2)
            for i, j in zip(*np.nonzero(cells == 0)):  # the black cells (border and bits)
                x0, y1 = xy[0] - tag_m / 2 + j * cell, xy[1] + tag_m / 2 - i * cell
                rect(x0, y1 - cell, x0 + cell, y1, (0.03, 0.03, 0.03))
        # the world position of texel (0, 0)'s centre, the board-frame corner (-x, +y) of the image
        corner = np.array([-half_img[0] + texel / 2, half_img[1] - texel / 2])
        image = MipImage(img, centre + np.array([[c, -si], [si, c]]) @ corner, texel, yaw)
    else:
        n_tags = sum(u for _, u, _ in slots)
    return Board(np.asarray(centre), float(yaw), mat_half, board_half, image, int(n_tags))


def _inside_room(room: Room, xy, margin) -> bool:
    return bool(np.all(room.normals @ (xy - room.centre) <= room.dist - margin))


def _clutter(rng, board: Board, room: Room, max_h, s) -> list:
    out = []
    c, si = np.cos(board.yaw), np.sin(board.yaw)
    for _ in range(int(rng.integers(2, 6))):
        kind = "box" if rng.random() < 0.55 else "cylinder"
        half = rng.uniform(0.02, 0.06, 2) * s
        radius = rng.uniform(0.02, 0.05) * s
        height = min(rng.uniform(0.04, 0.16) * s, 0.7 * max_h)
        ax, side, along = int(rng.integers(0, 2)), rng.choice([-1, 1]), rng.uniform(-1, 1)
        gap = rng.uniform(0.01, 0.2) * s  # beyond the board's edge
        yaw = rng.uniform(-np.pi, np.pi)
        colour = _colour(rng)
        foot = float(np.hypot(*half)) if kind == "box" else radius
        local = np.zeros(2)
        local[ax] = side * (board.board_half[ax] + gap + foot)
        local[1 - ax] = along * board.board_half[1 - ax]
        xy = board.centre + np.array([c * local[0] - si * local[1], si * local[0] + c * local[1]])
        if height > 0.01 and _inside_room(room, xy, foot + 0.02):
            out.append(Primitive(kind, np.array([xy[0], xy[1], 0.0]), float(height), float(radius), half,
                                 float(yaw), colour, "clutter"))
    return out


def _distractors(rng, centre_obj, foot_xy, room: Room, max_h, s) -> list:
    out = []
    r_obj = float(np.linalg.norm(foot_xy - centre_obj, axis=1).max())
    for _ in range(int(rng.integers(1, 4))):
        u = rng.random()
        kind = "sphere" if u < 0.6 else ("cylinder" if u < 0.8 else "box")
        glass = kind == "sphere" and u < 0.4
        radius = rng.uniform(0.012, 0.035) * s
        half = np.full(2, radius * 0.8)
        height = 2 * radius if kind == "sphere" else min(rng.uniform(0.02, 0.08) * s, 0.7 * max_h)
        ang, dist = rng.uniform(-np.pi, np.pi), r_obj + radius + rng.uniform(0.05, 0.2) * s
        xy = centre_obj + dist * np.array([np.cos(ang), np.sin(ang)])
        colour = _colour(rng)
        ior, absorption = rng.uniform(1.45, 1.55), rng.uniform(0.5, 4.0, 3)
        if _inside_room(room, xy, radius + 0.02):
            out.append(Primitive(kind, np.array([xy[0], xy[1], 0.0]), float(height), float(radius), half,
                                 float(rng.uniform(-np.pi, np.pi)), colour, "distractor", bool(glass), float(ior),
                                 absorption))
    return out


def capture_layout(obj: SynthObject, seq: SequenceParams, texture: int, pose: int, seed: int,
                   options: SceneOptions) -> CaptureLayout:
    """The capture scene of sequence (object, texture, pose): all parts are laid out (the lamp needs the room,
    the clutter the board) whichever are on; only the board's image is built only when it is shown."""
    keys = (obj.name, int(texture), int(pose))
    s = max(1.0, obj.view_distance_scale)
    low = _lowest_camera(seq, obj)
    foot_xy, centre = _object_footprint(obj, seq)
    room, gaps = _room(rng_for(seed, "capture-walls", *keys), centre, s)
    yaw_room = float(np.arctan2(room.normals[0, 1], room.normals[0, 0]))
    board = _board(rng_for(seed, "capture-board", *keys), centre, yaw_room, foot_xy, s, options.board)
    room = _fit_room(room, gaps, board)
    lamp = _lamp(rng_for(seed, "capture-lamp", *keys), room, s)
    prims = []
    if options.clutter:
        prims += _clutter(rng_for(seed, "capture-clutter", *keys), board, room, low, s)
    if options.distractors:
        prims += _distractors(rng_for(seed, "capture-distractors", *keys), centre, foot_xy, room, low, s)
    return CaptureLayout(options, room, board, lamp, tuple(prims))


# ----------------------------------------------------------------------------- primitive geometry


def _to_local(prim: Primitive, o, d):
    c, s = np.cos(prim.yaw), np.sin(prim.yaw)
    q = o - prim.base
    ol = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    return ol, dl


def hit_primitive(prim: Primitive, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance (N,) along unit rays o (N,3), d (N,3) to the primitive's surface (inf where missed)."""
    t = np.full(len(o), np.inf)
    if prim.kind == "sphere":
        oc = o - (prim.base + np.array([0, 0, prim.radius]))
        b = np.einsum("ij,ij->i", oc, d)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - prim.radius ** 2)
        ok = disc >= 0
        t0 = -b - np.sqrt(np.maximum(disc, 0))
        return np.where(ok & (t0 > 1e-6), t0, t)
    ol, dl = _to_local(prim, o, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        if prim.kind == "box":
            hi = np.array([prim.half_xy[0], prim.half_xy[1], prim.height])
            lo = np.array([-prim.half_xy[0], -prim.half_xy[1], 0.0])
            dsafe = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
            t1, t2 = (lo - ol) / dsafe, (hi - ol) / dsafe
            tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
            return np.where((tf >= tn) & (tn > 1e-6), tn, t)
        a = dl[:, 0] ** 2 + dl[:, 1] ** 2
        b = ol[:, 0] * dl[:, 0] + ol[:, 1] * dl[:, 1]
        disc = b * b - a * (ol[:, 0] ** 2 + ol[:, 1] ** 2 - prim.radius ** 2)
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(a, 1e-12)
        zs = ol[:, 2] + ts * dl[:, 2]
        side = np.where((disc >= 0) & (a > 1e-12) & (ts > 1e-6) & (zs >= 0) & (zs <= prim.height), ts, np.inf)
        tc = (prim.height - ol[:, 2]) / np.where(dl[:, 2] < -1e-12, dl[:, 2], -1e-12)
        xc, yc = ol[:, 0] + tc * dl[:, 0], ol[:, 1] + tc * dl[:, 1]
        cap = np.where((dl[:, 2] < -1e-12) & (tc > 1e-6) & (xc ** 2 + yc ** 2 <= prim.radius ** 2), tc, np.inf)
    return np.minimum(side, cap)


def primitive_normal(prim: Primitive, p: np.ndarray) -> np.ndarray:
    """Outward unit normals (N,3) at surface points p (N,3) of the primitive."""
    if prim.kind == "sphere":
        return (p - prim.base - np.array([0, 0, prim.radius])) / prim.radius
    c, s = np.cos(prim.yaw), np.sin(prim.yaw)
    pl, _ = _to_local(prim, p, p)
    if prim.kind == "box":
        rel = np.abs(np.stack([pl[:, 0] / prim.half_xy[0], pl[:, 1] / prim.half_xy[1],
                               (pl[:, 2] - prim.height / 2) / (prim.height / 2)], 1))
        k = np.argmax(rel, 1)
        nl = np.zeros_like(pl)
        nl[np.arange(len(p)), k] = np.sign(np.where(k == 2, pl[:, 2] - prim.height / 2, pl[np.arange(len(p)), k]))
    else:
        top = pl[:, 2] >= prim.height - 1e-6
        nl = np.stack([pl[:, 0], pl[:, 1], np.zeros(len(p))], 1) / prim.radius
        nl[top] = (0.0, 0.0, 1.0)
    return np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], 1)


def primitive_corners(prim: Primitive) -> np.ndarray:
    """(8, 3) corners of a box around the primitive (world)."""
    r = prim.bound_radius
    c = prim.bound_centre
    return c + r * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
