"""Ray tracer for one glass object on a textured table (vectorised numpy over embree first-hit queries).

Per camera ray: the table plane z = 0 (mip-mapped texture, point light, soft shadow of the glass) or
the environment; rays that meet the object refract through every glass/air boundary (Snell's law,
exact Fresnel split, total internal reflection), pick up a Fresnel-weighted reflection of the
environment and a specular highlight at the outer surface, and lose light by Beer-Lambert
absorption inside the glass (the tint). Strong internal reflections spawn their own rays.
Shells of one object may overlap (mug handle in the wall): a nesting counter makes only the
boundary of their union refract.

Units: metres, pixels; colours linear RGB in about [0, 1] (the environment's windows are brighter).
A scene with more than the table (:class:`.capture_scene.CaptureScene`) overrides ``surfaces``,
``background``, ``background_distance`` and ``extra_highlights``; the glass tracing stays the same.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from .camera import pixel_rays
from .optics import refract
from .raycast import Intersector
from .scenes import TEXTURE_TILE_M, SequenceParams, texture_pyramid

__all__ = ["GlassScene", "ViewRender", "render_view", "object_image_box"]

_EPS_M = 2e-5  # ray origin offset past a surface


def sample_bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Bilinear lookup of img at float pixel coordinates x, y (N,) -> (N, C); edges wrap or replicate."""
    n = len(x)
    cols = 1024
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, -1)[:n]


