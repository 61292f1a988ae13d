"""Rendering of a TOD-like capture scene (:mod:`.capture`): a :class:`GlassScene` whose background is the room,
the board, the clutter and the distractors instead of an endless table under the environment.

Every ray that leaves the glass object (or never met it) is shaded by :meth:`CaptureScene.background`, so the
refracting and reflecting glass sees the walls, tags and clutter as the camera does. Per ray: the nearest of
the table plane, the room's walls (up to their height; the environment above them) and the primitives.
Table: the texture mat inside the board (premultiplied board image over the mat texture), lit by the
scene's light and the lamp, with the glass object's shadow of both and a contact shadow at the foot of every
primitive. Walls: light albedo, ambient darkened towards the floor and the corners, both lights with their
1/r^2 falloff (the lamp's hotspot). Primitives: diffuse, or glass spheres refracted exactly (two Snell
refractions, Fresnel, Beer-Lambert tint) and traced on once more.
"""
from __future__ import annotations

import copy

import numpy as np

from .capture import CaptureLayout, hit_primitive, primitive_corners, primitive_normal
from .optics import refract
from .render import _EPS_M, GlassScene, object_image_box

__all__ = ["CaptureScene"]

_TABLE, _ENV = 0, -1  # surface codes; walls are 1 + k, primitives 10 + i
_MAX_DEPTH = 2  # glass-distractor recursion


