"""Even sampling plans for the generator, chosen once at export (``plans.npz``, manifest ``generator.plans``).

The generator maps a UV square per patch onto the garment.  Fed a regular grid (what it was trained
on), its points are as dense as the map is stretched: on the default floor dress one patch's median
spacing was 13 mm and another's 1.3 mm, and the spacing CV of the generated points 1.13 against the
scans' 0.52 (docs/RESULTS.md, "where the spacing comes from").  No thinning of those points can fix
that: the sparse patch has too few of them.

A plan gives each patch as many UV points as its surface needs, where it needs them:

1. candidates: a fine midpoint lattice per patch (``candidates`` x ``candidates``);
2. their positions on a few training poses (:meth:`export.graphs.FusedGenerator.forward_plan`,
   the statistics grid fixed, so a point's position does not depend on which others are decoded);
3. farthest point sampling of ``n`` candidates on their mean position over those poses (fpsample),
   so the points are even on the garment and overlapping patches do not double up;
4. the chosen UV points packed in rows of ``row`` points, one patch per row (the graph decodes a
   row with its patch's weights); a patch's last row is padded with its last point, and ``keep``
   names the real rows.

The graph's instance norms then take their statistics from :func:`drape.sampling.stats_grid`
(a 16 x 32 midpoint lattice that has the statistics of the training grid: 0.2-0.3 mm from them on
the default model), not from the points they decode.
"""

from __future__ import annotations

import numpy as np

from drape.sampling import Plan, midpoint_lattice

#: candidate lattice side per patch, and points per decoded row (the manifest records both)
CANDIDATES, ROW = 128, 512


def pack(uv: np.ndarray, patch: np.ndarray, K: int, row: int) -> Plan:
    """Chosen UV points (n, 2) and their patches (n,) -> a :class:`Plan` with rows of ``row`` points."""
    rows, rp, keep, base = [], [], [], 0
    for k in range(K):
        u = uv[patch == k]
        for s in range(0, len(u), row):
            chunk = u[s:s + row]
            keep.append(base + np.arange(len(chunk)))
            rows.append(np.concatenate([chunk, np.repeat(chunk[-1:], row - len(chunk), 0)]))
            rp.append(k)
            base += row
    return Plan(np.ascontiguousarray(np.stack(rows), np.float32), np.asarray(rp, np.int64),
                np.concatenate(keep).astype(np.int64))


def choose(positions: np.ndarray, uv: np.ndarray, cand_patch: np.ndarray, n: int, K: int, row: int = ROW,
           seed: int = 0, start: np.ndarray | None = None) -> Plan:
    """The plan from candidates' positions.

    Args:
        positions: (R, C, 3) float32 the C candidates' points on R poses (normalised frame).
        uv: (C, 2) float32 their UV points; cand_patch: (C,) int64 their patches.
        n: points in the plan (at most C).
        start: candidate indices the plan keeps whatever FPS does (its start set), or None.
    """
    import fpsample
    from scipy.spatial import cKDTree

    if n > positions.shape[1]:
        raise ValueError(f"a plan of {n} points needs at least as many candidates, got {positions.shape[1]}")
    x = np.ascontiguousarray(positions.mean(0), np.float32)
    rng = np.random.default_rng(seed)
    if start is None or not len(start):
        idx = np.asarray(fpsample.bucket_fps_kdline_sampling(x, n, 7, start_idx=int(rng.integers(len(x)))), np.int64)
    else:
        # fpsample 1.0.2 cannot start from a set, so: the candidates farther from the start set than its
        # own median spacing are the gaps, and FPS spreads the rest of the points over them
        start = np.unique(np.asarray(start, np.int64))[:n]
        tree = cKDTree(x[start])
        spacing = float(np.median(tree.query(x[start], k=2)[0][:, 1])) if len(start) > 1 else 0.0
        d = tree.query(x)[0]
        rest = n - len(start)
        pool = np.setdiff1d(np.flatnonzero(d > spacing), start)
        if len(pool) < rest:  # too few gaps: every other candidate may be picked
            pool = np.setdiff1d(np.arange(len(x)), start)
        extra = np.zeros(0, np.int64)
        if rest > 0:
            h = max(1, min(7, int(np.log2(len(pool)))))
            extra = pool[np.asarray(fpsample.bucket_fps_kdline_sampling(x[pool], rest, h,
                                                                     start_idx=int(rng.integers(len(pool)))), np.int64)]
        idx = np.concatenate([start, extra])
    order = np.lexsort((idx, cand_patch[idx]))  # by patch, then candidate order
    idx = idx[order]
    return pack(uv[idx], cand_patch[idx], K, row)