class GlassScene:
    """One static scene: the glass object placed in the world, the table texture, light and environment."""

    def __init__(self, mesh_model: trimesh.Trimesh, seq: SequenceParams, texture_id: int, texture_seed: int = 0,
                 max_bounces: int = 8, use_embree: bool | None = None, material: str = "glass",
                 albedo=(0.8, 0.35, 0.15)):
        if material not in ("glass", "opaque"):
            raise ValueError(f"material: expected 'glass' or 'opaque', got {material!r}")
        self.opaque = material == "opaque"
        self.albedo = np.asarray(albedo, np.float64).reshape(3)
        self.mesh = mesh_model.copy()
        self.mesh.apply_transform(seq.world_from_model)
        self.seq = seq
        self.hit = Intersector(self.mesh, use_embree)
        self.face_normals = np.asarray(self.mesh.face_normals, np.float64)
        self.vertex_normals = np.asarray(self.mesh.vertex_normals, np.float64)
        self.faces = np.asarray(self.mesh.faces)
        tex = texture_pyramid(int(texture_id), int(texture_seed))
        # all mip levels side by side, each with a one-pixel wrapped border, for two remaps per lookup
        padded = [cv2.copyMakeBorder(t, 1, 1, 1, 1, cv2.BORDER_WRAP) for t in tex]
        self.tex_sizes = np.array([t.shape[0] for t in tex], np.float32)
        self.tex_offsets = np.concatenate([[0], np.cumsum([q.shape[1] for q in padded])[:-1]]).astype(np.float32)
        self.tex_atlas = np.zeros((padded[0].shape[0], sum(q.shape[1] for q in padded), 3), np.float32)
        for q, off in zip(padded, self.tex_offsets):
            self.tex_atlas[:q.shape[0], int(off):int(off) + q.shape[1]] = q
        self.env = seq.environment
        self.max_bounces = int(max_bounces)
        self.sphere_c = self.mesh.bounding_sphere.primitive.center
        self.sphere_r = float(self.mesh.bounding_sphere.primitive.radius)

    # --------------------------------------------------------------- background

    def _sample(self, img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap: bool) -> np.ndarray:
        return sample_bilinear(img, x, y, wrap)

    def environment(self, d: np.ndarray) -> np.ndarray:
        h, w = self.env.shape[:2]
        el = np.arcsin(np.clip(d[:, 2], -1, 1))
        az = np.arctan2(d[:, 1], d[:, 0])
        x = (az / (2 * np.pi) + 0.5) * w - 0.5
        y = (0.5 - el / np.pi) * h - 0.5
        return self._sample(self.env, x % w, y, wrap=True)

    def _texture(self, p: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear (mip) texture lookup at table points p (N,3) for pixel footprints (N,) m."""
        texel = TEXTURE_TILE_M / self.tex_sizes[0]
        lod = np.clip(np.log2(np.maximum(footprint_m / np.float32(texel), 1e-6)), 0, len(self.tex_sizes) - 1.001)
        lo = np.floor(lod).astype(np.int64)
        frac = (lod - lo)[:, None]
        u, v = p[:, 0] / TEXTURE_TILE_M, -p[:, 1] / TEXTURE_TILE_M  # rows along -y: reads unmirrored
        u, v = u - np.floor(u), v - np.floor(v)
        out = 0.0
        for lv, wgt in ((lo, 1 - frac), (lo + 1, frac)):
            size = self.tex_sizes[lv]
            x = self.tex_offsets[lv] + 1 + (u * size - 0.5) % size
            y = 1 + (v * size - 0.5) % size
            out = out + wgt * self._sample(self.tex_atlas, x, y, wrap=False)
        return out

    def _shadow(self, p: np.ndarray) -> np.ndarray:
        """Light reaching table points p (N,3) past the glass: 1, or about 0.6 in the object's shadow."""
        return self._shadow_from(p, self.seq.lighting.position_w)

    def _shadow_from(self, p: np.ndarray, light: np.ndarray) -> np.ndarray:
        """Light from ``light`` (3,) reaching points p (N,3) past the object: 1, or its shadow's factor."""
        L = light - p
        dist = np.linalg.norm(L, axis=1)
        L = L / dist[:, None]
        oc = self.sphere_c - p
        tc = np.einsum("ij,ij->i", oc, L)
        near = (tc > 0) & (np.einsum("ij,ij->i", oc, oc) - tc ** 2 < self.sphere_r ** 2)
        out = np.ones(len(p))
        if near.any():
            idx = np.nonzero(near)[0]
            tri, t, _ = self.hit.first_hit(p[idx] + _EPS_M * L[idx], L[idx])
            blocked = (tri >= 0) & (t < dist[idx])
            out[idx[blocked]] = 0.2 if self.opaque else 0.6
        return out

    def background(self, o: np.ndarray, d: np.ndarray, path_m: np.ndarray, pixel_rad: float,
                   shadows: bool = True, surfaces=None) -> np.ndarray:
        """Colour (N,3) of rays that leave the glass (or never met it): table or environment.

        path_m: distance already travelled from the camera (for the texture footprint). surfaces: what
        :meth:`surfaces` gave for these rays (scenes with more than a table reuse it; ignored here).
        """
        col = np.zeros((len(o), 3))
        down = d[:, 2] < -1e-6
        if (~down).any():
            col[~down] = self.environment(d[~down])
        if down.any():
            # float32 is ample for shading (and twice as fast on the full-frame background)
            od, dd = o[down].astype(np.float32), d[down].astype(np.float32)
            t = -od[:, 2] / dd[:, 2]
            p = od + t[:, None] * dd
            foot = (path_m[down].astype(np.float32) + t) * np.float32(pixel_rad) / np.sqrt(np.abs(dd[:, 2]))
            albedo = self._texture(p, foot)
            lt = self.seq.lighting
            L = lt.position_w.astype(np.float32) - p
            r2 = np.einsum("ij,ij->i", L, L)
            diffuse = lt.intensity * np.maximum(L[:, 2], 0) / np.sqrt(r2) / r2
            if shadows:
                diffuse = diffuse * self._shadow(p)
            shade = np.float32(lt.ambient) + diffuse[:, None] * lt.color[None].astype(np.float32)
            col[down] = albedo * shade
        return col

    def surfaces(self, o: np.ndarray, d: np.ndarray):
        """The first non-object surfaces along rays (N,3), for :meth:`background` and
        :meth:`background_distance` to share, or None (the table needs no search)."""
        return None

    def background_distance(self, o: np.ndarray, d: np.ndarray, surfaces=None) -> np.ndarray:
        """Distance (N,) along rays (N,3) to the first surface that is not the object (the table; 0 where none)."""
        return np.where(d[:, 2] < -1e-6, -o[:, 2] / np.minimum(d[:, 2], -1e-6), 0.0)

    def extra_highlights(self, p: np.ndarray, d: np.ndarray, n: np.ndarray):
        """Highlights (N,3) of lights beyond the scene's own at glass points p (N,3) seen along d with normals n,
        or None (the plain scene has none)."""
        return None

    # --------------------------------------------------------------- glass

    def _normals(self, tri: np.ndarray, bary: np.ndarray):
        vn = self.vertex_normals[self.faces[tri]]  # (N,3,3)
        w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1)
        ns = np.einsum("nk,nkj->nj", w, vn)
        ns /= np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-12)
        return self.face_normals[tri], ns

    def trace(self, o: np.ndarray, d: np.ndarray, pixel_rad: float):
        """Trace camera rays (N,3) origins, (N,3) unit directions.

        Returns colour (N,3), first object hit distance (N,) (inf where the ray misses the object).
        """
        if self.opaque:
            return self._trace_opaque(o, d, pixel_rad)
        n = len(o)
        colour = np.zeros((n, 3))
        first_t = np.full(n, np.inf)
        seq, lt = self.seq, self.seq.lighting
        # ray state: owner pixel, origin, direction, throughput, glass nesting count, path length
        own = np.arange(n)
        o, d = o.copy(), d.copy()
        w = np.ones((n, 3))
        count = np.zeros(n, np.int64)
        path = np.zeros(n)
        for bounce in range(self.max_bounces):
            if len(own) == 0:
                break
            tri, t, bary = self.hit.first_hit(o, d)
            miss = tri < 0
            if miss.any():
                c = self.background(o[miss], d[miss], path[miss], pixel_rad)
                np.add.at(colour, own[miss], w[miss] * c)
            keep = ~miss
            own, o, d, w, count, path, tri, t, bary = (a[keep] for a in (own, o, d, w, count, path, tri, t, bary))
            if len(own) == 0:
                break
            if bounce == 0:
                first_t[own] = t
            p = o + t[:, None] * d
            in_glass = count > 0
            w[in_glass] *= np.exp(-seq.absorption_per_m[None] * t[in_glass, None])
            path = path + t
            ng, ns = self._normals(tri, bary)
            entering = np.einsum("ij,ij->i", d, ng) < 0
            new_count = count + np.where(entering, 1, -1)
            boundary = (entering & (count == 0)) | (~entering & (count == 1))
            # orient the shading normal against the ray; fall back to the face normal if it disagrees
            n_face = np.where(entering[:, None], ng, -ng)
            n_s = np.where(entering[:, None], ns, -ns)
            bad = np.einsum("ij,ij->i", n_s, d) >= 0
            n_s[bad] = n_face[bad]
            n1, n2 = np.where(entering, 1.0, seq.ior), np.where(entering, seq.ior, 1.0)
            refl, refr, F, tir = refract(d, n_s, n1, n2)
            # outer surface: environment reflection + highlight, then go in
            outer = boundary & entering
            if outer.any():
                refl_col = self.background(p[outer], refl[outer], path[outer], pixel_rad, shadows=False)
                L = lt.position_w - p[outer]
                L /= np.linalg.norm(L, axis=1, keepdims=True)
                h = L - d[outer]
                h /= np.linalg.norm(h, axis=1, keepdims=True)
                spec = 2.5 * np.maximum(np.einsum("ij,ij->i", h, n_s[outer]), 0) ** 400
                np.add.at(colour, own[outer], w[outer] * (F[outer, None] * refl_col
                                                           + spec[:, None] * lt.color[None]))
                more = self.extra_highlights(p[outer], d[outer], n_s[outer])
                if more is not None:
                    np.add.at(colour, own[outer], w[outer] * more)
            # inner surface: strong internal reflections get their own ray
            inner = boundary & ~entering & ~tir & (F > 0.25)
            spawn = (own[inner], p[inner] + _EPS_M * refl[inner], refl[inner], w[inner] * F[inner, None],
                     count[inner], path[inner])
            new_d = np.where(boundary[:, None], np.where(tir[:, None], refl, refr), d)
            w = np.where((boundary & ~tir)[:, None], w * (1 - F)[:, None], w)
            count = np.where(boundary & tir, count, new_count)
            d = new_d
            o = p + _EPS_M * d
            if len(spawn[0]):
                own, o, d, w, count, path = (np.concatenate([a, b]) for a, b in
                                             zip((own, o, d, w, count, path), spawn))
        if len(own):  # bounce budget spent: let the rays leave as they point
            c = self.background(o, d, path, pixel_rad, shadows=False)
            np.add.at(colour, own, w * c)
        return colour, first_t

    def _trace_opaque(self, o: np.ndarray, d: np.ndarray, pixel_rad: float):
        """A diffuse coloured object: ambient + point light (with its shadow) + a soft highlight, no refraction."""
        n = len(o)
        colour = np.zeros((n, 3))
        first_t = np.full(n, np.inf)
        tri, t, bary = self.hit.first_hit(o, d)
        miss = tri < 0
        if miss.any():
            colour[miss] = self.background(o[miss], d[miss], np.zeros(int(miss.sum())), pixel_rad)
        h = np.nonzero(~miss)[0]
        if len(h) == 0:
            return colour, first_t
        first_t[h] = t[h]
        p = o[h] + t[h, None] * d[h]
        ng, ns = self._normals(tri[h], bary[h])
        ns = np.where((np.einsum("ij,ij->i", ns, d[h]) > 0)[:, None], -ns, ns)  # face the viewer (open meshes)
        lt = self.seq.lighting
        L = lt.position_w - p
        r2 = np.einsum("ij,ij->i", L, L)
        L = L / np.sqrt(r2)[:, None]
        lam = np.maximum(np.einsum("ij,ij->i", ns, L), 0.0)
        s_tri, s_t, _ = self.hit.first_hit(p + 4 * _EPS_M * ns + _EPS_M * L, L)
        lit = ((s_tri < 0) | (s_t ** 2 > r2)).astype(np.float64)
        diffuse = lt.intensity * lam * lit / r2
        hv = L - d[h]
        hv /= np.maximum(np.linalg.norm(hv, axis=1, keepdims=True), 1e-12)
        spec = 0.25 * lit * np.maximum(np.einsum("ij,ij->i", hv, ns), 0.0) ** 60
        sky = 0.5 + 0.5 * np.clip(ns[:, 2], -1, 1)  # more ambient light from above
        colour[h] = (self.albedo[None] * (lt.ambient * (0.6 + 0.6 * sky)[:, None] + diffuse[:, None] * lt.color[None])
                     + spec[:, None] * lt.color[None])
        return colour, first_t


