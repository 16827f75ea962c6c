"""``make soak``: the reliability checks of issue 14 at full length, on the default bundle, with the
figures written to docs/results/reliability.json (docs/RELIABILITY.md quotes them).

1. load: 8 clients x 60 s on POST /v1/clothe (raw float32 in and out);
2. overload: DRAPE_MAX_IN_FLIGHT=2, a burst of 16 -> 503 + Retry-After, then recovery;
3. stream: a sender faster than the model that reads nothing until it is done;
4. memory: RSS after 100 and after 1000 requests;
5. faults: missing / truncated / tampered graph, SIGTERM under load (as in the tests);
6. contract and decoder fuzzing with more examples (schemathesis, hypothesis), through pytest.

    python scripts/soak.py [--seconds 60] [--requests 1000] [--skip-fuzz]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from tests.live import LiveServer  # noqa: E402
from tests.loadgen import BINARY, burst, run_load  # noqa: E402

BUNDLE = ROOT / "models" / "bundles" / "default"


def example(url: str) -> bytes:
    name = httpx.get(url + "/v1/examples").json()["examples"][0]
    return httpx.get(f"{url}/v1/examples/{name}?format=bin").content


def load(seconds: float) -> dict:
    with LiveServer(BUNDLE, max_in_flight=16, warmup="blocking") as srv:
        body = example(srv.url)
        stats = run_load(srv.url + "/v1/clothe", body, clients=8, seconds=seconds)
        stats["bundle"] = "models/bundles/default"
        stats["rss_mib"] = round(srv.rss_bytes() / 2**20, 1)
    return stats


def overload() -> dict:
    with LiveServer(BUNDLE, max_in_flight=2, lanes=1, retry_after_s=1, warmup="blocking") as srv:
        body = example(srv.url)
        got = asyncio.run(burst(srv.url + "/v1/clothe", body, 16))
        codes = [s for s, _, _ in got]
        busy = [t for s, _, t in got if s == 503]
        retry = sorted({h.get("retry-after") for s, h, _ in got if s == 503})
        after = [httpx.post(srv.url + "/v1/clothe", content=body, headers=BINARY, timeout=120).status_code
                 for _ in range(5)]
        return {"burst": 16, "max_in_flight": 2, "ok": codes.count(200), "busy_503": codes.count(503),
                "other": len([c for c in codes if c not in (200, 503)]), "retry_after": retry,
                "busy_answer_max_ms": round(max(busy) * 1e3, 1) if busy else None,
                "recovery_after_burst": after, "inflight_after": srv.metric("drape_inflight_requests")}


def stream(frames: int = 300) -> dict:
    from websockets.sync.client import connect

    from service import formats as fm

    with LiveServer(BUNDLE, warmup="blocking") as srv:
        v = np.frombuffer(example(srv.url), "<f4").reshape(-1, 3)
        rss0 = srv.rss_bytes()
        with connect(srv.url.replace("http", "ws") + "/v1/stream", max_size=None) as ws:
            ws.recv()
            t0 = time.perf_counter()
            for i in range(frames):
                ws.send(fm.ws_encode_request(i, v))
            send_s = time.perf_counter() - t0
            rss1 = srv.rss_bytes()
            answers = dropped = 0
            last = None
            while True:
                try:
                    m = ws.recv(timeout=10)
                except TimeoutError:
                    break
                if isinstance(m, bytes):
                    answers += 1
                    last = fm.ws_decode_response(m)[0]
                else:
                    dropped += json.loads(m).get("type") == "dropped"
        return {"frames_sent": frames, "mib_sent": round(frames * (16 + v.nbytes) / 2**20, 1),
                "send_seconds": round(send_s, 2), "answers": answers, "dropped_notices": dropped,
                "last_answered": last, "rss_growth_mib": round((rss1 - rss0) / 2**20, 1)}


def memory(requests: int) -> dict:
    with LiveServer(BUNDLE, max_in_flight=16, warmup="blocking") as srv:
        body = example(srv.url)
        first = max(1, requests // 10)
        s1 = run_load_n(srv.url, body, first)
        after_first = srv.rss_bytes()
        s2 = run_load_n(srv.url, body, requests - first)
        after_all = srv.rss_bytes()
    return {"requests": requests, "rss_mib_after_first": round(after_first / 2**20, 1), "first": first,
            "rss_mib_after_all": round(after_all / 2**20, 1), "growth": round((after_all - after_first) / after_first, 4),
            "failures": s1["failures"] + s2["failures"]}


def run_load_n(url, body, n, clients=4) -> dict:
    """``n`` requests from ``clients`` keep-alive clients."""
    async def go():
        left = {"n": n, "fail": 0}

        async def one():
            async with httpx.AsyncClient(timeout=120) as c:
                while left["n"] > 0:
                    left["n"] -= 1
                    r = await c.post(url + "/v1/clothe", content=body, headers=BINARY)
                    left["fail"] += r.status_code != 200
        await asyncio.gather(*[one() for _ in range(clients)])
        return {"failures": left["fail"]}
    return asyncio.run(go())


def faults() -> dict:
    out = {}
    for how in ("missing", "truncated", "tampered"):
        with tempfile.TemporaryDirectory() as d:
            b = Path(d) / "b"
            shutil.copytree(BUNDLE, b)
            p = b / "generator.onnx"
            if how == "missing":
                p.unlink()
            elif how == "truncated":
                p.write_bytes(p.read_bytes()[:1000])
            else:
                raw = bytearray(p.read_bytes())
                raw[len(raw) // 3] ^= 1
                p.write_bytes(bytes(raw))
            srv = LiveServer(b, timeout=120)
            srv.start()
            code = srv.proc.wait(120)
            log = srv.log()
            line = next((ln for ln in log.splitlines() if "generator.onnx" in ln), "")
            out[how] = {"exit": code, "names_the_file": "generator.onnx" in log, "message": line.strip()[-200:]}
    return out


def sigterm() -> dict:
    import threading

    with LiveServer(BUNDLE, max_in_flight=8, drain_s=2, warmup="blocking") as srv:
        body = example(srv.url)
        results, errors, stop = [], [], threading.Event()

        def client():
            try:
                with httpx.Client(timeout=120) as c:
                    while not stop.is_set():
                        results.append(c.post(srv.url + "/v1/clothe", content=body, headers=BINARY).status_code)
            except httpx.HTTPError as e:
                errors.append(type(e).__name__)

        threads = [threading.Thread(target=client) for _ in range(4)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 300
        while len(results) < 4 and time.monotonic() < deadline:
            time.sleep(0.1)
        t0 = time.monotonic()
        srv.terminate()
        ready = None
        while time.monotonic() < t0 + 1.9:  # poll: the signal lands asynchronously
            ready = httpx.get(srv.url + "/readyz", timeout=10).status_code
            if ready == 503:
                break
            time.sleep(0.02)
        code = srv.proc.wait(120)
        exited = time.monotonic() - t0
        stop.set()
        for t in threads:
            t.join(120)
        try:
            httpx.get(srv.url + "/healthz", timeout=2)
            refused = False
        except httpx.ConnectError:
            refused = True
    return {"answered": len(results), "statuses": sorted(set(results)), "client_errors": sorted(set(errors)),
            "readyz_after_sigterm": ready, "exit": code, "exit_seconds": round(exited, 1),
            "drain_s": 2, "new_connections_refused_after": refused}


def fuzz() -> dict:
    env = {**os.environ, "DRAPE_ST_EXAMPLES": "60", "DRAPE_FUZZ_EXAMPLES": "600"}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "tests/test_service_contract.py", "tests/test_service_fuzz.py",
                        "tests/test_service_reliability.py", "tests/test_service_security.py"],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    tail = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-300:]
    return {"returncode": r.returncode, "summary": tail, "seconds": round(time.perf_counter() - t0, 1),
            "schemathesis_examples_per_operation": 60, "hypothesis_examples_per_decoder": 600}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--skip-fuzz", action="store_true")
    ap.add_argument("--only", help="comma-separated parts to (re)run, merged into an existing --out file")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "reliability.json"))
    a = ap.parse_args(argv)
    res = {"host": {"cpus": os.cpu_count(), "python": platform.python_version(), "note":
                    "2 shared cores, a cloth simulation running beside it: latencies are this machine's"}}
    parts = (("load", lambda: load(a.seconds)), ("overload", overload), ("stream", stream),
             ("memory", lambda: memory(a.requests)), ("faults", faults), ("sigterm", sigterm),
             *([] if a.skip_fuzz else [("fuzz", fuzz)]))
    if a.only:
        res = json.loads(Path(a.out).read_text())
        parts = [p for p in parts if p[0] in a.only.split(",")]
    for name, fn in parts:
        t0 = time.perf_counter()
        res[name] = fn()
        print(f"{name} ({time.perf_counter() - t0:.0f} s): {json.dumps(res[name])}", flush=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    ok = (res["load"]["failures"] == 0 and res["load"]["server_errors_5xx"] == 0 and res["memory"]["growth"] < 0.05
          and res["overload"]["other"] == 0 and all(f["exit"] != 0 and f["names_the_file"] for f in res["faults"].values())
          and set(res["sigterm"]["statuses"]) <= {200} and (a.skip_fuzz or res["fuzz"]["returncode"] == 0))
    print("soak:", "passed" if ok else "FAILED", "->", a.out)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
