"""A small typed client for the drape service (httpx; the stream needs ``websockets``).

    import numpy as np
    from service.client import DrapeClient

    with DrapeClient("http://127.0.0.1:8000") as c:            # api_key="..." if the server has one
        body = c.example("walk_000")                              # (V, 3) float32, a shipped example
        cloud = c.clothe(body, garment="knee_skirt", num_points=20000)
        cloud.points, cloud.normals, cloud.labels                 # (N, 3), (N, 3), (N,)
        mixed = c.clothe(body, garment={"mix": {"knee_skirt": 0.5, "floor_dress": 0.5}})
        frames = c.clothe_batch([body, body])                     # one batched inference
        with c.stream(garment="knee_skirt") as s:                 # WebSocket, stable points per frame
            for i, v in enumerate(motion):
                cloud = s.send(v)                                 # returns frame i's cloud
        with c.stream(garment="knee_skirt") as s:                 # pipelined: one frame ahead
            s.submit(motion[0])
            for v in motion[1:]:
                s.submit(v)
                cloud = s.receive()                               # the previous frame's cloud
            cloud = s.receive()
        with c.tcp_stream(9000, garment="knee_skirt") as s:       # the same over plain TCP (DRAPE_TCP_PORT)
            cloud = s.send(body)

Binary transport (raw float32 in, planar float32/uint8 out) is the default; ``binary=False`` sends
and receives JSON (needed for ``canonical_vertices``, ``vtransf`` and ``pose``).

The binary frame routes (``clothe``, ``clothe_batch``) go over a keep-alive connection of the
standard library's ``http.client`` (:class:`FrameConnection`, one per thread), everything else over
httpx.  httpx spent ~3.5 ms of the client's CPU on each 1.2 MB answer here, ``http.client`` ~0.4 ms
(docs/PERFORMANCE.md, round 17): on a machine whose cores the server needs too, that was a third of
the gap between this client and a bare socket.  ``frames="httpx"`` (or a custom ``transport``, or a
proxy in the environment) sends them through httpx too.
"""

from __future__ import annotations

import http.client
import json
import socket
import sys
import threading
import urllib.request
from collections import deque
from dataclasses import dataclass, field
from urllib.parse import urlencode, urlsplit

import httpx
import numpy as np

from . import formats as fm


class DrapeError(RuntimeError):
    """An error response: ``status``, ``error``, ``detail``."""

    def __init__(self, status: int, error: str, detail: str = ""):
        super().__init__(f"{status} {error}: {detail}")
        self.status, self.error, self.detail = status, error, detail


@dataclass
class PointCloud:
    """A clothed body: points (N, 3) float32, normals (N, 3) float32, labels (N,) uint8
    (0 unclothed, 1 deformed, 2 generated).  The last ``coverage_points`` are the per-frame coverage
    rule's (their number varies from frame to frame); :attr:`selected` are the points before them."""

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    frame_id: int | None = None
    info: dict = field(default_factory=dict)
    coverage_points: int = 0

    def __len__(self) -> int:
        return len(self.points)

    @property
    def selected(self) -> int:
        """How many leading points are the selection (same index, same point from frame to frame)."""
        return len(self.points) - self.coverage_points


@dataclass
class Reply:
    """A :class:`FrameConnection` answer, with the parts of ``httpx.Response`` the client reads:
    ``status_code``, ``reason_phrase``, ``headers`` (case-insensitive), ``content`` (a bytearray, so
    the arrays decoded from it are writable without a copy), ``json()``, ``text``."""

    status_code: int
    reason_phrase: str
    headers: httpx.Headers
    content: bytearray

    def json(self):
        return json.loads(bytes(self.content))

    @property
    def text(self) -> str:
        return bytes(self.content).decode("utf-8", "replace")


