"""The stream over plain TCP (service/tcp.py, DRAPE_TCP_PORT) against a real ``drape serve`` on
loopback: the same answers as HTTP and the WebSocket, errors that name what was expected (the
connection kept where it can go on, closed after a message where it cannot), the API key, latest
frame wins with bounded memory, timeouts instead of hangs, the connection limit, SIGTERM.  The
message reader's framing is tested on a socket pair."""

from __future__ import annotations

import json
import signal
import socket
import struct
import time

import httpx
import numpy as np
import pytest

from service import formats as fm
from tests.live import LiveServer, free_port
from tests.service_fixtures import fake_bundle_dir  # noqa: F401

BINARY = {"Content-Type": "application/octet-stream"}


def _example(url: str) -> np.ndarray:
    name = httpx.get(url + "/v1/examples").json()["examples"][0]
    return np.frombuffer(httpx.get(f"{url}/v1/examples/{name}?format=bin").content, "<f4").reshape(-1, 3)


class Raw:
    """A bare TCP stream client: messages as sent, answers as read."""

    def __init__(self, port: int, timeout: float = 30.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)

    def send(self, kind: int, payload: bytes) -> None:
        self.sock.sendall(fm.tcp_header(kind, len(payload)) + payload)

    def text(self, obj) -> None:
        self.send(fm.TCP_TEXT, json.dumps(obj).encode() if not isinstance(obj, bytes) else obj)

    def _exact(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            k = self.sock.recv(n - len(out))
            if not k:
                raise ConnectionError("closed")
            out += k
        return out

    def recv(self):
        size, kind = fm.TCP_HEADER.unpack(self._exact(fm.TCP_HEADER.size))
        payload = self._exact(size)
        return (kind, json.loads(payload)) if kind == fm.TCP_TEXT else (kind, payload)

    def closed(self, within: float = 10.0) -> bool:
        """True when the server closes the connection within ``within`` seconds."""
        self.sock.settimeout(within)
        try:
            return self.sock.recv(1) == b""
        except ConnectionResetError:
            return True
        except TimeoutError:
            return False

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def server(fake_bundle_dir):  # noqa: F811
    port = free_port()
    with LiveServer(fake_bundle_dir, tcp_port=port, tcp_read_s=1.5, tcp_max_connections=3, max_body_bytes=1 << 20,
                    warmup="blocking") as srv:
        if srv.proc.poll() is not None:
            pytest.fail(f"server exited:\n{srv.log()[-3000:]}")
        srv.tcp_port = port
        srv.body = _example(srv.url)
        srv.garment = httpx.get(srv.url + "/v1/garments").json()["garments"][0]["name"]
        yield srv


def test_tcp_answers_as_http_and_websocket(server):
    from service.client import DrapeClient

    v = server.body
    with DrapeClient(server.url) as c:
        ref = c.clothe(v, garment=server.garment, num_points=100)
        with c.stream(garment=server.garment, num_points=100) as ws:
            w = ws.send(v, frame_id=7)
        with c.tcp_stream(server.tcp_port, garment=server.garment, num_points=100) as t:
            assert t.config["type"] == "config" and t.config["num_points"] == 100
            a = t.send(v, frame_id=7)
            assert a.frame_id == 7
            np.testing.assert_array_equal(a.points, ref.points)
            np.testing.assert_array_equal(a.normals, ref.normals)
            np.testing.assert_array_equal(a.labels, ref.labels)
            np.testing.assert_array_equal(a.points, w.points)
            # a config message changes the later frames, as on the WebSocket
            assert t.configure(num_points=50)["num_points"] == 50
            assert len(t.send(v)) == 50
            moved = t.send(v + np.float32([1, 2, 0]))
            np.testing.assert_allclose(moved.points, t.send(v).points + np.float32([1, 2, 0]), atol=1e-4)
    # "timings": each answer is followed by the engine's stages (what drape bench reads)
    r = Raw(server.tcp_port)
    r.text({"type": "config", "garment": server.garment, "timings": True})
    assert r.recv()[1]["timings"] is True
    r.send(fm.TCP_BINARY, fm.ws_encode_request(5, v))
    assert fm.ws_decode_response(r.recv()[1])[0] == 5
    kind, t = r.recv()
    assert t["type"] == "timings" and t["frame_id"] == 5 and t["ms"]["total"] > 0, t
    r.close()


def test_compact_replies_on_both_streams(server):
    """``layout: compact``: 10 bytes a point instead of 25, the same cloud to the int16 grid's step."""
    from service.client import DrapeClient

    v = server.body
    with DrapeClient(server.url) as c:
        ref = c.clothe(v, garment=server.garment, num_points=100)
        half = float((ref.points.max(0) - ref.points.min(0)).max()) / 2
        with c.tcp_stream(server.tcp_port, garment=server.garment, num_points=100, layout="compact") as t, \
                c.stream(garment=server.garment, num_points=100, layout="compact") as ws:
            assert t.config["layout"] == ws.config["layout"] == "compact"
            for got in (t.send(v), ws.send(v)):
                assert np.abs(got.points - ref.points).max() <= half / 32767 + 1e-6
                assert np.degrees(np.arccos(np.clip((got.normals * ref.normals).sum(1), -1, 1))).max() < 0.5
                np.testing.assert_array_equal(got.labels, ref.labels)
            assert t.configure(layout="float32")["layout"] == "float32"
            np.testing.assert_array_equal(t.send(v).points, ref.points)
    r = Raw(server.tcp_port)  # the reply's size and flag
    r.text({"type": "config", "garment": server.garment, "num_points": 100, "layout": "compact"})
    r.recv()
    r.send(fm.TCP_BINARY, fm.ws_encode_request(1, v))
    kind, msg = r.recv()
    assert len(msg) == 16 + 16 + 10 * 100 and fm.ws_decode_response(msg)[4] & fm.FLAG_COMPACT
    r.text({"type": "config", "layout": "half"})
    assert "layout" in r.recv()[1]["detail"]
    r.close()


def test_tcp_bad_messages_are_named_and_the_stream_goes_on(server):
    v = server.body
    r = Raw(server.tcp_port)
    r.text({"type": "config", "garment": server.garment, "num_points": 100})
    assert r.recv()[1]["ok"] is True
    r.send(fm.TCP_BINARY, fm.ws_encode_request(1, v[:10]))  # wrong vertex count
    kind, err = r.recv()
    assert err["type"] == "error" and err["frame_id"] == 1 and f"vertex count must be {len(v)}" in err["detail"], err
    r.send(fm.TCP_BINARY, b"XXXX" + bytes(12))
    assert "frame magic must be" in r.recv()[1]["detail"]
    r.text(b"{not json")
    assert "not JSON" in r.recv()[1]["detail"]
    r.text({"type": "config", "colour": "red"})
    assert "unknown fields ['colour']" in r.recv()[1]["detail"]
    r.text({"type": "config", "garment": "no-such-garment"})
    assert r.recv()[1]["type"] == "error"
    r.send(fm.TCP_BINARY, fm.ws_encode_request(2, v))  # and the stream still answers
    kind, ans = r.recv()
    assert kind == fm.TCP_BINARY and fm.ws_decode_response(ans)[0] == 2
    r.close()


@pytest.mark.parametrize("how, expect", [
    ("binary first", "the first message must be a text"),
    ("unknown kind", "u8 kind"),
    ("too large", "limited to 1048576 bytes"),
    ("partial", "did not arrive within 1.5 s"),
    ("bad first option", "num_points"),
    ("bad timings", "timings must be true or false"),
])
def test_tcp_fatal_messages_close_after_an_error(server, how, expect):
    r = Raw(server.tcp_port)
    if how == "binary first":
        r.send(fm.TCP_BINARY, fm.ws_encode_request(0, server.body))
    elif how == "bad first option":
        r.text({"type": "config", "num_points": -5})
    elif how == "bad timings":
        r.text({"type": "config", "timings": "yes"})
    else:
        r.text({"type": "config"})
        assert r.recv()[1]["ok"] is True
        if how == "unknown kind":
            r.sock.sendall(struct.pack("<IB", 4, 9) + b"abcd")
        elif how == "too large":
            r.sock.sendall(fm.tcp_header(fm.TCP_BINARY, 2 << 20))
        else:  # a header and half the frame, then nothing: a timeout, not a hang
            msg = fm.ws_encode_request(0, server.body)
            r.sock.sendall(fm.tcp_header(fm.TCP_BINARY, len(msg)) + msg[:len(msg) // 2])
    t0 = time.monotonic()
    kind, err = r.recv()
    assert kind == fm.TCP_TEXT and err["type"] == "error" and expect in err["detail"], err
    assert err["detail"].endswith("closing the connection")
    assert r.closed(), "the server keeps a connection it cannot go on with"
    assert time.monotonic() - t0 < 10
    r.close()


def test_tcp_latest_frame_wins_with_bounded_memory(server):
    v = server.body
    r = Raw(server.tcp_port, timeout=60)
    r.text({"type": "config", "garment": server.garment})
    r.recv()
    frame = fm.ws_encode_request(0, v)
    n = 1500  # 1500 x ~20 kB = 30 MB sent before reading a single answer
    rss0 = server.rss_bytes()
    blob = b"".join(fm.tcp_header(fm.TCP_BINARY, len(frame)) + fm.ws_encode_request(i, v) for i in range(n))
    r.sock.sendall(blob)
    rss1 = server.rss_bytes()
    answers, dropped, last = 0, 0, None
    r.sock.settimeout(3)
    while True:
        try:
            kind, m = r.recv()
        except TimeoutError:
            break
        if kind == fm.TCP_BINARY:
            answers += 1
            last = fm.ws_decode_response(m)[0]
        else:
            assert m["type"] == "dropped", m
            dropped += 1
    assert answers >= 1 and answers + dropped == n and answers < n, (answers, dropped)
    assert last == n - 1, "the newest frame is always answered"
    grown = (rss1 - rss0) / 2**20
    assert grown < 25, f"RSS grew {grown:.1f} MiB while {len(blob) / 2**20:.0f} MiB of frames arrived"
    r.close()


def _no_tcp_streams(server, within: float = 10.0) -> float:
    deadline = time.monotonic() + within
    while (n := server.metric("drape_tcp_stream_connections")) and time.monotonic() < deadline:
        time.sleep(0.1)
    return n


def test_tcp_connection_limit_and_metrics(server):
    assert _no_tcp_streams(server) == 0  # the earlier tests' connections are gone
    held = [Raw(server.tcp_port) for _ in range(3)]
    for h in held:
        h.text({"type": "config"})
        assert h.recv()[1]["ok"] is True
    assert server.metric("drape_tcp_stream_connections") == 3
    extra = Raw(server.tcp_port)
    kind, err = extra.recv()
    assert err["error"] == "busy" and "DRAPE_TCP_MAX_CONNECTIONS" in err["detail"], err
    assert extra.closed()
    assert server.metric('drape_rejected_requests_total{reason="connections"}') >= 1
    for h in held:
        h.close()
    assert _no_tcp_streams(server) == 0
    again = Raw(server.tcp_port)  # the slots came back
    again.text({"type": "config"})
    assert again.recv()[1]["ok"] is True
    again.close()


def test_tcp_needs_the_key_and_idles_out_then_sigterm_closes(fake_bundle_dir):  # noqa: F811
    port = free_port()
    with LiveServer(fake_bundle_dir, tcp_port=port, api_key="s3cret", tcp_idle_s=2) as srv:
        body = _example_with_key(srv.url, "s3cret")
        r = Raw(port)
        r.text({"type": "config"})
        err = r.recv()[1]
        assert err["error"] == "unauthorized" and "token" in err["detail"] and r.closed()
        assert srv.metric('drape_rejected_requests_total{reason="unauthorized"}',
                          {"Authorization": "Bearer s3cret"}) >= 1
        ok = Raw(port)
        ok.text({"type": "config", "token": "s3cret"})
        assert ok.recv()[1]["ok"] is True
        ok.send(fm.TCP_BINARY, fm.ws_encode_request(3, body))
        assert fm.ws_decode_response(ok.recv()[1])[0] == 3
        kind, err = ok.recv()  # then silence: closed after DRAPE_TCP_IDLE_S, with a message
        assert err["error"] == "timeout" and "DRAPE_TCP_IDLE_S" in err["detail"] and ok.closed()
        last = Raw(port)
        last.text({"type": "config", "token": "s3cret"})
        assert last.recv()[1]["ok"] is True
        srv.terminate()
        assert last.closed(within=30), "SIGTERM left a TCP stream open"
        # uvicorn re-raises the SIGTERM it handled once shut down (tests/test_service_reliability.py)
        assert srv.proc.wait(30) in (0, -signal.SIGTERM), srv.log()[-2000:]
        assert "Traceback" not in srv.log(), srv.log()[-2000:]


def _example_with_key(url: str, key: str) -> np.ndarray:
    h = {"Authorization": f"Bearer {key}"}
    name = httpx.get(url + "/v1/examples", headers=h).json()["examples"][0]
    return np.frombuffer(httpx.get(f"{url}/v1/examples/{name}?format=bin", headers=h).content, "<f4").reshape(-1, 3)


def test_message_reader_framing_on_a_socket_pair():
    from service.tcp import MessageReader, ProtocolError

    a, b = socket.socketpair()
    try:
        r = MessageReader(b, max_bytes=1000, idle_s=5, read_s=5)
        msgs = [(fm.TCP_TEXT, b'{"type": "config"}'), (fm.TCP_BINARY, b"DRQ1" + bytes(40)),
                (fm.TCP_BINARY, b"DRQ1" + b"\x07" + bytes(39))]
        wire = b"".join(fm.tcp_header(k, len(p)) + p for k, p in msgs)
        a.sendall(wire[:3])  # a header cut in two: nothing complete yet
        assert r.ready() == []
        a.sendall(wire[3:30])
        assert r.next() == msgs[0]
        a.sendall(wire[30:])
        time.sleep(0.05)
        got = r.ready()  # the older frame is cut to its header: it will be reported dropped
        assert got == [(fm.TCP_BINARY, msgs[1][1][:16]), msgs[2]]
        a.sendall(fm.tcp_header(fm.TCP_BINARY, 1001))
        with pytest.raises(ProtocolError, match="limited to 1000 bytes"):
            r.next()
        a.close()
        r2 = MessageReader(b, 1000, 5, 5)
        r2.buf = bytearray()
        r2.eof = False
        with pytest.raises(EOFError):
            r2.next()
    finally:
        b.close()


def test_admission_is_shared_and_thread_safe():
    """The TCP stream's threads and the event loop take the same admission slots (ServiceState)."""
    import threading

    from service.errors import ApiError
    from service.settings import Settings
    from service.state import ServiceState

    st = ServiceState(Settings(_env_file=None, max_in_flight=3, lanes=1))
    st.engine = object()  # admission only needs an engine to be there
    seen, errors = [], []

    def worker():
        for _ in range(2000):
            try:
                st.try_admit()
            except ApiError as e:
                errors.append(e.status)
                continue
            seen.append(st.inflight)
            st.release()

    ts = [threading.Thread(target=worker) for _ in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert st.inflight == 0 and max(seen) <= 3 and set(errors) <= {503}
    for _ in range(3):
        st.try_admit()
    with pytest.raises(ApiError, match="DRAPE_MAX_IN_FLIGHT=3"):
        st.try_admit()
