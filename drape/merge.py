"""Merging the model's outputs into one clothed point cloud, and choosing which points to return.

numpy only (with ``fpsample``): training/evaluation and the service both use it, so it must not
import torch or any web framework.

One frame of the hybrid model gives

* body points (P, 3) + normals from the shape decoder, one per template body point, and
* generated points (K*M, 3) + normals from the free-form generator.

:func:`merge` keeps the body points the garment's cut map allows (``hybrid``: regions 0 and 1;
``deform-only`` and ``no-cutmap``: all of them) and appends the generated points.  Labels:
0 unclothed body (cut region 0), 1 deformed body (region 1, and region 2 when a variant keeps it),
2 generated.  The merged order is fixed for a garment: body points in template order, then the
generator's patches in order, so index ``i`` of a merged cloud is the same surface point in every
frame of that garment.

Point selection to ``n`` points:

* :func:`farthest_point_sample` -- exact FPS (``fpsample.fps_sampling``), in sampling order;
  :func:`farthest_point_sample_reference` is the readable numpy loop it is tested against.
* :func:`farthest_point_sample_fast` -- ``fpsample``'s bucket/kd-line QuickFPS, for clouds of tens
  of thousands of points (exact FPS of 48k out of 60k points takes seconds); it returns a
  well-spread subset in ascending index order, not the exact FPS set.
* "stable" selection (:class:`StableSelector`): the subset is chosen ONCE per garment and body (by
  FPS of the rest-pose result) and reused every frame, so the same output index is the same
  surface point from frame to frame (no resampling jitter).  "fps" selection resamples per frame.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

from .bundle_format import LABEL_DEFORMED, LABEL_GENERATED, LABEL_NAMES, LABEL_UNCLOTHED  # noqa: F401
from .bundle_format import MODEL_VARIANTS as VARIANTS

SELECTIONS = ("stable", "fps")

#: above this many source points, "fps" uses the bucket QuickFPS instead of exact FPS
EXACT_FPS_MAX_POINTS = 2048
#: exact FPS ("fps" selection and stable subsets below EXACT_FPS_MAX_POINTS) treats distances
#: within this many metres of the farthest as a tie (about 10 float32 ulps of a 1 m coordinate),
#: so a backend's last-bit differences cannot break an exact tie the other way
#: (:func:`farthest_point_sample_tolerant`)
FPS_TIE_TOL = 1e-6


@dataclass
class Merged:
    """A merged clothed point cloud (one frame).

    Attributes:
        points: (N, 3) float32; normals: (N, 3) float32 unit; labels: (N,) uint8.
    """

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def take(self, idx: np.ndarray) -> "Merged":
        return Merged(self.points[idx], self.normals[idx], self.labels[idx])


def body_point_mask(cut_map: np.ndarray, variant: str = "hybrid") -> np.ndarray:
    """(P,) bool: the body points a variant keeps for a garment's cut map."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    cut_map = np.asarray(cut_map)
    if variant == "hybrid":
        return cut_map != 2
    return np.ones(cut_map.shape, bool)


def merged_count(cut_map: np.ndarray, num_generated: int, variant: str = "hybrid") -> int:
    """Number of points :func:`merge` returns for a garment (body points kept + generated)."""
    gen = 0 if variant == "deform-only" else int(num_generated)
    return int(body_point_mask(cut_map, variant).sum()) + gen


def merge(body_points: np.ndarray, body_normals: np.ndarray, cut_map: np.ndarray,
          gen_points: np.ndarray | None = None, gen_normals: np.ndarray | None = None,
          variant: str = "hybrid") -> Merged:
    """Merge one frame's body and generated points.

    Args:
        body_points, body_normals: (P, 3) over all template body points.
        cut_map: (P,) uint8 region per body point (0 unclothed, 1 deformed, 2 generated).
        gen_points, gen_normals: (G, 3) generated points, or None (no generator).
        variant: ``hybrid`` (drop region-2 body points), ``deform-only`` (keep all, ignore any
            generated points), ``no-cutmap`` (keep all body points and add the generated ones).
    Returns:
        :class:`Merged` with float32 points/normals and uint8 labels.
    """
    cut_map = np.asarray(cut_map)
    P = cut_map.shape[0]
    if body_points.shape != (P, 3) or body_normals.shape != (P, 3):
        raise ValueError(f"body points/normals must be ({P}, 3), got {body_points.shape} / {body_normals.shape}")
    keep = body_point_mask(cut_map, variant)
    pts = [np.asarray(body_points[keep], np.float32)]
    nml = [np.asarray(body_normals[keep], np.float32)]
    lab = [np.where(cut_map[keep] == 0, LABEL_UNCLOTHED, LABEL_DEFORMED).astype(np.uint8)]
    if gen_points is not None and variant != "deform-only":
        if gen_normals is None or gen_points.shape != gen_normals.shape or gen_points.ndim != 2:
            raise ValueError(f"generated points/normals must both be (G, 3), got {gen_points.shape} / "
                             f"{None if gen_normals is None else gen_normals.shape}")
        pts.append(np.asarray(gen_points, np.float32))
        nml.append(np.asarray(gen_normals, np.float32))
        lab.append(np.full(len(gen_points), LABEL_GENERATED, np.uint8))
    return Merged(np.concatenate(pts), np.concatenate(nml), np.concatenate(lab))