class FrameConnection:
    """A keep-alive HTTP/1.1 connection per thread (``http.client``) for the per-frame POSTs.

    Args: base_url (``http://`` or ``https://``, a path prefix is kept); headers sent with every
    request (the bearer token); timeout (s).  ``post`` returns a :class:`Reply`.  A connection the
    server has closed meanwhile (its keep-alive timeout) is opened again and the request sent once
    more: a frame is a pure function of its body, so sending it twice is safe.  Network errors and
    timeouts raise httpx's exceptions (``httpx.ConnectError``, ``httpx.ReadError``,
    ``httpx.TimeoutException``), as the rest of the client does.
    """

    def __init__(self, base_url: str, headers: dict, timeout: float):
        u = urlsplit(base_url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"base_url must be http://host[:port] or https://..., got {base_url!r}")
        self.https = u.scheme == "https"
        self.host, self.port = u.hostname, u.port or (443 if self.https else 80)
        self.prefix = u.path.rstrip("/")
        self.headers, self.timeout = dict(headers), timeout
        self._local = threading.local()

    def _connection(self) -> tuple[http.client.HTTPConnection, bool]:
        c = getattr(self._local, "conn", None)
        if c is not None:
            return c, True
        cls = http.client.HTTPSConnection if self.https else http.client.HTTPConnection
        c = cls(self.host, self.port, timeout=self.timeout)
        c.connect()
        c.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._local.conn = c
        return c, False

    def _drop(self) -> None:
        c = getattr(self._local, "conn", None)
        self._local.conn = None
        if c is not None:
            c.close()

    def post(self, path: str, params: dict, content: bytes, headers: dict) -> Reply:
        url = self.prefix + path + ("?" + urlencode(params) if params else "")
        hdrs = {**self.headers, **headers}
        while True:
            try:
                c, reused = self._connection()
            except TimeoutError as e:
                raise httpx.ConnectTimeout(f"{self.host}:{self.port}: {e}") from e
            except OSError as e:
                raise httpx.ConnectError(f"{self.host}:{self.port}: {e}") from e
            try:
                c.request("POST", url, body=content, headers=hdrs)
                r = c.getresponse()
                n = r.getheader("Content-Length")
                if n is not None:  # read straight into one buffer (the answers are ~1.2 MB)
                    body = bytearray(int(n))
                    mv, got = memoryview(body), 0
                    while got < len(body):
                        k = r.readinto(mv[got:])
                        if not k:
                            raise http.client.IncompleteRead(bytes(body[:got]), len(body) - got)
                        got += k
                else:
                    body = bytearray(r.read())
                reply = Reply(r.status, r.reason, httpx.Headers(r.getheaders()), body)
                if r.will_close:
                    self._drop()
                return reply
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError) as e:
                self._drop()
                if not reused:  # a fresh connection failed: the server, not a stale keep-alive
                    raise httpx.ReadError(f"{self.host}:{self.port}: {e}") from e
            except TimeoutError as e:
                self._drop()
                raise httpx.ReadTimeout(f"{self.host}:{self.port}: {e}") from e
            except (OSError, http.client.HTTPException) as e:
                self._drop()
                raise httpx.ReadError(f"{self.host}:{self.port}: {e!r}") from e

    def close(self) -> None:
        """Closes this thread's connection (other threads' close when they end)."""
        self._drop()


def _proxied(base_url: str) -> bool:
    """Whether the environment's proxy settings (which httpx honours) apply to ``base_url``."""
    u = urlsplit(base_url)
    proxies = urllib.request.getproxies()
    return bool(proxies.get(u.scheme) or proxies.get("all")) and not urllib.request.proxy_bypass(u.hostname or "")


def _raise_for(r) -> None:
    if r.status_code >= 400:
        try:
            d = r.json()
            raise DrapeError(r.status_code, str(d.get("error")), str(d.get("detail", "")))
        except (ValueError, AttributeError):
            raise DrapeError(r.status_code, r.reason_phrase, r.text[:200]) from None


