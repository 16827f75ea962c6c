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

#: paths served without the bearer token (probes, metrics, the API description)
PUBLIC_PATHS = {"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/metrics", "/openapi.json", "/docs",
                "/docs/oauth2-redirect", "/redoc"}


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
        if key is None or scope["path"] in PUBLIC_PATHS or scope.get("method") == "OPTIONS":  # CORS preflight
            return True
        headers = dict(scope.get("headers") or [])
        auth = headers.get(b"authorization", b"").decode("latin-1")
        token = auth[7:].strip() if auth[:7].lower() == "bearer " else ""
        if not token and scope["type"] == "websocket":
            token = (parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token") or [""])[0]
        return hmac.compare_digest(token.encode(), key.get_secret_value().encode())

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
                    raise ApiError(413, "request too large", f"bodies are limited to {limit} bytes "
                                   f"(DRAPE_MAX_BODY_BYTES); this one is larger")
            return msg

        try:
            if not self._authorised(scope):
                st.metrics.rejected.labels("unauthorized").inc()
                err = ApiError(401, "unauthorized", "this service needs 'Authorization: Bearer <API key>'",
                               {"WWW-Authenticate": "Bearer"})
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
                    err = ApiError(413, "request too large", f"bodies are limited to {limit} bytes "
                                   f"(DRAPE_MAX_BODY_BYTES), Content-Length is {n}")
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
