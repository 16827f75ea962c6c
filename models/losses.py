"""Training losses of the hybrid model (FreeCloth's code, ``FreeClothModel.training_step``).

Nearest neighbours are found without gradient (:func:`models.ops.nearest_neighbours`: a KD-tree on
CPU, chunked cdist elsewhere -- never an N x M matrix) and the matched points are gathered
afterwards, which gives the usual chamfer gradient.
"""

from __future__ import annotations

import math

import torch

from .config import LossConfig
from .ops import batch_gather, nearest_neighbours, nearest_one_way


def chamfer_terms(pred: torch.Tensor, pred_n: torch.Tensor, gt: torch.Tensor, gt_n: torch.Tensor,
                  bidirectional_normals: bool = True, chunk: int = 4096,
                  weights: torch.Tensor | None = None,
                  matches: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """POP / FreeCloth point and normal terms.

    m2s = mean_p ((x_NN(p) - p) . n_NN(p))^2   (squared point-to-plane, prediction -> GT)
    s2m = mean_x |x - p_NN'(x)|^2              (squared distance, GT -> prediction)
    nml = mean_p mean_xyz |n_p - n_NN(p)|      (L1; with ``bidirectional_normals`` averaged with
                                                the GT -> prediction direction, as the code does)

    Args:
        pred, pred_n: (B, N, 3) predicted points and unit normals.
        gt, gt_n: (B, M, 3) GT scan points and unit normals.
        weights: (B, N) float32 per predicted point weights of m2s (mean 1), or None (all 1).
        matches: ``nearest_neighbours(pred, gt)`` when the caller has it, or None (found here).
    Returns:
        dict of scalar tensors m2s, s2m, nml (means over points and batch).
    """
    p2g, g2p = nearest_neighbours(pred, gt, chunk=chunk) if matches is None else matches
    g = batch_gather(gt, p2g)
    gn = batch_gather(gt_n, p2g)
    e = ((g - pred) * gn).sum(-1) ** 2  # (B, N)
    m2s = (e if weights is None else e * weights).mean()
    s2m = ((gt - batch_gather(pred, g2p)) ** 2).sum(-1).mean()
    nml = (pred_n - gn).abs().mean()
    if bidirectional_normals:
        nml = 0.5 * (nml + (gt_n - batch_gather(pred_n, g2p)).abs().mean())
    return {"m2s": m2s, "s2m": s2m, "nml": nml}


def collision_loss(points: torch.Tensor, body_verts: torch.Tensor, body_normals: torch.Tensor,
                   margin: float = 0.005, chunk: int = 4096) -> torch.Tensor:
    """Penetration of generated points into the posed body deeper than ``margin``.

    Signed distance approximated with the nearest posed body VERTEX and its vertex normal:
    sdf(p) = (p - v) . n_v (negative inside).  The reference uses kaolin's exact point-to-mesh
    distance and sign test; near the surface (where the margin matters) the two agree to the
    mesh's curvature error.  As in the code, points with sdf > -margin count zero and the others
    count |sdf| (not the excess); the loss is a SUM over points, a mean over the batch.

    Args:
        points: (B, N, 3) generated points; body_verts, body_normals: (B, V, 3).
    Returns:
        () tensor.
    """
    nn_idx = nearest_one_way(points, body_verts, chunk=chunk)
    v = batch_gather(body_verts, nn_idx)
    n = batch_gather(body_normals, nn_idx)
    sdf = ((points - v) * n).sum(-1)
    pen = torch.relu(-sdf) * (sdf < -margin).to(sdf.dtype)
    return pen.sum(1).mean()


def expansion_loss(gen_points: torch.Tensor, patches: int, rows: int, cols: int, factor: float = 1.5) -> torch.Tensor:
    """MSN's expansion penalty on the generator's patch lattices: edges between grid neighbours longer
    than ``factor`` x their patch's mean edge (the mean without gradient) count their excess.

    A patch is a (rows, cols) lattice (:func:`models.networks.unit_grid`, rows vary the first
    coordinate: point ``r * cols + c``); a patch stretched over a gap leaves sparse, uneven points
    that the chamfer terms do not see.

    Args:
        gen_points: (B, patches * rows * cols, 3).
    Returns:
        () mean excess over every edge of every patch (metres).
    """
    B = gen_points.shape[0]
    p = gen_points.reshape(B, patches, rows, cols, 3)
    e = torch.cat([(p[:, :, 1:] - p[:, :, :-1]).norm(dim=-1).reshape(B, patches, -1),
                   (p[:, :, :, 1:] - p[:, :, :, :-1]).norm(dim=-1).reshape(B, patches, -1)], -1)
    mean = e.mean(-1, keepdim=True).detach()
    return torch.relu(e - factor * mean).mean()


def expansion_loss_reference(gen_points, patches, rows, cols, factor=1.5):
    """:func:`expansion_loss` one edge at a time (tests)."""
    B = gen_points.shape[0]
    total, n = 0.0, 0
    for b in range(B):
        for k in range(patches):
            edges = []
            for r in range(rows):
                for c in range(cols):
                    i = k * rows * cols + r * cols + c
                    if r + 1 < rows:
                        edges.append(float((gen_points[b, i + cols] - gen_points[b, i]).norm()))
                    if c + 1 < cols:
                        edges.append(float((gen_points[b, i + 1] - gen_points[b, i]).norm()))
            m = sum(edges) / len(edges)
            total += sum(max(0.0, x - factor * m) for x in edges)
            n += len(edges)
    return total / n


def patch_areas(gen_points: torch.Tensor, patches: int, rows: int, cols: int) -> torch.Tensor:
    """(B, patches) surface area of each patch's lattice: the sum of its cells' parallelogram areas
    |(p[r+1, c] - p[r, c]) x (p[r, c+1] - p[r, c])| (metres^2).

    Args:
        gen_points: (B, patches * rows * cols, 3), lattices as in :func:`expansion_loss`.
    """
    return cell_areas(gen_points, patches, rows, cols).sum((2, 3))


def cell_areas(gen_points: torch.Tensor, patches: int, rows: int, cols: int) -> torch.Tensor:
    """(B, patches, rows - 1, cols - 1) each lattice cell's parallelogram area (metres^2; clamped
    away from 0 so that its gradient stays finite)."""
    B = gen_points.shape[0]
    p = gen_points.reshape(B, patches, rows, cols, 3)
    o = p[:, :, :-1, :-1]
    cell = torch.linalg.cross(p[:, :, 1:, :-1] - o, p[:, :, :-1, 1:] - o, dim=-1)
    return (cell * cell).sum(-1).clamp_min(1e-20).sqrt()


def lattice_point_weights(gen_points: torch.Tensor, patches: int, rows: int, cols: int,
                          cap: float = 10.0) -> torch.Tensor:
    """(B, patches * rows * cols) detached weights of mean 1 per sample: the area of the lattice cell
    each point opens (the last row and column take their neighbour's), over the sample's mean cell
    area, capped at ``cap`` and renormalised -- a weighted mean over the points is then a mean over
    the surface they span (:attr:`models.config.LossConfig.area_weighted`).

    Args:
        gen_points: (B, patches * rows * cols, 3), lattices as in :func:`expansion_loss` (rows, cols >= 2).
    """
    B = gen_points.shape[0]
    with torch.no_grad():
        a = cell_areas(gen_points.detach().float(), patches, rows, cols)
        a = torch.cat([a, a[:, :, -1:]], 2)
        a = torch.cat([a, a[:, :, :, -1:]], 3).reshape(B, -1)  # (B, G)
        w = (a / a.mean(1, keepdim=True).clamp_min(1e-20)).clamp_max(cap)
        return w / w.mean(1, keepdim=True).clamp_min(1e-20)


def lattice_point_weights_reference(gen_points, patches, rows, cols, cap=10.0):
    """:func:`lattice_point_weights` one cell at a time (tests)."""
    B = gen_points.shape[0]
    out = torch.zeros(B, patches * rows * cols)
    for b in range(B):
        for k in range(patches):
            for r in range(rows):
                for c in range(cols):
                    r0, c0 = min(r, rows - 2), min(c, cols - 2)
                    i = k * rows * cols + r0 * cols + c0
                    o = gen_points[b, i]
                    out[b, k * rows * cols + r * cols + c] = float(torch.linalg.cross(
                        gen_points[b, i + cols] - o, gen_points[b, i + 1] - o).norm())
        w = (out[b] / out[b].mean()).clamp_max(cap)
        out[b] = w / w.mean()
    return out


def balance_loss(gen_points: torch.Tensor, patches: int, rows: int, cols: int) -> torch.Tensor:
    """Patch balance: the variance of the log patch areas (:func:`patch_areas`) across a sample's
    patches, averaged over the batch.

    Every patch has the same number of points, so patches of equal area are patches of equal
    density.  Without it one patch of the trained generator spans the lower skirt on both legs
    (2.1 m^2, ~10 mm spacing, its points 3-12 cm off the scan) while two others shrink to a few
    dm^2 (1-2 mm spacing): the spread of the generated spacing (CV ~1.9x the scan's) and a large
    part of the generated points' error.

    Returns:
        () tensor (dimensionless).
    """
    la = patch_areas(gen_points, patches, rows, cols).log()
    return ((la - la.mean(-1, keepdim=True)) ** 2).mean()


def balance_loss_reference(gen_points, patches, rows, cols):
    """:func:`balance_loss` one cell at a time (tests)."""
    B = gen_points.shape[0]
    total = 0.0
    for b in range(B):
        logs = []
        for k in range(patches):
            a = 0.0
            for r in range(rows - 1):
                for c in range(cols - 1):
                    i = k * rows * cols + r * cols + c
                    o = gen_points[b, i]
                    a += float(torch.linalg.cross(gen_points[b, i + cols] - o, gen_points[b, i + 1] - o).norm())
            logs.append(math.log(a))
        m = sum(logs) / len(logs)
        total += sum((x - m) ** 2 for x in logs) / len(logs)
    return total / B


def spacing_loss(gen_points: torch.Tensor, chunk: int = 4096, method: str = "auto") -> torch.Tensor:
    """Repulsion of crowded generated points (:attr:`models.config.LossConfig.w_spacing`).

    Each point's nearest other generated point of its sample, over all patches (found without
    gradient, :func:`_self_nearest`); its distance d_i counts against the sample's mean
    nearest-neighbour distance m (detached):

        loss = mean_b mean_i relu(1 - d_i / m_b)^2

    A point nearer its neighbour than the sample's mean spacing is pushed away from it; the points
    of an even garment cost nothing, and the term does not depend on the garment's scale.  It is
    the lower tail of the spacing CV that ``drape eval --bundle`` reports
    (:func:`drape.metrics.spacing_cv`), where crowding is what the Chamfer loss rewards.

    Args:
        gen_points: (B, N, 3) generated points, N >= 2.
        method: nearest-neighbour search, as :func:`_self_nearest`.
    Returns:
        () tensor.
    """
    nn = _self_nearest(gen_points, chunk, method)
    d = ((gen_points - batch_gather(gen_points, nn)) ** 2).sum(-1).add(1e-12).sqrt()  # (B, N)
    m = d.detach().mean(1, keepdim=True).clamp_min(1e-9)
    return (torch.relu(1.0 - d / m) ** 2).mean()


def _self_nearest(points: torch.Tensor, chunk: int = 4096, method: str = "auto") -> torch.Tensor:
    """(B, N) int64 index of each point's nearest OTHER point of its sample: a KD-tree
    (``"kdtree"``, the ``"auto"`` choice on CPU) or chunked cdist with the diagonal masked
    (``"cdist"``, elsewhere)."""
    pts = points.detach()
    if method == "auto":
        method = "kdtree" if pts.device.type == "cpu" else "cdist"
    if method == "kdtree":
        import numpy as np
        from scipy.spatial import cKDTree

        arr = pts.float().numpy()
        out = np.empty(arr.shape[:2], np.int64)
        own = np.arange(arr.shape[1])
        for b in range(len(arr)):
            _, j = cKDTree(arr[b]).query(arr[b], k=2)
            # a point with a duplicate may come second to it: take whichever of the two is not itself
            out[b] = np.where(j[:, 1] == own, j[:, 0], j[:, 1])
        return torch.from_numpy(out)
    n = pts.shape[1]
    out = torch.empty(pts.shape[:2], dtype=torch.long, device=pts.device)
    for s in range(0, n, chunk):
        dist = torch.cdist(pts[:, s:s + chunk], pts)
        r = torch.arange(s, min(n, s + chunk), device=pts.device)
        dist[:, r - s, r] = float("inf")
        out[:, s:s + chunk] = dist.argmin(2)
    return out


def spacing_loss_reference(gen_points: torch.Tensor) -> torch.Tensor:
    """Loop twin of :func:`spacing_loss`: a full distance matrix per sample, the diagonal excluded."""
    total = gen_points.new_zeros(())
    for b in range(gen_points.shape[0]):
        p = gen_points[b]
        d2 = ((p[:, None] - p[None]) ** 2).sum(-1)
        d2 = d2 + torch.diag(torch.full((len(p),), float("inf"), dtype=p.dtype))
        d = (d2.min(1).values + 1e-12).sqrt()
        m = d.detach().mean().clamp_min(1e-9)
        total = total + (torch.relu(1.0 - d / m) ** 2).mean()
    return total / gen_points.shape[0]


def far_loss(gen_points: torch.Tensor, scan: torch.Tensor, margin: float = 0.015, chunk: int = 4096,
             nearest: torch.Tensor | None = None) -> torch.Tensor:
    """Generated points farther than ``margin`` from every scan point
    (:attr:`models.config.LossConfig.w_far`): mean_b mean_i relu(|p_i - x_NN(i)| - margin)^2.

    A far point pays its whole excess, squared, whichever way it is off; the point-to-plane
    prediction-to-scan term charges a point past the hem only its offset across the hem's tangent
    plane, and the repulsion of :func:`spacing_loss` pushes points outwards.  Nothing is charged
    within ``margin`` (the scan's own spacing is ~1 cm).

    Args:
        gen_points: (B, N, 3) generated points; scan: (B, M, 3) scan points.
        nearest: (B, N) int64 each generated point's nearest scan point when the caller has it
            (the chamfer terms' own match), or None (found here).
    Returns:
        () tensor (m^2).
    """
    nn = nearest_one_way(gen_points, scan, chunk=chunk) if nearest is None else nearest
    d = ((gen_points - batch_gather(scan, nn)) ** 2).sum(-1).add(1e-12).sqrt()
    return (torch.relu(d - margin) ** 2).mean()


def far_loss_reference(gen_points: torch.Tensor, scan: torch.Tensor, margin: float = 0.015) -> torch.Tensor:
    """Loop twin of :func:`far_loss`: a full distance matrix per sample."""
    total = gen_points.new_zeros(())
    for b in range(gen_points.shape[0]):
        d = ((gen_points[b][:, None] - scan[b][None]) ** 2).sum(-1).min(1).values.add(1e-12).sqrt()
        total = total + (torch.relu(d - margin) ** 2).mean()
    return total / gen_points.shape[0]


def normal_weight(cfg: LossConfig, progress: float) -> float:
    """Weight of the normal term at ``progress`` (fraction of the total steps done): ``w_nml`` from
    ``nml_start`` on, ``w_nml * nml_pre_factor`` before (the reference switches it on late)."""
    return cfg.w_nml * (1.0 if progress >= cfg.nml_start else cfg.nml_pre_factor)


def apply_coverage(out: dict[str, torch.Tensor], q: int) -> dict[str, torch.Tensor]:
    """The per-frame coverage rule in the loss: the loss sees what the service serves.

    ``out``'s body rows ``q:`` are region-2 candidates.  Those the generated garment leaves
    uncovered (:func:`drape.coverage.uncovered`, decided without gradient) stay as deformed body
    points, at most ``kept_reach`` from the naked body (:func:`drape.coverage.limit_reach`, the
    detached scale on the offset: the gradient still reaches it); a covered one is replaced by its nearest generated point, so the prediction keeps a
    fixed size per batch (the duplicate counts twice in the prediction-to-scan term, once in the
    other).

    Args:
        out: model output with body_points/body_normals/body_offsets (B, q + C, 3) and
            gen_points/gen_normals (B, G, 3).
    Returns:
        a new dict with the same keys and shapes.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    from drape.coverage import DEFAULT_RULE, uncovered

    if "gen_points" not in out or out["body_points"].shape[1] == q:
        return out
    bp, bn, gp, gn = (out[k] for k in ("body_points", "body_normals", "gen_points", "gen_normals"))
    cand = bp[:, q:].detach().cpu().numpy()
    g = gp.detach().cpu().numpy()
    g_n = gn.detach().cpu().numpy()
    keep = np.zeros(cand.shape[:2], bool)
    near = np.zeros(cand.shape[:2], np.int64)
    for b in range(len(cand)):
        keep[b] = uncovered(cand[b], g[b], g_n[b])
        near[b] = cKDTree(g[b]).query(cand[b])[1]
    keep_t = torch.as_tensor(keep, device=bp.device)[..., None]
    near_t = torch.as_tensor(near, device=bp.device)[..., None].expand(-1, -1, 3)
    # a kept point moves at most kept_reach from the naked body, as served (drape.coverage.limit_reach)
    off = out["body_offsets"][:, q:]
    kept_pts = bp[:, q:]
    if DEFAULT_RULE.kept_reach > 0:
        n = off.detach().norm(dim=-1, keepdim=True)
        scale = torch.clamp(DEFAULT_RULE.kept_reach / n.clamp_min(1e-12), max=1.0)
        kept_pts = kept_pts - off + off * scale
        off = off * scale
    res = dict(out)
    res["body_points"] = torch.cat([bp[:, :q], torch.where(keep_t, kept_pts, gp.gather(1, near_t))], 1)
    res["body_normals"] = torch.cat([bn[:, :q], torch.where(keep_t, bn[:, q:], gn.gather(1, near_t))], 1)
    res["body_offsets"] = torch.cat([out["body_offsets"][:, :q],
                                     torch.where(keep_t, off, torch.zeros_like(off))], 1)
    res["coverage_kept"] = torch.as_tensor(float(keep.mean()))
    return res


def total_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], cfg: LossConfig,
               progress: float, lattice: tuple[int, int, int] | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """All terms of one batch.

    Args:
        out: :meth:`models.networks.DrapeModel.forward` output.
        batch: needs scan_pc, scan_n (B, M, 3), posed_verts, body_normals (B, V, 3).
        progress: fraction of training done, in [0, 1] (switches the normal loss on).
        lattice: (patches, rows, cols) of the generator's grid, for the expansion and balance terms.
    Returns:
        the weighted total and a dict of the unweighted terms (floats) plus ``loss``.
    """
    pred, pred_n = out["body_points"], out["body_normals"]
    if "gen_points" in out:
        pred = torch.cat([pred, out["gen_points"]], 1)
        pred_n = torch.cat([pred_n, out["gen_normals"]], 1)
    weights = None
    if "gen_points" in out and cfg.area_weighted and lattice is not None:
        nb = out["body_points"].shape[1]
        gw = lattice_point_weights(out["gen_points"], *lattice)
        weights = torch.cat([torch.ones(gw.shape[0], nb, device=gw.device), gw.to(pred.device)], 1)
    # one nearest-neighbour search for the chamfer terms and the far hinge (the generated rows' matches)
    matches = nearest_neighbours(pred, batch["scan_pc"], chunk=cfg.nn_chunk)
    terms = chamfer_terms(pred, pred_n, batch["scan_pc"], batch["scan_n"], cfg.nml_bidirectional, cfg.nn_chunk,
                          weights, matches)
    terms["cd"] = terms["m2s"] + terms["s2m"]
    terms["reg"] = (out["body_offsets"] ** 2).mean()  # global frame, already x0.01, region 0 = 0
    terms["latent"] = out["code_reg"]
    if "gen_points" in out:
        terms["collision"] = collision_loss(out["gen_points"], batch["posed_verts"], batch["body_normals"],
                                            cfg.collision_margin, cfg.nn_chunk)
    else:
        terms["collision"] = torch.zeros((), device=pred.device)
    if "gen_points" in out and cfg.w_expansion > 0 and lattice is not None:
        terms["expansion"] = expansion_loss(out["gen_points"], *lattice, factor=cfg.expansion_factor)
    if "gen_points" in out and cfg.w_balance > 0 and lattice is not None:
        terms["balance"] = balance_loss(out["gen_points"], *lattice)
    if "gen_points" in out and cfg.w_spacing > 0:
        terms["spacing"] = spacing_loss(out["gen_points"], cfg.nn_chunk)
    if "gen_points" in out and cfg.w_far > 0:
        terms["far"] = far_loss(out["gen_points"], batch["scan_pc"], cfg.far_margin, cfg.nn_chunk,
                                nearest=matches[0][:, out["body_points"].shape[1]:])
    nml_w = normal_weight(cfg, progress)
    loss = (cfg.w_cd * terms["cd"] + nml_w * terms["nml"] + cfg.w_reg * terms["reg"]
            + cfg.w_latent * terms["latent"] + cfg.w_collision * terms["collision"])
    if "expansion" in terms:
        loss = loss + cfg.w_expansion * terms["expansion"]
    if "balance" in terms:
        loss = loss + cfg.w_balance * terms["balance"]
    if "spacing" in terms:
        loss = loss + cfg.w_spacing * terms["spacing"]
    if "far" in terms:
        loss = loss + cfg.w_far * terms["far"]
    logs = {k: float(v.detach()) for k, v in terms.items()}
    logs["loss"] = float(loss.detach())
    if "coverage_kept" in out:
        logs["coverage_kept"] = float(out["coverage_kept"])
    return loss, logs
