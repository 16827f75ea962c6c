"""CD change and speed of the OpenVINO bf16 (and int8) serving paths against ONNX Runtime fp32.

    .venv/bin/python scripts/precision_check.py --bundle models/bundles/default --data data/synth --frames 4

Posts held-out test frames (world frame, as a client would) to the service in-process, once per
backend/precision, and compares each merged cloud (all points, no selection) with the frame's GT
scan (POP-protocol CD) and with the fp32 output.  Timings are medians of the service's own
per-request totals in one run, reported as ratios.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from scipy.spatial import cKDTree

from service.app import create_app
from service.settings import Settings


def pop_cd(pred, gt, gt_n):
    d, i = cKDTree(gt).query(pred)
    m2s = np.mean(np.einsum("ij,ij->i", gt[i] - pred, gt_n[i]) ** 2)
    s2m = np.mean(cKDTree(pred).query(gt)[0] ** 2)
    return float(m2s + s2m)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    files = []
    for g in sorted(d for d in a.data.iterdir() if (d / "garment.json").exists()):
        fs = sorted((g / "test").glob("*.npz"))
        files += [(g.name, f) for f in fs[:: max(1, len(fs) // a.frames)][: max(1, a.frames // 4 or 1)]]
    configs = {"ort-fp32": dict(backend="cpu", precision="fp32"), "ort-int8": dict(backend="cpu", precision="int8"),
               "openvino-fp32": dict(backend="openvino", precision="fp32"),
               "openvino-bf16": dict(backend="openvino", precision="bf16")}
    out, ref = {}, {}
    for name, kw in configs.items():
        settings = Settings(_env_file=None, bundle=a.bundle, warmup="off", log_level="warning", **kw)
        cds, diffs, times = [], [], []
        with TestClient(create_app(settings)) as c:
            for gname, f in files:
                z = np.load(f)
                body = {"vertices": z["body_verts"].tolist(), "canonical_vertices": z["cano_verts"].tolist(),
                        "garment": gname, "num_points": None}
                c.post("/v1/clothe", json=body)  # compile / warm up this shape
                best = []
                for _ in range(a.repeats):
                    t = time.perf_counter()
                    r = c.post("/v1/clothe", json=body)
                    best.append(time.perf_counter() - t)
                r.raise_for_status()
                pts = np.asarray(r.json()["points"], np.float32)
                times.append(float(np.median(best)))
                cds.append(pop_cd(pts, z["scan_pc"], z["scan_n"]))
                if name == "ort-fp32":
                    ref[f.stem] = pts
                else:
                    diffs.append(float(np.abs(pts - ref[f.stem]).max()))
        out[name] = {"cd_1e4m2": 1e4 * float(np.mean(cds)), "seconds": float(np.mean(times)),
                     "max_abs_vs_ort_fp32_m": max(diffs) if diffs else 0.0}
    base = out["ort-fp32"]
    for v in out.values():
        v["cd_change"] = v["cd_1e4m2"] / base["cd_1e4m2"] - 1
        v["speed_ratio_vs_ort_fp32"] = base["seconds"] / v["seconds"]
    print(json.dumps({"frames": [f.stem for _, f in files], "results": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
