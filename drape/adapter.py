"""Adapters: bodies of another topology (SOMA, SMPL-X, a fitted scan) onto the Anny template.

An adapter is made offline by ``drape adapt`` (``models/adapt.py``: fit Anny's phenotype and pose to
the source's rest mesh, refine non-rigidly, project) and is a small ``.npz`` of plain arrays (no
pickle).  Per frame, numpy only (this module is what the service runs):

* :meth:`Adapter.to_anny` -- posed source vertices (source world frame, axes and units) -> posed
  Anny vertices (Anny axes, metres): each Anny vertex is a point on a source triangle
  (barycentric coordinates) plus an offset along that triangle's unit normal;
* :meth:`Adapter.to_source` -- the reverse (Anny-topology vertices -> source vertices), the same
  rule on Anny triangles;
* :meth:`Adapter.points_to_source` / :meth:`Adapter.dirs_to_source` -- the clothed answer back
  into the source's frame.

Axes and units: ``rotation`` (3, 3) takes source axes to Anny's (+z up, -y front, +x the body's
left) and ``scale`` source units to metres: ``x_anny = scale * rotation @ x_source``.

Size: ``body_scale`` is the global scale the fit found (the source body ~ ``body_scale`` x an Anny
body; 1.0 for a source of Anny's size).  The mapping needs no per-frame step for it: the Anny
vertices are embedded on the source's own surface, so they come out at the source's size, and
``canonical`` (the fitted rest body) is stored already multiplied by it.

Folder (``adapters/`` in a bundle, or ``DRAPE_ADAPTERS``): ``NAME.npz`` files and ``adapters.json``
(``{"format_version": 1, "adapters": {NAME: {"file", "sha256", "template_id", "num_verts"}}}``);
:func:`load_adapters` verifies every checksum and that each adapter was made for the bundle's
template (its id and the sha256 of its faces).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .frames import polar_rotation

ADAPTER_FORMAT = 1
INDEX_FILE = "adapters.json"
#: the skinning correction's arrays (optional; all present when the header's skin_iters > 0)
SKIN_ARRAYS = ("skin_support", "skin_out", "skin_alpha", "skin_weights", "skin_rest", "skin_basis", "skin_prior")

#: source up axis -> rotation taking it to Anny's axes (front: -y for z-up sources, +z for y-up ones)
UP_ROTATIONS = {
    "z": np.eye(3, dtype=np.float64),
    # y-up, +z front, +x left (SMPL/SMPL-X, glTF): x -> x, y -> z, z -> -y
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class AdapterError(ValueError):
    """An adapter file or folder that cannot be used (the message says what was expected)."""


def faces_sha256(faces: np.ndarray) -> str:
    """sha256 of a template's faces as int32 (what an adapter records of the template it fits)."""
    return hashlib.sha256(np.ascontiguousarray(faces, np.int32).tobytes()).hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _unit_normals(tri: np.ndarray) -> np.ndarray:
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def skin_fit(y: np.ndarray, w: np.ndarray, rest0: np.ndarray, basis: np.ndarray, prior: np.ndarray, iters: int):
    """Anny's linear-blend skinning fitted to posed support vertices: rigid bone transforms and a rest
    shape ``rest0 + sum_k c_k basis_k`` (a PCA of Anny's phenotypes, registered offline), alternating
    (affine least squares -> nearest rotations -> translations -> shape coefficients).

    y (Ns, 3) posed support vertices; w (N, B) skinning weights of the support rows then the output
    rows (rows sum to 1); rest0 (N, 3), basis (K, N, 3) over the same rows; prior (K,) ridge.
    Returns the posed output rows (N - Ns, 3) by Anny's skinning.  Every per-vertex product is one
    einsum or BLAS call (no (K, Ns, 3, 3) temporaries): ~0.15 ms an alternation at Ns = 192."""
    Ns, nb, K = len(y), w.shape[1], len(prior)
    ws, r0, bs = w[:Ns], rest0[:Ns], basis[:, :Ns]
    T = np.linalg.solve(ws.T @ ws + 1e-9 * np.eye(nb), ws.T)  # (B, Ns): translations from residuals
    bs2 = bs.reshape(K, 3 * Ns)
    c = np.zeros(K)
    eye = 1e-9 * np.eye(4 * nb)
    ridge = np.diag(prior)
    h = np.ones((Ns, 4))  # homogeneous rest shape
    for _ in range(iters):
        h[:, :3] = r0 + (c @ bs2).reshape(Ns, 3)
        D = (ws[:, :, None] * h[:, None, :]).reshape(Ns, 4 * nb)
        A = np.linalg.solve(D.T @ D + eye, D.T @ y).reshape(nb, 4, 3)
        R = polar_rotation(A[:, :3, :].transpose(0, 2, 1))
        M = (ws @ R.reshape(nb, 9)).reshape(Ns, 3, 3)  # blended rotations per vertex
        t = T @ (y - np.einsum("nij,nj->ni", M, h[:, :3]))
        res = y - ws @ t - np.einsum("nij,nj->ni", M, r0)
        J = np.einsum("nij,knj->nik", M, bs).reshape(3 * Ns, K)  # d res / d c
        c = np.linalg.solve(J.T @ J + ridge, J.T @ res.reshape(-1))
    wo = w[Ns:]
    ro = rest0[Ns:] + np.tensordot(c, basis[:, Ns:], 1)
    Mo = (wo @ R.reshape(nb, 9)).reshape(-1, 3, 3)
    return np.einsum("nij,nj->ni", Mo, ro) + wo @ t


