"""``drape info --preset paper``: parameter count and FLOPs per frame of a preset.

FLOPs = 2 x multiply-accumulates of every ``nn.Linear`` (counted by forward hooks on one frame,
batch 1); BatchNorm, activations, AdaIN and gathers are left out, as in the usual MAC count
(they are a few percent).  The paper's 78.82 GFLOPs is matched by that convention with about
38.5k deformed body points and Ng = 16384 generated points (see the reference-code notes, section
4); ``--deformed-points`` / ``--generated-points`` change those counts.  The forward runs on the
``meta`` device, so no arithmetic is done.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from drape.template import BodyTemplate
from models import DEFAULT_TEMPLATE

from .config import VARIANTS, preset
from .networks import DrapeModel, count_parameters, unit_grid
from .precompute import compute_tables

PAPER_PARAMS = 10.83e6
PAPER_GFLOPS = 78.82
PAPER_DEFORMED_POINTS = 38500


def linear_flops(model: DrapeModel, cano, posed, vtransf, garment, point_idx, grid) -> dict[str, int]:
    """FLOPs (2 x MACs) of the Linear layers per top-level module for one forward."""
    counts: dict[str, int] = {}
    hooks = []
    for top in ("pose_encoder", "decoder", "generator"):
        sub = getattr(model, top)
        if sub is None:
            continue
        for m in sub.modules():
            if isinstance(m, torch.nn.Linear):
                def hook(mod, inp, out, top=top):
                    rows = inp[0].numel() // mod.in_features
                    counts[top] = counts.get(top, 0) + 2 * rows * mod.in_features * mod.out_features
                hooks.append(m.register_forward_hook(hook))
    try:
        with torch.no_grad():
            model(cano, posed, vtransf, garment, point_idx, grid)
    finally:
        for h in hooks:
            h.remove()
    return counts


def describe(preset_name: str = "paper", template: str | Path = DEFAULT_TEMPLATE, variant: str = "hybrid",
             deformed_points: int = PAPER_DEFORMED_POINTS, generated_points: int | None = None,
             num_garments: int = 1, condition_on_garment: bool | None = None) -> dict:
    """Sizes of a preset's model on a template: parameters per module and FLOPs per frame.

    ``condition_on_garment=False`` gives the reference's single-garment generator (exactly
    10,826,644 parameters for the paper preset).
    """
    cfg = preset(preset_name)
    if condition_on_garment is not None:
        cfg.model.generator.condition_on_garment = condition_on_garment
    tpl = BodyTemplate.load(template)
    tables = compute_tables(tpl, cfg.model)
    ng = generated_points if generated_points is not None else cfg.train.generated_points
    labels = np.ones((num_garments, tpl.num_points), np.uint8)
    model = DrapeModel(cfg.model, tables, tpl.num_verts, labels, [ng] * num_garments, variant)
    params = {k: count_parameters(getattr(model, k)) for k in ("pose_encoder", "decoder", "generator", "codes")}
    if model.generator is not None:
        params["generator.part_encoder"] = count_parameters(model.generator.part_encoder)
    total = params["pose_encoder"] + params["decoder"] + params["generator"]

    dev = torch.device("meta")
    model = model.to(dev).eval()
    V, D = tpl.num_verts, min(deformed_points, tpl.num_points)
    K = cfg.model.generator.num_patches
    cano = torch.empty(1, V, 3, device=dev)
    point_idx = torch.zeros(1, D, dtype=torch.long, device=dev)
    grid = unit_grid(max(1, ng // K)).to(dev) if model.generator is not None else None
    flops = linear_flops(model, cano, cano, torch.empty(1, V, 3, 3, device=dev),
                         torch.zeros(1, dtype=torch.long, device=dev), point_idx, grid)
    return {
        "preset": preset_name, "variant": variant, "template": tpl.template_id,
        "vertices": V, "deformed_points": D, "generated_points": (ng // K) * K if grid is not None else 0,
        "params": params, "params_without_codes": total,
        "gflops": {k: v / 1e9 for k, v in flops.items()}, "gflops_total": sum(flops.values()) / 1e9,
        "paper": {"params": PAPER_PARAMS, "gflops": PAPER_GFLOPS},
        "condition_on_garment": cfg.model.generator.condition_on_garment,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", help="paper | cpu | realtime | smoke")
    p.add_argument("--template", default=str(DEFAULT_TEMPLATE), help="template .npz (default: the Anny body)")
    p.add_argument("--variant", default="hybrid", choices=VARIANTS)
    p.add_argument("--deformed-points", type=int, default=PAPER_DEFORMED_POINTS,
                   help="body points decoded per frame (paper: ~38.5k = 47911 minus region 2)")
    p.add_argument("--generated-points", type=int, help="generated points per frame (default: the preset's)")
    p.add_argument("--garments", type=int, default=1, help="garments (for the code size)")
    p.add_argument("--reference-generator", action="store_true",
                   help="leave the garment code out of the generator's style, as the reference does")
    p.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    d = describe(args.preset, args.template, args.variant, args.deformed_points, args.generated_points, args.garments,
                 False if args.reference_generator else None)
    if args.json:
        print(json.dumps(d, indent=1))
        return 0
    p, g = d["params"], d["gflops"]
    print(f"preset {d['preset']} ({d['variant']}) on template {d['template']} ({d['vertices']} vertices), "
          f"{d['deformed_points']} deformed + {d['generated_points']} generated points per frame")
    for k in ("pose_encoder", "decoder", "generator"):
        if k in g or p.get(k):
            print(f"  {k:<13} {p[k] / 1e6:8.3f} M params  {g.get(k, 0.0):8.2f} GFLOPs")
    print(f"  {'codes':<13} {p['codes'] / 1e6:8.3f} M params  ({args.garments} garment(s), not counted below)")
    n, f = d["params_without_codes"], d["gflops_total"]
    print(f"  total         {n / 1e6:8.3f} M params  {f:8.2f} GFLOPs (2 x MACs of Linear layers)")
    print(f"  paper         {PAPER_PARAMS / 1e6:8.2f} M params  {PAPER_GFLOPS:8.2f} GFLOPs "
          f"-> ratio {n / PAPER_PARAMS:.3f} params, {f / PAPER_GFLOPS:.3f} FLOPs")
    if d["condition_on_garment"]:
        print("  note: the generator's style includes the garment's global code (multi-garment), which widens the\n"
              "  first AdaIN-MLP layer; --reference-generator leaves it out as the reference does (paper preset:\n"
              "  exactly 10,826,644 parameters, the count behind the paper's 10.83 M)")
    return 0
