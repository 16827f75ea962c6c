"""Per-frame coverage: which loose-region body points the generated garment really covers.

The cut map says what is loose at rest.  When a leg leaves the skirt (a kick, a wide step) the
static map would drop body points that nothing replaces, and the leg vanishes.  Per frame:

* a region-2 body point stays (as a deformed point) when the generated garment does not cover it:
  no generated point within ``margin`` and the point is not behind the garment surface (against
  the outward normal of its nearest generated point, within ``behind_max``);
* a generated point goes when it lies inside the body: behind the surface of its nearest body
  point by more than ``depth`` (the collision loss's 5 mm), within ``reach`` of it.

The kept points are decoded like region-1 points (the loss trains them so).  Serving them as the
naked body instead was measured on the 800-step cpu bundle (276 held-out frames): leg holes 4.7%
-> 0.006%, but CD 7.99 -> 10.43 and loose CD 17.5 -> 23.0: the decoded points are drawn to the
garment where the generator leaves a gap (the leg under a sitting dress is under the dress), the
naked ones show the leg through it.  So they stay decoded.  Measured again on the realtime 5,600-step
bundle (70 held-out frames, every 12th): almost every remaining hole (3,501 of 3,536 leg vertices)
is a loose-region vertex next to the garment (73% have a generated point within 6 cm) where the leg
pokes out of the generated skirt and its decoded points were pulled 3-13 cm towards the garment.
Serving the naked point only there (a generated point within 4.5 / 6 cm) took leg holes from 4.48% to
1.09 / 0.67% (worst class 6.5 -> 2.1 / 1.6%), CD 6.36 -> 6.83 / 7.30, loose CD 15.3 -> 16.4 / 17.4
(all naked: 0.04%, CD 7.98): holes for CD at a rate that would cost the hybrid its loose-CD lead
over deform-only, and training would have to see the same rule; not shipped.  Counting the deformed
garment points as a surface a leg may be behind (not only generated ones) changed nothing (4.63%).

Since then the kept points are served as decoded but at most ``kept_reach`` (2 cm) from the naked
body (:func:`limit_reach`): a softer form of the naked points above, and the same rule in the loss.
On the 11,200-step bundle (276 frames): leg holes 3.8 -> 1.3 %, 10 of 11 classes at <= 2 %, CD
6.09 -> 6.45; the default bundle, fine-tuned with the limit in its loss: 1.4 % at CD 6.09
(docs/RESULTS.md; that rebuild's CD, 5.90 on the repaired one).

The last holes came from the service testing against every 4th generated point, not every one (as
the loss does).  Against a sparse subset, the nearest point to a leg 4-5 cm outside the skirt lies
off to the side on the convex garment, and the leg reads as "behind" it: of the 52 hole vertices of
a sitting frame, 42 were uncovered against every point and 6 against every 4th.  Every point (the
service since round 12): leg holes 1.35 -> 0.42 %, worst class 2.3 -> 0.8 %, CD 5.899 -> 5.900.

Both tests are one exact nearest-neighbour query each (:func:`nearest_within`, a few ms per frame).
The same functions serve training (the loss sees what will be served), evaluation and the
service.  ``*_reference`` are brute-force twins for the tests.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

try:  # the faster exact KD-tree (float32, a serving dependency); scipy's when it is not installed
    from pykdtree.kdtree import KDTree as _PyKDTree
except ImportError:  # pragma: no cover - pykdtree is in the project's dependencies
    _PyKDTree = None

@functools.lru_cache(maxsize=1)
def _openmp_runtimes() -> tuple:
    """Every OpenMP runtime loaded when pykdtree first runs (threadpoolctl's controllers), found
    once.  Not only pykdtree's own libgomp: in a process that loaded another one first (torch's,
    for ``drape eval`` and ``drape bench``), pykdtree's parallel regions run in that one, and a team
    limited in pykdtree's own still started a worker thread."""
    from threadpoolctl import ThreadpoolController

    return tuple(ThreadpoolController().select(user_api="openmp").lib_controllers)


