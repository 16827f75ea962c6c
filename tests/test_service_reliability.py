"""Reliability (issue 14) against a real ``drape serve`` on loopback: load, overload, the stream
under a fast sender and a slow reader, memory, faults (broken bundles, SIGTERM under load, clients
that vanish, oversized bodies).  Short versions; ``make soak`` (scripts/soak.py) runs the full
durations on the default bundle and writes the figures docs/RELIABILITY.md quotes.

No timing assertions (the machine is shared): only counts, statuses, headers and memory.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.live import ROOT, LiveServer
from tests.loadgen import BINARY, burst, run_load
from tests.service_fixtures import fake_bundle_dir  # noqa: F401

DEFAULT_BUNDLE = ROOT / "models" / "bundles" / "default"


def example(url: str) -> bytes:
    name = httpx.get(url + "/v1/examples").json()["examples"][0]
    return httpx.get(f"{url}/v1/examples/{name}?format=bin").content


@pytest.fixture(scope="module")
def server(fake_bundle_dir):  # noqa: F811
    with LiveServer(fake_bundle_dir, max_in_flight=16) as srv:
        srv.body = example(srv.url)
        yield srv


# ------------------------------------------------------------------------------------ load and overload
def test_load_8_clients_no_failures(server):
    stats = run_load(server.url + "/v1/clothe", server.body, clients=8, seconds=4)
    print("load", json.dumps(stats))
    assert stats["sent"] > 8 and stats["failures"] == 0, stats
    assert stats["server_errors_5xx"] == 0 and stats["p95_ms"] is not None


def test_overload_is_503_with_retry_after_then_recovers(fake_bundle_dir):  # noqa: F811
    with LiveServer(fake_bundle_dir, max_in_flight=1, lanes=1, retry_after_s=2) as srv:
        body = example(srv.url)
        batch = np.tile(np.frombuffer(body, "<f4"), 8).tobytes()  # 8 frames: each admitted request takes a while
        for _ in range(5):  # a burst overlaps the one admitted request on any machine; retry if it did not
            got = asyncio.run(burst(srv.url + "/v1/clothe/batch", batch, 16))
            codes = [s for s, _, _ in got]
            if 503 in codes:
                break
        assert set(codes) <= {200, 503} and codes.count(200) >= 1 and codes.count(503) >= 1, codes
        for s, h, _ in got:
            if s == 503:
                assert h["retry-after"] == "2" and h["content-type"] == "application/json"
        assert srv.metric("drape_rejected_requests_total") >= codes.count(503)
        # load gone: every request is answered again, and nothing is left admitted
        for _ in range(5):
            assert httpx.post(srv.url + "/v1/clothe", content=body, headers=BINARY, timeout=60).status_code == 200
        assert srv.metric("drape_inflight_requests") == 0


def test_stream_fast_sender_slow_reader_latest_frame_wins_bounded_memory(server):
    from websockets.sync.client import connect

    from service import formats as fm

    v = np.frombuffer(server.body, "<f4").reshape(-1, 3)
    frame = fm.ws_encode_request(0, v)
    rss0 = server.rss_bytes()
    n = 3000  # 3000 x ~20 kB = 60 MB sent without reading a single answer
    with connect(server.url.replace("http", "ws") + "/v1/stream", max_size=None, max_queue=4) as ws:
        assert json.loads(ws.recv())["type"] == "config"
        for i in range(n):
            ws.send(fm.ws_encode_request(i, v) if i else frame)
        rss1 = server.rss_bytes()
        answers, dropped, last = 0, 0, None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                m = ws.recv(timeout=3)
            except TimeoutError:
                break
            if isinstance(m, bytes):
                answers += 1
                last = fm.ws_decode_response(m)[0]
            else:
                d = json.loads(m)
                assert d["type"] == "dropped", d
                dropped += 1
    assert answers >= 1 and answers + dropped <= n and answers < n, (answers, dropped)
    assert last == n - 1, "the newest frame is always answered"
    grown = (rss1 - rss0) / 2**20
    assert grown < 25, f"RSS grew {grown:.1f} MiB while {n * len(frame) / 2**20:.0f} MiB of frames arrived"


def test_memory_does_not_grow_over_1000_requests(server):
    with httpx.Client(timeout=60) as c:
        def post(k):
            for _ in range(k):
                assert c.post(server.url + "/v1/clothe", content=server.body, headers=BINARY).status_code == 200
        post(100)
        after_100 = server.rss_bytes()
        post(900)
        after_1000 = server.rss_bytes()
    growth = (after_1000 - after_100) / after_100
    print(f"memory: {after_100 / 2**20:.1f} MiB after 100, {after_1000 / 2**20:.1f} MiB after 1000 ({growth:+.2%})")
    assert growth < 0.05, (after_100, after_1000)


# ------------------------------------------------------------------------------------ faults
def _broken(src: Path, dst: Path, how: str) -> str:
    shutil.copytree(src, dst)
    rel = "shape_decoder.onnx"
    p = dst / rel
    if how == "missing":
        p.unlink()
    elif how == "truncated":
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    else:  # tampered: one byte flipped
        b = bytearray(p.read_bytes())
        b[len(b) // 2] ^= 0xFF
        p.write_bytes(bytes(b))
    return rel


@pytest.mark.parametrize("how", ["missing", "truncated", "tampered"])
def test_broken_bundle_refuses_to_start_naming_the_file(fake_bundle_dir, tmp_path, how):  # noqa: F811
    rel = _broken(fake_bundle_dir, tmp_path / "b", how)
    srv = LiveServer(tmp_path / "b", timeout=60)
    srv.start()
    try:
        code = srv.proc.wait(60)
        log = srv.log()
        assert code != 0, log
        assert rel in log and ("missing" in log if how == "missing" else "sha256 mismatch" in log), log[-2000:]
        with pytest.raises(httpx.ConnectError):  # never served, not even half-loaded
            httpx.get(srv.url + "/readyz", timeout=2)
    finally:
        srv.stop()


def test_sigterm_under_load_finishes_in_flight_and_exits(fake_bundle_dir):  # noqa: F811
    with LiveServer(fake_bundle_dir, max_in_flight=8, drain_s=1.5) as srv:
        body = example(srv.url)
        batch = np.tile(np.frombuffer(body, "<f4"), 8).tobytes()
        results, errors = [], []

        def client():
            try:
                with httpx.Client(timeout=60) as c:
                    while not stop.is_set():
                        results.append(c.post(srv.url + "/v1/clothe/batch", content=batch, headers=BINARY).status_code)
            except httpx.HTTPError as e:
                errors.append(e)

        stop = threading.Event()
        threads = [threading.Thread(target=client) for _ in range(3)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 60
        while len(results) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(results) >= 3, (results, errors)
        t0 = time.monotonic()
        srv.terminate()
        ready = None
        while time.monotonic() < t0 + 1.4:  # the signal lands asynchronously: poll within the drain window
            ready = httpx.get(srv.url + "/readyz", timeout=10)
            if ready.status_code == 503:
                break
            time.sleep(0.02)
        assert ready is not None and ready.status_code == 503 and "draining" in ready.json()["detail"], ready
        code = srv.proc.wait(60)
        exited = time.monotonic() - t0
        stop.set()
        for t in threads:
            t.join(60)
        # uvicorn re-raises the SIGTERM it handled once shut down: exit status 0 or "killed by SIGTERM"
        # (143 in a shell) -- after the graceful shutdown, not instead of it (the results say so)
        assert code in (0, -signal.SIGTERM), (code, srv.log()[-2000:])
        assert "Traceback" not in srv.log(), srv.log()[-2000:]
        assert results and set(results) == {200}, results  # every answered request was answered in full
        # after the drain the listener is closed: new connections are refused
        with pytest.raises(httpx.ConnectError):
            httpx.get(srv.url + "/healthz", timeout=2)
        assert exited < 1.5 + 30 + 10  # drain + uvicorn's graceful timeout (+ slack): it did exit
        # clients mid-request when the server closed see a transport error, never a 5xx
        assert all(isinstance(e, httpx.TransportError) for e in errors), errors


def test_client_disconnects_leave_no_stuck_work_or_slot(fake_bundle_dir):  # noqa: F811
    with LiveServer(fake_bundle_dir, max_in_flight=1, lanes=1) as srv:
        body = example(srv.url)
        port = srv.port
        head = (f"POST /v1/clothe HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                f"Content-Length: {len(body)}\r\n\r\n").encode()
        for cut in (len(body) // 2, len(body)):  # mid-upload, and right after the upload (mid-inference)
            for _ in range(5):
                s = socket.create_connection(("127.0.0.1", port))
                s.sendall(head + body[:cut])
                s.close()
        # mid-stream: frames sent, connection dropped without a close frame
        from websockets.sync.client import connect

        from service import formats as fm

        v = np.frombuffer(body, "<f4").reshape(-1, 3)
        for _ in range(3):
            ws = connect(srv.url.replace("http", "ws") + "/v1/stream")
            ws.recv()
            for i in range(5):
                ws.send(fm.ws_encode_request(i, v))
            ws.socket.close()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (srv.metric("drape_inflight_requests") or
                                               srv.metric("drape_stream_connections")):
            time.sleep(0.2)
        assert srv.metric("drape_inflight_requests") == 0 and srv.metric("drape_stream_connections") == 0
        # the one admission slot is free: requests go through one after another
        for _ in range(3):
            assert httpx.post(srv.url + "/v1/clothe", content=body, headers=BINARY, timeout=60).status_code == 200


def test_oversized_body_413_reaches_the_client(fake_bundle_dir):  # noqa: F811
    limit = 64 * 1024
    with LiveServer(fake_bundle_dir, max_body_bytes=limit) as srv:
        big = b"\0" * (16 * 1024 * 1024)
        with httpx.Client(timeout=60) as c:
            r = c.post(srv.url + "/v1/clothe", content=big, headers=BINARY)  # Content-Length: refused up front
            assert r.status_code == 413 and "DRAPE_MAX_BODY_BYTES" in r.json()["detail"]
            r = c.post(srv.url + "/v1/clothe", content=(big[i:i + 65536] for i in range(0, len(big), 65536)),
                       headers=BINARY)  # chunked: refused once the limit is passed
            assert r.status_code == 413
            # the connection stays usable after a drained 413
            assert c.get(srv.url + "/healthz").status_code == 200
