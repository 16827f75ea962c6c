"""Renders of trained runs next to the ground truth, front and back, one PNG per test frame.

The drawing is :mod:`drape.render`'s (numpy z-buffer splatting, Pillow; no display, no torch), the same
renderer as ``drape render`` and the docs' pictures; this module adds what needs the training side:
loading runs and predicting test frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drape.render import normal_colours, render_png, splat, view_basis  # noqa: F401 - one renderer, re-exported


def render_clouds(clouds: Sequence[tuple[str, np.ndarray, np.ndarray]], path: str | Path, title: str | None = None,
                  size: int = 512, up: str = "+z", front: str = "-y", radius: int = 2) -> Path:
    """Front and back renders of several clouds side by side (one column per cloud), one PNG.

    Args:
        clouds: (label, points (N, 3), normals (N, 3)) each; all share one screen window.
        path: output .png.
    """
    return render_png(clouds, path, size=size, radius=radius, up=up, front=front, title=title)


def render_runs(runs: dict[str, str | Path], data: str | Path, out: str | Path, frames_per_garment: int = 1,
                split: str = "test", size: int = 512) -> list[Path]:
    """Front/back renders of the same test frames for several runs (one PNG per frame).

    Columns: GT, then each run's prediction after point selection (as ``drape eval`` scores it).

    Args:
        runs: label -> run folder (e.g. {"hybrid": "runs/h", "deform-only": "runs/d"}).
        data: dataset folder; out: output folder.
    Returns:
        the PNG paths.
    """
    from .data import FrameDataset
    from .evaluate import predict, select_points
    from .train import load_run

    loaded = {k: load_run(v) for k, v in runs.items()}
    model0, ck0 = next(iter(loaded.values()))
    tpl = ck0["template"]
    names = [g["name"] for g in ck0["garments"]]
    ds = FrameDataset(data, split, tpl, names)
    seen: dict[int, int] = {}
    paths = []
    for i, (gi, _) in enumerate(ds.items):
        if seen.get(gi, 0) >= frames_per_garment:
            continue
        seen[gi] = seen.get(gi, 0) + 1
        s = ds[i]
        clouds = [("GT", s["scan_pc"], s["scan_n"])]
        for label, (model, ck) in loaded.items():
            g = [x["name"] for x in ck["garments"]].index(names[gi])
            pred = select_points(predict(model, s, g, ck["cfg"].eval.generated_points or None),
                                 ck["cfg"].eval.num_points)
            clouds.append((label, pred["points"], pred["normals"]))
        paths.append(render_clouds(clouds, Path(out) / f"{s['scan_name']}.png", title=s["scan_name"], size=size,
                                   up=tpl.up_axis, front=tpl.front_axis))
    return paths


def main(argv: list[str] | None = None) -> int:
    """``python -m models.render --runs hybrid=RUN deform-only=RUN2 --data DIR --out DIR``"""
    import argparse

    p = argparse.ArgumentParser(prog="python -m models.render", description=render_runs.__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, metavar="LABEL=RUN")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--frames", type=int, default=1, help="frames per garment")
    p.add_argument("--split", default="test")
    p.add_argument("--size", type=int, default=512)
    a = p.parse_args(argv)
    runs = dict(r.split("=", 1) for r in a.runs)
    for path in render_runs(runs, a.data, a.out, a.frames, a.split, a.size):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
