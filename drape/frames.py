"""Per-vertex local frames ``vtransf`` (V, 3, 3) estimated from posed vs canonical vertices.

numpy only (the service uses this so clients need to send vertices only).

Two estimators:

* :func:`estimate_vtransf` -- the fast one.  With skinning weights it fits one rotation per bone by
  weighted Kabsch over the vertices that bone influences (weights = the template's fixed skinning
  weights), then blends the bone rotations per vertex with the same weights and projects the
  blend back onto SO(3).  Without skinning data it falls back to 1-ring fits.
* :func:`estimate_vtransf_reference` -- the same per-bone fit written as a plain loop over bones,
  kept as the readable reference the fast version is tested against.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass

import numpy as np

from .template import BodyTemplate


def polar_rotation(m: np.ndarray) -> np.ndarray:
    """Nearest rotation (SO(3)) to each matrix.

    Args:
        m: (..., 3, 3) float.
    Returns:
        (..., 3, 3) rotations R = U diag(1, 1, det(U V^T)) V^T of the SVD m = U S V^T.
    """
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def polar_rotation_newton(m: np.ndarray, iterations: int = 12, tol: float | None = None, dtype=np.float64) -> np.ndarray:
    """Fast polar rotation for matrices near SO(3) (blends of rotations), by the scaled Newton
    iteration R <- (g R + R^-T / g) / 2, g = |det R|^(-1/3), the inverse-transpose written as
    cofactor / determinant, stopping when no entry moves by more than ``tol``.

    Structure of arrays: the nine entries are (N,) float64 rows, so every step is a handful of
    flat element-wise operations (no (N, 3, 3) temporaries, no np.cross); the determinant scaling
    takes blends of rotations to 1e-10 in 3-4 steps instead of 5 unscaled ones.

    ``dtype=np.float32`` runs the same steps in single precision (half the memory traffic; what the
    service's float32 vtransf needs): it stops once a step moves no entry by more than 2e-4, since
    the iteration converges quadratically the next error is ~(2e-4)^2, under float32's own rounding
    (equals the SVD to ~1e-6; 3 steps on Anny's skinning blends instead of 4).

    Args:
        m: (..., 3, 3) float with positive determinant.
        iterations: at most this many steps.
        tol: stop when no entry moves by more than this (default 1e-10, float32: 2e-4).
        dtype: np.float64 or np.float32, the arithmetic and the result.
    Returns:
        (..., 3, 3) rotations in ``dtype``; float64 equals :func:`polar_rotation` (the SVD reference) to
        ~1e-9, float32 to ~1e-6.
    """
    dtype = np.dtype(dtype)
    if tol is None:
        tol = 2e-4 if dtype == np.float32 else 1e-10
    shape = m.shape
    r = np.ascontiguousarray(np.asarray(m, dtype).reshape(-1, 9).T)  # (9, N)
    c = np.empty_like(r)
    for _ in range(iterations):
        a, b, cc, d, e, f, g, h, i = r
        np.subtract(e * i, f * h, out=c[0])
        np.subtract(f * g, d * i, out=c[1])
        np.subtract(d * h, e * g, out=c[2])
        np.subtract(cc * h, b * i, out=c[3])
        np.subtract(a * i, cc * g, out=c[4])
        np.subtract(b * g, a * h, out=c[5])
        np.subtract(b * f, cc * e, out=c[6])
        np.subtract(cc * d, a * f, out=c[7])
        np.subtract(a * e, b * d, out=c[8])
        det = a * c[0] + b * c[1] + cc * c[2]
        gam = np.cbrt(np.abs(det)) ** -1.0
        new = 0.5 * (gam * r + c * (1.0 / (gam * det)))
        moved = float(np.abs(new - r).max()) if r.size else 0.0
        r = new
        if moved <= tol:
            break
    return r.T.reshape(shape)


def polar_rotation_newton_reference(m: np.ndarray, iterations: int = 5) -> np.ndarray:
    """The unscaled Newton iteration R <- (R + R^-T) / 2 on (..., 3, 3) arrays (the readable form of
    :func:`polar_rotation_newton`, the estimator's version before issue 10's second round)."""
    r = m.astype(np.float64, copy=True)
    for _ in range(iterations):
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        cof = np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=-2)
        det = np.einsum("...i,...i->...", a, cof[..., 0, :])
        r = 0.5 * (r + cof / det[..., None, None])
    return r


def kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum_i w_i |R (src_i - src_bar) - (dst_i - dst_bar)|^2.

    Args:
        src, dst: (N, 3); w: (N,) non-negative weights.
    Returns:
        (3, 3) rotation.
    """
    ws = w.sum()
    cs = (w[:, None] * src).sum(0) / ws
    cd = (w[:, None] * dst).sum(0) / ws
    h = ((src - cs) * w[:, None]).T @ (dst - cd)  # (3,3) sum w s d^T
    return polar_rotation(h.T)


def _bone_order(parents: np.ndarray) -> tuple[int, ...]:
    """Bones ordered so that every parent comes before its children (cached per parents array:
    0.076 ms of recursion for Anny's 104 bones on every estimate otherwise, 0.002 so)."""
    return _bone_order_of(np.ascontiguousarray(parents, np.int64).tobytes())


@functools.lru_cache(maxsize=16)
def _bone_order_of(parents: bytes) -> tuple[int, ...]:
    return tuple(_bone_order_uncached(np.frombuffer(parents, np.int64)))


def _bone_order_uncached(parents: np.ndarray) -> list[int]:
    order, seen = [], set()

    def visit(b: int) -> None:
        if b in seen:
            return
        p = int(parents[b])
        if p >= 0:
            visit(p)
        seen.add(b)
        order.append(b)

    for b in range(len(parents)):
        visit(b)
    return order


def _fallback_to_parents(rot: np.ndarray, ok: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Replace rotations of badly conditioned bones by their nearest well-conditioned ancestor's."""
    rot = rot.copy()
    for b in _bone_order(parents):
        if not ok[b]:
            p = int(parents[b])
            rot[b] = rot[p] if p >= 0 else np.eye(3)
    return rot


def _conditioned(w_sum: np.ndarray, sv: np.ndarray, min_weight: float, min_ratio: float) -> np.ndarray:
    return (w_sum > min_weight) & (sv[:, 1] > min_ratio * np.maximum(sv[:, 0], 1e-20))


def _weight_matrix(skin_idx: np.ndarray, skin_w: np.ndarray, bones: int):
    """(J, V) scipy CSR matrix of skinning weights."""
    from scipy.sparse import csr_matrix

    V, K = skin_idx.shape
    return csr_matrix((skin_w.reshape(-1).astype(np.float64), (skin_idx.reshape(-1), np.repeat(np.arange(V), K))),
                      shape=(bones, V))


def bone_rotations(posed: np.ndarray, canonical: np.ndarray, skin_idx: np.ndarray, skin_w: np.ndarray,
                   parents: np.ndarray, min_weight: float = 1.0, min_ratio: float = 1e-3,
                   weight_matrix=None) -> np.ndarray:
    """Per-bone weighted Kabsch rotations, vectorised over bones.

    Args:
        posed, canonical: (V, 3) float.
        skin_idx: (V, K) int bone ids; skin_w: (V, K) float weights; parents: (J,) int.
        min_weight: a bone whose weights sum to less than this takes its parent's rotation;
        min_ratio: so does one whose point spread is nearly degenerate (second/first singular value).
        weight_matrix: optional precomputed ``_weight_matrix(skin_idx, skin_w, J)`` (the same weights).
    Returns:
        (J, 3, 3) float64 rotations taking canonical to posed directions.
    """
    J = len(parents)
    c = canonical.astype(np.float64)
    p = posed.astype(np.float64)
    Wm = weight_matrix if weight_matrix is not None else _weight_matrix(skin_idx, skin_w, J)  # (J, V) sparse
    feats = np.concatenate([np.ones((len(c), 1)), c, p, (c[:, :, None] * p[:, None, :]).reshape(-1, 9)], 1)
    acc = np.asarray(Wm @ feats)  # (J, 16): weight sum, sum w c, sum w p, sum w c p^T
    return _rotations_from_moments(acc[:, 0], acc[:, 1:4], acc[:, 4:7], acc[:, 7:].reshape(J, 3, 3), parents,
                                   min_weight, min_ratio)


def _rotations_from_moments(W: np.ndarray, sum_c: np.ndarray, sum_p: np.ndarray, sum_cp: np.ndarray,
                            parents: np.ndarray, min_weight: float, min_ratio: float) -> np.ndarray:
    """Kabsch rotations from each bone's weighted moments: W (J,) weight sums, sum_c / sum_p (J, 3)
    weighted sums of the canonical / posed points, sum_cp (J, 3, 3) sum w c p^T (overwritten)."""
    safe = np.maximum(W, 1e-12)
    cbar, pbar = sum_c / safe[:, None], sum_p / safe[:, None]
    H = sum_cp
    H -= W[:, None, None] * cbar[:, :, None] * pbar[:, None, :]  # sum w (c-cbar)(p-pbar)^T
    live = np.flatnonzero(W > min_weight)  # the others take their parents' rotations anyway
    rot = np.tile(np.eye(3), (len(W), 1, 1))
    ok = np.zeros(len(W), bool)
    if len(live):
        u, sv, vt = np.linalg.svd(np.swapaxes(H[live], 1, 2))  # one SVD: the polar part and the spread
        d = np.sign(np.linalg.det(u @ vt))
        u[..., :, 2] *= np.where(d == 0, 1.0, d)[..., None]
        rot[live] = u @ vt
        ok[live] = _conditioned(W[live], sv, min_weight, min_ratio)
    return _fallback_to_parents(rot, ok, parents)


@dataclass(frozen=True)
class RestMoments:
    """The rest body's share of :func:`bone_rotations`' moments, built once (:func:`rest_moments`).

    The per-bone sums that involve only the canonical points (the weight sums, sum w c) do not change
    from frame to frame, and sum w c p^T is linear in the posed points: one sparse (4J, C) product
    with the posed points gives sum w p and sum w c p^T at once, instead of building the (C, 16)
    features of every vertex each frame.

    Attributes:
        stacked: (4J, C) sparse: the fit weights W, then W * c_x, W * c_y, W * c_z (per column).
        w_sum: (J,) float64 weight sums; sum_c: (J, 3) float64 sum w c.
    """

    stacked: object
    w_sum: np.ndarray
    sum_c: np.ndarray


def rest_moments(canonical: np.ndarray, weight_matrix) -> RestMoments:
    """:class:`RestMoments` of the rest points ``canonical`` (C, 3) under the (J, C) fit weights."""
    from scipy.sparse import diags, vstack

    c = np.asarray(canonical, np.float64)
    W = weight_matrix.tocsr()
    stacked = vstack([W] + [W @ diags(c[:, a]) for a in range(3)]).tocsr()
    return RestMoments(stacked, np.asarray(W.sum(1)).ravel(), np.asarray(W @ c))


def bone_rotations_rest(posed: np.ndarray, rest: RestMoments, parents: np.ndarray, min_weight: float = 1.0,
                        min_ratio: float = 1e-3) -> np.ndarray:
    """:func:`bone_rotations` of posed points (C, 3) against the rest body of ``rest`` (the same
    rotations, to float64 rounding; tested)."""
    J = len(parents)
    acc = np.asarray(rest.stacked @ np.asarray(posed, np.float64))  # (4J, 3)
    sum_cp = np.ascontiguousarray(acc[J:].reshape(3, J, 3).transpose(1, 0, 2))  # [j, a, b] = sum w c_a p_b
    return _rotations_from_moments(rest.w_sum, rest.sum_c, acc[:J], sum_cp, parents, min_weight, min_ratio)


def bone_rotations_reference(posed, canonical, skin_idx, skin_w, parents, min_weight=1.0, min_ratio=1e-3):
    """Same as :func:`bone_rotations`, one bone at a time (readable reference)."""
    J = len(parents)
    rot = np.tile(np.eye(3), (J, 1, 1))
    ok = np.zeros(J, bool)
    for bone in range(J):
        wv = (skin_w * (skin_idx == bone)).sum(1).astype(np.float64)
        if wv.sum() <= min_weight:
            continue
        sel = wv > 0
        src, dst, ww = canonical[sel].astype(np.float64), posed[sel].astype(np.float64), wv[sel]
        cs = (ww[:, None] * src).sum(0) / ww.sum()
        cd = (ww[:, None] * dst).sum(0) / ww.sum()
        h = ((src - cs) * ww[:, None]).T @ (dst - cd)
        s = np.linalg.svd(h, compute_uv=False)
        if s[1] <= min_ratio * max(s[0], 1e-20):
            continue
        rot[bone] = kabsch(src, dst, ww)
        ok[bone] = True
    return _fallback_to_parents(rot, ok, parents)


def blend_rotations(bone_rot: np.ndarray, skin_idx: np.ndarray, skin_w: np.ndarray,
                    fast: bool = True, blend_matrix=None, dtype=np.float64) -> np.ndarray:
    """(V, 3, 3) float32: polar part of sum_k w_vk R_{b_vk}.

    ``fast``: the polar part by :func:`polar_rotation_newton` (its steps in ``dtype``: float64 for the
    dataset's ground-truth frames, whose cloth simulation amplifies any change; float32 for the
    service's per-frame estimate), and with ``blend_matrix`` (the
    transposed :func:`_weight_matrix` of ``skin_w``, (V, J) sparse, cached per template by
    :func:`estimate_vtransf`) the blend as one sparse (V, J) @ (J, 9) product; otherwise the
    reference: a gather + einsum and the SVD.
    """
    if fast and blend_matrix is not None:
        J = len(bone_rot)
        m = np.asarray(blend_matrix @ np.asarray(bone_rot, np.float64).reshape(J, 9)).reshape(-1, 3, 3)
    else:
        m = np.einsum("vk,vkij->vij", skin_w.astype(np.float64), bone_rot[skin_idx])
    if fast:  # dtype float32: the service's estimate (within 2e-6 of the SVD, tests/test_frames.py)
        return polar_rotation_newton(m, dtype=dtype).astype(np.float32, copy=False)
    return polar_rotation(m).astype(np.float32)


def one_ring_vtransf(posed: np.ndarray, canonical: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Geometry-only fallback: one Kabsch fit per vertex over its 1-ring (V, 3, 3) float32."""
    V = len(canonical)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    i, j = e[:, 0], e[:, 1]
    dc = (canonical[j] - canonical[i]).astype(np.float64)
    dp = (posed[j] - posed[i]).astype(np.float64)
    H = np.zeros((V, 3, 3))
    np.add.at(H, i, dc[:, :, None] * dp[:, None, :])
    return polar_rotation(np.swapaxes(H, 1, 2)).astype(np.float32)


#: the per-bone fits weight each vertex by w**FIT_POWER: vertices a bone dominates count most, blend
#: zones least.  Measured on 30 random Anny poses and shapes: power 1 -> 96.7% of vertices within
#: 5 degrees of the skinning frames, 2 -> 98.5%, 3 -> 99.0%, 4 -> 99.1%.
FIT_POWER = 3


def _fit_weights(template: BodyTemplate):
    """w**FIT_POWER (V, K), its (J, V) sparse matrix and the (V, J) blend matrix of the plain
    weights, built once per template (they depend on nothing else) and kept on the template
    object, so per-frame estimates do not rebuild them."""
    cached = template.__dict__.get("_fit_weights")
    if cached is None:
        w = template.skin_w ** FIT_POWER
        J = len(template.bone_names)
        cached = (w, _weight_matrix(template.skin_idx, w, J),
                  _weight_matrix(template.skin_idx, template.skin_w, J).T.tocsr())
        template.__dict__["_fit_weights"] = cached
    return cached


@dataclass(frozen=True)
class VtransfRows:
    """What :func:`estimate_vtransf` needs to estimate the rows ``vertices`` only (:func:`vtransf_rows`).

    Attributes:
        vertices: (N,) int64 ascending vertex ids.
        fit: (J, C) sparse fit weights, rows zero for the bones that skin none of ``vertices`` (they
            fall back to their parents, unused), columns the C vertices the other bones weight.
        cols: (C,) int64 those vertices.
        blend: (N, J) sparse blend weights of ``vertices``.
        rest: the template's own rest body's moments over ``cols`` (:class:`RestMoments`), used when
            :func:`estimate_vtransf` is given no canonical body.
    """

    vertices: np.ndarray
    fit: object
    cols: np.ndarray
    blend: object
    rest: RestMoments | None = None


def vtransf_rows(template: BodyTemplate, vertices: np.ndarray) -> VtransfRows:
    """The restricted fit and blend of ``vertices`` (ascending ids) for a skinning template, built once
    by the caller (the service's engine, at load) and passed to every :func:`estimate_vtransf`."""
    if not template.has_skinning:
        raise ValueError("vtransf_rows needs a template with skinning weights")
    vertices = np.asarray(vertices, np.int64)
    _, wm, bm = _fit_weights(template)
    bones = np.unique(template.skin_idx[vertices][template.skin_w[vertices] > 0])
    keep = np.zeros(wm.shape[0], bool)
    keep[bones] = True
    sub = wm.multiply(keep[:, None]).tocsr()  # zero rows for the bones no wanted vertex uses
    sub.eliminate_zeros()
    cols = np.unique(sub.indices).astype(np.int64)
    fit = sub[:, cols].tocsr()
    rest = rest_moments(np.asarray(template.verts, np.float32)[cols], fit)
    return VtransfRows(vertices, fit, cols, bm[vertices].tocsr(), rest)


def estimate_vtransf(posed: np.ndarray, canonical: np.ndarray | None, template: BodyTemplate,
                     rows: VtransfRows | None = None) -> np.ndarray:
    """Per-vertex local->world rotations of a posed body.

    Args:
        posed: (V, 3) float posed vertices (any translation / orientation).
        canonical: (V, 3) float the same body in its rest pose; None: the template's own rest body
            (``template.verts`` as float32; with ``rows``, its moments are precomputed there:
            :class:`RestMoments`, about half the time of the estimate).
        template: the body template (its skinning weights, if any, are used).
        rows: optional :func:`vtransf_rows` of this template: only the rows of its vertices are
            estimated (the same rotations as the full estimate: each needed bone is fitted on all
            the vertices it weights), the other rows are the identity.  The service asks for the
            vertices under the body points its shape decoder moves (the head, hands and feet, 72 %
            of Anny's vertices, are served as the posed surface).  Ignored by templates without
            skinning, which estimate every row.
    Returns:
        (V, 3, 3) float32 rotations.
    """
    if canonical is None and not (template.has_skinning and rows is not None and rows.rest is not None):
        canonical = np.asarray(template.verts, np.float32)
    if template.has_skinning:
        if rows is not None:
            if canonical is None:
                rot = bone_rotations_rest(posed[rows.cols], rows.rest, template.bone_parents, min_weight=0.1)
            else:
                rot = bone_rotations(posed[rows.cols], canonical[rows.cols], template.skin_idx, None,
                                     template.bone_parents, min_weight=0.1, weight_matrix=rows.fit)
            out = np.empty((len(posed), 3, 3), np.float32)
            out[:] = np.eye(3, dtype=np.float32)
            out[rows.vertices] = blend_rotations(rot, template.skin_idx, template.skin_w, blend_matrix=rows.blend,
                                                 dtype=np.float32)
            return out
        w, wm, bm = _fit_weights(template)
        rot = bone_rotations(posed, canonical, template.skin_idx, w, template.bone_parents, min_weight=0.1,
                             weight_matrix=wm)
        return blend_rotations(rot, template.skin_idx, template.skin_w, blend_matrix=bm, dtype=np.float32)
    return one_ring_vtransf(posed, canonical, template.faces)


def skinning_vtransf(bone_poses: np.ndarray, rest_bone_poses: np.ndarray, skin_idx: np.ndarray,
                     skin_w: np.ndarray) -> np.ndarray:
    """Ground-truth frames from skinning: polar part of sum_b w_vb G_b inv(G_b^rest).

    Args:
        bone_poses: (J, 4, 4) posed world bone transforms; rest_bone_poses: (J, 4, 4).
    Returns:
        (V, 3, 3) float32.
    """
    rel = bone_poses.astype(np.float64) @ np.linalg.inv(rest_bone_poses.astype(np.float64))
    return blend_rotations(rel[:, :3, :3], skin_idx, skin_w)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,) angle in degrees of a^T b for (..., 3, 3) rotations."""
    tr = np.einsum("...ij,...ij->...", a.astype(np.float64), b.astype(np.float64))
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))
