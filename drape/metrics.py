"""Evaluation metrics, numpy only: what the checkpoint evaluation and the bundle evaluation score.

POP / FreeCloth protocol, in metres:

* ``cd``  = mean_p ((x_NN(p) - p) . n_NN(p))^2 + mean_x |x - p_NN(x)|^2 against all GT points,
  reported x1e-4 m^2; ``nml`` = mean_p mean_xyz |n_p - n_NN(p)|, reported x1e-1;
* ``loose_cd`` / ``loose_nml``: the same on the loose region: GT points whose nearest posed body
  point lies in region 2 of the garment's cut map, against the predicted points of the loose
  region -- every generated point wherever it lands (below the hem too), and the body points
  whose nearest body point is in region 2 (deform-only's region-2 points, coverage-kept points);
* ``uniformity``: coefficient of variation of the nearest-neighbour spacing of the predicted loose
  points; ``gen_uniformity`` of the generated points alone; ``gt_uniformity`` of the GT loose points;
* the per-frame checks users see: ``leg_holes`` (share of leg vertices with no output point within
  3 cm that are not behind the garment surface), ``below_floor`` (share of output points more
  than 5 mm under the floor) and ``in_seat`` (share inside an active seat by more than 5 mm).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree as _cKDTree

from .bundle_format import LABEL_GENERATED
from .template import PART

METRICS = ("cd", "nml", "loose_cd", "loose_nml", "uniformity", "gen_uniformity", "gt_uniformity", "leg_holes",
           "below_floor", "in_seat")
UNITS = {"cd": 1e-4, "loose_cd": 1e-4, "nml": 1e-1, "loose_nml": 1e-1}
LEG_PARTS = ("left_upper_leg", "right_upper_leg", "left_lower_leg", "right_lower_leg")
HOLE_RADIUS = 0.03
FLOOR_TOLERANCE = 0.005


def cKDTree(points: np.ndarray) -> _cKDTree:
    """A KD-tree built for one-off queries (unbalanced, uncompacted: builds ~2x faster)."""
    return _cKDTree(points, balanced_tree=False, compact_nodes=False)


def cd_nml(pred: np.ndarray, pred_n: np.ndarray, gt: np.ndarray, gt_n: np.ndarray) -> tuple[float, float]:
    """POP-protocol (CD, NML) in m^2 and raw L1 units; NaN if either set is empty."""
    if len(pred) == 0 or len(gt) == 0:
        return math.nan, math.nan
    _, i = cKDTree(gt).query(pred, workers=-1)
    d2, _ = cKDTree(pred).query(gt, workers=-1)
    m2s = float(((((gt[i] - pred) * gt_n[i]).sum(1)) ** 2).mean())
    s2m = float((d2 ** 2).mean())
    nml = float(np.abs(pred_n - gt_n[i]).mean())
    return m2s + s2m, nml


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean squared nearest-neighbour distance (m^2) between two clouds."""
    da, _ = cKDTree(b).query(a, workers=-1)
    db, _ = cKDTree(a).query(b, workers=-1)
    return float((da ** 2).mean() + (db ** 2).mean())


def spacing_cv(points: np.ndarray) -> float:
    """Coefficient of variation of nearest-neighbour distances (NaN below 3 points)."""
    if len(points) < 3:
        return math.nan
    d, _ = cKDTree(points).query(points, k=2, workers=-1)
    s = d[:, 1]
    return float(s.std() / max(s.mean(), 1e-12))


def leg_holes(leg_verts: np.ndarray, points: np.ndarray, gen_points: np.ndarray, gen_normals: np.ndarray,
              radius: float = HOLE_RADIUS, behind_max: float = 0.15) -> float:
    """Share of leg vertices (L, 3) with no output point within ``radius`` and not behind the garment.

    "Behind the garment": against the outward normal of the nearest generated point, within
    ``behind_max`` of it (a thigh under a skirt is hidden, not a hole).
    """
    if len(leg_verts) == 0:
        return 0.0
    d, _ = cKDTree(points).query(leg_verts, workers=-1)
    hole = d > radius
    if len(gen_points) and hole.any():
        dg, j = cKDTree(gen_points).query(leg_verts[hole], workers=-1)
        behind = (np.einsum("ij,ij->i", leg_verts[hole] - gen_points[j], gen_normals[j]) < 0) & (dg < behind_max)
        hole[np.flatnonzero(hole)[behind]] = False
    return float(hole.mean())


def below_floor(points: np.ndarray, floor_z: float, up: np.ndarray = np.array([0.0, 0.0, 1.0]),
                tol: float = FLOOR_TOLERANCE) -> float:
    """Share of points more than ``tol`` under the floor plane (height ``floor_z`` along ``up``)."""
    return float(((points @ up) < floor_z - tol).mean()) if len(points) else 0.0


def in_seat(points: np.ndarray, seat: np.ndarray | None, tol: float = FLOOR_TOLERANCE) -> float:
    """Share of points deeper than ``tol`` inside a seat box (7,) = centre, half extents, yaw (deg)."""
    if seat is None or not len(points):
        return 0.0
    c, h, yaw = seat[:3], seat[3:6], np.radians(seat[6])
    axes = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    loc = np.abs((points - c) @ axes.T)
    return float((loc < h - tol).all(axis=1).mean())


