"""``drape template``: build the Anny body template and save it as .npz."""

from __future__ import annotations

import argparse
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output .npz path")
    p.add_argument("--points", type=int, default=47911, help="number of body points (default 47911)")
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    from .body import build_anny_template

    t = time.time()
    tpl = build_anny_template(num_points=args.points, seed=args.seed)
    tpl.save(args.out)
    print(f"{tpl.template_id}: {tpl.num_verts} vertices, {tpl.num_faces} faces, {tpl.num_points} body points "
          f"-> {args.out} ({time.time() - t:.1f} s)")
    return 0
