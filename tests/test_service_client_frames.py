"""The client's per-frame connection (``service.client.FrameConnection``, stdlib ``http.client``):
the same clouds as through httpx from a real ``drape serve`` on loopback, the bearer token, one
connection per thread, a keep-alive connection the server closed is opened again, network
failures raise httpx's exceptions, and a proxy in the environment sends frames through httpx."""

from __future__ import annotations

import socket
import socketserver
import threading

import httpx
import numpy as np
import pytest

from service.client import DrapeClient, DrapeError, FrameConnection
from tests.live import LiveServer, free_port
from tests.service_fixtures import bundle_dir  # noqa: F401


@pytest.fixture(scope="module")
def server(bundle_dir):  # noqa: F811
    with LiveServer(bundle_dir, timeout=90, warmup="blocking", threads=1, api_key="k3y") as srv:
        if srv.proc.poll() is not None:
            pytest.fail(f"server exited with {srv.proc.returncode}:\n{srv.log()[-3000:]}")
        yield srv.url


def test_frames_match_httpx(server):
    with DrapeClient(server, api_key="k3y") as fast, DrapeClient(server, api_key="k3y", frames="httpx") as ref:
        assert isinstance(fast.frames, FrameConnection) and ref.frames is None
        v = fast.example(fast.examples()[0])
        garment = fast.garments()[0]
        for num_points in ("default", 100, None):
            a, b = fast.clothe(v, garment=garment, num_points=num_points), ref.clothe(v, garment=garment,
                                                                                    num_points=num_points)
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_array_equal(a.normals, b.normals)
            np.testing.assert_array_equal(a.labels, b.labels)
            assert a.coverage_points == b.coverage_points and a.info["garment"] == b.info["garment"]
            assert "total;dur=" in a.info["server_timing"]
            assert a.points.flags.writeable and a.labels.flags.writeable  # views of the client's own buffer
        fa = fast.clothe_batch([v, v + np.float32([0, 0, 1])], garment=garment, num_points=100)
        fb = ref.clothe_batch([v, v + np.float32([0, 0, 1])], garment=garment, num_points=100)
        for x, y in zip(fa, fb):
            np.testing.assert_array_equal(x.points, y.points)
            np.testing.assert_array_equal(x.labels, y.labels)
        # errors: the service's 4xx and its message, as through httpx
        with pytest.raises(DrapeError) as e:
            fast.clothe(v[:10])
        assert e.value.status == 422 and f"({len(v)}, 3)" in e.value.detail
    with DrapeClient(server) as anon, pytest.raises(DrapeError) as e:  # no token
        anon.clothe(v)
    assert e.value.status == 401


def test_frames_one_connection_per_thread(server):
    with DrapeClient(server, api_key="k3y") as c:
        v = c.example(c.examples()[0])
        want = c.clothe(v, num_points=64).points
        got, errors = [], []

        def worker(k):
            try:
                for _ in range(3):
                    got.append((k, c.clothe(v + np.float32([k, 0, 0]), num_points=64).points))
            except Exception as e:  # noqa: BLE001 - reported below
                errors.append(e)
        ts = [threading.Thread(target=worker, args=(k,)) for k in range(3)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        assert not errors and len(got) == 9
        for k, p in got:
            np.testing.assert_allclose(p, want + [k, 0, 0], atol=1e-4)


class _OneRequestHandler(socketserver.BaseRequestHandler):
    """Answers one request on each connection, then closes it without saying so (a keep-alive
    connection the server dropped between two frames)."""

    connections = 0

    def handle(self):
        type(self).connections += 1
        data = b""
        while b"\r\n\r\n" not in data:
            data += self.request.recv(65536)
        head, _, body = data.partition(b"\r\n\r\n")
        n = int([h for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")][0].split(b":")[1])
        while len(body) < n:
            body += self.request.recv(65536)
        self.request.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/octet-stream\r\n"
                             b"Content-Length: %d\r\n\r\n" % len(body) + body[::-1])


def test_frames_reopen_a_dropped_keepalive_connection():
    srv = socketserver.ThreadingTCPServer(("127.0.0.1", 0), _OneRequestHandler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        fc = FrameConnection(f"http://127.0.0.1:{srv.server_address[1]}/prefix", {}, timeout=10)
        for k in range(4):
            body = bytes(range(k, k + 200)) * 50
            r = fc.post("/echo", {"k": k}, body, {"Content-Type": "application/octet-stream"})
            assert r.status_code == 200 and bytes(r.content) == body[::-1]
        assert _OneRequestHandler.connections == 4
        fc.close()
    finally:
        srv.shutdown()
        srv.server_close()


def test_frames_network_errors_are_httpx_errors():
    port = free_port()  # nothing listens there
    fc = FrameConnection(f"http://127.0.0.1:{port}", {}, timeout=5)
    with pytest.raises(httpx.ConnectError):
        fc.post("/v1/clothe", {}, b"x", {})
    # a server that accepts and never answers: the client's timeout, as httpx.ReadTimeout
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        fc = FrameConnection(f"http://127.0.0.1:{s.getsockname()[1]}", {}, timeout=0.5)
        with pytest.raises(httpx.TimeoutException):
            fc.post("/v1/clothe", {}, b"x", {})
    with pytest.raises(ValueError, match="base_url must be"):
        FrameConnection("ftp://example.org", {}, 1)


def test_frames_follow_httpx_under_a_proxy(monkeypatch):
    monkeypatch.setenv("HTTP_PROXY", "http://proxy.invalid:3128")
    monkeypatch.delenv("NO_PROXY", raising=False)
    monkeypatch.delenv("no_proxy", raising=False)
    with DrapeClient("http://example.invalid:8000") as c:
        assert c.frames is None  # httpx honours the proxy; the frames go with it
    with DrapeClient("http://127.0.0.1:8000", transport=httpx.MockTransport(lambda r: httpx.Response(200))) as c:
        assert c.frames is None  # a custom transport carries every request
    with pytest.raises(ValueError, match="frames must be"):
        DrapeClient(frames="fast")


def test_stream_pipelined_answers_every_frame_in_order(server):
    """submit / receive one frame ahead: every frame answered, in order, the same clouds as send();
    three at once: answers in order, and every id either answered or listed as dropped."""
    with DrapeClient(server, api_key="k3y") as c:
        v = c.example(c.examples()[0])
        shifts = [np.float32([0.05 * k, 0, 0]) for k in range(6)]
        with c.stream(num_points=80) as s:
            want = [s.send(v + d).points for d in shifts]
            s.submit(v + shifts[0])
            got = []
            for d in shifts[1:]:
                s.submit(v + d)
                got.append(s.receive())
            got.append(s.receive())
            assert [x.frame_id for x in got] == list(range(6, 12)) and not s.dropped and not s.inflight
            for a, b in zip(got, want):
                np.testing.assert_allclose(a.points, b, atol=1e-5)
            ids = [s.submit(v + d) for d in shifts[:3]]
            answered = []
            while s.inflight:
                answered.append(s.receive().frame_id)
            assert answered == sorted(answered) and answered[-1] == ids[-1]  # the newest is never dropped
            assert sorted(answered + s.dropped) == ids
            with pytest.raises(RuntimeError, match="no frame in flight"):
                s.receive()
            with pytest.raises(DrapeError) as e:  # a bad frame: its error, and the stream goes on
                s.submit(v[:10])
                s.receive()
            assert e.value.status == 422 and not s.inflight
            assert len(s.send(v)) == 80
