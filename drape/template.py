"""Body templates: the fixed mesh, part labels, body-point samples and skinning data.

numpy only: training (`models/`) and serving (`service/`) both import this module, so it must not
import torch.  A template is saved as one ``.npz`` (no pickle) with a format version.

Conventions
-----------
* ``verts`` are the CANONICAL (rest-pose) vertices of the template's default body, metres.
* Body points are fixed (face id, barycentric) samples, uniform by area, drawn once per template.
* Part labels use :data:`PART_NAMES`; the body's left is the ``+x`` side on the Anny template.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1

PART_NAMES: tuple[str, ...] = (
    "head",
    "left_hand",
    "right_hand",
    "left_foot",
    "right_foot",
    "torso",
    "left_arm",
    "right_arm",
    "left_upper_leg",
    "right_upper_leg",
    "left_lower_leg",
    "right_lower_leg",
)
PART = {name: i for i, name in enumerate(PART_NAMES)}
#: parts that are never clothed (region 0 of a cut map)
UNCLOTHED_PARTS: tuple[str, ...] = ("head", "left_hand", "right_hand", "left_foot", "right_foot")
#: the four leg parts the free-form generator is conditioned on, in the reference code's order
LEG_PARTS: tuple[str, ...] = ("left_upper_leg", "left_lower_leg", "right_upper_leg", "right_lower_leg")


def mirror_part_ids() -> np.ndarray:
    """(len(PART_NAMES),) int: part id -> part id of its left/right mirror (itself if central)."""
    out = np.arange(len(PART_NAMES))
    for i, name in enumerate(PART_NAMES):
        if name.startswith("left_"):
            out[i] = PART["right_" + name[5:]]
        elif name.startswith("right_"):
            out[i] = PART["left_" + name[6:]]
    return out


AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


@dataclass
class BodyTemplate:
    """A body template.  Shapes: V vertices, F faces, P body points, J bones, K skin influences.

    Attributes:
        template_id: e.g. ``"anny-default"`` or ``"smplx"``.
        verts: (V, 3) float32 canonical vertices, metres.
        faces: (F, 3) int32 triangle indices.
        face_parts: (F,) uint8 part id per face (:data:`PART_NAMES`).
        vert_parts: (V,) uint8 part id per vertex.
        point_face: (P,) int32 face id of each body point.
        point_bary: (P, 3) float32 barycentric coordinates of each body point.
        up_axis, front_axis: keys of :data:`AXES` (Anny: ``+z`` up, ``-y`` front).
        mirror_vertex: (V,) int32 index of the vertex mirrored across x = 0 (for flip augmentation).
        skin_idx: (V, K) int32 bone indices, or empty (0, 0) if the template has no skinning.
        skin_w: (V, K) float32 skinning weights (rows sum to 1).
        bone_names: (J,) bone labels; bone_parents: (J,) int32 parent index (-1 for the root).
        rest_bone_poses: (J, 4, 4) float32 world rest transforms of the bones.
        root_vertices: (R,) int32 vertices whose mean is the body's root (normalisation).
        left_hip_vertices, right_hip_vertices: (H,) int32 vertices defining the yaw (normalisation).
    """

    template_id: str
    verts: np.ndarray
    faces: np.ndarray
    face_parts: np.ndarray
    vert_parts: np.ndarray
    point_face: np.ndarray
    point_bary: np.ndarray
    up_axis: str = "+z"
    front_axis: str = "-y"
    mirror_vertex: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    skin_idx: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int32))
    skin_w: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    bone_names: np.ndarray = field(default_factory=lambda: np.zeros(0, "<U32"))
    bone_parents: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    rest_bone_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4), np.float32))
    root_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    left_hip_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    right_hip_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))

    # ------------------------------------------------------------------ derived
    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.point_face.shape[0])

    @property
    def has_skinning(self) -> bool:
        return self.skin_idx.size > 0

    @property
    def point_parts(self) -> np.ndarray:
        """(P,) uint8 part id of each body point (that of its face)."""
        return self.face_parts[self.point_face]

    @property
    def up(self) -> np.ndarray:
        return np.asarray(AXES[self.up_axis], np.float32)

    @property
    def front(self) -> np.ndarray:
        return np.asarray(AXES[self.front_axis], np.float32)

    def part_mask(self, names, *, points: bool = False) -> np.ndarray:
        """Boolean mask over vertices (or body points) whose part is one of ``names``."""
        ids = [PART[n] for n in names]
        labels = self.point_parts if points else self.vert_parts
        return np.isin(labels, ids)

    def points_on(self, verts: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """Body points evaluated on a mesh with this topology.

        Args:
            verts: (..., V, 3) vertices (any pose or shape); ids: (M,) body points to evaluate
                (default: all P).
        Returns:
            (..., P, 3) points (or (..., M, 3)), same dtype.
        """
        if ids is None:
            return barycentric_interpolate(verts, self.faces, self.point_face, self.point_bary)
        return barycentric_interpolate(verts, self.faces, self.point_face[ids], self.point_bary[ids])

    def normals_on(self, verts: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """Unit face normals of a mesh with this topology at body points (each point's own face):
        what the scans' body points carry (models/synth.make_scan).

        Args:
            verts: (..., V, 3) vertices; ids: (M,) body points (default: all P).
        Returns:
            (..., P, 3) (or (..., M, 3)) unit normals, same dtype.
        """
        f = self.point_face if ids is None else self.point_face[ids]
        return face_normals(verts, self.faces[f]).astype(verts.dtype, copy=False)

    def surface_on(self, verts: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`points_on` and :meth:`normals_on` at the body points ``ids`` in one pass (the
        service's per-frame path): the corners are gathered once per coordinate (structure of
        arrays, contiguous rows), the cross product written out.  Equal to the two (tested).

        Args:
            verts: (B, V, 3) float32 vertices; ids: (M,) int body points.
        Returns:
            points (B, M, 3), unit normals (B, M, 3), float32.
        """
        return self.surface_at(verts, *self.surface_tables(ids))

    def surface_tables(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) int corner vertices and (M, 3) float32 barycentric weights of the body points ``ids``:
        what :meth:`surface_at` reads (a caller serving the same points every frame keeps them)."""
        return self.faces[self.point_face[ids]], self.point_bary[ids].astype(np.float32, copy=False)

    def surface_at(self, verts: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`surface_on` from :meth:`surface_tables`: points and unit face normals (B, M, 3)."""
        B, M = verts.shape[0], len(tri)
        pts = np.empty((B, M, 3), np.float32)
        nrm = np.empty((B, M, 3), np.float32)
        for b in range(B):
            vt = np.ascontiguousarray(verts[b].T, dtype=np.float32)  # (3, V)
            a, p, c = vt[:, tri[:, 0]], vt[:, tri[:, 1]], vt[:, tri[:, 2]]  # (3, M) each
            pts[b] = (a * bary[:, 0] + p * bary[:, 1] + c * bary[:, 2]).T
            u, v = p - a, c - a
            n = np.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])
            n /= np.maximum(np.sqrt((n * n).sum(0)), 1e-12)
            nrm[b] = n.T
        return pts, nrm

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise ValueError naming the first field whose shape or range is wrong."""
        V, F, P = self.num_verts, self.num_faces, self.num_points
        _expect(self.verts, (V, 3), np.float32, "verts")
        _expect(self.faces, (F, 3), np.int32, "faces")
        _expect(self.face_parts, (F,), np.uint8, "face_parts")
        _expect(self.vert_parts, (V,), np.uint8, "vert_parts")
        _expect(self.point_face, (P,), np.int32, "point_face")
        _expect(self.point_bary, (P, 3), np.float32, "point_bary")
        if self.faces.min() < 0 or self.faces.max() >= V:
            raise ValueError(f"faces must index 0..{V - 1}, got range {self.faces.min()}..{self.faces.max()}")
        if self.point_face.min() < 0 or self.point_face.max() >= F:
            raise ValueError(f"point_face must index 0..{F - 1}")
        for a in (self.up_axis, self.front_axis):
            if a not in AXES:
                raise ValueError(f"axis must be one of {sorted(AXES)}, got {a!r}")
        if self.mirror_vertex.size:
            _expect(self.mirror_vertex, (V,), np.int32, "mirror_vertex")
        if self.has_skinning:
            K = self.skin_idx.shape[1]
            J = len(self.bone_names)
            _expect(self.skin_idx, (V, K), np.int32, "skin_idx")
            _expect(self.skin_w, (V, K), np.float32, "skin_w")
            _expect(self.bone_parents, (J,), np.int32, "bone_parents")
            _expect(self.rest_bone_poses, (J, 4, 4), np.float32, "rest_bone_poses")

    # ------------------------------------------------------------------ io
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
        np.savez_compressed(path, format_version=np.int32(FORMAT_VERSION), **arrays)
        return path

    @classmethod
    def load(cls, path) -> "BodyTemplate":
        """From a template .npz: a path, or a binary file object (bytes already verified)."""
        path = path if hasattr(path, "read") else Path(path)
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"]) if "format_version" in z else -1
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: template format_version must be {FORMAT_VERSION}, got {version}")
            kwargs = {}
            for f in dataclasses.fields(cls):
                if f.name in z:
                    v = z[f.name]
                    kwargs[f.name] = str(v) if v.dtype.kind == "U" and v.ndim == 0 else v
        tpl = cls(**kwargs)
        tpl.validate()
        return tpl


def _expect(a: np.ndarray, shape: tuple, dtype, name: str) -> None:
    if a.shape != shape or a.dtype != np.dtype(dtype):
        raise ValueError(f"{name} must be {shape} {np.dtype(dtype)}, got {a.shape} {a.dtype}")


# ---------------------------------------------------------------------- geometry helpers
def barycentric_interpolate(values: np.ndarray, faces: np.ndarray, face_id: np.ndarray,
                            bary: np.ndarray, vertex_axis: int = -2) -> np.ndarray:
    """Interpolate per-vertex values at (face, barycentric) samples.

    Args:
        values: per-vertex values with the vertex axis at ``vertex_axis``: (..., V, C) positions or
            codes (axis -2), or (..., V, 3, 3) frames (axis -3).
        faces: (F, 3) int; face_id: (P,) int; bary: (P, 3) float.
    Returns:
        values with the V axis replaced by P.
    """
    ax = vertex_axis % values.ndim
    tri = faces[face_id]  # (P, 3)
    corners = np.take(values, tri, axis=ax)  # (..., P, 3, C...)
    w = bary.astype(values.dtype, copy=False).reshape(bary.shape + (1,) * (values.ndim - ax - 1))
    return (corners * w).sum(axis=ax + 1)


def face_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(..., F, 3) unit face normals of (..., V, 3) vertices (right-hand rule)."""
    a, b, c = (verts[..., faces[:, k], :] for k in range(3))
    n = np.cross(b - a, c - a)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of one mesh (V, 3)."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)  # area weighted
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return (vn / np.maximum(np.linalg.norm(vn, axis=-1, keepdims=True), 1e-12)).astype(verts.dtype)


