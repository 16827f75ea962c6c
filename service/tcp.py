"""The stream over plain TCP (``DRAPE_TCP_PORT``): the WebSocket's messages without an HTTP framework.

A game or VR pipeline that asks for a cloud every frame pays, on the WebSocket, for the ASGI server,
the framework and two thread hops per frame: ~4 ms on these two cores beside a ~21 ms model
(docs/PERFORMANCE.md, round 11), several times the rest of the frame outside the model.  Here each
connection has one thread that reads a frame, runs the engine and writes the answer itself: ~1.1-1.4 ms
beyond the engine, most of it moving the 1.2 MB answer.  It lives in the service's process and shares its engine, lanes, admission
(DRAPE_MAX_IN_FLIGHT), API key and metrics; the HTTP routes and the WebSocket are unchanged.

Protocol (docs/SERVICE.md): every message, both ways, is a 5-byte header -- payload length (u32 LE)
and kind (u8: 1 text, 2 binary, the WebSocket's opcodes) -- then the payload:

* the client's first message is a text ``{"type": "config", ...}`` with the WebSocket query's options
  (``garment``, ``num_points``, ``selection``, ``smoothing``, ``fps``, ``template``,
  ``canonical_vertices``) and, when the service has a key, ``"token"``; the answer is the
  ``{"type": "config", "ok": true, ...}`` the WebSocket sends on connecting;
* then binary frames (:func:`service.formats.ws_encode_request`) are answered with binary frames
  (:func:`service.formats.ws_encode_response`), and text config messages change later frames;
* errors come as text ``{"type": "error", "frame_id": ..., "error": ..., "detail": ...}``; frames that
  arrive while one is being clothed are dropped but the newest (``{"type": "dropped", ...}``), as on
  the WebSocket;
* ``"timings": true`` in the first message (this transport's one option of its own) follows each
  answer with a text ``{"type": "timings", "frame_id": ..., "ms": {stage: ms}}``: the engine's stages,
  what the HTTP routes send as ``Server-Timing`` (``drape bench`` reads them).

A connection is closed, after an error message naming why, when its first message is not a valid
config, its key is wrong, a header announces more than DRAPE_MAX_BODY_BYTES or an unknown kind, a
started message does not arrive within DRAPE_TCP_READ_S, or nothing arrives for DRAPE_TCP_IDLE_S.
"""

from __future__ import annotations

import hmac
import json
import logging
import socket
import threading
import uuid

from . import formats as fm
from .errors import ApiError
from .logs import request_id_var
from .requests import StreamConfig
from .routers.stream import StreamSettings, infer_frame

log = logging.getLogger("drape.service")

RECV_CHUNK = 1 << 20
#: bytes :meth:`MessageReader.ready` reads at most per call
READY_BUDGET = 8 << 20


class ProtocolError(Exception):
    """A message the connection cannot go on after: (error, detail) for the client, then close."""

    def __init__(self, error: str, detail: str):
        super().__init__(f"{error}: {detail}")
        self.error, self.detail = error, detail


class MessageReader:
    """Length-prefixed messages (:data:`service.formats.TCP_HEADER`) from a socket.

    Args:
        sock: the connection.
        max_bytes: the largest payload accepted (a larger header is a :class:`ProtocolError`).
        idle_s: how long :meth:`next` waits for a message to start; read_s: for a started one to end.
    """

    def __init__(self, sock: socket.socket, max_bytes: int, idle_s: float, read_s: float):
        self.sock, self.max_bytes, self.idle_s, self.read_s = sock, max_bytes, idle_s, read_s
        self.buf = bytearray()
        self.eof = False

    def _parse(self) -> tuple[int, bytes] | None:
        h = fm.TCP_HEADER.size
        if len(self.buf) < h:
            return None
        size, kind = fm.TCP_HEADER.unpack_from(self.buf)
        if kind not in (fm.TCP_TEXT, fm.TCP_BINARY):
            raise ProtocolError("invalid message", f"a message header is a u32 length and a u8 kind, "
                                f"{fm.TCP_TEXT} (text) or {fm.TCP_BINARY} (binary); got kind {kind}")
        if size > self.max_bytes:
            raise ProtocolError("frame too large", f"messages are limited to {self.max_bytes} bytes "
                                f"(DRAPE_MAX_BODY_BYTES); this one announces {size}")
        if len(self.buf) < h + size:
            return None
        payload = bytes(memoryview(self.buf)[h:h + size])
        del self.buf[:h + size]
        return kind, payload

    def next(self) -> tuple[int, bytes]:
        """The next message (kind, payload), waiting for it; EOFError when the peer closed."""
        while True:
            m = self._parse()
            if m is not None:
                return m
            if self.eof:
                raise EOFError
            started = bool(self.buf)
            self.sock.settimeout(self.read_s if started else self.idle_s)
            try:
                chunk = self.sock.recv(RECV_CHUNK)
            except socket.timeout:
                raise ProtocolError("timeout", f"a started message did not arrive within {self.read_s} s "
                                    "(DRAPE_TCP_READ_S)" if started else
                                    f"no message for {self.idle_s} s (DRAPE_TCP_IDLE_S)") from None
            if not chunk:
                self.eof = True
                if self.buf:
                    raise EOFError  # a message cut off by the close: nothing to answer
                continue
            self.buf += chunk

    def ready(self, budget: int = READY_BUDGET) -> list[tuple[int, bytes]]:
        """The messages that have arrived in full by now (no waiting), reading at most ``budget`` bytes
        (a client that sends faster than it is answered leaves the rest in the socket: memory stays
        bounded).  A binary frame followed by a newer one keeps only its 16-byte header (it will be
        reported dropped)."""
        self.sock.settimeout(0.0)
        got = 0
        while not self.eof and got < budget:
            try:
                chunk = self.sock.recv(RECV_CHUNK)
            except (BlockingIOError, InterruptedError):
                break
            if not chunk:
                self.eof = True
                break
            self.buf += chunk
            got += len(chunk)
        out = []
        while (m := self._parse()) is not None:
            out.append(m)
        frames = [i for i, (kind, _) in enumerate(out) if kind == fm.TCP_BINARY]
        for i in frames[:-1]:
            out[i] = (fm.TCP_BINARY, out[i][1][:fm.WS_HEADER.size])
        return out