def skin_fit_reference(y, w, rest0, basis, prior, iters):
    """:func:`skin_fit` written plainly (loops over vertices and bones), for tests."""
    Ns, nb, K = len(y), w.shape[1], len(prior)
    c = np.zeros(K)
    for _ in range(iters):
        r = [rest0[i] + sum(c[k] * basis[k, i] for k in range(K)) for i in range(Ns)]
        rows = [np.concatenate([w[i, b] * np.append(r[i], 1.0) for b in range(nb)]) for i in range(Ns)]
        D = np.array(rows)
        A = np.linalg.lstsq(D, y, rcond=None)[0].reshape(nb, 4, 3)
        R = []
        for b in range(nb):
            U, _, Vt = np.linalg.svd(A[b, :3, :].T)
            if np.linalg.det(U @ Vt) < 0:
                U[:, 2] = -U[:, 2]
            R.append(U @ Vt)
        q = np.array([y[i] - sum(w[i, b] * R[b] @ r[i] for b in range(nb)) for i in range(Ns)])
        t = np.linalg.lstsq(w[:Ns], q, rcond=None)[0]
        Js, res = [], []
        for i in range(Ns):
            M = sum(w[i, b] * R[b] for b in range(nb))
            res.append(y[i] - w[i, :] @ t - M @ rest0[i])
            Js.append(np.stack([M @ basis[k, i] for k in range(K)], 1))
        J, res = np.concatenate(Js), np.concatenate(res)
        c = np.linalg.solve(J.T @ J + np.diag(prior), J.T @ res)
    out = []
    for i in range(Ns, len(w)):
        M = sum(w[i, b] * R[b] for b in range(nb))
        out.append(M @ (rest0[i] + sum(c[k] * basis[k, i] for k in range(K))) + w[i] @ t)
    return np.array(out)


