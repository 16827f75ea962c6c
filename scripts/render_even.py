"""Generated points on a regular grid beside a sampling plan (docs/img/even_sampling.png).

One held-out frame of a garment served through two bundles' engines (the default bundle and one
exported with ``drape export --even-sampling``), as ``drape eval --bundle`` serves it (coverage
stable): the scan, then each bundle's generated points alone, small splats so their spacing shows.

    .venv/bin/python scripts/render_even.py --even runs/dn-ft/bundle-even --data data/synth \\
        --garment floor_dress --frame 30 --out docs/img/even_sampling.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from drape.bundle_format import LABEL_GENERATED
    from drape.metrics import spacing_cv
    from drape.render import render_png
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", default=str(ROOT / "models" / "bundles" / "default"), help="bundle on the regular grid")
    p.add_argument("--even", required=True, help="bundle exported with --even-sampling")
    p.add_argument("--data", default=str(ROOT / "data" / "synth"))
    p.add_argument("--garment", default="floor_dress")
    p.add_argument("--frame", type=int, default=30, help="index into the garment's sorted test frames")
    p.add_argument("--out", default=str(ROOT / "docs" / "img" / "even_sampling.png"))
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)

    f = sorted((Path(a.data) / a.garment / "test").glob("*.npz"))[a.frame]
    with np.load(f, allow_pickle=False) as z:
        verts, cano = z["body_verts"].astype(np.float32), z["cano_verts"].astype(np.float32)
        scan, scan_n = z["scan_pc"], z["scan_n"]
    clouds = [(f"scan, CV {spacing_cv(scan):.2f}", scan, scan_n)]
    for label, path in (("regular grid", a.grid), ("sampling plan", a.even)):
        eng = Engine(Bundle.load(path), create_backend("cpu", a.threads), coverage="stable")
        g = eng.garment(eng._index[a.garment])
        o = eng.run([eng.validate_frame(PreparedFrame(verts, g, canonical=cano, num_points=-1, selection="stable"))])[0]
        m = o.labels == LABEL_GENERATED
        clouds.append((f"{label}: generated, CV {spacing_cv(o.points[m]):.2f}", o.points[m], o.normals[m]))
    out = render_png(clouds, a.out, size=420, radius=1, views=("front", "side"),
                     title=f"{f.stem}: generated points on the regular grid and on the sampling plan")
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
