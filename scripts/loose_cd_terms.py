"""The served loose-region CD split into its two terms, per loose garment (docs/RESULTS.md).

``m2s``: the predicted loose points to the scan, along the scan's normals; ``s2m``: the scan's loose
points to the nearest prediction (both mean squared, x1e-4 m^2, as drape.metrics.cd_nml); ``*_far``:
the part of each mean that comes from deviations over 3 cm.  Through the service's engine (OpenVINO
bf16, the coverage rule on, the default selection), every ``--every``-th held-out frame:

    .venv/bin/python scripts/loose_cd_terms.py --bundle models/bundles/default --data data/synth --every 12
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drape.bundle_format import LABEL_GENERATED  # noqa: E402
from service.backends import create_backend  # noqa: E402
from service.bundle import Bundle  # noqa: E402
from service.inference import Engine, PreparedFrame  # noqa: E402

FAR = 0.03


def terms(engine: Engine, data: Path, garment: str, every: int) -> dict[str, float]:
    gi = engine._index[garment]
    cut = engine.garment(gi).cut_map
    acc: dict[str, list] = {"m2s": [], "s2m": [], "m2s_far": [], "s2m_far": []}
    for f in sorted((data / garment / "test").glob("*.npz"))[::every]:
        with np.load(f) as z:
            v, cano = z["body_verts"].astype(np.float32), z["cano_verts"].astype(np.float32)
            gt, gn = z["scan_pc"], z["scan_n"]
        o = engine.run([engine.validate_frame(PreparedFrame(v, engine.garment(gi), num_points=-1, canonical=cano))])[0]
        tree = cKDTree(engine.tpl.points_on(v))
        loose_gt = cut[tree.query(gt)[1]] == 2
        loose_pred = (o.labels == LABEL_GENERATED) | (cut[tree.query(o.points)[1]] == 2)
        p, g, n = o.points[loose_pred], gt[loose_gt], gn[loose_gt]
        _, i = cKDTree(g).query(p)
        m2s = (((g[i] - p) * n[i]).sum(1)) ** 2
        d, _ = cKDTree(p).query(g)
        s2m = d ** 2
        acc["m2s"].append(m2s.mean())
        acc["s2m"].append(s2m.mean())
        acc["m2s_far"].append(m2s[m2s > FAR ** 2].sum() / len(m2s))
        acc["s2m_far"].append(s2m[d > FAR].sum() / len(s2m))
    return {k: 1e4 * float(np.mean(x)) for k, x in acc.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default="models/bundles/default")
    p.add_argument("--data", default="data/synth")
    p.add_argument("--every", type=int, default=12)
    p.add_argument("--garments", nargs="+", default=["floor_dress", "knee_skirt", "short_flared_skirt"])
    a = p.parse_args(argv)
    b = Bundle.load(a.bundle)
    backend = create_backend("auto", 2, "auto")
    engine = Engine(b, backend, backend.precision, coverage=True)
    for g in a.garments:
        print(g, {k: round(v, 2) for k, v in terms(engine, Path(a.data), g, a.every).items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
