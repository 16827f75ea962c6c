"""Point-cloud operators: sampling and grouping (numpy, run once per template) and the gathers the
networks are made of (torch, exportable).

FreeCloth groups points in CANONICAL space, so every sampling index, neighbourhood and
interpolation weight depends on the template only.  The numpy functions below build those tables
once (:mod:`models.precompute`); the torch functions turn them into plain ``Gather``/``MatMul``
graphs.  Each fast function has a readable reference twin (``*_reference``) that the tests
compare it with.

Conventions: ``N`` source points, ``S`` sampled centroids, ``K`` neighbours, ``C`` channels.
"""

from __future__ import annotations

import numpy as np
import torch

# ---------------------------------------------------------------------------------------------
# farthest point sampling (numpy): one home, the shared core (drape/merge.py), so the template
# tables, evaluation and the service pick points by the same code
from drape.merge import (farthest_point_sample, farthest_point_sample_fast,  # noqa: E402,F401
                         farthest_point_sample_reference)


# ---------------------------------------------------------------------------------------------
# neighbourhoods (numpy)


def ball_query(points: np.ndarray, centres: np.ndarray, radius: float, k: int) -> np.ndarray:
    """The ``k`` nearest points within ``radius`` of each centre (scipy cKDTree).

    Differs from the CUDA ball query of PointNet++ (``pointnet2_ops``), which takes the first ``k``
    points within the radius *in index order*: with an arbitrary vertex order that choice is
    arbitrary, so here the ``k`` nearest ones are kept.  Slots left empty (fewer than ``k`` points
    in the ball) repeat the nearest point, as the CUDA op repeats its first hit.  A centre that is
    itself one of ``points`` always has at least itself.

    Args:
        points: (N, 3) float; centres: (S, 3) float; radius: metres; k: neighbours, k <= N.
    Returns:
        (S, k) int64 indices into ``points``, nearest first.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    centres = np.asarray(centres, np.float64)
    if k > len(points):
        raise ValueError(f"ball_query: k={k} exceeds the number of points {len(points)}")
    dist, idx = cKDTree(points).query(centres, k=k)
    dist, idx = dist.reshape(len(centres), k), idx.reshape(len(centres), k)
    outside = dist > radius
    idx = np.where(outside, idx[:, :1], idx)
    return idx.astype(np.int64)


def ball_query_reference(points: np.ndarray, centres: np.ndarray, radius: float, k: int) -> np.ndarray:
    """Brute force :func:`ball_query` (full distance matrix, stable sort).  Same Args/Returns."""
    p = np.asarray(points, np.float64)
    c = np.asarray(centres, np.float64)
    d = np.sqrt(((c[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    dk = np.take_along_axis(d, order, 1)
    return np.where(dk > radius, order[:, :1], order).astype(np.int64)


def three_nn_weights(points: np.ndarray, known: np.ndarray, eps: float = 1e-8) -> tuple[np.ndarray, np.ndarray]:
    """3-NN inverse-distance interpolation weights (PointNet++ feature propagation).

    Like ``pointnet2_ops.three_nn`` + ``three_interpolate``: weights are 1 / (squared distance + eps)
    normalised to sum to 1 over the 3 nearest known points.

    Args:
        points: (N, 3) points to interpolate at; known: (S, 3) points carrying the features, S >= 3.
    Returns:
        idx (N, 3) int64 into ``known``, weight (N, 3) float32 (rows sum to 1).
    """
    from scipy.spatial import cKDTree

    if len(known) < 3:
        raise ValueError(f"three_nn_weights: need at least 3 known points, got {len(known)}")
    d, idx = cKDTree(np.asarray(known, np.float64)).query(np.asarray(points, np.float64), k=3)
    return idx.astype(np.int64), _idw(d)


def three_nn_weights_reference(points: np.ndarray, known: np.ndarray, eps: float = 1e-8):
    """Brute force :func:`three_nn_weights`.  Same Args/Returns."""
    p = np.asarray(points, np.float64)
    q = np.asarray(known, np.float64)
    d = np.sqrt(((p[:, None, :] - q[None, :, :]) ** 2).sum(-1))
    idx = np.argsort(d, axis=1, kind="stable")[:, :3]
    return idx.astype(np.int64), _idw(np.take_along_axis(d, idx, 1), eps)


def _idw(d: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    # pointnet2_ops three_nn returns squared distances; the interpolation uses 1 / (d2 + eps)
    w = 1.0 / (d.astype(np.float64) ** 2 + eps)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# exportable torch gathers


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of a batch of point sets, indices shared by the batch.

    Written as ``index_select`` on the flattened indices, which exports to one ONNX ``Gather``
    (axis 1) rather than ``x[:, idx]``'s Transpose + GatherND.

    Args:
        x: (B, N, *C) values.
        idx: (*I) int64 indices into N (per-sample indices: :func:`batch_gather`).
    Returns:
        (B, *I, *C).
    """
    out = torch.index_select(x, 1, idx.reshape(-1))
    return out.reshape(x.shape[:1] + idx.shape + x.shape[2:])