class CaptureScene(GlassScene):
    """A :class:`GlassScene` in a TOD-like capture scene ``layout`` (whose options say which parts show)."""

    def __init__(self, mesh_model, seq, texture_id: int, texture_seed: int, layout: CaptureLayout,
                 material: str = "glass", albedo=(0.8, 0.35, 0.15), use_embree: bool | None = None):
        super().__init__(mesh_model, seq, texture_id, texture_seed, use_embree=use_embree, material=material,
                         albedo=albedo)
        self.layout = layout
        self.opts = layout.options
        self.prims = layout.primitives
        self.board_image = layout.board.image if self.opts.board else None
        self.lamp = layout.lamp if self.opts.lamp else None
        self.walls = tuple(range(4)) if self.opts.walls else ()  # the walls shown (a frame leaves some out)

    def for_views(self, K: np.ndarray, T_cam_worlds, width: int, height: int) -> "CaptureScene":
        """This scene as one frame's views (camera <- world (4,4) each) see it: without the walls that have a
        camera on their outer side, and without the primitives that could cover the object in any view (their
        image box meets the object's, or they reach behind a camera), so that labels and masks stay those of
        the plain scene."""
        room = self.layout.room
        eyes = np.array([-T[:3, :3].T @ T[:3, 3] for T in T_cam_worlds])  # camera centres (V,3)
        inside = ((eyes[:, :2] - room.centre) @ room.normals.T < room.dist - 0.02).all(0)  # (4,)
        boxes = [object_image_box(self.mesh, K, T, width, height) for T in T_cam_worlds]
        keep = []
        for prim in self.prims:
            corners = primitive_corners(prim)
            ok = True
            for T, (u0, v0, u1, v1) in zip(T_cam_worlds, boxes):
                X = corners @ T[:3, :3].T + T[:3, 3]
                if (X[:, 2] <= 1e-2).any():
                    ok = False
                    break
                uv = X[:, :2] / X[:, 2:] * np.diag(K)[:2] + K[:2, 2]
                if uv[:, 0].max() >= u0 - 2 and uv[:, 0].min() <= u1 + 2 and uv[:, 1].max() >= v0 - 2 \
                        and uv[:, 1].min() <= v1 + 2:
                    ok = False
                    break
            keep.append(ok)
        out = copy.copy(self)
        out.walls = tuple(k for k in self.walls if inside[k])
        out.prims = tuple(p for p, k in zip(self.prims, keep) if k)
        return out

    # --------------------------------------------------------------- geometry

    def _first_surface(self, o: np.ndarray, d: np.ndarray):
        """Nearest non-object surface along rays: distance (N,) (inf = none) and its code (N,) int."""
        n = len(o)
        t = np.full(n, np.inf)
        code = np.full(n, _ENV)
        down = d[:, 2] < -1e-6
        t[down] = -o[down, 2] / d[down, 2]
        code[down] = _TABLE
        if self.walls:
            # the room is convex: a ray from inside leaves it through the wall of the nearest exit
            room = self.layout.room
            rel = o[:, :2] - room.centre
            t_exit, k_exit = np.full(n, np.inf), np.zeros(n, np.int64)
            for k in self.walls:
                dn = d[:, :2] @ room.normals[k]
                with np.errstate(divide="ignore", invalid="ignore"):
                    tk = np.where(dn > 1e-9, (room.dist[k] - rel @ room.normals[k]) / dn, np.inf)
                closer = (tk > 0) & (tk < t_exit)
                t_exit[closer], k_exit[closer] = tk[closer], k
            # leaving above the walls' top: the environment
            wall = np.isfinite(t_exit) & (t_exit < t) & (o[:, 2] + t_exit * d[:, 2] <= room.height)
            t[wall], code[wall] = t_exit[wall], 1 + k_exit[wall]
        if self.prims:
            for i, cand in self._candidates(o, d):
                ti = hit_primitive(self.prims[i], o[cand], d[cand])
                better = ti < t[cand]
                t[cand[better]] = ti[better]
                code[cand[better]] = 10 + i
        return t, code

    def _candidates(self, o: np.ndarray, d: np.ndarray):
        """(primitive index, indices of the rays that pass within its bounding sphere) for every primitive met."""
        C = np.array([p.bound_centre for p in self.prims])  # (P,3)
        r = np.array([p.bound_radius for p in self.prims])
        if len(o) > 64 and (o[0] == o[-1]).all() and (o == o[0]).all():
            # rays from one point (a camera): a cone test per primitive, one (P, N) product in float32
            oc = C - o[0]
            dist = np.linalg.norm(oc, axis=1)
            cos_min = np.sqrt(np.maximum(1 - (r * 1.01 / np.maximum(dist, 1e-9)) ** 2, 0)) - 1e-4
            cos_min[dist <= r * 1.01] = -2.0  # the origin is inside the bounding sphere: all rays
            near = ((oc / np.maximum(dist, 1e-9)[:, None]).astype(np.float32) @ d.T.astype(np.float32)) > \
                cos_min[:, None].astype(np.float32)
            for i in np.nonzero(near.any(1))[0]:
                yield int(i), np.nonzero(near[i])[0]
            return
        dc, oc = d @ C.T, o @ C.T  # (N,P), all primitives in two matrix products
        od = np.einsum("ij,ij->i", o, d)[:, None]
        tc = dc - od
        dist2 = (C * C).sum(1)[None] - 2 * oc + np.einsum("ij,ij->i", o, o)[:, None] - tc ** 2
        near = (dist2 < r[None] ** 2) & (tc > -r[None])
        for i in np.nonzero(near.any(0))[0]:
            yield int(i), np.nonzero(near[:, i])[0]

    def surfaces(self, o: np.ndarray, d: np.ndarray):
        return self._first_surface(o, d)

    def background_distance(self, o: np.ndarray, d: np.ndarray, surfaces=None) -> np.ndarray:
        t, _ = self._first_surface(o, d) if surfaces is None else surfaces
        return np.where(np.isfinite(t), t, 0.0)

    # --------------------------------------------------------------- shading

    def _lights(self):
        lt = self.seq.lighting
        out = [(lt.position_w, lt.color, lt.intensity)]
        if self.lamp is not None:
            out.append((self.lamp.position_w, self.lamp.color, self.lamp.intensity))
        return out

    def _contact(self, p: np.ndarray) -> np.ndarray:
        """Contact shadow (N,) at table points p (N,3) around the primitives' feet (1 = none)."""
        out = np.ones(len(p), np.float32)
        x, y = np.ascontiguousarray(p[:, 0], np.float32), np.ascontiguousarray(p[:, 1], np.float32)
        for prim in self.prims:
            scale = 0.12 * prim.height + 0.004
            reach = prim.bound_radius + 5 * scale  # beyond it the shadow is < 1 %
            bx, by = np.float32(prim.base[0]), np.float32(prim.base[1])
            idx = np.nonzero((np.abs(x - bx) < reach) & (np.abs(y - by) < reach))[0]
            if not len(idx):
                continue
            rel = np.stack([x[idx], y[idx]], 1).astype(np.float64) - prim.base[:2]
            if prim.kind == "box":
                c, s = np.cos(prim.yaw), np.sin(prim.yaw)
                lx = np.abs(c * rel[:, 0] + s * rel[:, 1]) - prim.half_xy[0]
                ly = np.abs(-s * rel[:, 0] + c * rel[:, 1]) - prim.half_xy[1]
                gap = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
            else:
                gap = np.maximum(np.hypot(rel[:, 0], rel[:, 1]) - (0.0 if prim.kind == "sphere" else prim.radius), 0)
            out[idx] *= 1 - (0.25 if prim.glass else 0.55) * np.exp(-gap / scale)
        return out

    def _diffuse(self, p: np.ndarray, n: np.ndarray | None, shadows: bool = False) -> np.ndarray:
        """Irradiance (N,3) at points p (N,3) with normals n (N,3) (None: the table's, +z, with the glass
        object's shadows when ``shadows``) from the scene's light and the lamp."""
        out = np.zeros((len(p), 3), p.dtype)
        for pos, colour, intensity in self._lights():
            L = pos.astype(p.dtype) - p
            r2 = np.einsum("ij,ij->i", L, L)
            cos_r = L[:, 2] if n is None else np.einsum("ij,ij->i", L, n)
            e = intensity * np.maximum(cos_r, 0) / (np.sqrt(r2) * r2)
            if shadows and n is None:
                e = e * self._shadow_from(p, pos)
            out += e[:, None] * colour[None].astype(p.dtype)
        return out

    def background(self, o: np.ndarray, d: np.ndarray, path_m: np.ndarray, pixel_rad: float,
                   shadows: bool = True, surfaces=None, _depth: int = 0) -> np.ndarray:
        """Colour (N,3) of rays (N,3) that leave the glass (or never met it): table, walls, primitives or sky."""
        col = np.zeros((len(o), 3))
        t, code = self._first_surface(o, d) if surfaces is None else surfaces
        amb = self.seq.lighting.ambient
        env = code == _ENV
        if env.any():
            col[env] = self.environment(d[env])
        tab = np.nonzero(code == _TABLE)[0]
        if len(tab):
            # float32 is ample for shading the table (as in GlassScene.background), and faster
            p = (o[tab] + t[tab, None] * d[tab]).astype(np.float32)
            p[:, 2] = 0.0
            foot = ((path_m[tab] + t[tab]) * pixel_rad / np.sqrt(np.abs(d[tab, 2]))).astype(np.float32)
            albedo = self._table_albedo(p, foot)
            light = amb + self._diffuse(p, None, shadows)
            if self.prims:
                light = light * self._contact(p)[:, None]
            col[tab] = albedo * light
        if self.walls:
            room = self.layout.room
            for k in self.walls:
                w = np.nonzero(code == 1 + k)[0]
                if not len(w):
                    continue
                p = o[w] + t[w, None] * d[w]
                n_in = np.broadcast_to(np.array([-room.normals[k][0], -room.normals[k][1], 0.0]), p.shape)
                # gentle shading: darker towards the floor and towards the walls beside (ambient occlusion)
                gap = np.full(len(w), np.inf)
                for j in self.walls:
                    if j != k:
                        gap = np.minimum(gap, room.dist[j] - (p[:, :2] - room.centre) @ room.normals[j])
                ao = (1 - 0.3 * np.exp(-p[:, 2] / 0.06)) * (1 - 0.25 * np.exp(-np.maximum(gap, 0) / 0.12))
                ao = ao * (0.92 + 0.08 * np.clip(p[:, 2] / room.height, 0, 1))
                col[w] = room.albedo[k][None] * (amb * ao[:, None] + self._diffuse(p, n_in))
        for i, prim in enumerate(self.prims):
            h = np.nonzero(code == 10 + i)[0]
            if not len(h):
                continue
            p = o[h] + t[h, None] * d[h]
            n = primitive_normal(prim, p)
            if prim.glass:
                col[h] = self._glass_sphere(prim, i, p, d[h], n, path_m[h] + t[h], pixel_rad, shadows, _depth)
            else:
                sky = 0.6 + 0.4 * np.clip(n[:, 2], -1, 1)  # more ambient light from above
                col[h] = prim.colour[None] * (amb * sky[:, None] + self._diffuse(p, n))
        return col

    def _table_albedo(self, p: np.ndarray, foot: np.ndarray) -> np.ndarray:
        """Table colour (N,3) at table points p (N,3): the board's image over the mat's texture."""
        p32, foot32 = np.asarray(p, np.float32), np.asarray(foot, np.float32)
        if self.board_image is None:
            return self._texture(p32, foot32).astype(np.float64)
        rgba = self.board_image.lookup(p32, foot32).astype(np.float64)
        out = rgba[:, :3].copy()
        mat = np.nonzero(rgba[:, 3] < 0.999)[0]
        if len(mat):
            out[mat] += (1 - rgba[mat, 3:]) * self._texture(p32[mat], foot32[mat])
        return out

    def _glass_sphere(self, prim, i, p, d, n, path_m, pixel_rad, shadows, depth):
        """A glass sphere: Fresnel reflection, and the exactly refracted ray through it traced on (N,3)."""
        refl, refr, F, _ = refract(d, n, 1.0, prim.ior)
        c = prim.base + np.array([0, 0, prim.radius])
        chord = np.maximum(-2 * np.einsum("ij,ij->i", p - c, refr), 0)
        p2 = p + chord[:, None] * refr
        n2 = -(p2 - c) / prim.radius  # facing the ray inside
        _, out_d, F2, tir = refract(refr, n2, prim.ior, 1.0)
        out_d = np.where(tir[:, None], refr, out_d)  # cannot happen in a sphere; numerically safe
        tint = np.exp(-prim.absorption[None] * chord[:, None])
        if depth < _MAX_DEPTH:
            through = self.background(p2 + _EPS_M * out_d, out_d, path_m + chord, pixel_rad, shadows, _depth=depth + 1)
            mirror = self.background(p + _EPS_M * refl, refl, path_m, pixel_rad, False, _depth=depth + 1)
        else:
            through, mirror = self.environment(out_d), self.environment(refl)
        col = (1 - F)[:, None] * (1 - F2)[:, None] * tint * through + F[:, None] * mirror
        return col + self._highlights(p, d, n, self._lights())

    def _highlights(self, p: np.ndarray, d: np.ndarray, n: np.ndarray, lights) -> np.ndarray:
        """Sharp highlights (N,3) of ``lights`` on glass points p (N,3) seen along d (N,3), normals n (N,3); each
        as bright as the scene light's (render.GlassScene.trace) times its irradiance relative to that light's."""
        lt = self.seq.lighting
        r2_scene = np.einsum("ij,ij->i", lt.position_w - p, lt.position_w - p)
        out = np.zeros((len(p), 3))
        for pos, colour, intensity in lights:
            L = pos - p
            r2 = np.einsum("ij,ij->i", L, L)
            L = L / np.sqrt(r2)[:, None]
            h = L - d
            h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
            rel = np.clip(intensity / r2 / (lt.intensity / r2_scene), 0.3, 4.0)
            spec = 2.5 * rel * np.maximum(np.einsum("ij,ij->i", h, n), 0) ** 400
            out += spec[:, None] * colour[None]
        return out

    def extra_highlights(self, p: np.ndarray, d: np.ndarray, n: np.ndarray):
        """The lamp's highlight (N,3) on the glass object (the scene light's is drawn by the tracer), or None."""
        return None if self.lamp is None else self._highlights(p, d, n, self._lights()[1:])
