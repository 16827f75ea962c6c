"""Measure the service: latency per frame by transport, and temporal jitter of stable vs fps selection.

    python -m service.bench --bundle models/bundles/default            # starts a server on loopback
    python -m service.bench --url http://127.0.0.1:8000                # or measures a running one

Latency: the same example body posted ``--repeats`` times per transport over one keep-alive
connection (bodies encoded once beforehand, so client-side encoding is not counted; decoding the
response is), median and p90 wall time per frame as the client sees it, plus the server's own
``total`` from ``Server-Timing``.  Transports: JSON in/out, raw float32 in / planar binary out,
a batch of 4 raw frames (per frame), and the WebSocket stream.

Jitter: a smooth motion of ``--frames`` frames (a walk of the Anny rig, posed with
service.posing, when the bundle is local and on the Anny template; else a cosine-eased
interpolation between the first two example bodies plus a slow drift), clothed with each
selection mode; jitter = mean displacement of same-index points between consecutive frames
(drape.merge.frame_jitter), next to the body's own mean vertex displacement per frame (what a
perfectly coherent output would show).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from drape.merge import frame_jitter

from .client import DrapeClient
from .formats import decode_octet, parse_server_timing, ws_decode_response, ws_encode_request

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(bundle: str, threads: int | None = None, backend: str | None = None,
                 precision: str | None = None, max_in_flight: int | None = None,
                 tcp_port: int | None = None) -> tuple[subprocess.Popen, str]:
    """``drape serve`` on a free loopback port (and the TCP stream on ``tcp_port``), once ready:
    (the process, its URL)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "service.cli", "--bundle", bundle, "--port", str(port), "--warmup", "blocking",
           "--log-level", "warning"]
    if threads:
        cmd += ["--threads", str(threads)]
    if backend:
        cmd += ["--backend", backend]
    if precision:
        cmd += ["--precision", precision]
    if max_in_flight:
        cmd += ["--max-in-flight", str(max_in_flight)]
    if tcp_port:
        cmd += ["--tcp-port", str(tcp_port)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    url = f"http://127.0.0.1:{port}"
    import httpx

    for _ in range(600):
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server not ready after 120 s")


STAGES: dict[str, list[float]] = {}


def _server_total(headers) -> float:
    st = parse_server_timing(headers.get("server-timing"))
    for name, ms in st.items():
        STAGES.setdefault(name, []).append(ms)
    return st.get("total", float("nan"))


def _stats(wall: list[float], server: list[float], frames: int = 1) -> dict:
    w = sorted(x / frames for x in wall)
    return {"median_ms": round(statistics.median(w), 1), "p90_ms": round(w[int(0.9 * (len(w) - 1))], 1),
            "server_total_ms": round(statistics.median(server) / frames, 1) if server else None}


def latency(c: DrapeClient, v: np.ndarray, garment: str, num_points, repeats: int) -> dict:
    http = c.http
    q = {"garment": garment}
    if num_points is not None:
        q["num_points"] = num_points
    jbody = json.dumps({"vertices": v.tolist(), "garment": garment,
                        **({"num_points": num_points} if num_points is not None else {})}).encode()
    raw = np.ascontiguousarray(v, "<f4").tobytes()
    out = {}

    def run(name, fn, frames=1):
        for _ in range(3):
            fn()
        wall, server = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            s = fn()
            wall.append((time.perf_counter() - t0) * 1e3)
            server.append(s)
        out[name] = _stats(wall, server, frames)

    def js():
        r = http.post("/v1/clothe", content=jbody, headers={"Content-Type": "application/json"})
        r.raise_for_status()
        d = r.json()
        np.asarray(d["points"], np.float32)
        np.asarray(d["normals"], np.float32)
        return _server_total(r.headers)

    def binary():
        r = http.post("/v1/clothe", params=q, content=raw, headers={"Content-Type": "application/octet-stream",
                                                                    "Accept": "application/octet-stream"})
        r.raise_for_status()
        decode_octet(r.content, int(r.headers["x-drape-points"]))
        return _server_total(r.headers)

    def batch4():
        r = http.post("/v1/clothe/batch", params=q, content=raw * 4,
                      headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})
        r.raise_for_status()
        return _server_total(r.headers)

    run("json", js)
    STAGES.clear()
    run("binary", binary)
    out["binary_server_stages_ms"] = {k: round(statistics.median(v), 2) for k, v in STAGES.items()}
    run("binary_batch4_per_frame", batch4, frames=4)
    try:
        with c.stream(garment=garment, num_points=num_points if num_points is not None else "default") as s:
            ws = s.ws
            wall = []
            for i in range(repeats + 3):
                t0 = time.perf_counter()
                ws.send(ws_encode_request(i, v))
                while True:
                    msg = ws.recv()
                    if isinstance(msg, bytes):
                        ws_decode_response(msg)
                        break
                if i >= 3:
                    wall.append((time.perf_counter() - t0) * 1e3)
            out["websocket"] = _stats(wall, [])
    except ImportError:
        out["websocket"] = "websockets not installed"
    return out