def training_poses(data, garment: str, tpl, frames: int, seed: int) -> "np.ndarray | None":
    """(R, V, 3) float32 the normalised posed vertices of ``frames`` of a garment's training frames
    (drawn with ``seed``), the poses a plan is chosen on; None when the garment has none."""
    from pathlib import Path

    from drape.normalise import body_frame

    files = sorted((Path(data) / garment / "train").glob("*.npz"))
    if not files:
        return None
    pick = np.random.default_rng(seed).choice(len(files), min(frames, len(files)), replace=False)
    posed = []
    for j in sorted(pick):
        with np.load(files[j], allow_pickle=False) as z:
            v = z["body_verts"].astype(np.float32)
        posed.append(body_frame(v, tpl).to_local(v).astype(np.float32))
    return np.stack(posed)


def build(generator, posed: "np.ndarray", code_global: np.ndarray, n: int, stats: np.ndarray,
          candidates: int = CANDIDATES, row: int = ROW, seed: int = 0, grid_share: float = 0.0) -> Plan:
    """A garment's plan from an export module (or the model in training, ``train.plan_sampling``).

    Args:
        generator: :class:`export.graphs.FusedGenerator` (eval mode), or anything with its ``K``,
            ``part_encoder`` and ``forward_plan`` (:class:`models.networks.Generator`), on any device.
        posed: (R, V, 3) float32 normalised posed vertices of R training frames.
        code_global: (Cg,) float32 the garment's code.
        n: points in the plan; stats: (S, 2) the statistics grid.
        candidates: lattice side per patch (K * candidates^2 candidates).
        grid_share: the share of the ``n`` points that stay where the regular grid puts them (the
            unit grid of ``grid_share * n / K`` points per patch, the model's own density, as the
            FPS's start set); FPS spends the rest where they are farthest from those.  0: all even.
    """
    import torch

    from drape.bundle_format import unit_grid

    K = generator.K
    lat = midpoint_lattice(candidates, candidates)
    m0 = int(round(grid_share * n / K))
    per = np.concatenate([lat, unit_grid(m0)]) if m0 else lat
    uv = np.tile(per, (K, 1))
    cand_patch = np.repeat(np.arange(K, dtype=np.int64), len(per))
    start = (np.arange(K)[:, None] * len(per) + len(lat) + np.arange(m0)[None]).reshape(-1) if m0 else None
    dev = next(generator.parameters(), next(generator.buffers(), torch.zeros(0))).device
    q = torch.from_numpy(per)[None].expand(K, -1, -1).contiguous().to(dev)
    s = torch.from_numpy(np.asarray(stats, np.float32)).to(dev)
    cg = torch.from_numpy(np.asarray(code_global, np.float32))[None].to(dev)
    pos = []
    with torch.no_grad():
        for p in posed:
            pt = torch.from_numpy(np.asarray(p, np.float32))[None].to(dev)
            vel = (torch.zeros_like(pt),) if getattr(generator.part_encoder, "motion", False) else ()
            pts, _ = generator.forward_plan(pt, pt, cg, s, q, torch.arange(K, device=dev), *vel)
            pos.append(pts[0].float().cpu().numpy())
    return choose(np.stack(pos), uv, cand_patch, n, K, row, seed, start)
