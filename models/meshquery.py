"""Inside tests and ray casts against triangle meshes, on the CPU with Warp's BVH (simulation side).

Used by the dataset's quality gate (is a cloth particle inside the closed full-resolution body, at
any depth?) and by the coverage check of the cut maps (does a ray along a body point's normal hit
the cloth?).  Each fast query has a brute-force numpy twin (``*_reference``) that the tests compare
against on small meshes.
"""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=1)
def _warp():
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no "Module ... load" lines: users see the progress bar
    wp.init()
    return wp


@functools.lru_cache(maxsize=1)
def _kernels():
    wp = _warp()

    @wp.kernel
    def inside_kernel(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
        i = wp.tid()
        q = wp.mesh_query_point_sign_winding_number(mesh, pts[i], 1.0e6, 2.0, 0.5)
        out[i] = 0
        if q.result and q.sign < 0.0:
            out[i] = 1

    @wp.kernel
    def ray_kernel(mesh: wp.uint64, org: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), max_t: float,
                   out: wp.array(dtype=wp.float32)):
        i = wp.tid()
        q = wp.mesh_query_ray(mesh, org[i], dirs[i], max_t)
        out[i] = -1.0
        if q.result:
            out[i] = q.t

    return inside_kernel, ray_kernel


def _mesh(verts: np.ndarray, faces: np.ndarray, winding: bool):
    wp = _warp()
    return wp.Mesh(points=wp.array(np.ascontiguousarray(verts, np.float32), dtype=wp.vec3),
                   indices=wp.array(np.ascontiguousarray(faces, np.int32).reshape(-1), dtype=wp.int32),
                   support_winding_number=winding)


def inside_mesh(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) bool: points inside the closed mesh (generalised winding number > 0.5), at any depth.

    Args:
        points: (N, 3) float; verts: (V, 3) float; faces: (F, 3) int, outward (counter-clockwise) winding.
    """
    wp = _warp()
    inside_kernel, _ = _kernels()
    if len(points) == 0:
        return np.zeros(0, bool)
    mesh = _mesh(verts, faces, winding=True)
    pts = wp.array(np.ascontiguousarray(points, np.float32), dtype=wp.vec3)
    out = wp.zeros(len(points), dtype=wp.int32)
    wp.launch(inside_kernel, dim=len(points), inputs=[mesh.id, pts, out])
    return out.numpy().astype(bool)


def winding_number_reference(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) float exact generalised winding number (van Oosterom-Strackee solid angles / 4 pi)."""
    a, b, c = (verts[faces[:, k]][None] - points[:, None] for k in range(3))  # (N, F, 3)
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", b, c) * la
           + np.einsum("nfi,nfi->nf", c, a) * lb)
    return (2 * np.arctan2(num, den)).sum(1) / (4 * np.pi)


def inside_mesh_reference(points, verts, faces) -> np.ndarray:
    """Brute-force twin of :func:`inside_mesh` (O(N F) memory: small meshes only)."""
    return winding_number_reference(np.asarray(points, np.float64), np.asarray(verts, np.float64), faces) > 0.5


def ray_hit_distance(origins: np.ndarray, dirs: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                     max_t: float = 1.0) -> np.ndarray:
    """(N,) float32 distance along each unit ray to the first hit of either side of the mesh, -1 if none."""
    wp = _warp()
    _, ray_kernel = _kernels()
    if len(origins) == 0:
        return np.zeros(0, np.float32)
    mesh = _mesh(verts, faces, winding=False)
    o = wp.array(np.ascontiguousarray(origins, np.float32), dtype=wp.vec3)
    d = wp.array(np.ascontiguousarray(dirs, np.float32), dtype=wp.vec3)
    out = wp.zeros(len(origins), dtype=wp.float32)
    wp.launch(ray_kernel, dim=len(origins), inputs=[mesh.id, o, d, float(max_t), out])
    return out.numpy()


def ray_hit_distance_reference(origins, dirs, verts, faces, max_t: float = 1.0) -> np.ndarray:
    """Brute-force twin of :func:`ray_hit_distance` (Moller-Trumbore against every triangle)."""
    v0, v1, v2 = (np.asarray(verts, np.float64)[faces[:, k]] for k in range(3))
    e1, e2 = v1 - v0, v2 - v0
    o = np.asarray(origins, np.float64)[:, None]
    d = np.asarray(dirs, np.float64)[:, None]
    p = np.cross(d, e2[None])
    det = np.einsum("nfi,fi->nf", p, e1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - v0[None]
    u = np.einsum("nfi,nfi->nf", s, p) * inv
    q = np.cross(s, e1[None])
    v = np.einsum("nfi,nfi->nf", d, q) * inv
    t = np.einsum("nfi,fi->nf", q, e2) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t < max_t)
    t = np.where(hit, t, np.inf).min(1)
    return np.where(np.isfinite(t), t, -1.0).astype(np.float32)