# ------------------------------------------------------------------------------------ served points
@dataclass(frozen=True)
class ServedSet:
    """Which points of a frame are computed and returned, known before the graphs run.

    The shape decoder is asked for ``body_idx`` only (the graph's ``point_idx``: rows are gathered
    before its MLP), the generator's outputs are cut to ``gen_rows``, and :func:`merge_served`
    puts them together in merged order, so the service never decodes a body point it throws away.

    Attributes:
        body_idx: (Q,) int64 ascending body-point ids to decode (regions 0 and 1 of the cut map
            that the selection keeps; a variant that keeps region 2 includes those).  The
            per-frame coverage rule of issue 9 adds region-2 candidates here (``extra_body`` of
            :func:`served_set`) and decides in :func:`merge_served` which of them stay.
        body_labels: (Q,) uint8 labels of those points.
        gen_rows: (G',) int64 ascending rows of the generator output that are served, or None
            for all of them.
        num_generated: generator points of the garment (G).
    """

    body_idx: np.ndarray
    body_labels: np.ndarray
    gen_rows: np.ndarray | None
    num_generated: int

    def __len__(self) -> int:
        g = self.num_generated if self.gen_rows is None else len(self.gen_rows)
        return int(len(self.body_idx) + g)

    @property
    def key(self) -> tuple:
        """Hashable identity (frames with equal keys share one decoder call)."""
        return (self.body_idx.tobytes(), None if self.gen_rows is None else self.gen_rows.tobytes(), self.num_generated)


def served_set(cut_map: np.ndarray, num_generated: int, variant: str = "hybrid",
               selected: np.ndarray | None = None, extra_body: np.ndarray | None = None) -> ServedSet:
    """The points a frame serves: all merged points (``selected`` None) or the merged-cloud
    indices ``selected`` (ascending, e.g. a stable subset), split into body ids and generator rows.

    Args:
        cut_map: (P,) region per body point; num_generated: G; variant: as :func:`merge`.
        selected: ascending indices into the merged cloud (:func:`merge`'s order), or None.
        extra_body: body-point ids decoded in addition (the per-frame coverage candidates); they
            carry label ``LABEL_DEFORMED`` and come after the selected body points.
    """
    cut_map = np.asarray(cut_map)
    keep = np.flatnonzero(body_point_mask(cut_map, variant)).astype(np.int64)
    G = 0 if variant == "deform-only" else int(num_generated)
    if selected is None:
        body, gen = keep, None
    else:
        sel = np.asarray(selected, np.int64)
        nb = len(keep)
        body = keep[sel[sel < nb]]
        gen = sel[sel >= nb] - nb
    labels = np.where(cut_map[body] == 0, LABEL_UNCLOTHED, LABEL_DEFORMED).astype(np.uint8)
    if extra_body is not None and len(extra_body):
        extra = np.setdiff1d(np.asarray(extra_body, np.int64), body)
        body = np.concatenate([body, extra])
        labels = np.concatenate([labels, np.full(len(extra), LABEL_DEFORMED, np.uint8)])
    for a in (body, labels) + (() if gen is None else (gen,)):
        a.setflags(write=False)
    return ServedSet(body, labels, gen, G)


