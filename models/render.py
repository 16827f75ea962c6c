"""Normal-coloured point renders (the paper's figure style), front and back, to PNG.

Orthographic z-buffer splatting in numpy, written with matplotlib (no display, no OpenGL).  Colour
= n * 127.5 + 128 as the reference's ``vertex_normal_2_vertex_color``.  Views follow the
template's axes (Anny: +z up, -y front, +x the body's left): the front view looks at the body's
front, so its left appears on the image's right; the back view is the front view turned 180
degrees about the up axis (not mirrored -- the reference's side views are reflections).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drape.template import AXES


def view_basis(up: str = "+z", front: str = "-y", back: bool = False) -> np.ndarray:
    """(3, 3) rows: screen right, screen up, towards the viewer."""
    u = np.asarray(AXES[up], np.float64)
    f = np.asarray(AXES[front], np.float64)
    toward = -f if back else f  # the viewer stands in front (or behind)
    right = np.cross(u, toward)
    return np.stack([right, u, toward])


def splat(points: np.ndarray, colours: np.ndarray, basis: np.ndarray, size: int = 512,
          extent: tuple[float, float, float, float] | None = None, radius: int = 1,
          background: float = 1.0) -> np.ndarray:
    """Z-buffered orthographic image of coloured points.

    Args:
        points: (N, 3); colours: (N, 3) in [0, 1]; basis: :func:`view_basis`.
        extent: (x0, x1, y0, y1) screen window in metres (default: the points' bounds + 5%).
        radius: splat radius in pixels.
    Returns:
        (size, size, 3) float image.
    """
    s = points.astype(np.float64) @ basis.T  # screen x, screen y, depth (larger = nearer)
    if extent is None:
        lo, hi = s[:, :2].min(0), s[:, :2].max(0)
        c, h = (lo + hi) / 2, (hi - lo).max() * 0.525 + 1e-6
        extent = (c[0] - h, c[0] + h, c[1] - h, c[1] + h)
    x0, x1, y0, y1 = extent
    px = ((s[:, 0] - x0) / (x1 - x0) * (size - 1)).round().astype(np.int64)
    py = ((y1 - s[:, 1]) / (y1 - y0) * (size - 1)).round().astype(np.int64)
    img = np.full((size, size, 3), background, np.float64)
    depth = np.full((size, size), -np.inf)
    offs = [(dx, dy) for dx in range(-radius, radius + 1) for dy in range(-radius, radius + 1)
            if dx * dx + dy * dy <= radius * radius]
    order = np.argsort(s[:, 2])  # far to near: later writes win
    for dx, dy in offs:
        x, y = px[order] + dx, py[order] + dy
        ok = (x >= 0) & (x < size) & (y >= 0) & (y < size)
        x, y, o = x[ok], y[ok], order[ok]
        nearer = s[o, 2] > depth[y, x]
        x, y, o = x[nearer], y[nearer], o[nearer]
        # duplicate pixels: numpy fancy assignment keeps the last, i.e. the nearest (sorted order)
        depth[y, x] = s[o, 2]
        img[y, x] = colours[o]
    return img


def normal_colours(normals: np.ndarray) -> np.ndarray:
    return np.clip((normals * 127.5 + 128.0) / 255.0, 0.0, 1.0)


def render_clouds(clouds: Sequence[tuple[str, np.ndarray, np.ndarray]], path: str | Path, title: str | None = None,
                  size: int = 512, up: str = "+z", front: str = "-y", radius: int = 2) -> Path:
    """Front and back renders of several clouds side by side (one column per cloud), one PNG.

    Args:
        clouds: (label, points (N, 3), normals (N, 3)) each; all share one screen window.
        path: output .png.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    allp = np.concatenate([c[1] for c in clouds])
    front_b, back_b = view_basis(up, front), view_basis(up, front, back=True)
    windows = []
    for b in (front_b, back_b):
        s = allp @ b.T
        lo, hi = s[:, :2].min(0), s[:, :2].max(0)
        c, h = (lo + hi) / 2, (hi - lo).max() * 0.525 + 1e-6
        windows.append((c[0] - h, c[0] + h, c[1] - h, c[1] + h))
    fig, axes = plt.subplots(2, len(clouds), figsize=(3 * len(clouds), 6), squeeze=False, dpi=size / 3)
    for j, (label, p, n) in enumerate(clouds):
        col = normal_colours(n)
        for i, (b, w, view) in enumerate(((front_b, windows[0], "front"), (back_b, windows[1], "back"))):
            ax = axes[i, j]
            ax.imshow(splat(p, col, b, size, w, radius))
            ax.set_axis_off()
            ax.set_title(f"{label} ({view})", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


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
