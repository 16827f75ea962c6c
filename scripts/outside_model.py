"""Where a binary frame spends the time outside the engine (docs/PERFORMANCE.md, round 6).

    .venv/bin/python scripts/outside_model.py [--bundle DIR] [--frames 60] [--rounds 3]
                                              [--configs "httptools uvloop" "h11 asyncio"]

Starts the real app (``service.app.create_app``) under uvicorn in a subprocess for each
configuration (uvicorn's ``http`` and ``loop``), wrapped in an ASGI layer that timestamps the
request's arrival, the end of its body and the start and end of the answer, with the route's body
parsing and encoding timed too; a raw-socket keep-alive client (no HTTP library: what a native
game client would do) posts the same binary frame ``--frames`` times.  Prints the medians of the
last 50 frames per stage, interleaving the configurations ``--rounds`` times (the machine is
noisy: compare within one run).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SERVER = r'''
import json, os, signal, sys, time
sys.path.insert(0, {root!r})
import uvicorn
import service.routers.clothe as C
from service.app import create_app
from service.settings import Settings

T, cur = [], {{}}

def timed(fn, a, b):
    def wrapped(*args, **kw):
        cur[a] = time.perf_counter()
        out = fn(*args, **kw)
        cur[b] = time.perf_counter()
        return out
    return wrapped

C.frames_from_body = timed(C.frames_from_body, "parse0", "parse1")
C.encode = timed(C.encode, "enc0", "enc1")
inner = create_app(Settings(bundle={bundle!r}, log_level="warning").check())

async def app(scope, receive, send):
    if scope["type"] != "http" or scope["path"] != "/v1/clothe":
        return await inner(scope, receive, send)
    cur.clear()
    cur["start"] = time.perf_counter()

    async def rcv():
        m = await receive()
        if m["type"] == "http.request" and not m.get("more_body"):
            cur["body"] = time.perf_counter()
        return m

    async def snd(m):
        if m["type"] == "http.response.start":
            cur["rstart"] = time.perf_counter()
        await send(m)
        if m["type"] == "http.response.body" and not m.get("more_body"):
            cur["rend"] = time.perf_counter()

    await inner(scope, rcv, snd)
    T.append(dict(cur))

def dump(*_):
    json.dump(T, open({out!r}, "w"))
    os._exit(0)

signal.signal(signal.SIGUSR1, dump)
uvicorn.run(app, host="127.0.0.1", port={port}, http={http!r}, loop={loop!r}, log_level="warning",
            access_log=False)
'''


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client(port: int, body: bytes, frames: int) -> list[tuple[float, float, str]]:
    """Keep-alive posts of ``body`` on a bare socket: (sent, answer read, Server-Timing) per frame."""
    from export.bench import RawBinaryClient

    rc = RawBinaryClient(f"http://127.0.0.1:{port}")
    out = []
    try:
        for _ in range(frames):
            t0 = time.perf_counter()
            head, _ = rc.post(body)
            out.append((t0, time.perf_counter(), head["server-timing"]))
    finally:
        rc.close()
    return out


def measure(bundle: str, http: str, loop: str, frames: int) -> dict[str, float]:
    import numpy as np

    port = _port()
    tmp = Path(tempfile.mkdtemp(prefix="outside-"))
    code = SERVER.format(root=str(ROOT), bundle=bundle, out=str(tmp / "t.json"), port=port, http=http, loop=loop)
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.DEVNULL)
    try:
        import httpx

        for _ in range(600):
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        ex = httpx.get(f"http://127.0.0.1:{port}/v1/examples").json()["examples"][0]
        v = httpx.get(f"http://127.0.0.1:{port}/v1/examples/{ex}", headers={"Accept": "application/octet-stream"}).content
        body = np.frombuffer(v, "<f4").tobytes()
        client = _client(port, body, frames)
        os.kill(proc.pid, signal.SIGUSR1)
        proc.wait(30)
        server = json.loads((tmp / "t.json").read_text())
    finally:
        if proc.poll() is None:
            proc.kill()
    rows = []
    for t, (c0, c1, timing) in list(zip(server, client))[-50:]:
        total = float(next(p for p in timing.split(", ") if p.startswith("total")).split("=")[1])
        ms = lambda a, b: (b - a) * 1e3  # noqa: E731
        rows.append({"client send -> request start": ms(c0, t["start"]), "request body": ms(t["start"], t["body"]),
                     "hand-off to the worker thread": ms(t["body"], t["parse0"]), "parse": ms(t["parse0"], t["parse1"]),
                     "engine total": total, "encode": ms(t["enc0"], t["enc1"]),
                     "hand-back + response": ms(t["enc1"], t["rstart"]), "write the answer": ms(t["rstart"], t["rend"]),
                     "client wall": ms(c0, c1)})
    res = {k: round(statistics.median(r[k] for r in rows), 2) for k in rows[0]}
    res["outside the engine"] = round(statistics.median(r["client wall"] - r["engine total"] for r in rows), 2)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default=str(ROOT / "models" / "bundles" / "default"))
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--configs", nargs="+", default=["httptools uvloop", "h11 asyncio"])
    a = p.parse_args(argv)
    results: dict[str, list[dict]] = {}
    for r in range(a.rounds):
        for cfg in a.configs:
            http, loop = cfg.split()
            results.setdefault(cfg, []).append(measure(a.bundle, http, loop, a.frames))
            print(f"round {r + 1} {cfg}: {results[cfg][-1]}", flush=True)
    keys = list(next(iter(results.values()))[0])
    print(f"\n{'median of the rounds, ms':32s}" + "".join(f"{c:>20s}" for c in results))
    for k in keys:
        print(f"{k:32s}" + "".join(f"{statistics.median(x[k] for x in rs):20.2f}" for rs in results.values()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
