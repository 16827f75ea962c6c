"""Where a binary frame's time outside the engine goes (docs/PERFORMANCE.md, round 9).

A real ``drape serve`` on loopback (tests/live.LiveServer) with the default bundle, 200 frames from a
keep-alive bare-socket client (export.bench.RawBinaryClient): the client's latency, the middleware's
own time of the request (its JSON access log, ``ms``) and the engine's total (Server-Timing), paired
per frame.  ``client - asgi`` is the transport and the client; ``asgi - engine`` is the service around
Engine.run (routing, the thread hops, parsing, encoding, sending).

    .venv/bin/python scripts/service_overhead.py [DRAPE_SETTING=value ...]   # e.g. coverage=off
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.live import LiveServer
from export.bench import RawBinaryClient
from service.formats import decode_octet, parse_server_timing
from service.bundle import Bundle
b = Bundle.load(str(ROOT / "models/bundles/default"))
v = b.examples["vertices"][1].astype("<f4").tobytes()
settings = dict(log_format="json", log_level="info", threads=0, coverage="stable", precision="auto")
settings.update(dict(a.split("=") for a in sys.argv[1:]))
with LiveServer(str(ROOT / "models/bundles/default"), timeout=120, **settings) as srv:
    rc = RawBinaryClient(srv.url)
    for _ in range(10):
        rc.post(v)
    srv_log_start = len(srv.log())
    lat, tot = [], []
    for _ in range(200):
        t0 = time.perf_counter(); h, body = rc.post(v); decode_octet(body, int(h["x-drape-points"]))
        lat.append((time.perf_counter() - t0) * 1e3)
        tot.append(parse_server_timing(h["server-timing"])["total"])
    rc.close()
    time.sleep(0.5)
    logs = srv.log()[srv_log_start:]
asgi = []
for line in logs.splitlines():
    try:
        d = json.loads(line)
    except ValueError:
        continue
    f = d.get("fields") or d
    if f.get("path") == "/v1/clothe" and "ms" in f:
        asgi.append(f["ms"])
asgi = asgi[-200:]
print(settings)
print("client p50 %.2f  asgi p50 %.2f  engine total p50 %.2f" % (np.median(lat), np.median(asgi) if asgi else -1, np.median(tot)))
print("client - asgi %.2f   asgi - engine %.2f  (medians of differences over paired frames)" % (
    np.median(np.array(lat[-len(asgi):]) - np.array(asgi)) if asgi else -1,
    np.median(np.array(asgi) - np.array(tot[-len(asgi):])) if asgi else -1))
