"""``drape eval --bundle DIR --data DIR``: score an exported bundle through the service's own engine.

What a user receives is what is scored: each test frame's posed vertices (world frame) go through
:class:`service.inference.Engine` exactly as a request would -- normalisation, the vtransf
estimated from the vertices (the frame's own vtransf is not given), the graphs, the merge, the
service's default selection and point count -- with the body's rest vertices as
``canonical_vertices`` (what a client that knows its body sends).  The per-frame coverage rule is
on as trained (``--coverage on``, the default), or as the service serves it by default
(``--coverage stable``), or off (``--no-coverage``).  Metrics (:mod:`drape.metrics`) are computed on every returned
point, per garment, overall and per motion class.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from drape.metrics import METRICS, by_motion, frame_metrics, leg_vertex_mask, summarise


def _frames(data: Path, split: str, garments: list[str], every: int, max_frames: int):
    for g in garments:
        files = sorted((data / g / split).glob("*.npz"))[::max(1, every)]
        if max_frames:
            files = files[:max_frames]
        for f in files:
            yield g, f


def evaluate_bundle(bundle: str | Path, data: str | Path, split: str = "test", garments: list[str] | None = None,
                    num_points: int | None = -1, selection: str = "stable", coverage: bool | str = True,
                    every: int = 1, max_frames: int = 0, backend: str = "cpu", threads: int = 0,
                    progress: bool = True, render_dir: str | Path | None = None,
                    fixed_points: str = "surface", patches: bool = False, kept_reach: float | None = None,
                    vertex_decode: str | None = None, still: bool = False) -> dict:
    """Results dict of a bundle on a dataset split (see the module docstring).

    ``num_points``: -1 the service's default count, None all merged points, else that many.
    ``fixed_points``: the engine's (the service default ``surface``, or ``decoder``).
    ``render_dir``: also write ``<garment>.<motion>.png`` there for each hard motion class
    (:data:`models.motion.HARD_MOTIONS`) in the split: its middle frame, the answer beside the GT
    scan, front and side (:func:`render_picks` chooses the frames).
    ``patches``: also the generator's patches (``patches`` in the results, :func:`patch_report`).
    ``vertex_decode``: ``"SPREAD,COS"``, ``"off"`` or None (the service's default,
    :data:`drape.vertex_decode.DEFAULT_RULE`; :func:`drape.vertex_decode.parse_rule`).
    ``still``: a motion bundle scored without the previous frames (zero velocity, what a client that
    sends one pose a frame receives); a pose-only bundle is the same either way.
    """
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    data = Path(data)
    b = Bundle.load(bundle)
    from drape.vertex_decode import parse_rule

    rule = parse_rule(vertex_decode)
    engine = Engine(b, create_backend(backend, threads), coverage=coverage, fixed_points=fixed_points,
                    kept_reach=kept_reach, vertex_decode=rule)
    coverage = engine.coverage  # "on" / "stable" / "off" in the results
    names = engine.names
    wanted = garments or [g for g in names if (data / g / split).is_dir()]
    missing = set(wanted) - set(names)
    if missing:
        raise SystemExit(f"drape eval --bundle: the bundle has no garments {sorted(missing)} (it has {names})")
    tpl = engine.tpl
    legs = leg_vertex_mask(tpl.vert_parts)
    jobs = list(_frames(data, split, wanted, every, max_frames))
    previous: dict = {}
    if engine.motion and not still:  # a motion bundle gets each frame's previous body (the frame before, or
        # model.motion_lag seconds back), as a stream would pick it
        from models.data import previous_frames
        from models.motion import FPS

        previous = previous_frames([f for g in wanted for f in sorted((data / g / split).glob("*.npz"))], FPS,
                                   engine.motion_lag)
    if not jobs:
        raise SystemExit(f"drape eval --bundle: no {split} frames of {wanted} under {data}")
    picks = render_picks(jobs) if render_dir is not None else {}
    rendered = []
    if progress:
        from tqdm import tqdm

        jobs = tqdm(jobs, desc="eval bundle", dynamic_ncols=True)
    per_garment: dict[str, list[dict]] = {g: [] for g in wanted}
    per_patch: dict[str, list[dict]] = {g: [] for g in wanted}
    t0 = time.time()
    for g, f in jobs:
        with np.load(f, allow_pickle=False) as z:
            fr = {k: z[k] for k in z.files}
        verts = fr["body_verts"].astype(np.float32)
        if verts.shape != (tpl.num_verts, 3):
            raise SystemExit(f"{f}: body_verts must be ({tpl.num_verts}, 3) for the bundle's template, got {verts.shape}")
        pf = PreparedFrame(verts, engine.garment(engine._index[g]), num_points=num_points, selection=selection,
                           canonical=fr["cano_verts"].astype(np.float32) if "cano_verts" in fr else None)
        if f in previous:
            with np.load(previous[f][0], allow_pickle=False) as z:
                pf.previous, pf.dt = z["body_verts"].astype(np.float32), previous[f][1]
        out = engine.run([engine.validate_frame(pf)])[0]
        pred = {"points": out.points, "normals": out.normals, "labels": out.labels}
        seat = fr["seat"] if bool(fr.get("seat_active", False)) else None
        row = frame_metrics(pred, fr["scan_pc"], fr["scan_n"], tpl.points_on(verts), engine.garment(
            engine._index[g]).cut_map, leg_verts=verts[legs],
            floor_z=float(fr["floor_z"]) if "floor_z" in fr else None, seat=seat)
        row["frame"] = str(fr["scan_name"])
        row["motion"] = str(fr["motion"]) if "motion" in fr else None
        row["ms"] = float(sum(out.timings_ms.values()))
        per_garment[g].append(row)
        # lattice areas need the regular grid: a garment on a sampling plan has no patch report
        planned = engine._plan(engine.garment(engine._index[g])) is not None
        by_patch = generated_by_patch(engine, g, verts, out.frame, pf) if patches and "generator" in engine.sessions \
            and not planned \
            else None
        if by_patch is not None:
            per_patch[g].append(patch_report(engine, g, by_patch[0], fr["scan_pc"], fr["scan_n"]))
        if f in picks:
            from drape.render import render_png

            title = (f"{Path(bundle).name} - {fr['scan_name']} ({picks[f]}): CD {row['cd'] / 1e-4:.2f}e-4 m^2, "
                     f"leg holes {100 * (row.get('leg_holes') or 0):.1f}%")
            rendered.append(str(render_png(
                [("answer", out.points, out.normals), ("GT scan", fr["scan_pc"], fr["scan_n"])],
                Path(render_dir) / f"{g}.{picks[f]}.png", views=("front", "side"), size=384, title=title)))
            if by_patch is not None:  # the generated points coloured by patch
                from drape.render import PATCH_COLOURS

                rendered.append(str(render_png(
                    [("generated, a colour per patch", *by_patch), ("GT scan", fr["scan_pc"], fr["scan_n"])],
                    Path(render_dir) / f"{g}.{picks[f]}.patches.png", views=("front", "side"), size=384,
                    title=f"{Path(bundle).name} - {fr['scan_name']} ({picks[f]}): the generator's {engine.K} patches",
                    colour="label", palette=PATCH_COLOURS)))
    rows = [r for rs in per_garment.values() for r in rs]
    return {
        "bundle": str(bundle), "data": str(data), "split": split, "selection": selection,
        "num_points": num_points, "coverage": coverage, "coverage_reach": engine.kept_reach, "backend": backend,
        "fixed_points": fixed_points,
        "motion": None if not engine.motion else "still" if still else (
            f"{engine.motion_lag:.3f} s back" if engine.motion_lag else "previous frame"),
        "vertex_decode": None if engine.vertex_rule is None else {"spread": engine.vertex_rule.spread,
                                                                  "normal_cos": engine.vertex_rule.normal_cos},
        "units": {"cd": "1e-4 m^2", "loose_cd": "1e-4 m^2", "nml": "1e-1", "loose_nml": "1e-1",
                  "uniformity": "coefficient of variation of nearest-neighbour spacing",
                  "leg_holes": "share of leg vertices", "below_floor": "share of points"},
        "garments": {g: summarise(rs) for g, rs in per_garment.items() if rs},
        "overall": summarise(rows),
        "motions": by_motion(rows),
        "frames": per_garment,
        **({"patches": {g: _mean_patches(rs) for g, rs in per_patch.items() if rs}} if patches else {}),
        "renders": rendered,
        "seconds": time.time() - t0,
    }


def generated_by_patch(engine, garment: str, verts: np.ndarray, frame,
                       prepared=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The engine's generator (:meth:`service.inference.Engine._generate`) run once more on a frame in
    its normalisation ``frame``, whose points are still in patch order, which the served cloud's are
    not: (points (K*M, 3) world, normals (K*M, 3), patch (K*M,) int64).  ``prepared``: the frame's
    :class:`service.inference.PreparedFrame` (its previous frame: a motion bundle's velocity)."""
    from drape.normalise import body_velocity

    g = engine.garment(engine._index[garment])
    posed = frame.to_local(verts)
    feeds = None
    if engine.motion:
        prev = getattr(prepared, "previous", None)
        vel = np.zeros_like(posed) if prev is None else body_velocity(posed, prev, frame, prepared.dt)
        feeds = {"velocity": vel[None]}
    pts, nml, _ = engine._generate(engine.tpl.verts.astype(np.float32)[None], posed[None],
                                   g.code_global[None].astype(np.float32), [g], {}, feeds=feeds)
    p = frame.to_world(pts[0])
    return p, frame.dirs_to_world(nml[0]), engine.generated_patch(g)


