"""Decode the shape decoder at the mesh's vertices and interpolate over each triangle, where that is exact enough.

The shape decoder is an MLP evaluated at every served body point. Its inputs are barycentric
interpolations of per-vertex features (pose code, rest position, local code), plus the rest face's
normal. The floor dress decodes 17,214 points, which lie on 4,556 faces with only 2,637 corner
vertices. Decoded at those vertices, the outputs can be interpolated barycentrically over each face
at about a sixth of the MLP work.

The interpolation is only a first-order fit of the MLP over one face, and it is wrong where the
decoded field bends inside a face (a wrinkle, the cloth bridging the legs). Each frame therefore
tests every face on its own decoded corners. A face is **rough** when a corner's offset lies more
than ``spread`` from the corners' mean, or when a corner's normal is farther than ``normal_cos``
from their mean direction. The points on rough faces are decoded exactly, in a second call. The
rest are interpolated, their normals corrected for the rest-face normal the decoder reads
(:class:`VertexPlan`).

The exact per-point decoder is the reference. ``tests/test_vertex_decode.py`` compares the two
through the engine.

The decoder graph reads the vertices through pseudo body points that ``export.rewrite`` appends to
its point tables (:func:`drape.graph_rewrite.vertex_points`):

- Row ``P + v`` is vertex ``v``, given as one corner (barycentric one-hot) of one incident face:
  the face whose rest normal is nearest the vertex's area-weighted normal (:func:`vertex_faces`).
- The graph then computes the same posed point, vtransf, codes and rest position as at the vertex.
  Only the rest-normal input is that of one face, not of whichever face a point lies on.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from drape.template import face_normals, vertex_normals


@dataclass(frozen=True)
class VertexRule:
    """When a face's points are interpolated from its decoded corners rather than decoded.

    A face is interpolated unless a corner's (world-frame) offset lies more than ``spread`` metres
    from the corners' mean offset, or a corner's unit normal has a cosine below ``normal_cos``
    against the corners' mean direction.  ``spread`` 0 decodes every point (the exact decoder, in
    two calls); ``inf`` and ``normal_cos`` -1 interpolate every face."""

    spread: float = 0.008
    normal_cos: float = -1.0

    def __post_init__(self):
        if not self.spread >= 0:
            raise ValueError(f"vertex decode spread must be >= 0 metres, got {self.spread!r}")
        if not -1.0 <= self.normal_cos <= 1.0:
            raise ValueError(f"vertex decode normal_cos must be in [-1, 1], got {self.normal_cos!r}")


#: the service's rule (None: every served point decoded), chosen on the 276 held-out frames of
#: docs/PERFORMANCE.md (round 16): CD unchanged, NML +0.5 %, a quarter of the decoder's rows (no normal test)
DEFAULT_RULE: VertexRule | None = VertexRule()


def parse_rule(text: str | None) -> VertexRule | None:
    """``"SPREAD,COS"`` (metres, cosine), ``"SPREAD"`` (no normal test), ``"off"`` -> a rule or None;
    None -> :data:`DEFAULT_RULE`."""
    if text is None:
        return DEFAULT_RULE
    t = str(text).strip().lower()
    if t in ("off", "none", "exact", ""):
        return None
    parts = t.split(",")
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        vals = []
    if len(vals) not in (1, 2):
        raise ValueError(f"vertex decode must be 'off', 'SPREAD' or 'SPREAD,COS' (metres, cosine), got {text!r}")
    return VertexRule(vals[0], vals[1] if len(vals) == 2 else -1.0)


def vertex_faces(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per vertex, one incident face and the vertex's corner in it: the face whose unit normal is
    nearest (largest cosine) the vertex's area-weighted normal.  verts (V, 3), faces (F, 3) ->
    (vertex_face (V,) int64, vertex_corner (V,) int64); a vertex on no face gets face 0, corner 0
    (never read: no body point lies on its faces)."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    V = len(verts)
    vn = vertex_normals(verts, faces)
    fu = face_normals(verts, faces)
    vid = faces.T.reshape(-1)  # (3F,) the vertex at corner k of face f, k-major
    fid = np.tile(np.arange(len(faces)), 3)
    cid = np.repeat(np.arange(3), len(faces))
    cos = (fu[fid] * vn[vid]).sum(1)
    order = np.lexsort((-cos, vid))  # per vertex, its best face first
    first = order[np.r_[True, vid[order][1:] != vid[order][:-1]]]
    vface = np.zeros(V, np.int64)
    vcorner = np.zeros(V, np.int64)
    vface[vid[first]], vcorner[vid[first]] = fid[first], cid[first]
    return vface, vcorner


def vertex_tables(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The V rows :func:`drape.graph_rewrite.vertex_points` appends to the decoder's point tables:
    (tri (V, 3) int64: each vertex's face, bary (V, 3) float32: one-hot at its corner)."""
    vface, vcorner = vertex_faces(verts, faces)
    bary = np.zeros((len(vface), 3), np.float32)
    bary[np.arange(len(vface)), vcorner] = 1.0
    return np.asarray(faces, np.int64)[vface], bary


