"""Test bodies for adapters that nobody licenses (tests and docs/ADAPTERS.md figures):

* :func:`soma_rest` -- Anny's SOMA topology (18,056 vertices, shipped in the ``anny`` wheel) at
  the default phenotype and the rest pose; posed with the same parameters as the Anny topology
  (:func:`models.body.pose_bodies` with ``topology="soma"``);
* :func:`remesh_anny` -- a remeshed copy of an Anny body: every triangle split in four, then every
  vertex slid along the surface by a random fraction of the local edge length and put back on it,
  so no vertex, edge or face is Anny's; it records where each new vertex lies on Anny
  (face + barycentric coordinates), which poses it exactly like the Anny body;
* :func:`to_frame` -- a body in another frame: Y-up (+z front) and/or centimetres.
"""

from __future__ import annotations

import numpy as np

from drape.adapter import UNITS, UP_ROTATIONS
from models.adapt import SurfaceQuery


def soma_rest() -> tuple[np.ndarray, np.ndarray]:
    """SOMA-topology rest vertices (default phenotype, metres, Anny axes) and triangles."""
    from models.body import identity_pose, load_anny, pose_bodies

    m = load_anny("soma")
    v = pose_bodies(identity_pose(1, m.bone_count), None, topology="soma").rest[0]
    return v.astype(np.float32), m.faces.numpy().astype(np.int32)


def remesh_anny(verts: np.ndarray, faces: np.ndarray, jitter: float = 0.35, seed: int = 0):
    """A different triangulation of the same surface -> (verts (N, 3), faces (M, 3), anny_face (N,),
    anny_bary (N, 3)) with ``verts == embed of anny_face/anny_bary on the input``."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    mid = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    nv = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
    nf = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1), np.stack([m20, m12, c], 1),
                         np.stack([m01, m12, m20], 1)])
    # slide every vertex along the surface: a random tangent step of `jitter` x its mean edge length
    rng = np.random.default_rng(seed)
    e = np.concatenate([nf[:, [0, 1]], nf[:, [1, 2]], nf[:, [2, 0]]])
    el = np.linalg.norm(nv[e[:, 0]] - nv[e[:, 1]], axis=1)
    mean_len = np.bincount(e[:, 0], el, len(nv)) / np.maximum(np.bincount(e[:, 0], minlength=len(nv)), 1)
    step = rng.normal(size=nv.shape)
    step *= (jitter * mean_len / np.maximum(np.linalg.norm(step, axis=1), 1e-12))[:, None]
    q = SurfaceQuery(v, f)
    fi, bary, x, _ = q.closest(nv + step - (step * _vn(nv, nf)).sum(1, keepdims=True) * _vn(nv, nf))
    return x.astype(np.float32), nf.astype(np.int32), fi.astype(np.int32), bary.astype(np.float32)


def _vn(v, f):
    from models.adapt import vertex_normals

    return vertex_normals(v, f)


def pose_embedded(anny_posed: np.ndarray, anny_faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Posed Anny bodies (B, Va, 3) -> the embedded mesh's vertices (B, N, 3)."""
    tri = anny_posed[:, anny_faces[face]]  # (B, N, 3, 3)
    return np.einsum("nk,bnkd->bnd", bary, tri).astype(np.float32)


def to_frame(x: np.ndarray, up: str = "z", units: str = "m") -> np.ndarray:
    """Anny-frame points (metres) -> a source frame (the inverse of what an adapter undoes)."""
    R = UP_ROTATIONS[up]
    return ((np.asarray(x, np.float64) @ R) / UNITS[units]).astype(np.float32)
