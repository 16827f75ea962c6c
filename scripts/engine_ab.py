"""The engine's frame as ``drape serve`` builds it (its settings' defaults), for A/B runs of two
bundles in alternating processes (docs/PERFORMANCE.md, round 18):

    for i in 1 2 3 4; do for b in OLD NEW; do .venv/bin/python scripts/engine_ab.py $b; done; done

    python scripts/engine_ab.py BUNDLE [--vtransf-thread auto|caller|pool] [--surface-thread auto|caller|pool]
        [--restore-mode auto|beside|end] [--frames 60] [--warm 10]

One JSON line: the frame's median / first quartile / minimum (ms) over a walk of the bundle's rig
on its first garment, the median of each stage, and where the vtransf estimate and the served set's
posed surface ended (docs/PERFORMANCE.md, rounds 18 and 19).  The settings
come from the environment like the service's (``DRAPE_*``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    p.add_argument("--vtransf-thread", default="auto", choices=("auto", "caller", "pool"))
    p.add_argument("--surface-thread", default="auto", choices=("auto", "caller", "pool"))
    p.add_argument("--restore-mode", default="auto", choices=("auto", "beside", "end"))
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--warm", type=int, default=10, help="frames run before the ones timed")
    a = p.parse_args(argv)
    from threadpoolctl import threadpool_limits

    from export.bench import walk_frames
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame
    from service.settings import Settings

    s = Settings(bundle=a.bundle)
    threadpool_limits(s.numpy_threads, user_api="blas")
    b = Bundle.load(s.bundle)
    be = create_backend(s.backend, s.graph_threads, s.precision)
    e = Engine(b, be, be.precision, max_generated=s.max_generated, stable_cache=s.stable_cache, coverage=s.coverage,
               concurrent=s.concurrent_graphs, fixed_points=s.fixed_points, kept_reach=s.coverage_reach,
               vertex_decode=s.vertex_rule)
    e.vtransf_thread, e.surface_thread, e.restore_mode = a.vtransf_thread, a.surface_thread, a.restore_mode
    e.warm_up()
    walk = walk_frames(b, 30)
    times, stages = [], {}
    for i in range(a.warm + a.frames):
        v = walk[i % len(walk)].astype(np.float32)
        t0 = time.perf_counter()
        out = e.run([e.validate_frame(PreparedFrame(v.copy(), e.garment(0)))])[0]
        if i >= a.warm:
            times.append((time.perf_counter() - t0) * 1e3)
            for k, x in out.timings_ms.items():
                stages.setdefault(k, []).append(x)
    t = np.array(times)
    print(json.dumps({"bundle": a.bundle, "backend": be.describe()["name"], "vtransf_thread": e.describe()["vtransf_thread"],
                      "surface_thread": e.describe()["surface_thread"], "restore_mode": a.restore_mode,
                      "frames": len(t), "median_ms": round(float(np.median(t)), 2),
                      "q1_ms": round(float(np.percentile(t, 25)), 2), "min_ms": round(float(t.min()), 2),
                      "stages_ms": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
                      "frames_with": {k: len(v) for k, v in stages.items() if len(v) < len(t)}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