def patch_report(engine, garment: str, points: np.ndarray, gt: np.ndarray, gt_n: np.ndarray) -> dict:
    """:func:`drape.metrics.patch_stats` of one frame's :func:`generated_by_patch` points (K*M, 3),
    in the world frame of the scan."""
    from drape.bundle_format import grid_shape
    from drape.metrics import patch_stats

    m = engine.garment(engine._index[garment]).num_generated // engine.K
    return {k: v.tolist() for k, v in patch_stats(points, engine.K, grid_shape(m), gt, gt_n).items()}


def _mean_patches(rows: list[dict]) -> dict:
    """Frames' :func:`patch_report` -> per patch means (m2s reported x1e-4 m^2), plus ``frames``."""
    out = {k: np.mean([r[k] for r in rows], 0) for k in rows[0]}
    out["m2s"] = out["m2s"] / 1e-4
    return {**{k: [round(float(x), 4) for x in v] for k, v in out.items()}, "frames": len(rows)}


def render_picks(jobs: list[tuple[str, Path]]) -> dict[Path, str]:
    """{frame file: motion}: the middle frame of each (garment, hard motion class) among ``jobs``."""
    from models.motion import HARD_MOTIONS

    by: dict[tuple[str, str], list[Path]] = {}
    for g, f in jobs:
        with np.load(f, allow_pickle=False) as z:
            motion = str(z["motion"]) if "motion" in z.files else None
        if motion in HARD_MOTIONS:
            by.setdefault((g, motion), []).append(f)
    return {fs[len(fs) // 2]: m for (g, m), fs in sorted(by.items())}


def print_table(res: dict) -> None:
    for g, m in list(res["garments"].items()) + [("overall", res["overall"])]:
        print(f"{g:>18}: " + "  ".join(f"{k} {m[k]:.4g}" if m[k] is not None else f"{k} -" for k in METRICS)
              + f"  ({m['frames']} frames)")
    for g, p in (res.get("patches") or {}).items():
        print(f"{g:>18} patches (area m^2 / spacing mm / m2s 1e-4 m^2 / share of the scan):")
        for k in range(len(p["area_m2"])):
            print(f"{'':>20}{k}: {p['area_m2'][k]:.3f} / {p['spacing_mm'][k]:.1f} / {p['m2s'][k]:.2f} / "
                  f"{100 * p['gt_share'][k]:.1f}%")


def write_json(res: dict, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(res, indent=1))