@contextlib.contextmanager
def _one_openmp_thread():
    """pykdtree's queries run as an OpenMP team over the query points.  In the service the other core
    is decoding meanwhile, so a second thread would only contend (and spin after the query): for the
    query, every OpenMP runtime's team is limited to the calling thread, and each runtime's setting is
    put back after it (``omp_set_num_threads`` is per thread, ~1 us a call; a torch op run later on
    the same thread keeps its threads)."""
    libs = _openmp_runtimes()
    before = [c.num_threads for c in libs]
    for c in libs:
        c.set_num_threads(1)
    try:
        yield
    finally:
        for c, n in zip(libs, before):
            c.set_num_threads(n)


def nearest_within(points: np.ndarray, queries: np.ndarray, bound: float,
                   backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """The nearest of ``points`` (G, 3) to each of ``queries`` (M, 3), searched only within ``bound``:
    (M,) distances (inf where none is that near) and (M,) int64 indices (meaningful where the
    distance is finite).  Exact either way; ``backend``: "auto" (pykdtree when installed), "pykdtree"
    or "scipy" (the tests compare them).

    The tree is built per frame, so its build counts as much as its query.  The floor dress's
    coverage test (20,519 served generated points, 1,911 candidates) took 2.35 + 2.25 ms with scipy's
    cKDTree (the faster sliding-midpoint build, leaves of 64) and 1.23 + 1.28 ms with pykdtree (leaves
    of 32) on one thread, with the same neighbours (docs/PERFORMANCE.md, round 17)."""
    if backend not in ("auto", "pykdtree", "scipy"):
        raise ValueError(f"backend must be auto, pykdtree or scipy, got {backend!r}")
    if backend == "pykdtree" and _PyKDTree is None:
        raise ImportError("pykdtree is not installed")
    if len(points) == 0:
        return np.full(len(queries), np.inf), np.zeros(len(queries), np.int64)
    if _PyKDTree is not None and backend != "scipy":
        with _one_openmp_thread():
            tree = _PyKDTree(np.ascontiguousarray(points, np.float32), leafsize=32)
            d, i = tree.query(np.ascontiguousarray(queries, np.float32), k=1, distance_upper_bound=bound)
        return d, i.astype(np.int64)
    # the faster build (sliding midpoint, no shrinking), and leaves of 64 points: the default
    # bundle's floor dress (24,576 points, 2,048 candidates) 4.4 -> 3.8 ms build + query against
    # leaves of 16 (the same neighbours: the search is exact at any leaf size)
    tree = cKDTree(points, leafsize=64, balanced_tree=False, compact_nodes=False)
    return tree.query(queries, k=1, workers=1, distance_upper_bound=bound)


@dataclass(frozen=True)
class CoverageRule:
    """Distances of the per-frame coverage rule (metres)."""

    margin: float = 0.03  # a generated point this close covers a body point
    behind_max: float = 0.15  # "behind the garment" only counts this close to it
    depth: float = 0.005  # generated points deeper than this inside the body are dropped
    reach: float = 0.05  # ... when the nearest body point is this close
    kept_reach: float = 0.02  # a kept body point moves at most this far from the naked body (0: any)


DEFAULT_RULE = CoverageRule()


def uncovered(cand: np.ndarray, gen_pts: np.ndarray, gen_nrm: np.ndarray,
              rule: CoverageRule = DEFAULT_RULE) -> np.ndarray:
    """(M,) bool: candidate body points (M, 3) the generated garment (G, 3) + normals does not cover."""
    if len(cand) == 0:
        return np.zeros(0, bool)
    if len(gen_pts) == 0:
        return np.ones(len(cand), bool)
    # only neighbours nearer than behind_max matter: the search stops there (d = inf beyond, which
    # is uncovered either way), several times faster for the candidates far from the garment
    d, i = nearest_within(gen_pts, cand, rule.behind_max)
    near = np.flatnonzero(np.isfinite(d))
    behind = np.zeros(len(cand), bool)
    behind[near] = np.einsum("ij,ij->i", cand[near] - gen_pts[i[near]], gen_nrm[i[near]]) < 0
    return (d > rule.margin) & ~(behind & (d < rule.behind_max))


def uncovered_reference(cand, gen_pts, gen_nrm, rule: CoverageRule = DEFAULT_RULE) -> np.ndarray:
    """Brute-force twin of :func:`uncovered`."""
    out = np.ones(len(cand), bool)
    for m, p in enumerate(cand):
        d = np.linalg.norm(gen_pts - p, axis=1)
        if not len(d):
            continue
        j = int(np.argmin(d))
        behind = float((p - gen_pts[j]) @ gen_nrm[j]) < 0
        out[m] = d[j] > rule.margin and not (behind and d[j] < rule.behind_max)
    return out


def limit_reach(points: np.ndarray, naked: np.ndarray, reach: float = DEFAULT_RULE.kept_reach) -> np.ndarray:
    """(M, 3) float32 kept body points moved back to within ``reach`` of their naked posed points
    (M, 3), along their offset (0 or less: unchanged).

    A region-2 body point is kept because no garment covers it: the leg has left the skirt, so it
    is bare leg.  Its decoder was trained on points under the skirt and pulls it 3-13 cm towards the
    garment (where most remaining leg holes were), so the leg vanished there after all.  Within
    2 cm, 276 held-out frames through the default bundle: leg holes 3.8 -> 1.3 %, 10 of 11 motion
    classes at <= 2 % (3 before), CD 6.09 -> 6.45 (docs/RESULTS.md)."""
    points = np.asarray(points, np.float32)
    if reach <= 0 or not len(points):
        return points
    d = points - naked
    n = np.sqrt(np.einsum("ij,ij->i", d, d))
    far = n > reach
    if not far.any():
        return points
    out = points.copy()
    out[far] = naked[far] + d[far] * (reach / n[far])[:, None]
    return out


def limit_reach_reference(points, naked, reach=DEFAULT_RULE.kept_reach) -> np.ndarray:
    """:func:`limit_reach` one point at a time (tests)."""
    out = np.array(points, np.float32)
    for i in range(len(out)):
        d = np.asarray(points[i], np.float64) - np.asarray(naked[i], np.float64)
        n = float(np.sqrt((d * d).sum()))
        if reach > 0 and n > reach:
            out[i] = np.asarray(naked[i], np.float64) + d * (reach / n)
    return out


def inside_body(gen_pts: np.ndarray, body_pts: np.ndarray, body_nrm: np.ndarray,
                rule: CoverageRule = DEFAULT_RULE) -> np.ndarray:
    """(G,) bool: generated points deeper than ``rule.depth`` behind the nearest body point's surface."""
    if len(gen_pts) == 0 or len(body_pts) == 0:
        return np.zeros(len(gen_pts), bool)
    d, i = nearest_within(body_pts, gen_pts, rule.reach)  # inf beyond
    near = np.flatnonzero(np.isfinite(d))
    out = np.zeros(len(gen_pts), bool)
    out[near] = np.einsum("ij,ij->i", gen_pts[near] - body_pts[i[near]], body_nrm[i[near]]) < -rule.depth
    return out


def inside_body_reference(gen_pts, body_pts, body_nrm, rule: CoverageRule = DEFAULT_RULE) -> np.ndarray:
    """Brute-force twin of :func:`inside_body`."""
    out = np.zeros(len(gen_pts), bool)
    for k, g in enumerate(gen_pts):
        d = np.linalg.norm(body_pts - g, axis=1)
        j = int(np.argmin(d))
        out[k] = float((g - body_pts[j]) @ body_nrm[j]) < -rule.depth and d[j] < rule.reach
    return out
