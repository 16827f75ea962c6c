"""Figures of docs/ADAPTERS.md -> docs/results/adapters.json and docs/img/adapter_soma.png.

Three sources nobody licenses, each registered with ``models.adapt.build_adapter`` (what ``drape
adapt`` runs): Anny's SOMA topology (Z-up, metres), a remeshed Anny body scaled by 1.08 and given
Y-up, and the SOMA body in centimetres.  For random bodies (``models.body.sample_phenotypes``,
``models.motion.random_poses``) posed in both topologies with the same parameters:

* recovery: Anny vertices from the source body (``Adapter.to_anny``) vs the Anny body, mm;
* clothing: the service engine (default bundle) on the recovered body vs on the Anny body itself;
  ``cd_between`` is the POP-protocol CD (x1e-4 m^2) between the two answers (all merged points)
  and ``cd_change_pct`` = 100 x cd_between / the bundle's own test CD for that garment (squared
  errors add, so a body that came through the adapter scores at most that much worse);
* leg holes and points below the floor (``drape.metrics``; the floor is the posed body's lowest
  vertex) of both answers, so the adapter's effect on them is visible;
* per-frame cost of the mapping with the skinning correction (median of 50 calls, ms, numpy's BLAS
  on one thread as in the service), and the recovery without the correction beside it;
* the floor of the mapping: the same recovery with the exact rest correspondence (Anny's own rest
  vertices, x the true scale, projected onto the source rest mesh) instead of the fitted one -- what a
  registration with no error at rest would give; the rest of the error is the two posed surfaces
  parting (skinning), which no rest-pose correspondence can see.

    .venv/bin/python scripts/adapter_figures.py [--bodies 32] [--cloth 8] [--steps 60] [--polish 4]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drape.template import BodyTemplate  # noqa: E402
from drape.adapter import embed  # noqa: E402
from drape.bundle_format import LABEL_GENERATED  # noqa: E402
from drape.metrics import below_floor, leg_holes, leg_vertex_mask  # noqa: E402
from models.adapt import SurfaceQuery, build_adapter  # noqa: E402
from models.adapt_bodies import pose_embedded, remesh_anny, soma_rest, to_frame  # noqa: E402


def pop_cd(pred, pred_n, ref, ref_n) -> float:
    """POP protocol CD x1e-4 m^2: point-to-plane pred -> ref + squared ref -> pred."""
    _, i = cKDTree(ref).query(pred)
    p2p = (((pred - ref[i]) * ref_n[i]).sum(1) ** 2).mean()
    d, _ = cKDTree(pred).query(ref)
    return float((p2p + (d ** 2).mean()) * 1e4)


def recovery(err: np.ndarray) -> dict:
    """Mean / p99 / max of per-vertex recovery errors (bodies, vertices) in mm, as the JSON stores them."""
    return {"recovery_mean_mm": round(float(err.mean()), 3), "recovery_p99_mm": round(float(np.percentile(err, 99)), 3),
            "recovery_max_mm": round(float(err.max()), 3)}


def engine():
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine

    b = Bundle.load(ROOT / "models" / "bundles" / "default")
    return Engine(b, create_backend("cpu", 2, "fp32"), "fp32"), b


def clothe(eng, verts, cano, garment):
    from service.inference import PreparedFrame

    f = eng.validate_frame(PreparedFrame(verts, eng.resolve_garment(garment), cano, None, None, "fps"))
    return eng.run([f])[0]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bodies", type=int, default=32)
    ap.add_argument("--cloth", type=int, default=8)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--polish", type=int, default=4)
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "adapters.json"))
    ap.add_argument("--png", default=str(ROOT / "docs" / "img" / "adapter_soma.png"))
    ap.add_argument("--reference", default=str(ROOT / "docs" / "results" / "served.json"),
                    help="drape eval --bundle results; the row named by --reference-key gives each garment's CD")
    ap.add_argument("--reference-key", default="(DRAPE_COVERAGE default)",
                    help="a substring of the row's name (the service's default configuration)")
    a = ap.parse_args()
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")  # as the service runs numpy (service/state.py, DRAPE_NUMPY_THREADS)

    from models.body import load_anny, pose_bodies, sample_phenotypes
    from models.motion import random_poses

    tpl = BodyTemplate.load(ROOT / "models" / "assets" / "anny_default.npz")
    labels = list(load_anny().bone_labels)
    ph = sample_phenotypes(a.bodies, seed=11)
    P = random_poses(a.bodies, seed=12, bone_labels=labels)
    anny = pose_bodies(P, ph).verts
    soma = pose_bodies(P, ph, topology="soma").verts
    sv, sf = soma_rest()
    rv, rf, r_face, r_bary = remesh_anny(tpl.verts, tpl.faces, seed=3)
    scale = 1.08
    cases = {
        "soma": dict(rest=sv, faces=sf, up="z", units="m", posed=soma, truth=anny, size=1.0),
        "remeshed_yup_x1.08": dict(rest=to_frame(rv * scale, "y"), faces=rf, up="y", units="m",
                                   posed=to_frame(pose_embedded(anny, tpl.faces, r_face, r_bary) * scale, "y"),
                                   truth=anny * scale, size=scale),
        "soma_cm": dict(rest=to_frame(sv, "z", "cm"), faces=sf, up="z", units="cm",
                        posed=to_frame(soma, "z", "cm"), truth=anny, size=1.0),
    }
    eng, bundle = engine()
    ref = json.loads(Path(a.reference).read_text())
    rows = [k for k in ref if a.reference_key in k]
    if len(rows) != 1:
        raise SystemExit(f"{a.reference}: need exactly one row whose name contains {a.reference_key!r}, found {rows}")
    garments = list(eng.names)
    model_cd = {g: float(ref[rows[0]][g]["cd"]) for g in garments}
    legs = leg_vertex_mask(tpl.vert_parts)
    results = {"bodies": a.bodies, "clothed_bodies": a.cloth, "fit_steps": a.steps, "polish_rounds": a.polish,
               "targets": {"recovery_mean_mm": 3.0, "recovery_max_mm": 15.0, "cd_change_pct": 5.0, "ms_per_frame": 5.0},
               "cd_rule": "cd_between: POP CD (x1e-4 m^2) between the adapted and the direct answer (all merged points); "
                          "cd_change_pct: 100 x cd_between / the bundle's served test CD of that garment",
               "reference": {"file": str(Path(a.reference).resolve().relative_to(ROOT)) if Path(a.reference).resolve().is_relative_to(ROOT) else a.reference,
                             "row": rows[0], "cd": {g: round(v, 4) for g, v in model_cd.items()}},
               "cases": {}}
    pics = {}
    for name, c in cases.items():
        t0 = time.perf_counter()
        ad = build_adapter(name, c["rest"], c["faces"], up=c["up"], units=c["units"], template=tpl, steps=a.steps,
                           polish=a.polish)
        build_s = time.perf_counter() - t0
        rec = np.stack([ad.to_anny(x) for x in c["posed"]])
        err = np.linalg.norm(rec - c["truth"], axis=-1) * 1e3
        err_off = np.linalg.norm(np.stack([ad.to_anny(x, skin=False) for x in c["posed"]]) - c["truth"], axis=-1) * 1e3
        # the floor: the exact rest correspondence on the same per-frame rule
        src = np.stack([ad.source_to_anny_frame(x) for x in c["posed"]])
        rest_src = ad.source_to_anny_frame(c["rest"])
        q_face, q_bary, q_off = SurfaceQuery(rest_src, ad.source_faces).project(tpl.verts * c["size"])
        corners = ad.source_faces[q_face]
        floor = np.linalg.norm(np.stack([embed(x, corners, q_bary, q_off) for x in src]) - c["truth"], axis=-1) * 1e3
        x = c["posed"][0]
        for _ in range(5):
            ad.to_anny(x)
        ts = []
        for _ in range(50):
            t1 = time.perf_counter()
            ad.to_anny(x)
            ts.append((time.perf_counter() - t1) * 1e3)
        cds, changes, holes, floors = [], [], {"direct": [], "via": []}, {"direct": [], "via": []}
        for i in range(min(a.cloth, a.bodies)):
            g = garments[i % len(garments)]
            direct = clothe(eng, c["truth"][i].astype(np.float32), None, g)
            via = clothe(eng, rec[i], ad.canonical, g)
            cd = pop_cd(via.points, via.normals, direct.points, direct.normals)
            cds.append(cd)
            changes.append(100 * cd / model_cd[g])
            for k, o in (("direct", direct), ("via", via)):
                gen = o.labels == LABEL_GENERATED
                holes[k].append(leg_holes(c["truth"][i][legs], o.points, o.points[gen], o.normals[gen]))
                floors[k].append(below_floor(o.points, float(c["truth"][i][:, 2].min())))
            if name == "soma" and i == 0:
                pics = {"direct": direct, "via": via, "garment": g,
                        "via_src": (ad.points_to_source(via.points), ad.dirs_to_source(via.normals), via.labels)}
        results["cases"][name] = {
            "source_verts": int(len(c["rest"])), "up": c["up"], "units": c["units"],
            "adapter_seconds": round(build_s, 1), "adapter_kb": None, "fit": ad.meta,
            **recovery(err),
            "floor_exact_rest_correspondence": recovery(floor),
            "worst_vertices": [int(i) for i in np.argsort(err.max(0))[::-1][:6]],
            "recovery_max_mm_per_body": [round(float(e), 2) for e in err.max(1)],
            "ms_per_frame": round(float(np.median(ts)), 3),
            "skin_correction": ad.meta.get("skin_correction"),
            "without_skin_correction": {**recovery(err_off), "bodies_over_15mm": int((err_off.max(1) > 15).sum())},
            "bodies_over_15mm": int((err.max(1) > 15).sum()),
            "leg_holes_pct": {k: round(100 * float(np.mean(v)), 3) for k, v in holes.items()},
            "leg_holes_max_pct": {k: round(100 * float(np.max(v)), 3) for k, v in holes.items()},
            "below_floor_pct": {k: round(100 * float(np.mean(v)), 4) for k, v in floors.items()},
            "cd_between_1e4": [round(v, 4) for v in cds], "cd_change_pct": [round(v, 3) for v in changes],
            "cd_change_pct_max": round(float(max(changes)), 3), "cd_change_pct_mean": round(float(np.mean(changes)), 3)}
        p = Path("/tmp") / f"adapter_{name}.npz"
        ad.save(p)
        results["cases"][name]["adapter_kb"] = round(p.stat().st_size / 1024, 1)
        print(name, json.dumps({k: v for k, v in results["cases"][name].items() if k != "recovery_max_mm_per_body"}),
              flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(results, indent=2) + "\n")
    if pics:
        from drape.render import Cloud, render_png

        d, v = pics["direct"], pics["via"]
        render_png([Cloud(v.points, v.normals, v.labels, "SOMA body via adapter"),
                    Cloud(d.points, d.normals, d.labels, "Anny body, direct")], a.png, size=384,
                   title=f"{pics['garment']}: same shape and pose, two topologies", colour="label")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