def frame_metrics(pred: dict[str, np.ndarray], gt: np.ndarray, gt_n: np.ndarray, body_points: np.ndarray,
                  cut: np.ndarray, leg_verts: np.ndarray | None = None, floor_z: float | None = None,
                  seat: np.ndarray | None = None) -> dict[str, float]:
    """Metrics of one frame (raw units: m^2 and L1).

    Args:
        pred: the served prediction: points, normals (N, 3), labels (N,) uint8.
        gt, gt_n: (M, 3) GT scan points / normals.
        body_points: (P, 3) the template's body points on the posed body (loose-region rule).
        cut: (P,) the garment's cut map.
        leg_verts: (L, 3) posed leg vertices for the hole check; floor_z: floor height (z up);
            seat: (7,) an active seat box, or None.
    """
    pts, nrm, lab = pred["points"], pred["normals"], pred["labels"]
    cd, nml = cd_nml(pts, nrm, gt, gt_n)
    tree = cKDTree(body_points)
    loose_gt = cut[tree.query(gt, workers=-1)[1]] == 2
    gen = lab == LABEL_GENERATED
    loose_pred = gen | (cut[tree.query(pts, workers=-1)[1]] == 2)
    lcd, lnml = cd_nml(pts[loose_pred], nrm[loose_pred], gt[loose_gt], gt_n[loose_gt])
    row = {"cd": cd, "nml": nml, "loose_cd": lcd, "loose_nml": lnml,
           "uniformity": spacing_cv(pts[loose_pred]), "gen_uniformity": spacing_cv(pts[gen]),
           "gt_uniformity": spacing_cv(gt[loose_gt]), "points": int(len(pts)), "loose_points": int(loose_pred.sum()),
           "leg_holes": math.nan, "below_floor": math.nan, "in_seat": math.nan}
    if leg_verts is not None:
        row["leg_holes"] = leg_holes(leg_verts, pts, pts[gen], nrm[gen])
    if floor_z is not None:
        row["below_floor"] = below_floor(pts, floor_z)
        row["in_seat"] = in_seat(pts, seat)
    return row


def lattice_areas(points: np.ndarray, patches: int, rows: int, cols: int) -> np.ndarray:
    """(patches,) surface area (m^2) of each generator patch's lattice: its cells' parallelogram
    areas |(p[r+1, c] - p[r, c]) x (p[r, c+1] - p[r, c])| summed (``models.losses.patch_areas``'s
    numpy twin).  ``points``: (patches * M, 3), patch k rows k*M.., M >= rows * cols (a truncated
    last row of the lattice is left out)."""
    m = len(points) // patches
    p = np.asarray(points, np.float64).reshape(patches, m, 3)[:, :rows * cols].reshape(patches, rows, cols, 3)
    o = p[:, :-1, :-1]
    return np.linalg.norm(np.cross(p[:, 1:, :-1] - o, p[:, :-1, 1:] - o), axis=-1).sum((1, 2))


def patch_stats(points: np.ndarray, patches: int, grid: tuple[int, int], gt: np.ndarray,
                gt_n: np.ndarray) -> dict[str, np.ndarray]:
    """Per generator patch of one frame (each (patches,) float64): ``area_m2`` (:func:`lattice_areas`),
    ``spacing_mm`` (median nearest-neighbour distance of its points among all generated points),
    ``m2s`` (mean squared point-to-plane distance of its points to the GT scan, m^2) and
    ``gt_share`` (share of GT points whose nearest generated point is in the patch).

    ``points``: (patches * M, 3) generated points, patch k rows k*M..; ``grid``: (rows, cols) of the
    patch lattice (:func:`drape.bundle_format.grid_shape` of M, complete rows only).
    """
    m = len(points) // patches
    rows, cols = grid
    rows = min(rows, m // cols)
    patch = np.arange(len(points)) // m
    tree = cKDTree(points)
    d, _ = tree.query(points, k=2, workers=-1)
    _, j = tree.query(gt, workers=-1)
    _, i = cKDTree(gt).query(points, workers=-1)
    m2s = (((gt[i] - points) * gt_n[i]).sum(1)) ** 2
    return {"area_m2": lattice_areas(points, patches, rows, cols),
            "spacing_mm": np.array([np.median(d[patch == k, 1]) for k in range(patches)]) * 1e3,
            "m2s": np.array([m2s[patch == k].mean() for k in range(patches)]),
            "gt_share": np.bincount(patch[j], minlength=patches) / len(gt)}


def leg_vertex_mask(vert_parts: np.ndarray) -> np.ndarray:
    """(V,) bool: the template's leg vertices (upper and lower legs)."""
    return np.isin(vert_parts, [PART[p] for p in LEG_PARTS])


def _mean(rows: list[dict], key: str) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None and not math.isnan(r[key])]
    return float(np.mean(v)) if v else None


def summarise(rows: list[dict]) -> dict:
    """Mean of the frames' metrics in reported units (cd x1e-4 m^2, nml x1e-1); leg holes also as max."""
    out = {}
    for k in METRICS:
        m = _mean(rows, k)
        out[k] = None if m is None else m / UNITS.get(k, 1.0)
    holes = [r["leg_holes"] for r in rows if not math.isnan(r.get("leg_holes", math.nan))]
    out["leg_holes_max"] = float(max(holes)) if holes else None
    out["frames"] = len(rows)
    out["points"] = _mean(rows, "points")
    out["loose_points"] = _mean(rows, "loose_points")
    return out


def by_motion(rows: list[dict]) -> dict[str, dict]:
    """:func:`summarise` per motion class (rows with a ``motion`` key)."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r.get("motion") or "unknown", []).append(r)
    return {m: summarise(g) for m, g in sorted(groups.items())}
