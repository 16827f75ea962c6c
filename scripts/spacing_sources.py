"""Where the generated points' spacing CV comes from (issue 9's target: at most 1.15x the scan's).

For held-out frames of each loose garment, through the service's engine (as ``drape eval --bundle``
serves them, coverage stable): the spacing CV of the served generated points; the CV once the
near-duplicates are thinned out (greedily dropping one point of each pair closer than a fraction of
the median spacing: what a repulsion term could at best achieve); and, from the generator's
patch-ordered output (:func:`export.evaluate_bundle.generated_by_patch`), each patch's own CV and
median spacing (a patch spread over more surface has fewer points per m^2: spacing that differs
between patches).

    .venv/bin/python scripts/spacing_sources.py --bundle models/bundles/default --data data/synth \\
        --every 24 --frames 6 --json FILE
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drape.bundle_format import LABEL_GENERATED  # noqa: E402
from drape.metrics import cKDTree, spacing_cv  # noqa: E402


def thinned(points: np.ndarray, frac: float) -> np.ndarray:
    """(N,) bool: the points kept when, closest pairs first, one point of every pair nearer than
    ``frac`` x the median nearest-neighbour spacing is dropped (both still kept at that moment)."""
    d, j = cKDTree(points).query(points, k=2)
    med = float(np.median(d[:, 1]))
    keep = np.ones(len(points), bool)
    for i in np.argsort(d[:, 1]):
        if d[i, 1] >= frac * med:
            break
        if keep[i] and keep[j[i, 1]]:
            keep[i] = False
    return keep


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default=str(ROOT / "models" / "bundles" / "default"))
    p.add_argument("--data", default=str(ROOT / "data" / "synth"))
    p.add_argument("--garments", nargs="*", default=["floor_dress", "knee_skirt", "short_flared_skirt"])
    p.add_argument("--every", type=int, default=24, help="every k-th test frame")
    p.add_argument("--frames", type=int, default=6, help="frames per garment at most")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="write the results here")
    a = p.parse_args(argv)

    from export.evaluate_bundle import generated_by_patch
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    eng = Engine(Bundle.load(a.bundle), create_backend("cpu", a.threads), coverage="stable")
    out: dict = {"command": "scripts/spacing_sources.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                 "garments": {}}
    for g in a.garments:
        files = sorted((Path(a.data) / g / "test").glob("*.npz"))[::a.every][:a.frames]
        rows = []
        for f in files:
            with np.load(f, allow_pickle=False) as z:
                verts, cano = z["body_verts"].astype(np.float32), z["cano_verts"].astype(np.float32)
                scan = z["scan_pc"]
            pf = PreparedFrame(verts, eng.garment(eng._index[g]), canonical=cano, num_points=-1, selection="stable")
            o = eng.run([eng.validate_frame(pf)])[0]
            gen = o.points[o.labels == LABEL_GENERATED]
            allp, _, patch = generated_by_patch(eng, g, verts, o.frame, pf)
            per = [allp[patch == k] for k in range(eng.K)]
            rows.append({
                "frame": f.stem, "gen_cv": spacing_cv(gen), "scan_cv": spacing_cv(scan),
                "thinned_0.3": spacing_cv(gen[thinned(gen, 0.3)]), "thinned_0.6": spacing_cv(gen[thinned(gen, 0.6)]),
                "kept_0.6": float(thinned(gen, 0.6).mean()),
                "patch_cv": [spacing_cv(x) for x in per],
                "patch_median_mm": [1e3 * float(np.median(cKDTree(x).query(x, k=2)[0][:, 1])) for x in per]})
            r = rows[-1]
            print(f"{g} {f.stem}: generated CV {r['gen_cv']:.3f} (scan {r['scan_cv']:.3f}), thinned 0.3 / 0.6: "
                  f"{r['thinned_0.3']:.3f} / {r['thinned_0.6']:.3f} ({100 * r['kept_0.6']:.0f} % kept); patch "
                  f"median spacing mm {np.round(r['patch_median_mm'], 1).tolist()}", flush=True)
        mean = {k: float(np.mean([r[k] for r in rows])) for k in ("gen_cv", "scan_cv", "thinned_0.3", "thinned_0.6",
                                                                   "kept_0.6")}
        mean["patch_median_mm"] = np.mean([r["patch_median_mm"] for r in rows], 0).round(2).tolist()
        mean["patch_cv"] = np.mean([r["patch_cv"] for r in rows], 0).round(3).tolist()
        out["garments"][g] = {"mean": mean, "frames": rows}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
