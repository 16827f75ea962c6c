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
``q_<name>``        (K,) float32             quality figures of each kept frame (penetration,
                                             body/floor/seat penetration, max cloth speed)
==================  =======================  =================================================

The anchor of a particle is the body vertex nearest to it in the rest pose (recomputed from the
garment and the body at rebuild).  float16 keeps offsets of up to 0.5 m within 0.25 mm.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ARCHIVE_VERSION = 1
QUALITY_KEYS = ("penetration", "body_penetration", "floor_penetration", "seat_penetration", "max_speed")


def cloth_anchors(cloth, rest: np.ndarray) -> np.ndarray:
    """(Nc,) int: the rest body vertex nearest to each rest cloth particle."""
    _, a = cKDTree(rest).query(cloth.verts)
    return a.astype(np.int64)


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
    meta = dict(rec["meta"], bones=int(P.shape[1]) if len(P) else 0)
    np.savez_compressed(
        tmp, meta=np.array(json.dumps(meta)), frames=rec["frames"].astype(np.int32),
        pose_joints=np.asarray(moving, np.int16), pose=P[:, moving, :3, :].astype(np.float32),
        label=rec["label"].astype(np.uint8), cloth=rec["offsets"].astype(np.float16),
        seat_active=rec["seat_active"].astype(bool),
        **{f"q_{k}": np.asarray(rec["quality"][k], np.float32) for k in QUALITY_KEYS})
    tmp.replace(path)


def read_archive(path: Path) -> dict:
    """One sequence record: ``meta`` (dict), ``P`` (K, J, 4, 4) float32 and the arrays of the format."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != ARCHIVE_VERSION:
            raise ValueError(f"{path}: archive format must be {ARCHIVE_VERSION}, got {meta.get('format')!r}")
        K, J = len(z["frames"]), meta["bones"]
        P = np.tile(np.eye(4, dtype=np.float32), (K, J, 1, 1))
        P[:, z["pose_joints"].astype(np.int64), :3, :] = z["pose"]
        out = {"meta": meta, "P": P, **{k: z[k] for k in ("frames", "label", "cloth", "seat_active")},
               "quality": {k: z[f"q_{k}"] for k in QUALITY_KEYS}}
    return out


def sequences(archive: Path) -> list[Path]:
    """Every sequence file of an archive, sorted."""
    return sorted(p for p in Path(archive).glob("*/*.npz") if not p.name.endswith(".tmp.npz"))