def _arrays(content, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A binary answer's points, normals and labels, writable: views of ``content`` when it is a
    writable buffer (:class:`Reply`'s bytearray), copies when it is not (httpx's bytes)."""
    p, q, lab = fm.decode_octet(content, n)
    if not p.flags.writeable:
        p, q, lab = p.copy(), q.copy(), lab.copy()
    return p, q, lab


def _garment_param(garment) -> str | None:
    if garment is None or isinstance(garment, str):
        return garment
    return json.dumps(garment)


class DrapeClient:
    """Synchronous client.  Args: base_url; api_key (bearer token); timeout (s); transport (httpx's);
    frames: ``"auto"`` sends the binary frame routes over :class:`FrameConnection` (unless a
    ``transport`` is given or a proxy applies), ``"httpx"`` over httpx like the rest."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout: float = 60.0,
                 transport: httpx.BaseTransport | None = None, frames: str = "auto"):
        if frames not in ("auto", "httpx"):
            raise ValueError(f"frames must be 'auto' or 'httpx', got {frames!r}")
        self.base_url = base_url.rstrip("/")
        self.api_key, self.timeout = api_key, timeout
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout, transport=transport)
        self.frames: FrameConnection | None = None
        if frames == "auto" and transport is None and not _proxied(self.base_url):
            self.frames = FrameConnection(self.base_url, headers, timeout)

    def _post_frames(self, path: str, params: dict, content: bytes, headers: dict):
        """POST a binary frame request: over :attr:`frames` when there is one, else httpx."""
        if self.frames is not None:
            return self.frames.post(path, params, content, headers)
        return self.http.post(path, params=params, content=content, headers=headers)

    def close(self) -> None:
        if self.frames is not None:
            self.frames.close()
        self.http.close()

    def __enter__(self) -> "DrapeClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ info
    def _get(self, path: str, **kw) -> httpx.Response:
        r = self.http.get(path, **kw)
        _raise_for(r)
        return r

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200

    def garments(self) -> list[str]:
        return [g["name"] for g in self._get("/v1/garments").json()["garments"]]

    def template(self) -> dict:
        return self._get("/v1/template").json()

    def model(self) -> dict:
        return self._get("/v1/model").json()

    def examples(self) -> list[str]:
        return self._get("/v1/examples").json()["examples"]

    def example(self, name: str) -> np.ndarray:
        """An example body's posed vertices (V, 3) float32."""
        r = self._get(f"/v1/examples/{name}", headers={"Accept": fm.OCTET})
        return np.frombuffer(r.content, "<f4").reshape(-1, 3).copy()

    # ------------------------------------------------------------------ clothe
    def clothe(self, vertices: np.ndarray | None = None, garment=None, num_points: int | None | str = "default",
               selection: str | None = None, binary: bool = True, canonical_vertices: np.ndarray | None = None,
               vtransf: np.ndarray | None = None, pose: dict | None = None,
               previous_vertices: np.ndarray | None = None, dt: float | None = None) -> PointCloud:
        """Clothe one body.  ``num_points``: an int, None (all merged points) or "default".
        ``previous_vertices``: the body a frame before (``dt`` seconds; default the bundle's
        ``engine.motion_lag_s``, else 1/30), for a motion bundle's velocity; a bundle with a motion
        lag wants the body that long before (:meth:`model`)."""
        if binary and canonical_vertices is None and vtransf is None and pose is None:
            params = {"garment": _garment_param(garment), "selection": selection,
                      "num_points": None if num_points == "default" else ("all" if num_points is None else num_points)}
            content = np.ascontiguousarray(vertices, "<f4").tobytes()
            if previous_vertices is not None:  # the body, then the body a frame before
                params.update(previous="true", dt=dt)
                content += np.ascontiguousarray(previous_vertices, "<f4").tobytes()
            r = self._post_frames("/v1/clothe", {k: v for k, v in params.items() if v is not None}, content,
                                  {"Content-Type": fm.OCTET, "Accept": fm.OCTET})
            _raise_for(r)
            n = int(r.headers["X-Drape-Points"])
            p, q, lab = _arrays(r.content, n)
            return PointCloud(p, q, lab, info={"garment": r.headers.get("X-Drape-Garment"),
                                               "server_timing": r.headers.get("Server-Timing")},
                              coverage_points=int(r.headers.get("X-Drape-Coverage-Points", 0)))
        body = self._frame_json(vertices, garment, num_points, selection, canonical_vertices, vtransf, pose)
        if previous_vertices is not None:
            body["previous_vertices"] = np.asarray(previous_vertices, np.float32).tolist()
            if dt is not None:
                body["dt"] = dt
        r = self.http.post("/v1/clothe", json=body, headers={"Accept": fm.JSON})
        _raise_for(r)
        return self._cloud(r.json())

    @staticmethod
    def _frame_json(vertices, garment, num_points, selection, canonical_vertices=None, vtransf=None, pose=None) -> dict:
        body: dict = {}
        if vertices is not None:
            body["vertices"] = np.asarray(vertices, np.float32).tolist()
        if pose is not None:
            body["pose"] = pose
        if garment is not None:
            body["garment"] = garment
        if num_points != "default":
            body["num_points"] = num_points
        if selection:
            body["selection"] = selection
        if canonical_vertices is not None:
            body["canonical_vertices"] = np.asarray(canonical_vertices, np.float32).tolist()
        if vtransf is not None:
            body["vtransf"] = np.asarray(vtransf, np.float32).tolist()
        return body

    @staticmethod
    def _cloud(d: dict) -> PointCloud:
        info = {k: v for k, v in d.items() if k not in ("points", "normals", "labels")}
        return PointCloud(np.asarray(d["points"], np.float32).reshape(-1, 3), np.asarray(d["normals"], np.float32).reshape(-1, 3),
                          np.asarray(d["labels"], np.uint8), info=info, coverage_points=int(d.get("coverage_points", 0)))

    def clothe_batch(self, frames: list[np.ndarray], garment=None, num_points: int | None | str = "default",
                     selection: str | None = None, binary: bool = True) -> list[PointCloud]:
        """Clothe several bodies (same garment) in one batched inference."""
        if binary:
            params = {"garment": _garment_param(garment), "selection": selection,
                      "num_points": None if num_points == "default" else ("all" if num_points is None else num_points)}
            body = b"".join(np.ascontiguousarray(f, "<f4").tobytes() for f in frames)
            r = self._post_frames("/v1/clothe/batch", {k: v for k, v in params.items() if v is not None}, body,
                                  {"Content-Type": fm.OCTET, "Accept": fm.OCTET})
            _raise_for(r)
            out, off = [], 0
            counts = [int(x) for x in r.headers["X-Drape-Points"].split(",")]
            tails = [int(x) for x in r.headers.get("X-Drape-Coverage-Points", ",".join("0" * len(counts))).split(",")]
            content = memoryview(r.content)
            for n, tail in zip(counts, tails):
                p, q, lab = _arrays(content[off:off + 25 * n], n)
                out.append(PointCloud(p, q, lab, coverage_points=tail))
                off += 25 * n
            return out
        body = {"frames": [self._frame_json(f, None, "default", None) for f in frames],
                **self._frame_json(None, garment, num_points, selection)}
        r = self.http.post("/v1/clothe/batch", json=body)
        _raise_for(r)
        return [self._cloud(f) for f in r.json()["frames"]]

    # ------------------------------------------------------------------ stream
    def stream(self, garment=None, num_points: int | None | str = "default", selection: str = "stable",
               smoothing: float = 0.0, fps: float | None = None, layout: str = "float32") -> "Stream":
        """A WebSocket stream (context manager); ``send(vertices)`` returns that frame's cloud.
        ``fps``: frames a second of the frame ids (the server's default 30), a motion bundle's dt;
        ``layout="compact"``: replies of 10 bytes a point instead of 25 (int16 positions, int8
        normals: ~0.015 mm and 0.4 degrees on a body; service.formats.encode_compact)."""
        return Stream(self, garment, num_points, selection, smoothing, fps, layout)

    def tcp_stream(self, port: int, garment=None, num_points: int | None | str = "default", selection: str = "stable",
                   smoothing: float = 0.0, fps: float | None = None, host: str | None = None,
                   layout: str = "float32") -> "TcpStream":
        """The stream over plain TCP (the service's DRAPE_TCP_PORT), on this client's host unless
        ``host`` is given; as :meth:`stream` otherwise (context manager, ``send(vertices)``)."""
        from urllib.parse import urlsplit

        return TcpStream(host or urlsplit(self.base_url).hostname or "127.0.0.1", port, garment, num_points,
                         selection, smoothing, fps, api_key=self.api_key, timeout=self.timeout, layout=layout)