def smooth_motion(c: DrapeClient, frames: int, bundle: str | None) -> tuple[list[np.ndarray], str]:
    """A smooth sequence of posed bodies (world frame, the bundle template's vertex order)."""
    tpl = None
    if bundle and c.template().get("pose_input"):
        from .bundle import Bundle
        from .posing import Rig

        tpl = Bundle.load(bundle).template
    if tpl is not None:
        rig = Rig(tpl)
        seq = []
        for k in range(frames):
            ph = 2 * np.pi * k / 60.0  # one stride a second at 60 fps
            rot = {"upperleg01.L": [-0.45 * np.sin(ph), 0, 0], "upperleg01.R": [0.45 * np.sin(ph), 0, 0],
                   "lowerleg01.L": [0.5 * max(0.0, np.sin(ph + 1.2)), 0, 0],
                   "lowerleg01.R": [0.5 * max(0.0, -np.sin(ph + 1.2)), 0, 0]}
            seq.append(rig.pose({"rotations": rot, "translation": [0.0, -0.02 * k, 0.0]})[0])
        return seq, "Anny walk (hips +-26 deg, knees up to 29 deg, 1 stride/s at 60 fps, 2 cm/frame forward)"
    names = c.examples()
    a = c.example(names[0])
    b = c.example(names[1 % len(names)])
    seq = []
    for k in range(frames):
        s = 0.5 - 0.5 * np.cos(np.pi * k / max(1, frames - 1))
        seq.append(((1 - s) * a + s * b + np.float32([0.005 * k, 0, 0])).astype(np.float32))
    return seq, f"interpolation {names[0]} -> {names[1 % len(names)]} (cosine ease) + 5 mm/frame drift"


def jitter(c: DrapeClient, garment: str, num_points, frames: int, bundle: str | None) -> dict:
    seq, what = smooth_motion(c, frames, bundle)
    res = {"motion": what, "frames": frames, "body_vertex_motion_mm": round(1e3 * frame_jitter(seq), 2)}
    for sel in ("stable", "fps"):
        clouds = []
        for x in seq:
            cloud = c.clothe(x, garment=garment, selection=sel,
                             num_points=num_points if num_points is not None else "default")
            clouds.append(cloud.points[:cloud.selected])  # the coverage points vary per frame
        res[f"{sel}_mm"] = round(1e3 * frame_jitter(clouds), 2)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.bench", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default=str(ROOT / "models" / "bundles" / "default"))
    p.add_argument("--url", help="measure a running server instead of starting one")
    p.add_argument("--garment", help="default: the bundle's first garment")
    p.add_argument("--num-points", type=int, help="default: the bundle's N")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--frames", type=int, default=30, help="frames of the jitter motion")
    p.add_argument("--threads", type=int, help="server intra-op threads")
    p.add_argument("--json", help="also write the results here")
    a = p.parse_args(argv)
    proc = None
    url = a.url
    if url is None:
        proc, url = start_server(a.bundle, a.threads)
    try:
        with DrapeClient(url, timeout=300) as c:
            g = a.garment or c.garments()[0]
            v = c.example(c.examples()[0])
            m = c.model()
            res = {"bundle": m["name"], "template": m["template"]["id"], "garment": g,
                   "backend": m["backend"], "load_avg": os.getloadavg()[0], "cpus": m["settings"]["cpus"],
                   "latency": latency(c, v, g, a.num_points, a.repeats),
                   "jitter": jitter(c, g, a.num_points, a.frames, None if a.url else a.bundle)}
            probe = c.clothe(v, garment=g, num_points=a.num_points if a.num_points is not None else "default")
            res["num_points"] = len(probe)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    text = json.dumps(res, indent=1)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
