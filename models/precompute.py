"""Index tables of one template, computed once (numpy) and baked into the networks as buffers.

FreeCloth groups points in canonical space, so every farthest-point sample, ball-query
neighbourhood and 3-NN interpolation weight of both encoders depends on the template alone, and
so do the generator's leg-part samples (fixed here; the reference redraws them every call).  With
these tables the forward pass is gathers and MLPs only.

All tables (``T`` = template, ``V`` vertices, ``P`` body points, ``M`` samples per leg part):

=========================  =================  ==================================================
key                        shape, dtype       meaning
=========================  =================  ==================================================
point_tri                  (P, 3) int64       vertex ids of each body point's triangle
point_bary                 (P, 3) float32     its barycentric coordinates
point_free                 (P,) float32       0 on unclothed parts (region 0: offset zeroed), else 1
pose_sa{l}_vidx            (S_l,) int64       vertex id of each level-l centroid
pose_sa{l}_nbr             (S_l, K) int64     neighbours of each centroid, into level l-1 points
pose_sa{l}_nbr_vidx        (S_l, K) int64     the same neighbours as vertex ids
pose_fp{l}_idx, _w         (N_{l-1}, 3)       3-NN of level l-1 points among level l points
part_face                  (4*M,) int64       template face of each leg-part sample
part_tri, part_bary        (4*M, 3)           its vertex ids and barycentrics (parts in LEG_PARTS
                                              order, M consecutive rows each)
part_sa{l}_nbr             (4*S_l, K) int64   per-part neighbours into the 4*S_{l-1} previous
                                              points (part offsets folded in)
=========================  =================  ==================================================

Level ``-1`` of the pose encoder is the V vertices; level ``-1`` of the part encoder is the M
samples of each part.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from drape.template import LEG_PARTS, PART, UNCLOTHED_PARTS, BodyTemplate, sample_surface_points

from .config import ModelConfig
from .ops import ball_query, farthest_point_sample, three_nn_weights

TABLES_VERSION = 2


def template_digest(tpl: BodyTemplate) -> str:
    """Short sha256 of the arrays that define a template's geometry and sampling."""
    h = hashlib.sha256()
    for a in (tpl.verts, tpl.faces, tpl.face_parts, tpl.point_face, tpl.point_bary):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _digest(tpl: BodyTemplate, cfg: ModelConfig) -> str:
    relevant = {"pose": asdict(cfg.pose), "parts": asdict(cfg.parts), "seed": cfg.part_sample_seed,
                "version": TABLES_VERSION}
    h = hashlib.sha256((template_digest(tpl) + json.dumps(relevant, sort_keys=True)).encode())
    return h.hexdigest()[:16]


def _sa_tables(xyz: np.ndarray, npoints, radii, nsample: int):
    """FPS + ball query per level.  Returns [(idx into previous level, nbr into previous level)]."""
    levels = []
    cur = xyz
    for n, r in zip(npoints, radii):
        if n > len(cur):
            raise ValueError(f"set abstraction asks for {n} centroids from {len(cur)} points; "
                             f"use a preset with fewer sa_points for this template")
        k = min(nsample, len(cur))
        idx = farthest_point_sample(cur, n, start=0)
        nbr = ball_query(cur, cur[idx], r, k)
        levels.append((idx, nbr))
        cur = cur[idx]
    return levels


def compute_tables(tpl: BodyTemplate, cfg: ModelConfig) -> dict[str, np.ndarray]:
    """All index tables of a template for a model configuration (deterministic)."""
    out: dict[str, np.ndarray] = {}
    tri = tpl.faces[tpl.point_face].astype(np.int64)
    out["point_tri"] = tri
    out["point_bary"] = tpl.point_bary.astype(np.float32)
    out["point_free"] = (~tpl.part_mask(UNCLOTHED_PARTS, points=True)).astype(np.float32)

    # pose encoder over the template's canonical vertices
    pc = cfg.pose
    if not (len(pc.sa_points) == len(pc.sa_radii) == len(pc.sa_mlps) == len(pc.fp_mlps)):
        raise ValueError("pose encoder: sa_points, sa_radii, sa_mlps and fp_mlps need one entry per level")
    verts = tpl.verts.astype(np.float64)
    vidx = np.arange(len(verts))
    positions = [verts]
    for l, (idx, nbr) in enumerate(_sa_tables(verts, pc.sa_points, pc.sa_radii, pc.sa_nsample)):
        out[f"pose_sa{l}_nbr"] = nbr
        out[f"pose_sa{l}_nbr_vidx"] = vidx[nbr]
        vidx = vidx[idx]
        out[f"pose_sa{l}_vidx"] = vidx
        positions.append(verts[vidx])
    for l in range(len(pc.sa_points)):
        i, w = three_nn_weights(positions[l], positions[l + 1])
        out[f"pose_fp{l}_idx"], out[f"pose_fp{l}_w"] = i, w

    # fixed leg-part samples for the part encoder (the reference resamples them every call)
    gc = cfg.parts
    M = gc.points_per_part
    tris, barys, cano, fids = [], [], [], []
    for k, name in enumerate(LEG_PARTS):
        mask = tpl.face_parts == PART[name]
        if not mask.any():
            raise ValueError(f"template {tpl.template_id!r} has no faces of part {name!r}")
        f, b = sample_surface_points(tpl.verts, tpl.faces, M, seed=cfg.part_sample_seed + k, face_mask=mask)
        t = tpl.faces[f].astype(np.int64)
        fids.append(f.astype(np.int64))
        tris.append(t)
        barys.append(b)
        cano.append((verts[t] * b[..., None]).sum(1))
    out["part_face"] = np.concatenate(fids)
    out["part_tri"] = np.concatenate(tris)
    out["part_bary"] = np.concatenate(barys).astype(np.float32)
    per_part = [_sa_tables(c, gc.sa_points, gc.sa_radii, gc.sa_nsample) for c in cano]
    prev = M
    for l, n in enumerate(gc.sa_points):
        out[f"part_sa{l}_nbr"] = np.concatenate([per_part[k][l][1] + k * prev for k in range(len(LEG_PARTS))])
        prev = n
    return out


def load_or_compute(tpl: BodyTemplate, cfg: ModelConfig, cache: str | Path | None = None) -> dict[str, np.ndarray]:
    """:func:`compute_tables`, read from / written to the ``.npz`` file ``cache`` when given.

    A cache whose digest (template arrays + relevant config) does not match is recomputed.
    """
    digest = _digest(tpl, cfg)
    if cache is not None:
        cache = Path(cache)
        if cache.exists():
            with np.load(cache, allow_pickle=False) as z:
                if str(z["digest"]) == digest:
                    return {k: z[k] for k in z.files if k != "digest"}
    tables = compute_tables(tpl, cfg)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(cache.name + ".tmp.npz")
        np.savez(tmp, digest=np.str_(digest), **tables)
        tmp.replace(cache)
    return tables
