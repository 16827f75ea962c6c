"""Point-cloud renders in the paper's figure style: front and back views, coloured by normal, to PNG.

Orthographic z-buffer splatting in numpy, written with Pillow -- no display, no OpenGL, no torch
(``pip install 'drape[render]'`` on top of the serving install).  Colour = ``n * 127.5 + 128`` (the
reference's ``vertex_normal_2_vertex_color``), or a colour per label.  Views follow the template's
axes (Anny: +z up, -y front, +x the body's left): the front view looks at the body's front, so its
left appears on the image's right; the back view is the front view turned 180 degrees about the up
axis.  Both are rotations (screen right x screen up = towards the viewer), never reflections (the
reference's side views are mirrored).

``drape render SOURCE --out PNG`` renders a ``.ply`` / ``.npz`` / ``.npy`` file, a dataset frame
(``scan_pc``, ``scan_n``), or a running service's answer for one of its example bodies (or a
frame's ``body_verts``), optionally beside a ground-truth frame.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drape.template import AXES

#: label colours (0 unclothed body, 1 deformed body, 2 generated garment), RGB in [0, 1]; the viewer uses the same
LABEL_COLOURS = np.array([[0.62, 0.62, 0.62], [0.25, 0.48, 0.85], [0.93, 0.45, 0.16]])
#: a colour per generator patch (``drape eval --bundle --patches --render``), RGB in [0, 1]
PATCH_COLOURS = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                          [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5]])
#: heights in pixels of the title strip and of each panel's caption strip in :func:`render_panels`
TITLE_PX, CAPTION_PX = 18, 16


@dataclass
class Cloud:
    """Points (N, 3), unit normals (N, 3) or None, labels (N,) or None."""

    points: np.ndarray
    normals: np.ndarray | None = None
    labels: np.ndarray | None = None
    label: str = ""


# ------------------------------------------------------------------------------------ views and splatting
def view_basis(up: str = "+z", front: str = "-y", back: bool = False, side: bool = False) -> np.ndarray:
    """(3, 3) rows: screen right, screen up, towards the viewer (a rotation: det +1).

    The viewer stands in front of the body, behind it (``back``) or at its left (``side``)."""
    u = np.asarray(AXES[up], np.float64)
    f = np.asarray(AXES[front], np.float64)
    toward = np.cross(u, f) if side else -f if back else f
    right = np.cross(u, toward)
    return np.stack([right, u, toward])


def fit_extent(points: np.ndarray, basis: np.ndarray, aspect: float = 1.0, margin: float = 0.05
               ) -> tuple[float, float, float, float]:
    """Screen window (x0, x1, y0, y1) in metres holding every point with ``margin`` to spare, of width/height = aspect."""
    s = np.asarray(points, np.float64) @ basis[:2].T
    lo, hi = s.min(0), s.max(0)
    c = (lo + hi) / 2
    half_h = max((hi[1] - lo[1]) / 2, (hi[0] - lo[0]) / 2 / aspect) * (1 + margin) + 1e-6
    half_w = half_h * aspect
    return (c[0] - half_w, c[0] + half_w, c[1] - half_h, c[1] + half_h)


def _disk(radius: int) -> list[tuple[int, int]]:
    return [(dx, dy) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)
            if dx * dx + dy * dy <= radius * radius + radius]  # + radius: rounder small disks


def splat(points: np.ndarray, colours: np.ndarray, basis: np.ndarray, size: int | tuple[int, int] = 512,
          extent: tuple[float, float, float, float] | None = None, radius: int = 1,
          background: float | Sequence[float] = 1.0) -> np.ndarray:
    """Z-buffered orthographic image of coloured points.

    Every point covers a disk of ``radius`` pixels; each pixel shows the nearest point covering it
    (exactly: candidates are sorted by pixel and depth, no reliance on write order).

    Args:
        points: (N, 3); colours: (N, 3) in [0, 1]; basis: :func:`view_basis`.
        size: square side in pixels, or (width, height).
        extent: (x0, x1, y0, y1) screen window in metres (default: :func:`fit_extent`).
        radius: splat radius in pixels (0 = one pixel).
        background: grey level or RGB in [0, 1].
    Returns:
        (height, width, 3) float64 image.
    """
    W, H = (size, size) if np.isscalar(size) else (int(size[0]), int(size[1]))
    points = np.asarray(points, np.float64).reshape(-1, 3)
    colours = np.asarray(colours, np.float64).reshape(-1, 3)
    if len(colours) != len(points):
        raise ValueError(f"{len(points)} points but {len(colours)} colours")
    if extent is None:
        extent = fit_extent(points, basis, W / H) if len(points) else (-1.0, 1.0, -1.0, 1.0)
    img = np.empty((H, W, 3), np.float64)
    img[:] = np.broadcast_to(np.asarray(background, np.float64), (3,))
    if not len(points):
        return img
    s = points @ basis.T  # screen x, screen y, depth (larger = nearer)
    x0, x1, y0, y1 = extent
    px = np.rint((s[:, 0] - x0) / (x1 - x0) * (W - 1)).astype(np.int64)
    py = np.rint((y1 - s[:, 1]) / (y1 - y0) * (H - 1)).astype(np.int64)
    lin, idx = [], []
    ids = np.arange(len(points))
    for dx, dy in _disk(max(0, int(radius))):
        x, y = px + dx, py + dy
        ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
        lin.append(y[ok] * W + x[ok])
        idx.append(ids[ok])
    lin, idx = np.concatenate(lin), np.concatenate(idx)
    if not len(lin):
        return img
    order = np.lexsort((s[idx, 2], lin))  # by pixel, then depth ascending: the last of each pixel is the nearest
    lin, idx = lin[order], idx[order]
    last = np.flatnonzero(np.r_[lin[1:] != lin[:-1], True])
    img.reshape(-1, 3)[lin[last]] = colours[idx[last]]
    return img


def normal_colours(normals: np.ndarray) -> np.ndarray:
    """(N, 3) colours in [0, 1]: ``(n * 127.5 + 128) / 255`` (the paper's figures)."""
    return np.clip((np.asarray(normals, np.float64) * 127.5 + 128.0) / 255.0, 0.0, 1.0)


def label_colours(labels: np.ndarray, palette: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) colours of integer labels from ``palette`` (K, 3) (default :data:`LABEL_COLOURS`),
    labels beyond it taking its last colour."""
    pal = LABEL_COLOURS if palette is None else np.asarray(palette, np.float64)
    return pal[np.clip(np.asarray(labels, np.int64), 0, len(pal) - 1)]


def cloud_colours(c: Cloud, colour: str = "normal", palette: np.ndarray | None = None) -> np.ndarray:
    if colour == "label" and c.labels is not None:
        return label_colours(c.labels, palette)
    if c.normals is not None and colour in ("normal", "label"):
        return normal_colours(c.normals)
    return np.full((len(c.points), 3), 0.45)


def to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------ panels
def render_panels(clouds: Sequence[Cloud | tuple], size: int = 512, radius: int = 2, up: str = "+z",
                  front: str = "-y", colour: str = "normal", title: str | None = None,
                  views: Sequence[str] = ("front", "back"), background: float = 1.0, captions: bool = True,
                  palette: np.ndarray | None = None):
    """One image: a column per cloud, a row per view; all clouds share one screen window per view.

    Args:
        clouds: :class:`Cloud`, or (label, points, normals[, labels]) tuples.
        size: panel side in pixels.
        colour: ``normal``, or ``label`` (clouds with labels coloured from ``palette``, default
            :data:`LABEL_COLOURS`; the others by normal).
    Returns:
        a ``PIL.Image.Image`` (RGB).
    """
    from PIL import Image, ImageDraw

    cl = [c if isinstance(c, Cloud) else Cloud(c[1], c[2], c[3] if len(c) > 3 else None, c[0]) for c in clouds]
    if not cl:
        raise ValueError("nothing to render")
    allp = np.concatenate([np.asarray(c.points, np.float64).reshape(-1, 3) for c in cl])
    bases = {v: view_basis(up, front, back=(v == "back"), side=(v == "side")) for v in views}
    windows = {v: fit_extent(allp, b) for v, b in bases.items()}
    cap = CAPTION_PX if captions else 0
    top = TITLE_PX if title else 0
    out = Image.new("RGB", (size * len(cl), top + (size + cap) * len(views)), (255, 255, 255))
    draw = ImageDraw.Draw(out)
    if title:
        draw.text((6, 3), title, fill=(0, 0, 0))
    for j, c in enumerate(cl):
        col = cloud_colours(c, colour, palette)
        for i, v in enumerate(views):
            img = splat(c.points, col, bases[v], size, windows[v], radius, background)
            y = top + i * (size + cap)
            out.paste(Image.fromarray(to_uint8(img)), (j * size, y + cap))
            if captions:
                draw.text((j * size + 6, y + 2), f"{c.label} ({v})" if c.label else v, fill=(0, 0, 0))
    return out


def render_png(clouds: Sequence[Cloud | tuple], path: str | Path, **kw) -> Path:
    """:func:`render_panels` written to ``path`` (.png)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    render_panels(clouds, **kw).save(path, format="PNG")
    return path


# ------------------------------------------------------------------------------------ reading clouds
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(data: bytes) -> dict[str, np.ndarray]:
    """The vertex element of a PLY (ascii or binary, the first element, scalar properties) as columns."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file")
    body_at = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for ln in lines:
        t = ln.split()
        if not t:
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "element":
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property":
            if t[1] == "list":
                elements[-1][2].append((t[-1], None))
            else:
                elements[-1][2].append((t[2], _PLY_TYPES[t[1]]))
    if not elements or elements[0][0] != "vertex":
        raise ValueError("PLY: the first element must be 'vertex'")
    _, n, props = elements[0]
    if any(t is None for _, t in props):
        raise ValueError("PLY: list properties on vertices are not supported")
    if fmt == "ascii":
        rows = np.loadtxt(data[body_at:].decode("ascii").splitlines()[:n], ndmin=2)
        return {name: rows[:, k] for k, (name, _) in enumerate(props)}
    endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if endian is None:
        raise ValueError(f"PLY: unknown format {fmt!r}")
    dt = np.dtype([(name, endian + t) for name, t in props])
    arr = np.frombuffer(data, dt, count=n, offset=body_at)
    return {name: arr[name] for name, _ in props}


def _from_columns(cols: dict, label: str) -> Cloud:
    p = np.stack([cols["x"], cols["y"], cols["z"]], 1).astype(np.float64)
    n = np.stack([cols["nx"], cols["ny"], cols["nz"]], 1).astype(np.float64) if "nx" in cols else None
    lab = np.asarray(cols["label"]).astype(np.int64) if "label" in cols else None
    return Cloud(p, n, lab, label)


def load_cloud(path: str | Path, label: str | None = None) -> Cloud:
    """A cloud from ``.ply`` (x y z [nx ny nz] [label]), ``.npy`` ((N, 3|6|7): x y z [nx ny nz [label]]) or
    ``.npz`` (a dataset frame's ``scan_pc``/``scan_n``, or ``points``/``normals``/``labels``)."""
    path = Path(path)
    label = path.stem if label is None else label
    suf = path.suffix.lower()
    if suf == ".ply":
        return _from_columns(read_ply(path.read_bytes()), label)
    if suf == ".npy":
        a = np.load(path, allow_pickle=False)
        return _from_array(a, label, str(path))
    if suf == ".npz":
        with np.load(path, allow_pickle=False) as z:
            for pk, nk, lk in (("scan_pc", "scan_n", None), ("points", "normals", "labels")):
                if pk in z.files:
                    return Cloud(np.asarray(z[pk], np.float64), np.asarray(z[nk], np.float64) if nk in z.files else None,
                                 np.asarray(z[lk]) if lk and lk in z.files else None, label)
            raise ValueError(f"{path}: expected 'scan_pc' (+ 'scan_n') or 'points' (+ 'normals', 'labels'); "
                             f"has {', '.join(z.files)}")
    raise ValueError(f"{path}: unknown file type {suf!r} (expected .ply, .npy or .npz)")


def _from_array(a: np.ndarray, label: str, where: str) -> Cloud:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] not in (3, 6, 7):
        raise ValueError(f"{where}: expected an (N, 3), (N, 6) or (N, 7) array, got {a.shape}")
    a = a.astype(np.float64)
    return Cloud(a[:, :3], a[:, 3:6] if a.shape[1] >= 6 else None,
                 np.rint(a[:, 6]).astype(np.int64) if a.shape[1] == 7 else None, label)


def cloud_from_service(url: str, vertices: np.ndarray | None = None, example: str | None = None,
                       garment: str | None = None, num_points: str | None = None, token: str | None = None,
                       timeout: float = 120.0) -> tuple[Cloud, dict]:
    """Clothe a body with a running drape service (binary ``/v1/clothe``); stdlib HTTP only.

    Args:
        url: the service's base URL.
        vertices: the posed body (V, 3); default: the bundle example ``example`` (default: the first).
        garment: a name or a JSON garment object (default: the example's or the service's default).
    Returns:
        the cloud and the service's ``/v1/template`` (for its axes).
    """
    import urllib.parse
    import urllib.request

    base = url.rstrip("/")
    hdr = {"Authorization": f"Bearer {token}"} if token else {}

    def get(path, accept="application/json"):
        req = urllib.request.Request(base + path, headers={**hdr, "Accept": accept})
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.read()

    tpl = json.loads(get("/v1/template"))
    if vertices is None:
        names = json.loads(get("/v1/examples"))["examples"]
        name = example or names[0]
        rec = json.loads(get(f"/v1/examples/{urllib.parse.quote(name)}"))
        vertices = np.asarray(rec["vertices"], np.float32)
        garment = garment or rec.get("garment")
    q = {}
    if garment:
        q["garment"] = garment
    if num_points:
        q["num_points"] = num_points
    body = np.ascontiguousarray(vertices, "<f4").tobytes()
    req = urllib.request.Request(f"{base}/v1/clothe?{urllib.parse.urlencode(q)}", data=body, method="POST",
                                 headers={**hdr, "Content-Type": "application/octet-stream",
                                          "Accept": "application/octet-stream"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        data, n = r.read(), int(r.headers["X-Drape-Points"])
        label = r.headers.get("X-Drape-Garment") or "service"
    p = np.frombuffer(data, "<f4", n * 3, 0).reshape(n, 3)
    nm = np.frombuffer(data, "<f4", n * 3, 12 * n).reshape(n, 3)
    lab = np.frombuffer(data, "u1", n, 24 * n)
    return Cloud(p.astype(np.float64), nm.astype(np.float64), lab.astype(np.int64), label), tpl


# ------------------------------------------------------------------------------------ the command
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", help="a .ply / .npz / .npy cloud, a dataset frame .npz (scan_pc, scan_n), "
                                  "or a service URL (http://127.0.0.1:8000)")
    p.add_argument("--out", "-o", required=True, help="output .png")
    p.add_argument("--gt", help="a ground-truth cloud or dataset frame shown beside (side-by-side comparison)")
    p.add_argument("--size", type=int, default=512, help="panel side in pixels (default 512)")
    p.add_argument("--point-size", type=int, default=2, help="splat radius in pixels (default 2)")
    p.add_argument("--colour", "--color", choices=("normal", "label"), default="normal",
                   help="normal: n*127.5+128 (the paper's figures); label: unclothed / deformed / generated")
    p.add_argument("--views", default="front,back", help="comma-separated: front, back (default both)")
    p.add_argument("--up", help="up axis (default: the service template's, else +z)")
    p.add_argument("--front", help="front axis (default: the service template's, else -y)")
    p.add_argument("--title", help="caption above the panels")
    g = p.add_argument_group("service source")
    g.add_argument("--example", help="the bundle example body to clothe (default: the first)")
    g.add_argument("--body", help="clothe this dataset frame's body_verts instead of an example (its scan is the GT "
                                  "unless --gt is given)")
    g.add_argument("--garment", help="garment name or JSON garment object")
    g.add_argument("--num-points", help="points to ask for (integer or 'all')")
    g.add_argument("--token", help="API key (DRAPE_API_KEY of the service)")


def run(a: argparse.Namespace) -> int:
    views = [v.strip() for v in a.views.split(",") if v.strip()]
    if not views or set(views) - {"front", "back"}:
        print(f"drape render: --views takes front and/or back, got {a.views!r}", file=sys.stderr)
        return 2
    up, front = a.up or "+z", a.front or "-y"
    clouds = []
    try:
        if a.source.startswith(("http://", "https://")):
            verts, gt = None, a.gt
            if a.body:
                with np.load(a.body, allow_pickle=False) as z:
                    verts = np.asarray(z["body_verts"], np.float32)
                    if gt is None and "scan_pc" in z.files:
                        gt = a.body
            pred, tpl = cloud_from_service(a.source, verts, a.example, a.garment, a.num_points, a.token)
            up, front = a.up or tpl.get("up_axis") or up, a.front or tpl.get("front_axis") or front
            pred.label = f"drape: {pred.label}"
            clouds.append(pred)
        else:
            gt = a.gt
            clouds.append(load_cloud(a.source))
        if gt:
            clouds.append(load_cloud(gt, label="GT"))
    except (OSError, ValueError, KeyError) as e:
        print(f"drape render: {e}", file=sys.stderr)
        return 2
    path = render_png(clouds, a.out, size=a.size, radius=a.point_size, up=up, front=front, colour=a.colour,
                      title=a.title, views=views)
    print(path)
    return 0