def merge_served(body_points: np.ndarray, body_normals: np.ndarray, served: ServedSet,
                 gen_points: np.ndarray | None = None, gen_normals: np.ndarray | None = None,
                 extra: tuple[np.ndarray, np.ndarray] | None = None, gen_keep: np.ndarray | None = None,
                 extra_last: bool = False) -> Merged:
    """One frame's served cloud from the decoder's rows for ``served.body_idx`` and the generator.

    Equal to ``merge(...)`` followed by ``take(selected)`` on the full outputs (tested), without
    decoding or copying the points that are not served.  This is where the per-frame coverage rule
    belongs (keep the region-2 candidates the garment does not cover, drop generated points inside
    the body): it sees both parts of the frame before they are concatenated.

    Args:
        extra: (points (E, 3), normals (E, 3)) region-2 body points the per-frame coverage keeps
            (:mod:`drape.coverage`), appended after the served body points as deformed points.
        gen_keep: (G',) bool over the served generated rows: False drops a point (inside the body).
        extra_last: put ``extra`` after the generated points instead: the served set's points come
            first in their own order, so a stable subset keeps its indices (the service's ``stable``
            coverage mode).
    """
    Q = len(served.body_idx)
    if body_points.shape != (Q, 3) or body_normals.shape != (Q, 3):
        raise ValueError(f"body points/normals must be ({Q}, 3) (the served body points), got {body_points.shape} / "
                         f"{body_normals.shape}")
    parts = [(body_points, body_normals, served.body_labels)]  # (points, normals, labels) in merged order
    kept = ([] if extra is None or not len(extra[0]) else
            [(extra[0], extra[1], np.full(len(extra[0]), LABEL_DEFORMED, np.uint8))])
    if not extra_last:
        parts += kept
    if served.num_generated and gen_points is not None:
        if gen_normals is None or gen_points.shape != gen_normals.shape or gen_points.ndim != 2:
            raise ValueError(f"generated points/normals must both be (G, 3), got {gen_points.shape} / "
                             f"{None if gen_normals is None else gen_normals.shape}")
        # np.take / np.compress: numpy's fancy indexing of (G, 3) rows costs ~5x as much
        if served.gen_rows is not None:
            gen_points, gen_normals = (np.take(a, served.gen_rows, axis=0) for a in (gen_points, gen_normals))
        if gen_keep is not None:
            gen_points, gen_normals = (np.compress(gen_keep, a, axis=0) for a in (gen_points, gen_normals))
        parts.append((gen_points, gen_normals, np.full(len(gen_points), LABEL_GENERATED, np.uint8)))
    if extra_last:
        parts += kept
    pts, nml, lab = zip(*parts)
    return Merged(np.concatenate([np.asarray(p, np.float32) for p in pts]),
                  np.concatenate([np.asarray(n, np.float32) for n in nml]), np.concatenate(lab))


# ------------------------------------------------------------------------------------ point sampling
def _check_count(n: int, total: int, name: str) -> None:
    if not 1 <= n <= total:
        raise ValueError(f"{name}: need 1 <= n <= {total} (number of points), got n={n}")