class TcpStreamServer:
    """The TCP stream's listener and its connection threads (see the module docstring).

    Args:
        state: the app's :class:`service.state.ServiceState` (engine, settings, metrics, lanes).
        host, port: where to listen (port 0: any free one, :attr:`port` tells which).
    """

    def __init__(self, state, host: str, port: int):
        self.state = state
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):  # uvicorn --workers N: every worker process listens too
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise OSError(f"DRAPE_TCP_PORT: cannot listen on {host}:{port}: {e.strerror or e}") from None
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.host = host
        self.conns: set[socket.socket] = set()
        self.lock = threading.Lock()
        self.stopping = False
        self.thread: threading.Thread | None = None

    def start(self) -> "TcpStreamServer":
        self.thread = threading.Thread(target=self._accept, name="drape-tcp", daemon=True)
        self.thread.start()
        log.info("tcp stream listening", extra={"fields": {"host": self.host, "port": self.port}})
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop listening; the open connections finish the frame they are clothing and close."""
        self.stopping = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        with self.lock:
            conns = list(self.conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RD)  # their reads end; an answer being written still goes out
            except OSError:
                pass
        if self.thread is not None:
            self.thread.join(timeout)

    def _json(self, conn: socket.socket, obj: dict) -> None:
        _send_json(conn, obj, self.state.settings.tcp_read_s)

    # ------------------------------------------------------------------ connections
    def _accept(self) -> None:
        while not self.stopping:
            try:
                conn, addr = self.sock.accept()
            except OSError:
                return  # closed by stop()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                full = len(self.conns) >= self.state.settings.tcp_max_connections
                if not full:
                    self.conns.add(conn)
            if full:
                self.state.metrics.rejected.labels("connections").inc()
                _send_json_quietly(conn, {"type": "error", "frame_id": None, "error": "busy",
                                          "detail": f"{self.state.settings.tcp_max_connections} TCP streams are open "
                                                    "(DRAPE_TCP_MAX_CONNECTIONS); retry later"})
                _close(conn)
                continue
            threading.Thread(target=self._serve, args=(conn, addr), name="drape-tcp-conn", daemon=True).start()

    def _serve(self, conn: socket.socket, addr) -> None:
        request_id_var.set(uuid.uuid4().hex[:16])
        st = self.state
        st.metrics.tcp_streams.inc()
        s = st.settings
        reader = MessageReader(conn, s.max_body_bytes, s.tcp_idle_s, s.tcp_read_s)
        try:
            cfg, timings = self._handshake(conn, reader)
            while True:
                msgs = [reader.next()] + reader.ready()
                frames = [i for i, (kind, _) in enumerate(msgs) if kind == fm.TCP_BINARY]
                for i, (kind, payload) in enumerate(msgs):
                    if kind == fm.TCP_TEXT:
                        self._config(conn, cfg, payload)
                    elif i != frames[-1]:  # latest frame wins, as on the WebSocket
                        st.metrics.dropped.inc()
                        self._json(conn, {"type": "dropped", "frame_id": fm.ws_frame_id(payload),
                                          "detail": "replaced by a newer frame"})
                    else:
                        self._frame(conn, cfg, payload, timings)
        except ProtocolError as e:
            if e.error == "frame too large":
                st.metrics.rejected.labels("too_large").inc()
            _send_json_quietly(conn, {"type": "error", "frame_id": None, "error": e.error,
                                      "detail": e.detail + "; closing the connection"})
        except (EOFError, OSError):
            pass  # the client went (or stop() ended the reads)
        finally:
            with self.lock:
                self.conns.discard(conn)
            _close(conn)
            st.metrics.tcp_streams.dec()

    def _handshake(self, conn: socket.socket, reader: MessageReader) -> tuple[StreamSettings, bool]:
        """The first message: a text config (+ ``token``, ``timings``) -> (the connection's settings,
        whether its answers are followed by their timings), answered with its description;
        :class:`ProtocolError` when the connection cannot go on."""
        st = self.state
        kind, payload = reader.next()
        try:
            obj = json.loads(payload) if kind == fm.TCP_TEXT else None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ProtocolError("invalid request", f"the first message is not JSON: {e}") from None
        if not isinstance(obj, dict) or obj.get("type") != "config":
            raise ProtocolError("invalid request", "the first message must be a text {\"type\": \"config\", ...} "
                                "(options, and \"token\" when the service has a key)")
        token = obj.pop("token", None)
        timings = obj.pop("timings", False)
        if not isinstance(timings, bool):
            raise ProtocolError("invalid request", f"timings must be true or false, got {timings!r}")
        key = st.settings.api_key
        if key is not None and not (isinstance(token, str) and hmac.compare_digest(
                token.encode("utf-8", "surrogateescape"), key.get_secret_value().encode("utf-8"))):
            st.metrics.rejected.labels("unauthorized").inc()
            raise ProtocolError("unauthorized", "this service needs the API key as \"token\" in the first message")
        if st.engine is None or st.draining:  # warming up is fine: the frame waits, as on the WebSocket
            raise ProtocolError("not ready", st.not_ready_reason())
        try:
            cfg = StreamSettings(st, {})
            cfg.apply(StreamConfig.parse(obj))
        except ApiError as e:
            raise ProtocolError(e.error, e.detail) from None
        self._json(conn, {**cfg.describe(), "timings": timings})
        return cfg, timings

    def _config(self, conn: socket.socket, cfg: StreamSettings, payload: bytes) -> None:
        try:
            obj = json.loads(payload)
            if not isinstance(obj, dict) or obj.get("type") != "config":
                raise ApiError(422, "invalid request", "text messages must be {\"type\": \"config\", ...}")
            cfg.apply(StreamConfig.parse(obj))
            self._json(conn, cfg.describe())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            self._json(conn, {"type": "error", "frame_id": None, "error": "invalid request",
                              "detail": f"text message is not JSON: {e}"})
        except ApiError as e:
            self._json(conn, {"type": "error", "frame_id": None, **e.body()})

    def _frame(self, conn: socket.socket, cfg: StreamSettings, msg: bytes, timings: bool) -> None:
        """Clothe one frame in this thread (a lane and an admission slot held) and answer it (then its
        stage timings, with ``timings``)."""
        st = self.state
        fid = fm.ws_frame_id(msg)
        snap = cfg.snapshot()
        try:
            st.try_admit()
            try:
                with st.lanes:
                    out, last, body, ms = infer_frame(st, fid, msg, snap, join=False)
            finally:
                st.release()
        except ApiError as e:
            self._json(conn, {"type": "error", "frame_id": fid, **e.body()})
            return
        except Exception as e:  # noqa: BLE001 - report, keep the connection
            log.exception("tcp stream frame failed")
            self._json(conn, {"type": "error", "frame_id": fid, "error": "internal error",
                              "detail": f"{type(e).__name__}; request id {request_id_var.get()}"})
            return
        if cfg.version == snap["version"]:
            if snap["smoothing"] > 0:
                cfg.prev = last
            cfg.remember(body)
        _send(conn, fm.TCP_BINARY, out, self.state.settings.tcp_read_s)
        if timings:
            self._json(conn, {"type": "timings", "frame_id": fid, "ms": ms})


def _send(conn: socket.socket, kind: int, payload, timeout: float) -> None:
    """One message: the header and the payload (bytes, or a sequence of buffers sent as one payload)
    without joining them; a client that reads nothing for ``timeout`` seconds fails the send
    (OSError), which ends its connection."""
    parts = [memoryview(b).cast("B") for b in ((payload,) if isinstance(payload, (bytes, bytearray, memoryview))
                                                else payload)]
    parts.insert(0, memoryview(fm.tcp_header(kind, sum(len(b) for b in parts))))
    conn.settimeout(timeout)
    while parts:
        n = conn.sendmsg(parts)  # may send less than all: then on from where it stopped
        while parts and n >= len(parts[0]):
            n -= len(parts[0])
            parts.pop(0)
        if parts and n:
            parts[0] = parts[0][n:]


def _send_json(conn: socket.socket, obj: dict, timeout: float) -> None:
    _send(conn, fm.TCP_TEXT, json.dumps(obj).encode(), timeout)


def _send_json_quietly(conn: socket.socket, obj: dict) -> None:
    """:func:`_send_json` within a second, or not at all (the connection is being closed anyway)."""
    try:
        _send_json(conn, obj, 1.0)
    except OSError:
        pass


def _close(conn: socket.socket) -> None:
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    conn.close()
