"""``drape eval RUN --data DIR --json OUT``: POP-protocol metrics of a trained run on test frames.

Per frame (batch 1, eval mode, no augmentation), in the normalised body frame (a rigid transform,
so distances are those of the world frame):

* the merged prediction -- body points of the variant's regions + generated points -- is reduced
  by farthest point sampling (``fpsample``) to ``eval.num_points`` (47911, as the reference);
* ``cd``  = mean_p ((x_NN(p) - p) . n_NN(p))^2 + mean_x |x - p_NN(x)|^2 against all GT points,
  reported x1e-4 m^2 (POP / FreeCloth ``compute_cd_nml``);
* ``nml`` = mean_p mean_xyz |n_p - n_NN(p)|, reported x1e-1;
* ``loose_cd`` / ``loose_nml``: the same restricted to the loose region: GT points and predicted
  points whose nearest posed body point lies in region 2 of the garment's cut map (one rule for
  every variant, so deform-only's region-2 body points and the generator's points are judged
  alike);
* ``uniformity``: coefficient of variation (std / mean) of the nearest-neighbour spacing of the
  predicted loose points (lower is more uniform; CD alone is blind to density, paper Fig. B5);
  ``gt_uniformity`` is the same for the GT loose points.

Nearest neighbours: scipy cKDTree.  Results: per garment (mean over its frames) and overall
(mean over all frames).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from drape.merge import select_fps
from drape.metrics import METRICS, by_motion, frame_metrics, leg_vertex_mask, summarise

from .data import FrameDataset
from .predict import FAIR_POINTS, predict, select_points  # noqa: F401 - re-exported for callers

def evaluate(run: str | Path, data: str | Path, split: str = "test", garments: list[str] | None = None,
             num_points: int | None = None, max_frames: int = 0, render_dir: str | Path | None = None,
             device: str = "cpu", progress: bool = True, generated_points: int | None = None,
             every: int = 1) -> dict:
    """Evaluate a run folder on a dataset split; returns the JSON-able results dict.

    ``generated_points`` overrides the generator's point count (default: the run's
    ``eval.generated_points``, else each garment's ``num_generated``).  ``every`` keeps every n-th
    test frame of each garment (consecutive 60 fps frames are nearly identical), then ``max_frames``.
    """
    from .train import load_run

    model, ckpt = load_run(run, map_location=device)
    model.to(device)
    tpl = ckpt["template"]
    cfg = ckpt["cfg"]
    names = [g["name"] for g in ckpt["garments"]]
    wanted = garments or names
    missing = set(wanted) - set(names)
    if missing:
        raise SystemExit(f"drape eval: the run has no garments {sorted(missing)} (it has {names})")
    n_out = num_points or min(cfg.eval.num_points, FAIR_POINTS)
    from .data import load_template
    from .precompute import template_digest

    if template_digest(load_template(data)) != ckpt["template_digest"]:
        raise SystemExit(f"drape eval: {data}/template.npz is not the template the run was trained on")
    ds = FrameDataset(data, split, tpl, wanted, motion=model.cfg.motion, motion_lag=model.cfg.motion_lag)
    per_garment: dict[str, list[dict]] = {g: [] for g in wanted}
    seen: dict[str, int] = {g: 0 for g in wanted}
    order: dict[str, int] = {}
    iterator = range(len(ds))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="eval", dynamic_ncols=True)
    t0 = time.time()
    for i in iterator:
        gi_ds, path = ds.items[i]
        name = wanted[gi_ds]
        order[name] = order.get(name, -1) + 1
        if order[name] % every or (max_frames and seen[name] >= max_frames):
            continue
        seen[name] += 1
        s = ds[i]
        gi = names.index(name)
        n_gen = generated_points or cfg.eval.generated_points or None
        full = predict(model, s, gi, n_gen, device)
        pred = {k: v[select_fps(full["points"], n_out)] for k, v in full.items()} if len(full["points"]) > n_out \
            else full
        body_pts = tpl.points_on(s["posed_verts"])
        row = frame_metrics(pred, s["scan_pc"], s["scan_n"], body_pts, model.cut_labels[gi].cpu().numpy(),
                            leg_verts=s["posed_verts"][leg_vertex_mask(tpl.vert_parts)])
        row["frame"] = s["scan_name"]
        row["motion"] = s.get("motion")
        per_garment[name].append(row)
        if render_dir is not None and seen[name] == 1:
            from drape.render import render_png

            render_png([("prediction", pred["points"], pred["normals"]), ("GT", s["scan_pc"], s["scan_n"])],
                       Path(render_dir) / f"{name}.png", title=f"{ckpt['variant']} - {s['scan_name']}")
    all_rows = [r for rows in per_garment.values() for r in rows]
    return {
        "run": str(run), "variant": ckpt["variant"], "preset": cfg.preset, "step": ckpt["step"],
        "split": split, "num_points": n_out, "generated_points": generated_points or cfg.eval.generated_points or
        {g: int(model.num_generated[names.index(g)]) for g in wanted},
        "units": {"cd": "1e-4 m^2", "loose_cd": "1e-4 m^2", "nml": "1e-1", "loose_nml": "1e-1",
                  "uniformity": "coefficient of variation of nearest-neighbour spacing"},
        "garments": {g: summarise(rows) for g, rows in per_garment.items() if rows},
        "overall": summarise(all_rows),
        "motions": by_motion(all_rows),
        "frames": {g: rows for g, rows in per_garment.items()},
        "seconds": time.time() - t0,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="run folder (checkpoint.pt); or --bundle")
    p.add_argument("--bundle", help="score an exported bundle through the service's engine instead "
                                    "(export/evaluate_bundle.py): what a user receives")
    p.add_argument("--no-coverage", action="store_true", help="--bundle: without the per-frame coverage rule "
                                                                 "(= --coverage off)")
    p.add_argument("--coverage", choices=("on", "stable", "off"), default="on",
                   help="--bundle: the coverage rule as trained (on, default), the service's default (stable: "
                        "the selection's points first, then the uncovered ones), or off")
    p.add_argument("--coverage-reach", type=float, default=None,
                   help="--bundle: metres a coverage point may move from the naked body (default: the "
                        "service's, drape.coverage.DEFAULT_RULE.kept_reach; 0: as decoded)")
    p.add_argument("--selection", default="stable", choices=("stable", "fps"), help="--bundle: point selection")
    p.add_argument("--fixed-points", default="surface", choices=("surface", "decoder"),
                   help="--bundle: the head, hands and feet as the posed surface (the service's default) or decoded")
    p.add_argument("--vertex-decode", default=None, metavar="SPREAD,COS | off",
                   help="--bundle: decode at the mesh vertices and blend the smooth faces (drape.vertex_decode; "
                        "a face is decoded exactly when a corner's offset is SPREAD metres from the corners' mean "
                        "or a corner normal's cosine to their mean is below COS); default: the service's")
    p.add_argument("--still", action="store_true",
                   help="--bundle: a motion bundle without the previous frames (zero velocity: what a client "
                        "sending one pose a frame receives); by default it gets each frame's previous frame")
    p.add_argument("--patches", action="store_true",
                   help="--bundle: also each generator patch's area, spacing, error and share of the scan")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--split", default="test")
    p.add_argument("--garments", nargs="+")
    p.add_argument("--num-points", type=int, help="points after FPS (default: the run's eval.num_points)")
    p.add_argument("--max-frames", type=int, default=0, help="at most this many frames per garment (0 = all)")
    p.add_argument("--every", type=int, default=1, help="keep every n-th test frame of each garment")
    p.add_argument("--generated-points", type=int,
                   help="generator points per frame (default: the run's eval.generated_points, else the garment's)")
    p.add_argument("--render", help="folder for renders: the first frame of each garment (a run), or with --bundle "
                                    "the middle frame of each hard motion class, front and side, beside the GT")
    p.add_argument("--threads", type=int)
    p.add_argument("--device", default="cpu")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    if args.bundle:
        from export.evaluate_bundle import evaluate_bundle, print_table, write_json

        res = evaluate_bundle(args.bundle, args.data, args.split, args.garments,
                              -1 if args.num_points is None else args.num_points, args.selection,
                              coverage="off" if args.no_coverage else args.coverage, every=args.every,
                              max_frames=args.max_frames,
                              fixed_points=args.fixed_points, threads=args.threads or 0, progress=not args.quiet,
                              render_dir=args.render, patches=args.patches, kept_reach=args.coverage_reach,
                              vertex_decode=args.vertex_decode, still=args.still)
        print_table(res)
        if args.json:
            write_json(res, args.json)
        return 0
    if not args.run:
        raise SystemExit("drape eval: name a run folder, or --bundle DIR")
    if args.threads:
        torch.set_num_threads(args.threads)
    res = evaluate(args.run, args.data, args.split, args.garments, args.num_points, args.max_frames,
                   args.render, args.device, progress=not args.quiet, generated_points=args.generated_points,
                   every=args.every)
    for g, m in list(res["garments"].items()) + [("overall", res["overall"])]:
        print(f"{g:>16}: " + "  ".join(f"{k} {m[k]:.4g}" if m[k] is not None else f"{k} -" for k in METRICS)
              + f"  ({m['frames']} frames)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0
