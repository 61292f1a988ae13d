"""First hits of rays against a triangle mesh: embree (embreex, as trimesh uses it) when it is installed,
else a brute-force numpy Moller-Trumbore."""
from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["has_embree", "Intersector"]


def has_embree() -> bool:
    try:
        import embreex  # noqa: F401
    except ImportError:
        return False
    return True


class Intersector:
    """First hit of rays against a triangle mesh: embree (embreex, as trimesh uses it) when present, else a
    brute-force numpy Moller-Trumbore (slow: for machines without embreex, and as the test oracle)."""

    def __init__(self, mesh: trimesh.Trimesh, use_embree: bool | None = None):
        self.mesh = mesh
        self.embree = has_embree() if use_embree is None else use_embree
        if self.embree:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(self._scene, np.ascontiguousarray(mesh.triangles, np.float32))
        else:
            tri = np.asarray(mesh.triangles, np.float64)
            self._v0, self._e1, self._e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray):
        """(N,3), (N,3) unit -> tri (N,) int (-1 = miss), t (N,) m, barycentric (N,2) of vertices 1 and 2."""
        n = len(origins)
        if n == 0:
            return np.zeros(0, int), np.zeros(0), np.zeros((0, 2))
        if self.embree:
            r = self._scene.run(np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(dirs, np.float32),
                                output=1)
            tri = r["primID"].astype(np.int64)
            tri[r["geomID"] < 0] = -1
            return tri, r["tfar"].astype(np.float64), np.stack([r["u"], r["v"]], 1).astype(np.float64)
        return self._first_hit_numpy(np.asarray(origins, np.float64), np.asarray(dirs, np.float64))

    def _first_hit_numpy(self, origins, dirs, chunk: int = 128):
        """Moller-Trumbore against every triangle (no acceleration structure): slow, obvious, exact."""
        n = len(origins)
        tri = np.full(n, -1, np.int64)
        t_out = np.full(n, np.inf)
        bary = np.zeros((n, 2))
        v0, e1, e2 = self._v0, self._e1, self._e2
        for s in range(0, n, chunk):
            o, d = origins[s:s + chunk, None], dirs[s:s + chunk, None]  # (c,1,3)
            p = np.cross(d, e2[None])
            det = np.einsum("cfj,fj->cf", p, e1)
            ok = np.abs(det) > 1e-14
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tv = o - v0[None]
            u = np.einsum("cfj,cfj->cf", tv, p) * inv
            q = np.cross(tv, e1[None])
            v = np.einsum("cj,cfj->cf", d[:, 0], q) * inv
            t = np.einsum("fj,cfj->cf", e2, q) * inv
            hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
            t = np.where(hit, t, np.inf)
            best = np.argmin(t, axis=1)
            rows = np.arange(len(best))
            found = np.isfinite(t[rows, best])
            sl = slice(s, s + len(best))
            tri[sl] = np.where(found, best, -1)
            t_out[sl] = t[rows, best]
            bary[sl] = np.stack([u[rows, best], v[rows, best]], 1) * found[:, None]
        return tri, t_out, bary