#: bytes the WebSocket stream's reader asks the socket for at a time
RECV_BUFSIZE = 1 << 20


class Stream:
    """One WebSocket connection to /v1/stream.

    ``send(vertices)`` sends a frame and waits for its cloud.  ``submit`` / ``receive`` pipeline: a
    frame submitted before the previous one's answer is read lets the server start it while this
    client reads the last answer (one frame of latency for the server's whole frame rate; ``drape
    bench``'s ``websocket_pipelined``).  The server keeps one frame waiting beside the one it runs:
    a newer frame replaces the waiting one ("latest frame wins"), whose id then goes to
    :attr:`dropped`, so keep at most one frame ahead.
    """

    def __init__(self, client: DrapeClient, garment, num_points, selection: str, smoothing: float,
                 fps: float | None = None, layout: str = "float32"):
        from urllib.parse import urlencode

        q = {"selection": selection, "smoothing": smoothing}
        if layout != "float32":
            q["layout"] = layout
        if fps is not None:
            q["fps"] = fps
        if garment is not None:
            q["garment"] = _garment_param(garment)
        if num_points != "default":
            q["num_points"] = "all" if num_points is None else num_points
        if client.api_key:
            q["token"] = client.api_key
        url = client.base_url.replace("http://", "ws://").replace("https://", "wss://")
        self.url = f"{url}/v1/stream?{urlencode(q)}"
        self.ws = None
        self.config: dict = {}
        self.next_id = 0
        self.inflight: deque[int] = deque()  # submitted frame ids without an answer yet, oldest first
        self.dropped: list[int] = []  # ids the server replaced by newer frames (never answered)

    def __enter__(self) -> "Stream":
        from websockets.sync.client import connect

        self._cm = connect(self.url, max_size=None, compression=None)
        self.ws = self._cm.__enter__()
        # the answers are ~1.2 MB: read them 1 MB at a time, not websockets' 64 KB (its reader thread
        # spent ~2.0 ms of CPU a frame here, ~1.5 ms so)
        self.ws.recv_bufsize = RECV_BUFSIZE
        try:
            self.config = self._text()
        except BaseException:
            self._cm.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.ws is not None:
            self._cm.__exit__(*exc)
            self.ws = None

    def _text(self) -> dict:
        msg = self.ws.recv()
        d = json.loads(msg)
        if d.get("type") == "error":
            raise DrapeError(422, d.get("error", ""), d.get("detail", ""))
        return d

    def configure(self, **cfg) -> dict:
        """Change garment / num_points / selection / smoothing / canonical_vertices for later frames."""
        self.ws.send(json.dumps({"type": "config", **cfg}))
        self.config = self._text()
        return self.config

    def send(self, vertices: np.ndarray, frame_id: int | None = None) -> PointCloud:
        """Send one frame and return its cloud (the answers of frames submitted before it are
        read and discarded)."""
        fid = self.submit(vertices, frame_id)
        while True:
            cloud = self.receive()
            if cloud.frame_id == fid:
                return cloud

    def submit(self, vertices: np.ndarray, frame_id: int | None = None) -> int:
        """Send one frame without waiting for its answer; returns its id (:meth:`receive` reads it)."""
        fid = self.next_id if frame_id is None else frame_id
        self.next_id = fid + 1
        self.ws.send(fm.ws_encode_request(fid, np.asarray(vertices, np.float32)))
        self.inflight.append(fid)
        return fid

    def receive(self) -> PointCloud:
        """The next answer, in the order the frames were submitted: the cloud of the oldest frame in
        flight that the server did not drop (dropped ids go to :attr:`dropped`).  A frame's error
        raises :class:`DrapeError` (so does a stream-wide one)."""
        if not self.inflight:
            raise RuntimeError("receive() with no frame in flight: submit() one first")
        while True:
            msg = self.ws.recv()
            if isinstance(msg, (bytes, bytearray)):
                rid, p, q, lab, flags = fm.ws_decode_response(bytes(msg))
                if rid not in self.inflight:
                    continue  # not one of ours (a frame id reused before its answer came)
                while self.inflight and self.inflight[0] != rid:
                    self.dropped.append(self.inflight.popleft())  # older ones got no answer
                self.inflight.popleft()
                return PointCloud(p.copy(), q.copy(), lab.copy(), frame_id=rid, coverage_points=flags >> 8)
            d = json.loads(msg)
            fid = d.get("frame_id")
            if d.get("type") == "dropped" and fid in self.inflight:
                self.inflight.remove(fid)
                self.dropped.append(fid)
                if not self.inflight:
                    raise DrapeError(409, "dropped", f"frame {fid} was replaced by a newer frame; none left in flight")
            elif d.get("type") == "error" and (fid is None or fid in self.inflight):
                if fid is not None:
                    self.inflight.remove(fid)
                raise DrapeError(422, d.get("error", ""), d.get("detail", ""))