def embed(verts: np.ndarray, corners: np.ndarray, bary: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Points at ``bary`` on triangles ``verts[corners]`` plus ``offset`` along their unit normals."""
    a, b, c = verts[corners[:, 0]], verts[corners[:, 1]], verts[corners[:, 2]]
    p = bary[:, 0:1] * a + bary[:, 1:2] * b + bary[:, 2:3] * c
    n = np.cross(b - a, c - a)
    n *= (offset / np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-12))[:, None]
    return p + n


@dataclass
class Adapter:
    """A registered body template (see the module doc).  Arrays are float32 / int32."""

    name: str
    template_id: str  # the Anny template it was made for
    template_faces_sha256: str
    template_num_verts: int
    source_faces: np.ndarray  # (Fs, 3) source triangles
    source_num_verts: int
    fwd_face: np.ndarray  # (Va,) source face of each Anny vertex
    fwd_bary: np.ndarray  # (Va, 3)
    fwd_offset: np.ndarray  # (Va,) metres along the source face's unit normal
    rev_face: np.ndarray  # (Vs,) Anny face of each source vertex
    rev_bary: np.ndarray  # (Vs, 3)
    rev_offset: np.ndarray  # (Vs,) metres along the Anny face's unit normal
    rotation: np.ndarray  # (3, 3) source axes -> Anny axes
    scale: float  # source units -> metres
    up: str  # source up axis (y | z)
    units: str  # source units (m | cm | mm)
    canonical: np.ndarray  # (Va, 3) the fitted Anny rest body x body_scale (Anny axes, metres)
    meta: dict = field(default_factory=dict)  # fit report (phenotype, residuals, ...)
    body_scale: float = 1.0  # the fitted global scale of the source body over an Anny body
    # skinning correction (optional; older files have none): Anny vertices `skin_out` are re-posed by
    # Anny's own skinning fitted per frame to the mapped vertices `skin_support` (see skin_fit)
    skin_support: np.ndarray | None = None  # (Ns,) Anny vertices the fit reads
    skin_out: np.ndarray | None = None  # (No,) Anny vertices it replaces
    skin_alpha: np.ndarray | None = None  # (No,) blend: 1 = Anny's skinning, 0 = the surface map
    skin_weights: np.ndarray | None = None  # (Ns + No, B) Anny's skinning weights over the B bones used
    skin_rest: np.ndarray | None = None  # (Ns + No, 3) mean rest shape (canonical + phenotype mean)
    skin_basis: np.ndarray | None = None  # (K, Ns + No, 3) phenotype PCA of the rest shape
    skin_prior: np.ndarray | None = None  # (K,) ridge on the PCA coefficients
    skin_iters: int = 0  # alternations per frame; 0 = no correction

    def __post_init__(self):
        self._fwd_corners = self.source_faces[self.fwd_face]
        self._R = np.asarray(self.rotation, np.float32)
        self._A = (self._R * np.float32(self.scale)).T  # row vectors: x_anny = x_src @ A

    @property
    def num_verts(self) -> int:
        return int(self.source_num_verts)

    # -------------------------------------------------------------- per frame
    def source_to_anny_frame(self, x: np.ndarray) -> np.ndarray:
        """Source points (axes, units) -> Anny axes and metres (no topology change)."""
        return np.asarray(x, np.float32) @ self._A

    def to_anny(self, source_verts: np.ndarray, skin: bool = True) -> np.ndarray:
        """(Vs, 3) source vertices (source frame) -> (Va, 3) float32 Anny vertices (Anny axes, metres);
        ``skin=False`` leaves out the skinning correction."""
        x = self.source_to_anny_frame(source_verts)
        v = embed(x, self._fwd_corners, self.fwd_bary, self.fwd_offset).astype(np.float32)
        return self.skin_correct(v) if skin and self.has_skin else v

    @property
    def has_skin(self) -> bool:
        return self.skin_iters > 0 and self.skin_out is not None and len(self.skin_out) > 0

    def skin_correct(self, v: np.ndarray, fit=None) -> np.ndarray:
        """Mapped Anny vertices -> the same with ``skin_out`` re-posed by Anny's skinning (blended by
        ``skin_alpha``); ``fit`` defaults to :func:`skin_fit`."""
        fit = fit or skin_fit
        p = fit(np.asarray(v, np.float64)[self.skin_support], self.skin_weights.astype(np.float64),
                self.skin_rest.astype(np.float64), self.skin_basis.astype(np.float64),
                self.skin_prior.astype(np.float64), int(self.skin_iters))
        out = np.array(v, np.float32, copy=True)
        a = self.skin_alpha[:, None]
        out[self.skin_out] = (1 - a) * out[self.skin_out] + a * p
        return out

    def to_source(self, anny_verts: np.ndarray, anny_faces: np.ndarray) -> np.ndarray:
        """(Va, 3) Anny-topology vertices (Anny frame) -> (Vs, 3) source vertices in the source frame."""
        p = embed(np.asarray(anny_verts, np.float32), anny_faces[self.rev_face], self.rev_bary, self.rev_offset)
        return self.points_to_source(p)

    def points_to_source(self, p: np.ndarray) -> np.ndarray:
        """Points in Anny axes and metres -> the source's axes and units."""
        return (np.asarray(p, np.float32) @ self._R / np.float32(self.scale)).astype(np.float32)

    def dirs_to_source(self, n: np.ndarray) -> np.ndarray:
        """Directions (normals) in Anny axes -> the source's axes (unit stays unit)."""
        return (np.asarray(n, np.float32) @ self._R).astype(np.float32)

    def rotations_to_anny(self, vtransf: np.ndarray) -> np.ndarray:
        """(Vs, 3, 3) per-source-vertex local -> world rotations -> (Va, 3, 3) in Anny axes: each Anny vertex
        takes the rotation of its source triangle's corner with the largest weight."""
        corner = self._fwd_corners[np.arange(len(self.fwd_face)), np.argmax(self.fwd_bary, 1)]
        R = self._R
        return np.einsum("ij,vjk,lk->vil", R, np.asarray(vtransf, np.float32)[corner], R).astype(np.float32)

    def describe(self) -> dict:
        return {"name": self.name, "num_verts": self.num_verts, "num_faces": int(len(self.source_faces)),
                "up": self.up, "units": self.units, "template_id": self.template_id,
                "front": "+z" if self.up == "y" else "-y"}

    # -------------------------------------------------------------- file
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        head = {"format_version": ADAPTER_FORMAT, "name": self.name, "template_id": self.template_id,
                "template_faces_sha256": self.template_faces_sha256, "template_num_verts": int(self.template_num_verts),
                "source_num_verts": int(self.source_num_verts), "scale": float(self.scale), "up": self.up,
                "units": self.units, "body_scale": float(self.body_scale), "meta": self.meta,
                "skin_iters": int(self.skin_iters if self.has_skin else 0)}
        skin = {k: np.asarray(getattr(self, k), np.int32 if k in ("skin_support", "skin_out") else np.float32)
                for k in SKIN_ARRAYS} if self.has_skin else {}
        with open(path, "wb") as f:
            np.savez_compressed(
                f, header=np.array(json.dumps(head)), source_faces=self.source_faces.astype(np.int32),
                fwd_face=self.fwd_face.astype(np.int32), fwd_bary=self.fwd_bary.astype(np.float32),
                fwd_offset=self.fwd_offset.astype(np.float32), rev_face=self.rev_face.astype(np.int32),
                rev_bary=self.rev_bary.astype(np.float32), rev_offset=self.rev_offset.astype(np.float32),
                rotation=np.asarray(self.rotation, np.float32), canonical=self.canonical.astype(np.float32), **skin)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Adapter":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise AdapterError(f"{path}: not an adapter .npz of plain arrays ({e})") from None
        need = ("header", "source_faces", "fwd_face", "fwd_bary", "fwd_offset", "rev_face", "rev_bary",
                "rev_offset", "rotation", "canonical")
        missing = [k for k in need if k not in a]
        if missing:
            raise AdapterError(f"{path}: adapter needs arrays {', '.join(need)}; missing {', '.join(missing)}")
        head = json.loads(str(a["header"]))
        if head.get("format_version") != ADAPTER_FORMAT:
            raise AdapterError(f"{path}: adapter format_version must be {ADAPTER_FORMAT}, got {head.get('format_version')}")
        ad = cls(name=head["name"], template_id=head["template_id"],
                 template_faces_sha256=head["template_faces_sha256"], template_num_verts=head["template_num_verts"],
                 source_faces=a["source_faces"].astype(np.int64), source_num_verts=head["source_num_verts"],
                 fwd_face=a["fwd_face"], fwd_bary=a["fwd_bary"], fwd_offset=a["fwd_offset"],
                 rev_face=a["rev_face"], rev_bary=a["rev_bary"], rev_offset=a["rev_offset"],
                 rotation=a["rotation"], scale=head["scale"], up=head["up"], units=head["units"],
                 canonical=a["canonical"], meta=head.get("meta", {}), body_scale=head.get("body_scale", 1.0))
        iters = int(head.get("skin_iters", 0))
        if iters > 0:
            miss = [k for k in SKIN_ARRAYS if k not in a]
            if miss:
                raise AdapterError(f"{path}: skin_iters {iters} needs arrays {', '.join(SKIN_ARRAYS)}; missing {', '.join(miss)}")
            for k in SKIN_ARRAYS:
                setattr(ad, k, a[k])
            ad.skin_iters = iters
        ad.check_shapes(str(path))
        return ad

    def check_shapes(self, where: str = "adapter") -> None:
        Va, Vs, Fs = self.template_num_verts, self.source_num_verts, len(self.source_faces)
        checks = [("source_faces", self.source_faces, (Fs, 3)), ("fwd_face", self.fwd_face, (Va,)),
                  ("fwd_bary", self.fwd_bary, (Va, 3)), ("fwd_offset", self.fwd_offset, (Va,)),
                  ("rev_face", self.rev_face, (Vs,)), ("rev_bary", self.rev_bary, (Vs, 3)),
                  ("rev_offset", self.rev_offset, (Vs,)), ("rotation", self.rotation, (3, 3)),
                  ("canonical", self.canonical, (Va, 3))]
        for name, arr, shape in checks:
            if tuple(arr.shape) != shape:
                raise AdapterError(f"{where}: {name} must be {shape}, got {tuple(arr.shape)}")
        if self.has_skin:
            Ns, No = len(self.skin_support), len(self.skin_out)
            nb = self.skin_weights.shape[1] if self.skin_weights.ndim == 2 else -1
            K = len(self.skin_prior)
            for name, arr, shape in [("skin_support", self.skin_support, (Ns,)), ("skin_out", self.skin_out, (No,)),
                                     ("skin_alpha", self.skin_alpha, (No,)), ("skin_weights", self.skin_weights, (Ns + No, nb)),
                                     ("skin_rest", self.skin_rest, (Ns + No, 3)), ("skin_basis", self.skin_basis, (K, Ns + No, 3)),
                                     ("skin_prior", self.skin_prior, (K,))]:
                if tuple(arr.shape) != shape:
                    raise AdapterError(f"{where}: {name} must be {shape}, got {tuple(arr.shape)}")
            for name, arr in (("skin_support", self.skin_support), ("skin_out", self.skin_out)):
                if arr.min(initial=0) < 0 or arr.max(initial=0) >= Va:
                    raise AdapterError(f"{where}: {name} must index the {Va} Anny vertices")
            if not np.allclose(self.skin_weights.sum(1), 1, atol=1e-3) or np.any(self.skin_alpha < 0) or np.any(self.skin_alpha > 1):
                raise AdapterError(f"{where}: skin_weights rows must sum to 1 and skin_alpha lie in [0, 1]")
        if Fs and (self.source_faces.min() < 0 or self.source_faces.max() >= Vs):
            raise AdapterError(f"{where}: source_faces must index 0..{Vs - 1}")
        if self.fwd_face.min(initial=0) < 0 or self.fwd_face.max(initial=0) >= Fs:
            raise AdapterError(f"{where}: fwd_face must index the {Fs} source faces")
        R = np.asarray(self.rotation, np.float64)
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise AdapterError(f"{where}: rotation must be a proper rotation (source axes -> Anny axes)")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise AdapterError(f"{where}: scale must be > 0 (source units -> metres), got {self.scale}")
        if not (np.isfinite(self.body_scale) and self.body_scale > 0):
            raise AdapterError(f"{where}: body_scale must be > 0 (the fitted size over Anny's), got {self.body_scale}")


