"""One frame's prediction of a trained model, and the point selection evaluation applies to it.

Shared by the evaluation (:mod:`models.evaluate`) and training's held-out check
(:mod:`models.train`), so neither imports the other.
"""

from __future__ import annotations

import numpy as np
import torch

from drape.bundle_format import LABEL_DEFORMED, LABEL_GENERATED, LABEL_UNCLOTHED
from drape.merge import select_fps

from .networks import DrapeModel, unit_grid

#: points every variant is selected to (farthest point sampling) before scoring: fewer than any
#: variant merges (deform-only has exactly the 47911 body points), so all of them are selected alike
FAIR_POINTS = 40000


@torch.no_grad()
def predict(model: DrapeModel, sample: dict, garment: int, num_generated: int | None = None,
            device: str | torch.device = "cpu") -> dict[str, np.ndarray]:
    """Clothed points of one normalised frame, before any point selection.

    Args:
        model: in eval mode.
        sample: needs cano_verts, posed_verts (V, 3), vtransf (V, 3, 3) numpy (local frame).
        garment: garment index of the model.
        num_generated: generator points (rounded down to a multiple of K); default: the garment's.
    Returns:
        points (N, 3), normals (N, 3) float32 and labels (N,) uint8 (0 unclothed, 1 deformed,
        2 generated), in the normalised frame.
    """
    def t(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)[None]

    g = torch.tensor([garment], device=device)
    K = model.cfg.generator.num_patches
    n_gen = int(num_generated or int(model.num_generated[garment]))
    grid = unit_grid(max(1, n_gen // K), device=device) if model.generator is not None else None
    vel = sample.get("velocity")
    out = model(t(sample["cano_verts"]), t(sample["posed_verts"]), t(sample["vtransf"]), g, None, grid,
                None if vel is None else t(vel))
    keep = model.body_point_mask(g)[0].cpu().numpy()
    cut = model.cut_labels[garment].cpu().numpy()
    pts = [out["body_points"][0].cpu().numpy()[keep]]
    nml = [out["body_normals"][0].cpu().numpy()[keep]]
    lab = [np.where(cut[keep] == 0, LABEL_UNCLOTHED, LABEL_DEFORMED).astype(np.uint8)]
    if "gen_points" in out:
        pts.append(out["gen_points"][0].cpu().numpy())
        nml.append(out["gen_normals"][0].cpu().numpy())
        lab.append(np.full(len(pts[-1]), LABEL_GENERATED, np.uint8))
    return {"points": np.concatenate(pts), "normals": np.concatenate(nml), "labels": np.concatenate(lab)}


def select_points(pred: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The service's "fps" selection (:func:`drape.merge.select_fps`) of a prediction to ``n``
    points (all of them if fewer), so evaluation scores the subset the service returns."""
    if len(pred["points"]) <= n:
        return pred
    idx = select_fps(pred["points"], n)
    return {k: v[idx] for k, v in pred.items()}