def batch_gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Per-sample rows: ``out[b, ...] = x[b, idx[b, ...]]``.

    Args:
        x: (B, N, *C); idx: (B, *I) int64.
    Returns:
        (B, *I, *C).
    """
    B, N = x.shape[:2]
    offset = (torch.arange(B, device=x.device) * N).view((B,) + (1,) * (idx.dim() - 1))
    return x.reshape((B * N,) + x.shape[2:])[idx + offset]


def gather_reference(x: torch.Tensor, idx: torch.Tensor, per_sample: bool = False) -> torch.Tensor:
    """Loop version of :func:`gather` / :func:`batch_gather`."""
    out = []
    for b in range(x.shape[0]):
        i = idx[b] if per_sample else idx
        out.append(torch.stack([x[b, j] for j in i.reshape(-1).tolist()]).reshape(i.shape + x.shape[2:]))
    return torch.stack(out)


def group(x: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """Neighbourhood features (ball query grouping).

    Args:
        x: (B, N, C); neighbours: (S, K) int64 into N.
    Returns:
        (B, S, K, C).
    """
    return gather(x, neighbours)


def interpolate(x: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted sum of rows (3-NN feature propagation, barycentric interpolation).

    Args:
        x: (B, S, *C) values at S known points.
        idx: (N, J) int64 into S; weight: (N, J) float (J = 3 neighbours or triangle corners).
    Returns:
        (B, N, *C): out[b, n] = sum_j weight[n, j] * x[b, idx[n, j]].
    """
    g = gather(x, idx)  # (B, N, J, *C)
    w = weight.reshape(weight.shape + (1,) * (x.dim() - 2)).to(g.dtype)
    return (g * w).sum(2)


def interpolate_reference(x: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Loop version of :func:`interpolate`."""
    B, N = x.shape[0], idx.shape[0]
    out = torch.zeros((B, N) + x.shape[2:], dtype=x.dtype)
    for n in range(N):
        for j in range(idx.shape[1]):
            out[:, n] += weight[n, j] * x[:, idx[n, j]]
    return out


# ---------------------------------------------------------------------------------------------
# nearest neighbours for losses (torch, chunked: never an N x M matrix of tens of thousands squared)


@torch.no_grad()
def nearest_neighbours(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096,
                       method: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the nearest point of the other set, both directions.

    Only indices are computed here (no gradient); losses gather the matched points afterwards,
    which gives the usual chamfer gradient.  Two methods, neither builds an N x M matrix:

    * ``"kdtree"``: scipy cKDTree per sample (CPU; about 20x faster than cdist on 2 cores);
    * ``"cdist"``: blocks of ``chunk`` rows of ``a`` against all of ``b`` (memory ``chunk * M``),
      reduced along both axes (GPU).

    Args:
        a: (B, N, 3); b: (B, M, 3) float.
        chunk: rows of ``a`` per block (cdist).
        method: ``"auto"`` (kdtree on CPU, cdist elsewhere), ``"kdtree"`` or ``"cdist"``.
    Returns:
        a_to_b (B, N) int64 (nearest point of b to each point of a), b_to_a (B, M) int64.
    """
    if method == "auto":
        method = "kdtree" if a.device.type == "cpu" else "cdist"
    if method == "kdtree":
        return _kdtree_nn(a, b, both=True)
    if method != "cdist":
        raise ValueError(f"nearest_neighbours: method must be auto, kdtree or cdist, got {method!r}")
    B, N, _ = a.shape
    M = b.shape[1]
    a_to_b = torch.empty(B, N, dtype=torch.long, device=a.device)
    best = torch.full((B, M), float("inf"), dtype=a.dtype, device=a.device)
    b_to_a = torch.zeros(B, M, dtype=torch.long, device=a.device)
    for s in range(0, N, chunk):
        d = torch.cdist(a[:, s:s + chunk], b)  # (B, n, M)
        a_to_b[:, s:s + chunk] = d.argmin(2)
        dmin, amin = d.min(1)  # (B, M)
        better = dmin < best
        best = torch.where(better, dmin, best)
        b_to_a = torch.where(better, amin + s, b_to_a)
    return a_to_b, b_to_a


def _kdtree_nn(a: torch.Tensor, b: torch.Tensor, both: bool):
    from scipy.spatial import cKDTree

    an = a.detach().cpu().double().numpy()
    bn = b.detach().cpu().double().numpy()
    ab = np.stack([cKDTree(bn[i]).query(an[i], workers=-1)[1] for i in range(len(an))])
    ab = torch.as_tensor(ab, dtype=torch.long, device=a.device)
    if not both:
        return ab
    ba = np.stack([cKDTree(an[i]).query(bn[i], workers=-1)[1] for i in range(len(an))])
    return ab, torch.as_tensor(ba, dtype=torch.long, device=a.device)


@torch.no_grad()
def nearest_neighbours_reference(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-matrix :func:`nearest_neighbours` (small inputs only).  Same Args/Returns."""
    d = ((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(-1)
    return d.argmin(2), d.argmin(1)


@torch.no_grad()
def nearest_one_way(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096, method: str = "auto") -> torch.Tensor:
    """(B, N) int64 nearest point of ``b`` (B, M, 3) to each point of ``a`` (B, N, 3).

    Same methods as :func:`nearest_neighbours`.
    """
    if method == "auto":
        method = "kdtree" if a.device.type == "cpu" else "cdist"
    if method == "kdtree":
        return _kdtree_nn(a, b, both=False)
    out = torch.empty(a.shape[:2], dtype=torch.long, device=a.device)
    for s in range(0, a.shape[1], chunk):
        out[:, s:s + chunk] = torch.cdist(a[:, s:s + chunk], b).argmin(2)
    return out