# ------------------------------------------------------------------------------------ folders
def write_index_entry(folder: str | Path, adapter_path: str | Path, adapter: Adapter) -> Path:
    """Add (or replace) ``adapter_path``'s entry in ``folder/adapters.json`` with its sha256."""
    folder, adapter_path = Path(folder), Path(adapter_path)
    idx_path = folder / INDEX_FILE
    idx = json.loads(idx_path.read_text()) if idx_path.exists() else {"format_version": ADAPTER_FORMAT, "adapters": {}}
    idx["adapters"][adapter.name] = {"file": adapter_path.name, "sha256": file_sha256(adapter_path),
                                     "template_id": adapter.template_id, "num_verts": adapter.num_verts}
    idx_path.write_text(json.dumps(idx, indent=2, sort_keys=True) + "\n")
    return idx_path


def load_adapters(folder: str | Path, template_id: str, template_faces: np.ndarray) -> dict[str, Adapter]:
    """Every adapter of ``folder/adapters.json``, verified: sha256 of each file, made for this template
    (id, faces sha256, vertex count).  AdapterError naming the first problem."""
    folder = Path(folder)
    idx_path = folder / INDEX_FILE
    if not idx_path.is_file():
        raise AdapterError(f"{folder}: an adapters folder needs {INDEX_FILE} (written by drape adapt)")
    try:
        idx = json.loads(idx_path.read_text())
        entries = idx["adapters"]
    except (ValueError, KeyError, TypeError):
        raise AdapterError(f"{idx_path}: must be {{\"format_version\": 1, \"adapters\": {{name: {{file, sha256, ...}}}}}}") from None
    tsha = faces_sha256(template_faces)
    out: dict[str, Adapter] = {}
    for name, e in sorted(entries.items()):
        p = folder / e["file"]
        if not p.is_file():
            raise AdapterError(f"{idx_path}: adapter {name!r} names {e['file']}, which is missing")
        got = file_sha256(p)
        if got != e.get("sha256"):
            raise AdapterError(f"{p}: sha256 {got} does not match {INDEX_FILE} ({e.get('sha256')})")
        ad = Adapter.load(p)
        if ad.name != name:
            raise AdapterError(f"{p}: holds adapter {ad.name!r}, {INDEX_FILE} calls it {name!r}")
        if ad.template_id != template_id or ad.template_faces_sha256 != tsha:
            raise AdapterError(f"{p}: made for template {ad.template_id!r} (faces sha256 {ad.template_faces_sha256[:12]}), "
                               f"the bundle's is {template_id!r} ({tsha[:12]})")
        if ad.template_num_verts != len(ad.canonical):
            raise AdapterError(f"{p}: template_num_verts {ad.template_num_verts} != canonical rows {len(ad.canonical)}")
        out[name] = ad
    return out


