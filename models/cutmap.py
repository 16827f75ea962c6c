"""Clothing-cut maps: which body points are unclothed (0), deformed (1) or generated (2).

The paper segmented renders with SAM; here the rule is geometric and uses only what a ReSynth
frame has (posed body vertices and the scan's points), so it runs on real data too:

1. **Unclothed (0)**: body points on the template's head, hands and feet.
2. **Gap evidence**: in every training frame, each body point's distance to the nearest scan
   point.  Skin and tight clothing lie on or just above the body (< ``tau``); under a loose
   garment the nearest visible surface is the garment, further away.  The evidence of a point is
   the share of frames in which its distance exceeds ``tau`` (default 1.2 cm).
3. **Smoothing**: evidence is averaged over each point's ``k`` nearest body points in canonical
   space (k = 32), which removes isolated points (creases, armpits).
4. **Bands**: the lower body (torso and legs) is cut into horizontal 1 cm bands in canonical
   space.  A band is loose when at least ``band_share`` (40%) of its points have smoothed evidence
   > 0.5.  A loose garment hangs from the waist down without holes, so every band between the
   highest and the lowest loose band is loose too; the loose region is the lower-body points of
   the loose bands (arms are excluded even where they hang beside the hips).

The check is independent of the rule that made the scans: a body point is covered in a frame
when a ray along its outward normal hits the cloth mesh (:func:`ray_coverage`); the truth is the
points covered in at least half the frames, and :func:`iou` compares it with the loose region.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from drape.template import UNCLOTHED_PARTS, BodyTemplate

UNCLOTHED, DEFORMED, GENERATED = 0, 1, 2
_LOWER = ("torso", "left_upper_leg", "right_upper_leg", "left_lower_leg", "right_lower_leg")


def gap_evidence(template: BodyTemplate, frames, tau: float = 0.012) -> np.ndarray:
    """(P,) float share of frames where each body point is further than ``tau`` from the scan.

    Args:
        frames: iterable of (body_verts (V,3), scan_pc (N,3)) pairs.
    """
    count, total = None, 0
    for body_verts, scan_pc in frames:
        d, _ = cKDTree(scan_pc).query(template.points_on(body_verts), workers=-1)
        far = (d > tau).astype(np.float64)
        count = far if count is None else count + far
        total += 1
    if not total:
        raise ValueError("gap_evidence needs at least one frame")
    return count / total


def cut_map_from_evidence(template: BodyTemplate, evidence: np.ndarray, k: int = 32, band: float = 0.01,
                          band_share: float = 0.4) -> np.ndarray:
    """(P,) uint8 cut map from per-point gap evidence (see the module docstring)."""
    cano = template.points_on(template.verts)
    up = template.up
    height = cano @ up
    labels = np.full(template.num_points, DEFORMED, np.uint8)
    labels[template.part_mask(UNCLOTHED_PARTS, points=True)] = UNCLOTHED
    _, nn = cKDTree(cano).query(cano, k=k, workers=-1)
    smooth = evidence[nn].mean(1)
    lower = template.part_mask(_LOWER, points=True)
    idx = np.flatnonzero(lower)
    b = np.floor(height[idx] / band).astype(int)
    b -= b.min()
    n = np.bincount(b)
    hits = np.bincount(b, weights=(smooth[idx] > 0.5).astype(float), minlength=len(n))
    loose = (n > 0) & (hits >= band_share * np.maximum(n, 1))
    if loose.any():
        lo, hi = np.flatnonzero(loose)[[0, -1]]
        loose[lo:hi + 1] = True
        labels[idx[loose[b]]] = GENERATED
    return labels


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 if both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def coverage_truth(covered_frames) -> np.ndarray:
    """(P,) bool: body points the simulator reports covered in at least half the frames."""
    stack = np.stack(list(covered_frames))
    return stack.mean(0) >= 0.5


def ray_coverage(template: BodyTemplate, body_verts: np.ndarray, cloth_verts: np.ndarray, cloth_faces: np.ndarray,
                 max_dist: float = 0.5) -> np.ndarray:
    """(P,) bool: body points whose outward normal ray hits the cloth mesh within ``max_dist`` m.

    Args:
        body_verts: (V, 3) posed body; cloth_verts: (Nc, 3); cloth_faces: (Fc, 3) int.
    """
    from drape.template import face_normals

    from .meshquery import ray_hit_distance

    pts = template.points_on(body_verts)
    n = face_normals(body_verts, template.faces)[template.point_face]
    hit = ray_hit_distance(pts + 0.001 * n, n, cloth_verts, cloth_faces, max_t=max_dist)
    return hit >= 0


def save_cut_map(path: Path, labels: np.ndarray, meta: dict) -> None:
    np.savez_compressed(path, labels=labels.astype(np.uint8), meta=np.array(json.dumps(meta)))


def load_cut_map(path: Path, num_points: int | None = None) -> np.ndarray:
    """(P,) uint8 labels of a saved cut map, checked against the template's point count."""
    with np.load(path, allow_pickle=False) as z:
        labels = z["labels"]
    if labels.dtype != np.uint8 or labels.ndim != 1 or (num_points is not None and len(labels) != num_points):
        raise ValueError(f"{path}: cut map must be ({num_points},) uint8, got {labels.shape} {labels.dtype}")
    if labels.max(initial=0) > GENERATED:
        raise ValueError(f"{path}: cut map labels must be 0, 1 or 2")
    return labels