def farthest_point_sample(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Exact farthest point sampling (``fpsample.fps_sampling``).

    Args:
        points: (N, D) float coordinates; n: samples, 1 <= n <= N; start: first sample.
    Returns:
        (n,) int64 indices in sampling order (the first is ``start``).
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    _check_count(n, len(points), "farthest_point_sample")
    if n == len(points) or n == 1:  # fpsample rejects n == N
        return farthest_point_sample_reference(points, n, start)
    import fpsample

    return np.asarray(fpsample.fps_sampling(points, n, start_idx=start), dtype=np.int64)


def farthest_point_sample_reference(points: np.ndarray, n: int, start: int = 0, tol: float = 0.0) -> np.ndarray:
    """Readable exact FPS: repeatedly take the point farthest from the chosen set.

    Distances are squared and computed in float32 like ``fpsample``'s, so with ``tol=0`` both pick
    the same points (ties, which random float data do not have, go to the lowest index).  With
    ``tol > 0`` every point whose distance to the chosen set is within ``tol`` (units of the points)
    of the largest counts as tied, and the lowest index of them is taken.  Same Args/Returns as
    :func:`farthest_point_sample`.
    """
    p = np.asarray(points, np.float32)
    _check_count(n, len(p), "farthest_point_sample_reference")
    out = np.empty(n, np.int64)
    dist = np.full(len(p), np.inf, np.float32)
    cur = int(start)
    for i in range(n):
        out[i] = cur
        d = p - p[cur]
        dist = np.minimum(dist, (d * d).sum(1))
        if tol > 0:  # tied: distance within tol of the farthest (compared squared, in float32)
            far = float(np.sqrt(np.float64(dist.max())))
            tied = np.flatnonzero(dist >= np.float32(max(far - tol, 0.0) ** 2))
            cur = int(tied[0])
        else:
            cur = int(np.argmax(dist))
    return out


def farthest_point_sample_tolerant(points: np.ndarray, n: int, start: int = 0,
                                   tol: float = FPS_TIE_TOL) -> np.ndarray:
    """Exact FPS in which distances within ``tol`` of the farthest are a tie (lowest index wins).

    Why: plain FPS is chaotic at ties.  Clouds with symmetric parts (copies of one patch grid, a
    mirrored garment) have many distances that are equal in exact arithmetic but differ in their
    last bit from one backend (or CPU) to the next; one tie broken the other way changes every
    later pick.  A tolerance of a few coordinate ulps (1e-6 m; ONNX Runtime and OpenVINO differ by
    ~3e-8 m on the fake test bundle) catches those ties: a wider one (1e-5 m was tried) moves the
    decision boundary to where random clouds have many near-ties and made ``fps`` selection less
    stable under a rigid motion of the body; a relative one (1e-6 of the squared distance) was too
    narrow for the late, short distances.  Same result as
    :func:`farthest_point_sample_reference` with the same ``rtol`` (tested); numpy, in place.
    """
    p = np.ascontiguousarray(points, dtype=np.float32)
    _check_count(n, len(p), "farthest_point_sample_tolerant")
    out = np.empty(n, np.int64)
    dist = np.full(len(p), np.inf, np.float32)
    d = np.empty_like(p)
    sq = np.empty(len(p), np.float32)
    cur = int(start)
    tol = float(tol)
    for i in range(n):
        out[i] = cur
        np.subtract(p, p[cur], out=d)
        np.einsum("ij,ij->i", d, d, out=sq)
        np.minimum(dist, sq, out=dist)
        far = float(np.sqrt(np.float64(dist.max())))
        cur = int(np.argmax(dist >= np.float32(max(far - tol, 0.0) ** 2)))  # the first tied point
    return out


def farthest_point_sample_fast(points: np.ndarray, n: int, height: int = 7) -> np.ndarray:
    """Well-spread subset of ``n`` points by bucket QuickFPS (``fpsample``), ascending indices.

    Deterministic for given points (the start is index 0).  Not the exact FPS set, but of the
    same quality (tested: same covering radius within a few percent).
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    _check_count(n, len(points), "farthest_point_sample_fast")
    if n == len(points):
        return np.arange(n, dtype=np.int64)
    if n == 1:
        return np.zeros(1, np.int64)
    import fpsample

    return np.sort(np.asarray(fpsample.bucket_fps_kdline_sampling(points, n, h=height, start_idx=0), np.int64))


def select_fps(points: np.ndarray, n: int | None) -> np.ndarray:
    """Indices of ``n`` well-spread points, ascending (all points if ``n`` is None or >= N).

    Exact FPS (tie-tolerant: :func:`farthest_point_sample_tolerant`) below
    :data:`EXACT_FPS_MAX_POINTS` source points, bucket QuickFPS above.
    """
    N = len(points)
    if n is None or n >= N:
        return np.arange(N, dtype=np.int64)
    if N <= EXACT_FPS_MAX_POINTS:
        return np.sort(farthest_point_sample_tolerant(points, n))
    return farthest_point_sample_fast(points, n)


class StableSelector:
    """Per (garment, body, n) point subsets chosen once and reused (thread-safe LRU cache).

    Usage::

        sel = StableSelector(capacity=64)
        idx = sel.get(key, lambda: rest_pose_merged_points, n)   # computes once per key
        frame_points = merged.points[idx]
    """

    def __init__(self, capacity: int = 64):
        self.capacity = int(capacity)
        self._cache: OrderedDict[Hashable, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[Hashable, threading.Lock] = {}
        self.computed = 0  # how many subsets were computed (a cache-miss counter)

    def get(self, key: Hashable, rest_points: Callable[[], np.ndarray], n: int | None) -> np.ndarray:
        """Indices (ascending int64) of the stable subset for ``key`` and ``n``.

        Args:
            key: identifies garment + body (anything hashable).
            rest_points: called on a cache miss; returns the merged rest-pose points (N, 3).
            n: subset size (None: all points).
        """
        full = (key, n)
        with self._lock:
            if full in self._cache:
                self._cache.move_to_end(full)
                return self._cache[full]
            klock = self._key_locks.setdefault(full, threading.Lock())
        with klock:  # one computation per key, others wait for it
            with self._lock:
                if full in self._cache:
                    return self._cache[full]
            idx = select_fps(rest_points(), n)
            idx.setflags(write=False)
            with self._lock:
                self._cache[full] = idx
                self.computed += 1
                while len(self._cache) > self.capacity:
                    old, _ = self._cache.popitem(last=False)
                    self._key_locks.pop(old, None)
            return idx

    def __len__(self) -> int:
        return len(self._cache)


def frame_jitter(frames: list[np.ndarray]) -> float:
    """Mean frame-to-frame displacement (metres) of same-index points over a sequence.

    Args:
        frames: list of (N, 3) arrays with the same N.
    """
    if len(frames) < 2:
        return 0.0
    d = [np.linalg.norm(b.astype(np.float64) - a, axis=1).mean() for a, b in zip(frames[:-1], frames[1:])]
    return float(np.mean(d))