class TcpStream:
    """One TCP stream connection (service/tcp.py: the WebSocket's messages, length-prefixed; one
    frame in flight).  ``send(vertices)`` returns that frame's :class:`PointCloud`."""

    def __init__(self, host: str, port: int, garment=None, num_points: int | None | str = "default",
                 selection: str = "stable", smoothing: float = 0.0, fps: float | None = None,
                 api_key: str | None = None, timeout: float = 60.0, timings: bool = False,
                 layout: str = "float32"):
        self.address = (host, int(port))
        # the options given; "timings": each answer followed by {"type": "timings", ...} (drape bench)
        given = {"fps": fps, "garment": garment, "timings": True if timings else None, "token": api_key or None,
                 "layout": None if layout == "float32" else layout,
                 "num_points": None if num_points == "default" else ("all" if num_points is None else num_points)}
        self.first = {"type": "config", "selection": selection, "smoothing": smoothing,
                      **{k: v for k, v in given.items() if v is not None}}
        self.timeout = timeout
        self.sock = None
        self.config: dict = {}
        self.next_id = 0

    def __enter__(self) -> "TcpStream":
        import socket

        self.sock = socket.create_connection(self.address, timeout=self.timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self.send_message(fm.TCP_TEXT, json.dumps(self.first).encode())
            self.config = self._text()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def send_message(self, kind: int, payload: bytes) -> None:
        """One message as it is (kind :data:`service.formats.TCP_TEXT` or ``TCP_BINARY``)."""
        self.sock.sendall(fm.tcp_header(kind, len(payload)) + payload)

    def _exact(self, n: int) -> bytearray:
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            k = self.sock.recv_into(view[got:])
            if not k:
                raise ConnectionError("the drape TCP stream closed the connection")
            got += k
        return buf

    def recv(self) -> tuple[int, memoryview]:
        """The next message from the server: (kind, payload)."""
        size, kind = fm.TCP_HEADER.unpack(self._exact(fm.TCP_HEADER.size))
        return kind, memoryview(self._exact(size))

    def _text(self) -> dict:
        kind, payload = self.recv()
        if kind != fm.TCP_TEXT:
            raise DrapeError(502, "protocol", "expected a text message from the server")
        d = json.loads(bytes(payload))
        if d.get("type") == "error":
            raise DrapeError(422, d.get("error", ""), d.get("detail", ""))
        return d

    def configure(self, **cfg) -> dict:
        """Change garment / num_points / selection / smoothing / canonical_vertices for later frames."""
        self.send_message(fm.TCP_TEXT, json.dumps({"type": "config", **cfg}).encode())
        self.config = self._text()
        return self.config

    def send(self, vertices: np.ndarray, frame_id: int | None = None) -> PointCloud:
        fid = self.next_id if frame_id is None else frame_id
        self.next_id = fid + 1
        self.send_message(fm.TCP_BINARY, fm.ws_encode_request(fid, np.asarray(vertices, np.float32)))
        while True:
            kind, msg = self.recv()
            if kind == fm.TCP_BINARY:
                rid, p, q, lab, flags = fm.ws_decode_response(msg)
                if rid == fid:
                    return PointCloud(p, q, lab, frame_id=rid, coverage_points=flags >> 8)
                continue
            d = json.loads(bytes(msg))
            if d.get("type") == "error" and d.get("frame_id") in (fid, None):
                raise DrapeError(422, d.get("error", ""), d.get("detail", ""))