@dataclass(frozen=True)
class ViewRender:
    """One rendered view.

    image: (H, W, 3) float32 linear RGB (no noise). mask: (H, W) bool, pixel centre ray meets the object.
    depth_opaque_m / depth_transparent_m: (H, W) float32 camera Z of the first surface with the object
    opaque / of the table seen through the object (0 where the ray meets neither; for an opaque
    material both are the first surface).
    """
    image: np.ndarray
    mask: np.ndarray
    depth_opaque_m: np.ndarray
    depth_transparent_m: np.ndarray


def object_image_box(mesh: trimesh.Trimesh, K: np.ndarray, T_cam_world: np.ndarray, W: int, H: int) -> tuple:
    """The object's image rectangle (u0, v0, u1, v1) px, inclusive: its bounding box's corners projected, 2 px
    margin, clipped to the image (the whole image when a corner is behind the camera)."""
    corners = trimesh.bounds.corners(mesh.bounds)
    Xc = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    if (Xc[:, 2] <= 1e-3).any():
        return (0, 0, W - 1, H - 1)
    uvp = Xc[:, :2] / Xc[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    return (max(int(np.floor(uvp[:, 0].min())) - 2, 0), max(int(np.floor(uvp[:, 1].min())) - 2, 0),
            min(int(np.ceil(uvp[:, 0].max())) + 2, W - 1), min(int(np.ceil(uvp[:, 1].max())) + 2, H - 1))


def render_view(scene: GlassScene, K: np.ndarray, T_cam_world: np.ndarray, width: int, height: int,
                antialias: int = 2, with_object: bool = True) -> ViewRender:
    """Render one pinhole view (pixel centres at integer u, v) of ``scene``.

    K: 3x3 intrinsics (px). T_cam_world: 4x4 camera <- world. antialias: n x n samples per pixel
    near the object (1 = none); the mask is always the centre sample's. with_object: False renders the
    scene with the object taken away (the mask empty): what the camera sees of the table alone.
    """
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected 3x3, got {K.shape}")
    if int(antialias) < 1:
        raise ValueError(f"antialias: expected >= 1, got {antialias}")
    W, H = int(width), int(height)
    pixel_rad = 1.0 / K[0, 0]
    vv, uu = np.mgrid[0:H, 0:W]
    u, v = uu.reshape(-1).astype(np.float64), vv.reshape(-1).astype(np.float64)
    o, d, dz = pixel_rays(K, T_cam_world, u, v)
    box = object_image_box(scene.mesh, K, T_cam_world, W, H)
    in_box = (u >= box[0]) & (u <= box[2]) & (v >= box[1]) & (v <= box[3]) & bool(with_object)
    image = np.zeros((H * W, 3))
    mask = np.zeros(H * W, bool)
    depth_o = np.zeros(H * W)
    out = ~in_box
    surf = scene.surfaces(o, d)

    def part(sel):  # the shared surface search of some of the rays
        return None if surf is None else tuple(a[sel] for a in surf)

    image[out] = scene.background(o[out], d[out], np.zeros(out.sum()), pixel_rad, shadows=bool(with_object),
                                  surfaces=part(out))
    # table depth along every primary ray (what a depth sensor sees through glass)
    depth_t = scene.background_distance(o, d, surf) * dz
    idx = np.nonzero(in_box)[0]
    n_aa = int(antialias)
    if len(idx):
        tri, t_first, _ = scene.hit.first_hit(o[idx], d[idx])
        hit = tri >= 0
        mask[idx] = hit
        depth_o[idx] = np.where(hit, t_first * dz[idx], depth_t[idx])
        if n_aa == 1:
            sel = idx
            col, _ = scene.trace(o[sel], d[sel], pixel_rad)
            image[sel] = col
        else:
            # supersample pixels whose 3x3 neighbourhood touches the object, all samples in one batch
            m2 = mask.reshape(H, W).astype(np.uint8)
            near = cv2.dilate(m2, np.ones((3, 3), np.uint8)).reshape(-1).astype(bool)
            sel = np.nonzero(near)[0]
            rest = idx[~near[idx]]
            image[rest] = scene.background(o[rest], d[rest], np.zeros(len(rest)), pixel_rad, surfaces=part(rest))
            offs = (np.arange(n_aa) + 0.5) / n_aa - 0.5
            du, dv = (a.reshape(-1) for a in np.meshgrid(offs, offs))
            oo, ddd, _ = pixel_rays(K, T_cam_world, (u[sel][None] + du[:, None]).reshape(-1),
                                     (v[sel][None] + dv[:, None]).reshape(-1))
            col, _ = scene.trace(oo, ddd, pixel_rad)
            image[sel] = col.reshape(n_aa * n_aa, len(sel), 3).mean(0)
    depth_o[~in_box] = depth_t[~in_box]
    if scene.opaque:  # a depth camera sees an opaque object itself
        depth_t = depth_o
    return ViewRender(image.reshape(H, W, 3).astype(np.float32), mask.reshape(H, W),
                      depth_o.reshape(H, W).astype(np.float32), depth_t.reshape(H, W).astype(np.float32))
