"""Generator sampling plans, the part the service reads (numpy only): :class:`Plan`, the plans file
and the statistics grid.  Chosen at export by :mod:`export.sampling_plan` (which says why).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drape.bundle_format import grid_shape

PLANS_FILE = "plans.npz"


@dataclass
class Plan:
    """A garment's sampling plan.

    query: (R, Mq, 2) float32 UV points, one patch per row; query_patch: (R,) int64 each row's patch;
    keep: (n,) int64 ascending indices into the R*Mq decoded rows (the padding left out);
    patch: (n,) int64 the patch of each kept point.
    """

    query: np.ndarray
    query_patch: np.ndarray
    keep: np.ndarray

    @property
    def patch(self) -> np.ndarray:
        return np.repeat(self.query_patch, self.query.shape[1])[self.keep]

    @property
    def n(self) -> int:
        return int(len(self.keep))


def midpoint_lattice(rows: int, cols: int, half_u: float = 1.0, half_v: float = 1.0) -> np.ndarray:
    """(rows*cols, 2) float32 cell centres of a rows x cols lattice on [-half_u, half_u] x [-half_v, half_v]."""
    u = (-half_u + (2 * np.arange(rows) + 1) * half_u / rows).astype(np.float32)
    v = (-half_v + (2 * np.arange(cols) + 1) * half_v / cols).astype(np.float32)
    return np.stack(np.meshgrid(u, v, indexing="ij"), -1).reshape(-1, 2).astype(np.float32)


def stats_grid_shape(reference: int, rows: int = 16) -> tuple[int, int]:
    """(rows, cols) of the default statistics grid for a unit grid of ``reference`` points: its
    aspect (``drape.bundle_format.grid_shape``) at ``rows`` rows."""
    r, c = grid_shape(reference)
    return rows, max(1, round(rows * c / r))


def stats_grid(reference: int, rows: int = 16, cols: int | None = None) -> np.ndarray:
    """(rows*cols, 2) float32 the statistics grid of a plan graph: a midpoint lattice with the
    statistics of :func:`drape.bundle_format.unit_grid` (``reference``) (a unit grid of r x c points
    is the midpoint lattice of [-(1 + 1/(r-1)), 1 + 1/(r-1)] x [...], so a coarse one on the same
    square has nearly its moments).  On the default model, 16 x 32 against the 2,048-point
    training grid moved points by 0.2-0.3 mm on average (2 mm at most)."""
    r, c = grid_shape(reference)
    cols = stats_grid_shape(reference, rows)[1] if cols is None else cols
    return midpoint_lattice(rows, cols, 1 + 1 / max(r - 1, 1), 1 + 1 / max(c - 1, 1))


def save(path, plans: dict[str, Plan]) -> None:
    """``plans.npz``: ``{name}.query``, ``{name}.query_patch``, ``{name}.keep`` per garment."""
    arrays = {}
    for name, p in plans.items():
        arrays[f"{name}.query"], arrays[f"{name}.query_patch"], arrays[f"{name}.keep"] = p.query, p.query_patch, p.keep
    np.savez(path, **arrays)


def check(name: str, query: np.ndarray, query_patch: np.ndarray, keep: np.ndarray,
          patches: int | None = None, num_generated: int | None = None) -> Plan:
    """One garment's plan arrays checked -> :class:`Plan`; raises ValueError naming what was
    expected.  ``patches``: the generator's K (query_patch in 0..K-1); ``num_generated``: the
    garment's count (``keep`` must hold that many rows)."""
    q, qp, keep = np.asarray(query), np.asarray(query_patch), np.asarray(keep)
    if q.ndim != 3 or q.shape[2] != 2 or q.dtype != np.float32:
        raise ValueError(f"{name}.query must be (R, Mq, 2) float32, got {q.shape} {q.dtype}")
    if qp.shape != (q.shape[0],) or keep.ndim != 1:
        raise ValueError(f"{name}.query_patch must be ({q.shape[0]},) (one per query row) and keep 1-D, "
                         f"got {qp.shape} and {keep.shape}")
    if patches is not None and len(qp) and (qp.min() < 0 or qp.max() >= patches):
        raise ValueError(f"{name}.query_patch must be in 0..{patches - 1}")
    if num_generated is not None and len(keep) != num_generated:
        raise ValueError(f"{name}.keep must hold num_generated = {num_generated} rows, got {len(keep)}")
    if len(keep) and (keep.min() < 0 or keep.max() >= q.shape[0] * q.shape[1] or np.any(np.diff(keep) <= 0)):
        raise ValueError(f"{name}.keep must be ascending indices below {q.shape[0] * q.shape[1]}")
    if not np.isfinite(q).all() or np.abs(q).max(initial=0) > 1:
        raise ValueError(f"{name}.query must be finite UV points in [-1, 1]")
    return Plan(np.ascontiguousarray(q), qp.astype(np.int64), keep.astype(np.int64))


def load(path) -> dict[str, Plan]:
    """:func:`save`'s file -> {garment name: Plan}, each :func:`check`-ed."""
    out = {}
    with np.load(path, allow_pickle=False) as z:
        names = sorted({k.rsplit(".", 1)[0] for k in z.files})
        for name in names:
            try:
                arrays = [z[f"{name}.{k}"] for k in ("query", "query_patch", "keep")]
            except KeyError as e:
                raise ValueError(f"{path}: garment {name!r} lacks {e.args[0]}") from None
            try:
                out[name] = check(name, *arrays)
            except ValueError as e:
                raise ValueError(f"{path}: {e}") from None
    return out
