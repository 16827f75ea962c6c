"""The ASGI middleware every request passes: request id, bearer auth, body-size limit, access
log and HTTP metrics."""

from __future__ import annotations

import hmac
import logging
import time
import uuid
from urllib.parse import parse_qs

from .errors import ApiError, error_response
from .logs import request_id_var

log = logging.getLogger("drape.service")

#: paths served without the bearer token: the health probes, and the browser viewer's page and
#: static files (no data in them; the page sends the key on its own API calls, docs/SERVICE.md)
PUBLIC_PATHS = {"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/viewer", "/viewer/"}
PUBLIC_PREFIXES = ("/viewer/static/",)
#: WebSocket subprotocols: browsers cannot set Authorization on a WebSocket, so the key may come
#: as the offered subprotocol ``drape.bearer.<base64url(key)>`` next to ``drape.v1`` (the one the
#: server selects); ``?token=`` works too
WS_PROTOCOL = "drape.v1"
WS_BEARER_PREFIX = "drape.bearer."
#: an oversized body is read and dropped up to this many bytes before the 413 is sent (so that
#: HTTP clients, which send the whole body before reading, see the 413 rather than a reset)
DRAIN_MAX_BYTES = 256 * 1024 * 1024
DRAIN_MAX_S = 30.0


def is_public(path: str) -> bool:
    return path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)


def ws_subprotocol_token(scope) -> str:
    """The key a browser passed as a ``drape.bearer.<base64url>`` WebSocket subprotocol ('' if none)."""
    import base64
    import binascii

    for p in scope.get("subprotocols") or []:
        if p.startswith(WS_BEARER_PREFIX):
            raw = p[len(WS_BEARER_PREFIX):]
            try:
                return base64.urlsafe_b64decode(raw + "=" * (-len(raw) % 4)).decode("utf-8")
            except (binascii.Error, ValueError):
                return ""
    return ""


async def drain(receive, already: int = 0) -> bool:
    """Read and drop the rest of a request body (bounded); True if it ended within the bounds."""
    import anyio

    n = already
    with anyio.move_on_after(DRAIN_MAX_S):
        while n <= DRAIN_MAX_BYTES:
            msg = await receive()
            if msg["type"] != "http.request":
                return False
            n += len(msg.get("body", b""))
            if not msg.get("more_body", False):
                return True
    return False


class ServiceMiddleware:
    """Request id, bearer auth, body-size limit, access log and HTTP metrics (pure ASGI).

    Args:
        app: the wrapped ASGI app.
        state: the :class:`service.state.ServiceState` (settings and metrics).
    """

    def __init__(self, app, state):
        self.app = app
        self.state = state

    def _authorised(self, scope) -> bool:
        key = self.state.settings.api_key
        if key is None or is_public(scope["path"]) or scope.get("method") == "OPTIONS":  # CORS preflight
            return True
        headers = dict(scope.get("headers") or [])
        auth = headers.get(b"authorization", b"").decode("latin-1")
        token = auth[7:].strip() if auth[:7].lower() == "bearer " else ""
        if not token and scope["type"] == "websocket":
            token = ws_subprotocol_token(scope) or (
                parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token") or [""])[0]
        # constant time in the key's content (hmac.compare_digest), whatever the token sent
        return hmac.compare_digest(token.encode("utf-8", "surrogateescape"), key.get_secret_value().encode("utf-8"))

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        rid = headers.get(b"x-request-id", b"").decode("latin-1")[:64]
        if not rid or not all(c.isalnum() or c in "-_." for c in rid):
            rid = uuid.uuid4().hex[:16]
        token = request_id_var.set(rid)
        try:
            if scope["type"] == "websocket":
                if not self._authorised(scope):
                    self.state.metrics.rejected.labels("unauthorized").inc()
                    await send({"type": "websocket.close", "code": 1008, "reason": "missing or wrong bearer token"})
                    return
                return await self.app(scope, receive, send)
            await self._http(scope, receive, send, rid, headers)
        finally:
            request_id_var.reset(token)

    async def _http(self, scope, receive, send, rid, headers):
        def receive_capped(cap):
            got = {"n": 0}

            async def rcv():
                if got["n"] > cap:
                    return {"type": "http.disconnect"}
                msg = await receive()
                got["n"] += len(msg.get("body", b""))
                return msg
            return rcv

        t0 = time.perf_counter()
        st = self.state
        status = {"code": 500, "bytes": 0}
        limit = st.settings.max_body_bytes

        async def send_wrapped(msg):
            if msg["type"] == "http.response.start":
                status["code"] = msg["status"]
                msg.setdefault("headers", [])
                msg["headers"] = list(msg["headers"]) + [(b"x-request-id", rid.encode())]
            elif msg["type"] == "http.response.body":
                status["bytes"] += len(msg.get("body", b""))
            await send(msg)

        received = {"n": 0}

        async def receive_limited():
            msg = await receive()
            if msg["type"] == "http.request":
                received["n"] += len(msg.get("body", b""))
                if received["n"] > limit:
                    st.metrics.rejected.labels("too_large").inc()
                    headers = {} if not msg.get("more_body") or await drain(receive, received["n"]) else \
                        {"Connection": "close"}
                    raise ApiError(413, "request too large", f"bodies are limited to {limit} bytes "
                                   f"(DRAPE_MAX_BODY_BYTES); this one is larger", headers)
            return msg

        try:
            if not self._authorised(scope):
                st.metrics.rejected.labels("unauthorized").inc()
                hdrs = {"WWW-Authenticate": "Bearer"}
                if scope.get("method") in ("POST", "PUT", "PATCH"):  # let the client finish sending, then read the 401
                    if not await drain(receive_capped(limit)):
                        hdrs["Connection"] = "close"
                err = ApiError(401, "unauthorized", "this service needs 'Authorization: Bearer <API key>'", hdrs)
                await error_response(err)(scope, receive, send_wrapped)
                return
            cl = headers.get(b"content-length")
            if cl is not None:
                try:
                    n = int(cl)
                except ValueError:
                    n = -1
                if n > limit:
                    st.metrics.rejected.labels("too_large").inc()
                    # refused before anything is parsed; the body is read and dropped (up to
                    # DRAIN_MAX_BYTES) so that the client, still sending, gets to read the 413
                    drained = n <= DRAIN_MAX_BYTES and await drain(receive)
                    err = ApiError(413, "request too large", f"bodies are limited to {limit} bytes "
                                   f"(DRAPE_MAX_BODY_BYTES), Content-Length is {n}",
                                   {} if drained else {"Connection": "close"})
                    await error_response(err)(scope, receive, send_wrapped)
                    return
            await self.app(scope, receive_limited, send_wrapped)
        finally:
            dt = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            method = scope.get("method", "GET")
            st.metrics.requests.labels(route, method, str(status["code"])).inc()
            st.metrics.latency.labels(route, method).observe(dt)
            if scope["path"] not in ("/healthz", "/metrics", "/readyz") or status["code"] >= 400:
                log.info("request", extra={"fields": {"method": method, "path": scope["path"], "route": route,
                                                      "status": status["code"], "ms": round(dt * 1e3, 2),
                                                      "bytes_in": received["n"], "bytes_out": status["bytes"]}})