def sample_surface_points(verts: np.ndarray, faces: np.ndarray, count: int, seed: int = 0,
                          face_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``count`` samples uniformly by area (deterministic for a seed).

    Args:
        verts: (V, 3); faces: (F, 3); face_mask: optional (F,) bool, faces allowed.
    Returns:
        face_id (count,) int32 and bary (count, 3) float32.
    """
    a, b, c = (verts[faces[:, k]].astype(np.float64) for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if face_mask is not None:
        area = np.where(face_mask, area, 0.0)
    if area.sum() <= 0:
        raise ValueError("cannot sample points: the selected faces have zero area")
    rng = np.random.default_rng(seed)
    face_id = rng.choice(len(faces), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    bary = np.stack([1 - u - v, u, v], axis=1)
    order = np.lexsort((bary[:, 0], face_id))  # stable, cache-friendly order
    return face_id[order].astype(np.int32), bary[order].astype(np.float32)


def mirror_map(verts: np.ndarray, axis: int = 0) -> tuple[np.ndarray, float]:
    """Index of the vertex nearest to each vertex mirrored across ``axis = 0``.

    Returns:
        (V,) int32 map and the max mirror distance (metres, a symmetry check).
    """
    from scipy.spatial import cKDTree

    m = verts.copy()
    m[:, axis] *= -1
    dist, idx = cKDTree(verts).query(m)
    return idx.astype(np.int32), float(dist.max())
