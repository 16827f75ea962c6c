"""The compact simulation archive: what the cloth simulator produced, from which every frame is rebuilt.

One ``.npz`` per sequence (no pickles), ``<archive>/<garment>/<garment>.<index>.npz``:

==================  =======================  =================================================
key                 shape, dtype             what
==================  =======================  =================================================
``meta``            () str (JSON)            format version, garment spec, split, seed, motion
                                             segments, body phenotype, settle, stride, simulator
                                             settings and attempts, seat box, quality maxima
``frames``          (K,) int32               simulated frame index of each kept frame (60 fps)
``pose_joints``     (A,) int16               bones whose pose parameters are not identity
``pose``            (K, A, 3, 4) float32     their local-ref pose parameters (root first: yaw +
                                             grounded translation); other bones are identity
``label``           (K,) uint8               motion segment each frame belongs to
``cloth``           (K, Nc, 3) float16       cloth particles as offsets from an anchor body
                                             vertex, in that vertex's skinning frame (metres)
``seat_active``     (K,) bool                the seat collider exists in this frame
``anchors``         (Nc,) int32              each cloth particle's anchor body vertex (format 2)
``q_<name>``        (K,) float32             quality figures of each kept frame (penetration,
                                             body/floor/seat penetration, max cloth speed)
==================  =======================  =================================================

The anchor of a particle is the body vertex nearest to it in the rest pose.  float16 keeps offsets
of up to 0.5 m within 0.25 mm.  Format 2 stores the anchors; format 1 (the first default archive)
did not, and the rebuild found them again as the nearest vertices.  That broke across machines:
particles on the garment's symmetry plane are as near one body vertex as its mirror twin (within
1e-9 m), so which one a KD tree returns depends on the last bit of the body's vertices.  The
archive was simulated on a Xeon; rebuilt on an AMD EPYC, 44 particles of 4 of its 64 sequences (a
pencil skirt and two short flared skirts of the test split, one knee skirt of training) got the other
twin, a vertex of the other leg, and moved 2-78 cm (median 11-33 cm): the rebuilt pencil skirt was
1.3 % inside the body where the simulator had measured 0.14 % (docs/DATA.md).  :func:`recover_anchors`
finds a format-1 archive's anchors again from its own offsets (tested), and
``drape synth --upgrade-archive`` writes them in.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ARCHIVE_VERSION = 2  # 2: the anchors are stored; 1 is still read (anchors recovered)
READABLE_VERSIONS = (1, 2)
#: metres: rest vertices this much nearer than the nearest count as tied for a particle's anchor
ANCHOR_TIE = 1e-5
QUALITY_KEYS = ("penetration", "body_penetration", "floor_penetration", "seat_penetration", "max_speed")


def cloth_anchors(cloth, rest: np.ndarray) -> np.ndarray:
    """(Nc,) int: the rest body vertex nearest to each rest cloth particle."""
    _, a = cKDTree(rest).query(cloth.verts)
    return a.astype(np.int64)


def tied_anchors(cloth_verts: np.ndarray, rest: np.ndarray, tie: float = ANCHOR_TIE, k: int = 4):
    """Particles whose nearest rest vertex is not clear: (T,) int64 particle ids, their candidates
    (a list of (c,) int64 rest vertices within ``tie`` of the nearest, nearest first), and (Nc,)
    int64 every particle's nearest rest vertex from the same query (:func:`cloth_anchors`' where
    it is clear; where tied, the k-nearest query may return the other twin)."""
    d, i = cKDTree(rest).query(cloth_verts, k=min(k, len(rest)))
    d, i = d.reshape(len(cloth_verts), -1), i.reshape(len(cloth_verts), -1)
    tied = np.flatnonzero(d[:, 1] - d[:, 0] < tie) if d.shape[1] > 1 else np.zeros(0, np.int64)
    return (tied.astype(np.int64), [i[p][d[p] - d[p, 0] < tie].astype(np.int64) for p in tied],
            i[:, 0].astype(np.int64))


def cloth_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 the unique edges of a triangle mesh (F, 3)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    return np.unique(np.sort(e, axis=1), axis=0)


def recover_anchors(cloth, rest: np.ndarray, offsets: np.ndarray, verts: np.ndarray, vtransf: np.ndarray,
                    tie: float = ANCHOR_TIE) -> np.ndarray:
    """(Nc,) int64 the anchors a format-1 archive's offsets were encoded with.

    The nearest rest vertex of each particle, except where another is within ``tie`` as near (a
    mirror twin): there the candidate that keeps the particle's cloth edges nearest their rest
    lengths over the given frames.  The wrong twin moves the particle by the twins' distance (cm),
    the right one leaves the cloth as simulated.

    Args:
        cloth: the garment's rest mesh (``verts`` (Nc, 3), ``faces``).
        rest: (V, 3) the rest body.  offsets: (F, Nc, 3) the archived offsets of F frames;
        verts: (F, V, 3) and vtransf: (F, V, 3, 3) the posed body of those frames.
    """
    tied, cands, anchors = tied_anchors(cloth.verts, rest, tie)
    if not len(tied):
        return anchors
    edges = cloth_edges(cloth.faces)
    rest_len = np.linalg.norm(cloth.verts[edges[:, 0]] - cloth.verts[edges[:, 1]], axis=1)
    off = np.asarray(offsets, np.float64)
    verts, vtransf = np.asarray(verts, np.float64), np.asarray(vtransf, np.float64)
    base = verts[:, anchors] + np.einsum("fnij,fnj->fni", vtransf[:, anchors], off)  # (F, Nc, 3)
    for p, cand in zip(tied, cands):
        inc = np.flatnonzero((edges == p).any(axis=1))
        other = np.where(edges[inc, 0] == p, edges[inc, 1], edges[inc, 0])
        strain = []
        for c in cand:
            pos = verts[:, c] + np.einsum("fij,fj->fi", vtransf[:, c], off[:, p])  # (F, 3)
            length = np.linalg.norm(base[:, other] - pos[:, None], axis=2)  # (F, E_p)
            strain.append(float(np.abs(length - rest_len[inc]).sum()))
        anchors[p] = cand[int(np.argmin(strain))]
        base[:, p] = verts[:, anchors[p]] + np.einsum("fij,fj->fi", vtransf[:, anchors[p]], off[:, p])
    return anchors


def encode_cloth(pos: np.ndarray, verts: np.ndarray, vtransf: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(Nc, 3) float16 offsets of cloth particles ``pos`` (Nc, 3) in their anchors' frames."""
    d = pos.astype(np.float64) - verts[anchors]
    return np.einsum("nji,nj->ni", vtransf[anchors], d).astype(np.float16)