def draw_cut_map(template: BodyTemplate, labels: np.ndarray, path: Path, title: str = "") -> None:
    """Front and back views of the canonical body points in three colours (PNG, as the paper's Fig. A2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = template.points_on(template.verts)
    up, front = template.up, template.front
    side = np.cross(up, front)  # the body's left
    colours = np.array([[0.75, 0.75, 0.75], [0.25, 0.45, 0.85], [0.9, 0.35, 0.2]])
    fig, axes = plt.subplots(1, 2, figsize=(8, 6))
    for ax, sgn, name in ((axes[0], 1, "front"), (axes[1], -1, "back")):
        depth = pts @ front * sgn
        order = np.argsort(depth)  # far first, near last
        x = (pts @ side) * sgn  # seen from the front, the body's left is on the viewer's right
        ax.scatter(x[order], (pts @ up)[order], c=colours[labels[order]], s=0.4, linewidths=0)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name)
    fig.suptitle(title or "cut map: grey unclothed, blue deformed, orange generated")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def compute_dataset_cut_map(root: Path, garment: str, template: BodyTemplate, tau: float = 0.012,
                            max_frames: int = 60) -> dict:
    """Cut map of one garment from its training frames; writes ``cut_map.npz`` and a PNG."""
    files = sorted((root / garment / "train").glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"{root / garment / 'train'} holds no frames")
    pick = files[:: max(1, len(files) // max_frames)][:max_frames]

    def frames():
        for f in pick:
            with np.load(f, allow_pickle=False) as z:
                yield z["body_verts"], z["scan_pc"]

    labels = cut_map_from_evidence(template, gap_evidence(template, frames(), tau=tau))
    meta = {"rule": "gap evidence + bands (models/cutmap.py)", "tau": tau, "frames": len(pick),
            "counts": np.bincount(labels, minlength=3).tolist()}
    covered, rays = [], []
    for f in pick:
        with np.load(f, allow_pickle=False) as z:
            if "covered" in z:
                covered.append(z["covered"])
            if "garment_faces" in z:
                rays.append(ray_coverage(template, z["body_verts"], z["garment_verts"], z["garment_faces"]))
    lower = template.part_mask(_LOWER, points=True)
    if covered:  # the scan rule's own coverage (not independent: it decided what the scans show)
        meta["iou_vs_scan_rule"] = iou(labels == GENERATED, coverage_truth(covered) & (labels != UNCLOTHED))
    if rays:  # independent: rays along the body normals against the cloth mesh
        meta["iou_vs_rays"] = iou(labels == GENERATED, coverage_truth(rays) & lower)
    save_cut_map(root / garment / "cut_map.npz", labels, meta)
    draw_cut_map(template, labels, root / garment / "cut_map.png", title=f"{garment}: cut map")
    return meta


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset root (drape synth layout)")
    p.add_argument("--garment", action="append", help="garment(s); default: every garment folder")
    p.add_argument("--tau", type=float, default=0.012, help="gap threshold, metres")
    p.add_argument("--png-dir", type=Path, default=None, help="also copy the PNGs here (e.g. docs/img)")
    p.add_argument("--report", type=Path, default=None,
                   help="also write the dataset's figures here (e.g. docs/results/dataset.json)")


def run(args: argparse.Namespace) -> int:
    import shutil

    template = BodyTemplate.load(args.data / "template.npz")
    garments = args.garment or sorted(p.name for p in args.data.iterdir() if (p / "garment.json").exists())
    report = {}
    for g in garments:
        report[g] = compute_dataset_cut_map(args.data, g, template, tau=args.tau)
        if args.png_dir:
            args.png_dir.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(args.data / g / "cut_map.png", args.png_dir / f"cut_map_{g}.png")
        print(g, json.dumps(report[g]))
    if args.report:
        from .synth import dataset_report

        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(dataset_report(args.data), indent=2) + "\n")
        print("wrote", args.report)
    return 0