def vertex_digest(vface: np.ndarray, vcorner: np.ndarray) -> str:
    """A digest of :func:`vertex_faces`' answer: the manifest records the one the decoder's vertex
    rows were made with, and the engine decodes at the vertices only where its own agrees."""
    import hashlib

    return hashlib.sha256(np.stack([vface, vcorner]).astype("<i8").tobytes()).hexdigest()[:16]


def sample_key(a: np.ndarray, samples: int = 16) -> tuple:
    """A cache key from ``a``'s shape, dtype and ``samples`` of its rows spread evenly: cheap to make
    every frame (an array of the same key may still differ elsewhere, so a cache confirms a hit by
    comparing the whole array, ``np.array_equal``)."""
    a = np.asarray(a)
    n = len(a)
    rows = np.linspace(0, n - 1, min(samples, n)).astype(np.int64) if n else np.zeros(0, np.int64)
    return a.shape, a.dtype.str, np.ascontiguousarray(a[rows]).tobytes()


class ArrayCache:
    """A bounded least-recently-used cache whose keys are arrays, made per frame by its callers: an
    entry is found by :func:`sample_key` and confirmed by comparing the whole array (a cached copy),
    so two arrays that share the sample stay apart (the newer replaces the older).  Thread-safe;
    ``make`` runs outside the lock (two threads may both make a missing entry, the same)."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self._items: OrderedDict = OrderedDict()  # sample_key -> (the array, its value)
        self._lock = threading.Lock()

    def get(self, a: np.ndarray, make):
        """The value cached for ``a``, else ``make()`` (cached)."""
        key = sample_key(a)
        with self._lock:
            hit = self._items.get(key)
            if hit is not None and np.array_equal(hit[0], a):
                self._items.move_to_end(key)
                return hit[1]
        value = make()
        kept = np.array(a, copy=True)
        kept.setflags(write=False)
        with self._lock:
            self._items[key] = (kept, value)
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._items)


class VertexPlan:
    """The interpolation of the body points ``idx`` (Q,) from the vertices under them.

    Attributes:
        idx: (Q,) int64 body points.
        verts: (Qv,) int64 the distinct corner vertices of their faces (the rows to decode).
        corner: (Q, 3) int64 each point's corners as rows of ``verts``.
        weight: (Q, 3) float32 each point's barycentric weights.
        face_of: (Q,) int64 each point's face as a row of ``faces``.
        faces: (Fq, 3) int64 the distinct faces' vertex ids; ``face_corner`` the same as rows of ``verts``.
        vert_faces: (Qv, 3) int64 the vertex ids of the face each of ``verts`` is decoded on
            (:func:`vertex_faces`).

    The decoder's normal follows the rest-face normal it is given nearly one to one.  A vertex is
    decoded with one face's normal, so the blend of the corner normals leans towards those faces.
    :meth:`interpolate` adds back the difference: the point's own rest-face normal minus the blend of
    its corners' decoding faces' normals, rotated by the blended ``vtransf``.  On the default bundle
    that takes the blended normals from ~4.2 to ~1.0 degrees off the exact decoder's.
    """

    def __init__(self, faces: np.ndarray, point_face: np.ndarray, point_bary: np.ndarray, idx: np.ndarray,
                 vertex_face: np.ndarray):
        faces = np.asarray(faces, np.int64)
        self.idx = np.asarray(idx, np.int64)
        pf = np.asarray(point_face, np.int64)[self.idx]
        ufaces, self.face_of = np.unique(pf, return_inverse=True)
        self.faces = faces[ufaces]  # (Fq, 3) vertex ids
        self.verts, inv = np.unique(self.faces, return_inverse=True)
        self.face_corner = inv.reshape(self.faces.shape)
        self.corner = self.face_corner[self.face_of]
        self.weight = np.asarray(point_bary, np.float32)[self.idx]
        self.vert_faces = faces[np.asarray(vertex_face, np.int64)[self.verts]]
        for a in (self.idx, self.verts, self.face_corner, self.corner, self.weight, self.face_of, self.faces,
                  self.vert_faces):
            a.setflags(write=False)
        self._blend = None  # the (Q, Qv) sparse blend, made on first use
        self._spread = None  # the (3 Fq, Qv) corner-minus-mean matrix of rough()
        self._deltas = ArrayCache(8)  # rest body -> rest_delta

    def __len__(self) -> int:
        return len(self.idx)

    def rough_reference(self, points: np.ndarray, posed: np.ndarray, rule: VertexRule) -> np.ndarray:
        """:meth:`rough` (its offset test) one face at a time."""
        out = np.zeros((len(points), len(self.idx)), bool)
        for b in range(len(points)):
            off = points[b] - posed[b][self.verts]
            bad = np.array([np.linalg.norm(off[c] - off[c].mean(0), axis=1).max() > rule.spread
                            for c in self.face_corner])
            out[b] = bad[self.face_of]
        return out

    def rough(self, points: np.ndarray, normals: np.ndarray, posed: np.ndarray, rule: VertexRule) -> np.ndarray:
        """(B, Q) bool: each sample's points on rough faces (:class:`VertexRule`).

        points, normals: (B, Qv, 3) float32 the decoder's outputs at ``verts``; posed: (B, V, 3) the
        posed vertices (offset = point - posed vertex)."""
        D = self._spread_matrix()
        Fq = len(self.face_corner)
        out = np.zeros((len(points), len(self.idx)), bool)
        s2 = np.float32(rule.spread) ** 2
        for b in range(len(points)):
            dev = D @ (points[b] - posed[b][self.verts])  # (3 Fq, 3): each corner's offset minus its face's mean
            bad = (_sq(dev) > s2).reshape(3, Fq).any(0)
            if rule.normal_cos > -1.0:
                fc = [self.face_corner[:, k] for k in range(3)]
                n = [normals[b][c] for c in fc]
                mn = n[0] + n[1] + n[2]
                mn /= np.sqrt(np.maximum(_sq(mn), 1e-24))[:, None]
                for nk in n:
                    bad |= _dot(nk, mn) < rule.normal_cos
            out[b] = bad[self.face_of]
        return out

    def _spread_matrix(self):
        """(3 Fq, Qv) sparse: row k * Fq + f is corner k of face f minus the mean of its three corners."""
        if self._spread is None:  # a race makes it twice, the same
            from scipy.sparse import csr_matrix

            Fq, Qv = len(self.face_corner), len(self.verts)
            cols = np.concatenate([np.stack([self.face_corner[:, k], *(self.face_corner[:, j] for j in range(3))], 1)
                                   for k in range(3)])  # (3 Fq, 4): the corner, then the three
            vals = np.tile(np.float32([1.0, -1 / 3, -1 / 3, -1 / 3]), (3 * Fq, 1))
            self._spread = csr_matrix((vals.ravel(), cols.ravel(), np.arange(0, 12 * Fq + 1, 4)), shape=(3 * Fq, Qv))
            self._spread.sum_duplicates()
        return self._spread

    def _blend_matrix(self):
        if self._blend is None:  # a race makes it twice, the same
            from scipy.sparse import csr_matrix

            Q, Qv = len(self.idx), len(self.verts)
            self._blend = csr_matrix((self.weight.ravel(), self.corner.ravel(), np.arange(0, 3 * Q + 1, 3)),
                                     shape=(Q, Qv))
        return self._blend

    def interpolate(self, points: np.ndarray, normals: np.ndarray, cano: np.ndarray,
                    vtransf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The decoder's outputs at ``verts`` (B, Qv, 3) each -> (points, unit normals) (B, Q, 3).

        Points: the barycentric blend of each point's corners (a point's posed surface position is
        the same blend of the posed corners, so blending the decoded points blends the offsets).
        Normals: the blend, corrected for the rest-face normals (the class docstring); ``cano``
        (B, V, 3) the rest vertices and ``vtransf`` (B, V, 3, 3) the rotations the decoder read.
        One sparse (Q, Qv) product per sample; the normals' arithmetic then runs on one contiguous
        (Q,) row per channel (the same element-wise operations in the same order as on (Q, 3)
        columns, so the same bits, at a sixth of the time); :meth:`interpolate_reference` is the
        plain form."""
        W = self._blend_matrix()
        out_p = np.empty((len(points), len(self.idx), 3), np.float32)
        out_n = np.empty_like(out_p)
        for b in range(len(points)):
            d = self._rest_delta_channels(cano[b])  # (3, Q)
            vt = vtransf[b][self.verts].reshape(-1, 9)
            y = W @ np.concatenate([points[b], normals[b], vt], axis=1)  # (Q, 15)
            out_p[b] = y[:, :3]
            c = np.ascontiguousarray(y[:, 3:].T)  # (12, Q): the blended normal, then the blended vtransf
            n = c[:3]
            for i in range(3):  # + vtransf @ d, row i: T_i0 d_0 + T_i1 d_1 + T_i2 d_2
                n[i] += c[3 + 3 * i] * d[0] + c[4 + 3 * i] * d[1] + c[5 + 3 * i] * d[2]
            n /= np.sqrt(np.maximum(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], np.float32(1e-24)))
            out_n[b] = n.T
        return out_p, out_n

    def rest_delta(self, cano: np.ndarray) -> np.ndarray:
        """(Q, 3) float32: each point's rest-face unit normal minus the blend of its corners'
        decoding-face normals, on the rest body ``cano`` (V, 3); the last few bodies are cached
        (found by a sample of the body's values, confirmed by comparing all of them: ~0.03 ms where
        hashing the body took 0.42)."""
        return self._rest_deltas(cano)[0]

    def _rest_delta_channels(self, cano: np.ndarray) -> np.ndarray:
        """:meth:`rest_delta` as (3, Q) contiguous rows, one per channel (cached with it)."""
        return self._rest_deltas(cano)[1]

    def _rest_deltas(self, cano: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cano = np.asarray(cano, np.float32)

        def make():
            own = face_normals(cano, self.faces)[self.face_of]
            dec = face_normals(cano, self.vert_faces)
            d = (own - self._blend_matrix() @ dec).astype(np.float32)
            dc = np.ascontiguousarray(d.T)
            for a in (d, dc):
                a.setflags(write=False)
            return d, dc
        return self._deltas.get(cano, make)

    def interpolate_reference(self, points: np.ndarray, normals: np.ndarray, cano: np.ndarray,
                              vtransf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`interpolate` as plain weighted sums of gathered corners."""
        w = self.weight[None, :, :, None]
        p = (points[:, self.corner] * w).sum(2)
        n = (normals[:, self.corner] * w).sum(2)
        own = face_normals(cano, self.faces)[:, self.face_of]
        dec = face_normals(cano, self.vert_faces)
        d = own - (dec[:, self.corner] * w).sum(2)
        T = (vtransf[:, self.verts][:, self.corner] * w[..., None]).sum(2)  # (B, Q, 3, 3)
        n = n + np.einsum("bqij,bqj->bqi", T, d)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        return p.astype(np.float32), n.astype(np.float32)


def _sq(a: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N,) squared norms (three element-wise products: faster than a reduction over 3)."""
    return a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1] + a[:, 2] * a[:, 2]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