def decode_cloth(off: np.ndarray, verts: np.ndarray, vtransf: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(Nc, 3) float32 cloth positions from :func:`encode_cloth`'s offsets (the reference inverse)."""
    return (verts[anchors] + np.einsum("nij,nj->ni", vtransf[anchors], off.astype(np.float64))).astype(np.float32)


def write_archive(path: Path, rec: dict) -> None:
    """Write one sequence record (see the module docstring) atomically."""
    P = rec["P"]  # (K, J, 4, 4)
    eye = np.eye(4, dtype=P.dtype)
    moving = np.flatnonzero((np.abs(P - eye).reshape(len(P), P.shape[1], -1).max(axis=(0, 2)) > 0) if len(P) else [])
    if len(P) and 0 not in moving:
        moving = np.concatenate([[0], moving])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    meta = dict(rec["meta"], format=ARCHIVE_VERSION, bones=int(P.shape[1]) if len(P) else 0)
    np.savez_compressed(
        tmp, meta=np.array(json.dumps(meta)), frames=rec["frames"].astype(np.int32),
        pose_joints=np.asarray(moving, np.int16), pose=P[:, moving, :3, :].astype(np.float32),
        label=rec["label"].astype(np.uint8), cloth=rec["offsets"].astype(np.float16),
        seat_active=rec["seat_active"].astype(bool), anchors=np.asarray(rec["anchors"], np.int32),
        **{f"q_{k}": np.asarray(rec["quality"][k], np.float32) for k in QUALITY_KEYS})
    tmp.replace(path)


def read_archive(path: Path) -> dict:
    """One sequence record: ``meta`` (dict), ``P`` (K, J, 4, 4) float32 and the arrays of the format
    (``anchors`` None in format 1: :func:`recover_anchors`)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") not in READABLE_VERSIONS:
            raise ValueError(f"{path}: archive format must be one of {READABLE_VERSIONS}, got {meta.get('format')!r}")
        K, J = len(z["frames"]), meta["bones"]
        P = np.tile(np.eye(4, dtype=np.float32), (K, J, 1, 1))
        P[:, z["pose_joints"].astype(np.int64), :3, :] = z["pose"]
        out = {"meta": meta, "P": P, **{k: z[k] for k in ("frames", "label", "cloth", "seat_active")},
               "quality": {k: z[f"q_{k}"] for k in QUALITY_KEYS},
               "anchors": z["anchors"].astype(np.int64) if "anchors" in z.files else None}
    if meta["format"] >= 2 and out["anchors"] is None:
        raise ValueError(f"{path}: an archive of format {meta['format']} must store 'anchors'")
    return out


def sequences(archive: Path) -> list[Path]:
    """Every sequence file of an archive, sorted."""
    return sorted(p for p in Path(archive).glob("*/*.npz") if not p.name.endswith(".tmp.npz"))