class AdapterSet:
    """The adapters a service accepts besides its own template: by name and by vertex count."""

    def __init__(self, adapters: dict[str, Adapter] | None = None, template_id: str = "", template_verts: int = 0):
        self.adapters = dict(adapters or {})
        self.template_id, self.template_verts = template_id, int(template_verts)

    def __len__(self) -> int:
        return len(self.adapters)

    def accepted(self) -> str:
        """Every accepted vertex count, for error messages."""
        parts = [f"({self.template_verts}, 3) ({self.template_id})"]
        parts += [f"({a.num_verts}, 3) (template {n!r})" for n, a in self.adapters.items()]
        return " or ".join(parts)

    def counts(self, name: str | None = None) -> list[int]:
        """Vertex counts a body may have: of the named template (ValueError if unknown), else of any."""
        if name is not None:
            if name == self.template_id:
                return [self.template_verts]
            if name not in self.adapters:
                self.resolve(name, 0)  # raises, naming what is accepted
            return [self.adapters[name].num_verts]
        return list(dict.fromkeys([self.template_verts, *(a.num_verts for a in self.adapters.values())]))

    def resolve(self, name: str | None, num_verts: int) -> Adapter | None:
        """The adapter for a frame (None: the bundle's own template).  ValueError naming what is accepted."""
        if name is not None:
            if name == self.template_id:
                return None
            if name not in self.adapters:
                raise ValueError(f"unknown template {name!r}; this service accepts "
                                 f"{', '.join([self.template_id, *self.adapters])} (GET /v1/templates)")
            return self.adapters[name]
        if num_verts == self.template_verts:
            return None
        hits = [a for a in self.adapters.values() if a.num_verts == num_verts]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise ValueError(f"{num_verts} vertices match templates {', '.join(repr(a.name) for a in hits)}; "
                             f"name one with \"template\"")
        raise ValueError(f"vertices must be {self.accepted()}, got ({num_verts}, 3)")
