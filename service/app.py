"""The HTTP service: ``create_app(settings)`` builds the FastAPI app.

Lifespan: settings checked, the bundle loaded and verified (``service.bundle``), one session per
graph created on the configured backend, then a warm-up inference per garment (in the background
by default); ``/readyz`` answers 200 only after that, and 503 again once shutdown (draining) begins.

Concurrency: handlers are ``async``; parsing, inference and encoding run in worker threads, at
most ``DRAPE_LANES`` at a time (ONNX Runtime releases the GIL); at most ``DRAPE_MAX_IN_FLIGHT``
requests are admitted at once and the next one gets 503 with ``Retry-After`` immediately (no
unbounded queue).

Errors: every refused request gets a JSON body ``{"error": ..., "detail": ...}`` with a 4xx status
(413 for bodies over ``DRAPE_MAX_BODY_BYTES``, 401 without the bearer token when
``DRAPE_API_KEY`` is set); a 500 would be a bug and carries the request id.

Routes: see docs/SERVICE.md and openapi.yaml (the same document the app serves at /openapi.json).
"""

from __future__ import annotations

import asyncio
import contextvars
import hmac
import json
import logging
import math
import sys
import threading
import time
import uuid
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
import numpy as np
from fastapi import FastAPI, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.websockets import WebSocketDisconnect

from . import formats as fm
from . import schemas
from .inference import ApiError, Engine, FrameInput, FrameOutput, bad, example_record, examples_of, open_bundle
from .metrics import Metrics
from .settings import Settings

API_VERSION = "1.0.0"
log = logging.getLogger("drape.service")
request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="-")
#: paths served without the bearer token (probes, metrics, the API description)
PUBLIC_PATHS = {"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/metrics", "/openapi.json", "/docs",
                "/docs/oauth2-redirect", "/redoc"}
FRAME_FIELDS = {"vertices", "pose", "canonical_vertices", "vtransf", "garment", "num_points", "selection"}


# ------------------------------------------------------------------------------------ logging
class JsonFormatter(logging.Formatter):
    """One JSON object a line: ts, level, logger, msg, request_id and any ``extra={"fields": {...}}``."""

    def format(self, record: logging.LogRecord) -> str:
        d = {"ts": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
             "msg": record.getMessage(), "request_id": request_id_var.get()}
        d.update(getattr(record, "fields", {}) or {})
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def configure_logging(settings: Settings) -> None:
    root = logging.getLogger("drape")
    level = getattr(logging, settings.log_level.upper())
    root.setLevel(level)
    if not any(getattr(h, "_drape", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h._drape = True  # type: ignore[attr-defined]
        root.addHandler(h)
        root.propagate = False
    for h in root.handlers:
        if getattr(h, "_drape", False):
            h.setFormatter(JsonFormatter() if settings.log_format == "json" else
                           logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))


# ------------------------------------------------------------------------------------ state
class ServiceState:
    """Per-app state: settings, engine, metrics, admission counter."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.engine: Engine | None = None
        self.bundle = None
        self.rig = None
        self.rig_error = "the bundle is not loaded"
        self.inflight = 0
        self.limiter: anyio.CapacityLimiter | None = None
        self.draining = False
        self.warmup_s: float | None = None
        self.warmup_error: str | None = None
        self.started = time.time()
        self._stable_seen = 0

    def sync_stable_metric(self) -> None:
        """Count stable subsets computed since the last call (event-loop side, so exact)."""
        if self.engine is not None:
            n = self.engine.stable.computed
            if n > self._stable_seen:
                self.metrics.stable.inc(n - self._stable_seen)
                self._stable_seen = n

    @property
    def ready(self) -> bool:
        return self.engine is not None and self.engine.ready.is_set() and not self.draining

    def not_ready_reason(self) -> str:
        if self.draining:
            return "draining: the server is shutting down"
        if self.engine is None:
            return "loading the bundle"
        if self.warmup_error:
            return f"warm-up failed: {self.warmup_error}"
        return "warming up (first inference per garment)"

    def require_engine(self) -> Engine:
        if self.engine is None:
            raise ApiError(503, "not ready", self.not_ready_reason(), {"Retry-After": str(self.settings.retry_after_s)})
        return self.engine

    @asynccontextmanager
    async def admit(self):
        """Admission control: 503 + Retry-After at once when DRAPE_MAX_IN_FLIGHT are in."""
        self.require_engine()
        if self.inflight >= self.settings.max_in_flight:
            self.metrics.rejected.labels("busy").inc()
            raise ApiError(503, "busy", f"{self.inflight} requests in flight (DRAPE_MAX_IN_FLIGHT="
                           f"{self.settings.max_in_flight}); retry after {self.settings.retry_after_s} s",
                           {"Retry-After": str(self.settings.retry_after_s)})
        self.inflight += 1
        self.metrics.inflight.set(self.inflight)
        try:
            yield
        finally:
            self.inflight -= 1
            self.metrics.inflight.set(self.inflight)

    async def run(self, fn, *args):
        """Run blocking work in a worker thread, at most DRAPE_LANES at a time."""
        ctx = contextvars.copy_context()
        return await anyio.to_thread.run_sync(lambda: ctx.run(fn, *args), limiter=self.limiter)


def _load(state: ServiceState) -> None:
    """Bundle -> backend -> engine (blocking; the lifespan calls it)."""
    from .backends import create_backend
    from .posing import PoseError, Rig

    s = state.settings
    t0 = time.perf_counter()
    bundle = open_bundle(s.bundle)
    backend = create_backend(s.backend, s.intra_op_threads, s.precision)
    m = state.metrics

    def observe(stage, sec):
        m.observe_stage(stage, sec)

    engine = Engine(bundle, backend, s.precision, observe=observe, max_generated=s.max_generated,
                    stable_cache=s.stable_cache)
    for name, sess in engine.sessions.items():
        m.session_load.labels(name).set(sess.load_seconds)
    try:
        state.rig, state.rig_error = Rig(bundle.template), ""
    except PoseError as e:
        state.rig, state.rig_error = None, str(e)
    state.bundle, state.engine = bundle, engine
    log.info("bundle loaded", extra={"fields": {"bundle": str(s.bundle), "name": bundle.name,
                                                "backend": backend.describe(), "seconds": round(time.perf_counter() - t0, 3)}})


def _warm_up(state: ServiceState) -> None:
    try:
        state.warmup_s = state.engine.warm_up()
        state.metrics.ready.set(1)
        log.info("warm-up done", extra={"fields": {"seconds": round(state.warmup_s, 3)}})
    except Exception as e:  # noqa: BLE001 - reported by /readyz
        state.warmup_error = f"{type(e).__name__}: {e}"
        log.exception("warm-up failed")


# ------------------------------------------------------------------------------------ middleware
class ServiceMiddleware:
    """Request id, bearer auth, body-size limit, access log and HTTP metrics (pure ASGI)."""

    def __init__(self, app, state: ServiceState):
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
            from urllib.parse import parse_qs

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
                await _error_response(err)(scope, receive, send_wrapped)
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
                    await _error_response(err)(scope, receive, send_wrapped)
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


def _error_response(e: ApiError) -> JSONResponse:
    return JSONResponse(e.body(), status_code=e.status, headers=e.headers)


# ------------------------------------------------------------------------------------ request parsing
def _num_points_query(v: str | None):
    if v is None:
        return -1
    if v.lower() in ("all", "null", "none"):
        return None
    try:
        return int(v)
    except ValueError:
        raise bad(f"num_points must be an integer or 'all', got {v!r}", error="num_points out of range") from None


def _garment_query(v: str | None):
    if v is None:
        return None
    if v.lstrip().startswith("{"):
        return fm.loads_json(v.encode())
    return v


def _options_from_query(q) -> dict:
    allowed = {"garment", "num_points", "selection", "format", "token"}
    extra = set(q.keys()) - allowed
    if extra:
        raise bad(f"unknown query parameters {sorted(extra)}; expected garment, num_points, selection, format")
    return {"garment": _garment_query(q.get("garment")), "num_points": _num_points_query(q.get("num_points")),
            "selection": q.get("selection")}


def _frame(state: ServiceState, obj, defaults: dict, where: str = "") -> FrameInput:
    """A JSON frame object (plus defaults) -> validated FrameInput."""
    eng = state.engine
    if not isinstance(obj, dict):
        raise bad(f"{where}body must be a JSON object with 'vertices' (or 'pose'), got {type(obj).__name__}")
    extra = set(obj) - FRAME_FIELDS
    if extra:
        raise bad(f"{where}unknown fields {sorted(extra)}; expected {', '.join(sorted(FRAME_FIELDS))}")
    garment = eng.resolve_garment(obj["garment"] if "garment" in obj else defaults.get("garment"))
    n = obj["num_points"] if "num_points" in obj else defaults.get("num_points", -1)
    sel = obj.get("selection") or defaults.get("selection") or state.settings.default_selection
    has_v, has_p = obj.get("vertices") is not None, obj.get("pose") is not None
    if has_v == has_p:
        raise bad(f"{where}send exactly one of 'vertices' ({eng.V}, 3) or 'pose' (Anny rig parameters)")
    vtransf = obj.get("vtransf")
    if has_p:
        from .posing import PoseError

        if state.rig is None:
            raise bad(f"{where}this bundle cannot pose bodies: {state.rig_error}")
        try:
            verts, vt = state.rig.pose(obj["pose"])
        except PoseError as e:
            raise bad(f"{where}{e}") from None
        vtransf = vt if vtransf is None else vtransf
    else:
        verts = obj["vertices"]
    f = FrameInput(verts, garment, obj.get("canonical_vertices"), vtransf, n, sel)
    try:
        return eng.validate_frame(f)
    except ApiError as e:
        if where:
            e.detail = where + e.detail
        raise


def _frames_from_body(state: ServiceState, ctype: str, body: bytes, query, batch: bool) -> list[FrameInput]:
    eng = state.engine
    if ctype == fm.JSON:
        if query.get("garment") or query.get("num_points") or query.get("selection"):
            raise bad("with a JSON body, put garment, num_points and selection in the body, not the query")
        obj = fm.loads_json(body)
        if not batch:
            return [_frame(state, obj, {})]
        if not isinstance(obj, dict) or not isinstance(obj.get("frames"), list):
            raise bad("batch body must be {\"frames\": [{\"vertices\": ...}, ...]} (+ optional garment, num_points, "
                      "selection defaults)")
        extra = set(obj) - {"frames", "garment", "num_points", "selection"}
        if extra:
            raise bad(f"unknown batch fields {sorted(extra)}; expected frames, garment, num_points, selection")
        frames = obj["frames"]
        _check_batch(state, len(frames))
        defaults = {k: obj[k] for k in ("garment", "num_points", "selection") if k in obj}
        return [_frame(state, fr, defaults, f"frames[{i}]: ") for i, fr in enumerate(frames)]
    opts = _options_from_query(query)
    arr = fm.decode_raw(body, eng.V, batch) if ctype == fm.OCTET else fm.decode_npy(body, eng.V, batch)
    arrs = list(arr) if batch else [arr]
    if batch:
        _check_batch(state, len(arrs))
    garment = eng.resolve_garment(opts["garment"])
    sel = opts["selection"] or state.settings.default_selection
    return [eng.validate_frame(FrameInput(a, garment, None, None, opts["num_points"], sel)) for a in arrs]


def _check_batch(state: ServiceState, n: int) -> None:
    if n < 1 or n > state.settings.max_batch:
        raise bad(f"a batch must have 1..{state.settings.max_batch} frames (DRAPE_MAX_BATCH), got {n}",
                  error="batch size out of range")


def _yaw_deg(o: FrameOutput, up: np.ndarray) -> float:
    R = o.frame.rotation
    a = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    b = R @ a
    return float(np.degrees(np.arctan2(np.cross(a, b) @ up, a @ b)))


def _frame_json(o: FrameOutput, up: np.ndarray) -> dict:
    return {"num_points": len(o.points), "merged_points": o.merged, "garment": o.garment, "selection": o.selection,
            "points": o.points, "normals": o.normals, "labels": o.labels,
            "frame": {"root": o.frame.root.astype(np.float32), "yaw_deg": round(_yaw_deg(o, up), 4)},
            "timings_ms": o.timings_ms}


def _server_timing(t: dict) -> str:
    return ", ".join(f"{k};dur={v:.2f}" for k, v in t.items())


def _encode(state: ServiceState, outs: list[FrameOutput], media: str, batch: bool) -> tuple[bytes, dict]:
    up = state.engine.tpl.up.astype(np.float64)
    t = outs[0].timings_ms
    headers = {"Server-Timing": _server_timing(t), "X-Drape-Garment": ",".join(dict.fromkeys(o.garment for o in outs)),
               "X-Drape-Points": ",".join(str(len(o.points)) for o in outs)}
    if media == fm.JSON:
        body = {"frames": [_frame_json(o, up) for o in outs], "timings_ms": t} if batch else _frame_json(outs[0], up)
        return fm.dumps_json(body), headers
    if media == fm.OCTET:
        headers["X-Drape-Layout"] = fm.LAYOUT
        headers["X-Drape-Frames"] = str(len(outs))
        return b"".join(fm.encode_octet(o.points, o.normals, o.labels) for o in outs), headers
    if media == fm.NPY:
        arrs = [fm.packed(o.points, o.normals, o.labels) for o in outs]
        if batch:
            if len({len(a) for a in arrs}) > 1:
                raise bad("an application/x-npy batch response needs the same point count in every frame; set "
                          "num_points or ask for application/octet-stream", error="not acceptable")
            return fm.encode_npy(np.stack(arrs)), headers
        return fm.encode_npy(arrs[0]), headers
    o = outs[0]
    if media == fm.PLY:
        return fm.encode_ply(o.points, o.normals, o.labels, comment=f"drape {o.garment}"), headers
    return fm.encode_glb(o.points, o.normals, o.labels, up_axis=state.engine.tpl.up_axis), headers


# ------------------------------------------------------------------------------------ the app
def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app.  ``settings`` default: from the environment (DRAPE_*); checked at start."""
    settings = settings or Settings()
    configure_logging(settings)
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.check()
        state.limiter = anyio.CapacityLimiter(settings.lanes)
        await anyio.to_thread.run_sync(_load, state)
        if settings.warmup == "blocking":
            await anyio.to_thread.run_sync(_warm_up, state)
        elif settings.warmup == "background":
            threading.Thread(target=_warm_up, args=(state,), name="drape-warmup", daemon=True).start()
        else:
            state.engine.ready.set()
            state.metrics.ready.set(1)
        try:
            yield
        finally:
            state.draining = True
            state.metrics.ready.set(0)
            log.info("shutting down")

    app = FastAPI(title="drape", version=API_VERSION, lifespan=lifespan,
                  summary="Clothed point clouds for posed human bodies (FreeCloth-style hybrid model on ONNX Runtime)",
                  description=schemas.API_DESCRIPTION)
    app.state.drape = state
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["*"], expose_headers=["X-Drape-Points", "X-Drape-Layout", "X-Drape-Frames",
                                                                "X-Drape-Garment", "X-Request-ID", "Server-Timing",
                                                                "Inference-Header-Content-Length"])
    app.add_middleware(ServiceMiddleware, state=state)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, e: ApiError):
        return _error_response(e)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, e: RequestValidationError):
        parts = []
        for err in e.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query", "path"))
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        return JSONResponse({"error": "invalid request", "detail": "; ".join(parts)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, e: StarletteHTTPException):
        from http import HTTPStatus

        phrase = HTTPStatus(e.status_code).phrase.lower() if e.status_code in HTTPStatus._value2member_map_ else "error"
        detail = e.detail if isinstance(e.detail, str) else json.dumps(e.detail)
        if e.status_code == 404:
            detail = f"no route {request.method} {request.url.path}; see /openapi.json"
        elif e.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}"
        return JSONResponse({"error": phrase, "detail": detail}, status_code=e.status_code,
                            headers=getattr(e, "headers", None))

    @app.exception_handler(Exception)
    async def _internal(request: Request, e: Exception):
        log.exception("unhandled error")
        return JSONResponse({"error": "internal error", "detail": f"request id {request_id_var.get()}"}, status_code=500)

    # ---------------------------------------------------------------- ops
    @app.get("/healthz", tags=["ops"], summary="Liveness: the process answers",
             responses=schemas.responses(200, schemas.Health))
    async def healthz():
        return {"status": "alive", "uptime_s": round(time.time() - state.started, 1)}

    @app.get("/readyz", tags=["ops"], summary="Readiness: bundle verified and warm-up inference done; 503 while draining",
             responses=schemas.responses(200, schemas.Ready, 503))
    async def readyz():
        if not state.ready:
            return JSONResponse({"error": "not ready", "detail": state.not_ready_reason()}, status_code=503,
                                headers={"Retry-After": str(settings.retry_after_s)})
        return {"status": "ready", "bundle": state.bundle.name, "warmup_s": round(state.warmup_s or 0.0, 3)}

    @app.get("/metrics", tags=["ops"], summary="Prometheus metrics", responses=schemas.METRICS_RESPONSE)
    async def metrics():
        state.sync_stable_metric()
        body, ctype = state.metrics.render()
        return Response(body, media_type=ctype)

    # ---------------------------------------------------------------- info
    @app.get("/v1/garments", tags=["info"], summary="The bundle's garments", responses=schemas.responses(200, schemas.Garments))
    async def garments():
        eng = state.require_engine()
        out = []
        for i, g in enumerate(state.bundle.garments):
            cut = np.bincount(state.bundle.cut_maps[i], minlength=3)
            out.append({"name": g.name, "index": g.index, "description": g.description, "length": g.length,
                        "flare": g.flare, "tightness": g.tightness, "num_generated": eng.garment(i).num_generated,
                        "merged_points": eng.merged_count(eng.garment(i)),
                        "cut_map": {"unclothed": int(cut[0]), "deformed": int(cut[1]), "generated": int(cut[2])}})
        return {"default": eng.default_garment, "garments": out,
                "code": {"global_dim": int(state.bundle.code_global.shape[1]),
                         "local_dim": int(state.bundle.code_local.shape[2])},
                "mix_rule": schemas.MIX_RULE}

    @app.get("/v1/template", tags=["info"], summary="The body template (JSON), or its canonical mesh as PLY",
             responses=schemas.TEMPLATE_RESPONSES)
    async def template(request: Request, format: str | None = None):
        eng = state.require_engine()
        media = fm.negotiate(request.headers.get("accept"), format, allowed=(fm.JSON, fm.PLY))
        tpl = eng.tpl
        if media == fm.PLY:
            return Response(fm.encode_mesh_ply(tpl.verts, tpl.faces, comment=f"drape template {tpl.template_id}"),
                            media_type=fm.PLY, headers={"Content-Disposition": f'inline; filename="{tpl.template_id}.ply"'})
        return {"id": tpl.template_id, "num_verts": tpl.num_verts, "num_faces": tpl.num_faces,
                "num_points": tpl.num_points, "units": "m", "up_axis": tpl.up_axis, "front_axis": tpl.front_axis,
                "left_axis": "+x" if tpl.front_axis == "-y" and tpl.up_axis == "+z" else None,
                "vertex_order": "the rows of the bundle's template.npz 'verts' (the canonical mesh served as PLY)",
                "has_skinning": tpl.has_skinning, "pose_input": state.rig is not None,
                "pose_input_note": state.rig_error or None,
                "bones": [str(b) for b in tpl.bone_names] if tpl.has_skinning else []}

    @app.get("/v1/model", tags=["info"], summary="Bundle manifest summary and the backend that runs",
             responses=schemas.responses(200, schemas.ModelInfo))
    async def model():
        eng = state.require_engine()
        b = state.bundle
        from .backends import available

        m = b.manifest
        return {"name": b.name, "format_version": b.format_version, "bundle": str(settings.bundle),
                "template": m.get("template"), "garments": b.garment_names, "num_output_points": b.num_output_points,
                "opset": b.opset, "onnxruntime_version_exported": m.get("onnxruntime_version"),
                "training": b.training, "parity": b.parity, "variants": b.variant_info,
                "backend": eng.backend.describe(), "engine": eng.describe(), "backends_available": available(),
                "ready": state.ready, "warmup_s": state.warmup_s, "settings": settings.public(),
                "service_version": API_VERSION}

    @app.get("/v1/examples", tags=["info"], summary="Names of the example bodies shipped in the bundle",
             responses=schemas.responses(200, schemas.Examples))
    async def examples():
        state.require_engine()
        return {"examples": list(examples_of(state.bundle))}

    @app.get("/v1/examples/{name}", tags=["info"], summary="One example body, ready to post to /v1/clothe",
             responses=schemas.EXAMPLE_RESPONSES)
    async def example(name: str, request: Request, format: str | None = None):
        eng = state.require_engine()
        rec = example_record(state.bundle, name)
        if rec is None:
            raise ApiError(404, "unknown example", f"no example {name!r}; examples: "
                           f"{', '.join(examples_of(state.bundle))}")
        media = fm.negotiate(request.headers.get("accept"), format, allowed=(fm.JSON, fm.OCTET, fm.NPY))
        v = rec["vertices"]
        if media == fm.OCTET:
            return Response(np.ascontiguousarray(v, "<f4").tobytes(), media_type=fm.OCTET)
        if media == fm.NPY:
            return Response(fm.encode_npy(v.astype(np.float32)), media_type=fm.NPY)
        rec.setdefault("garment", eng.default_garment)
        return Response(fm.dumps_json(rec), media_type=fm.JSON)

    # ---------------------------------------------------------------- inference
    async def _clothe(request: Request, batch: bool) -> Response:
        state.require_engine()
        ctype = fm.request_type(request.headers.get("content-type"))
        accept = request.headers.get("accept")
        q = request.query_params
        allowed = (fm.JSON, fm.OCTET, fm.NPY) if batch else fm.RESPONSE_TYPES
        media = fm.negotiate(accept, q.get("format"), allowed=allowed)
        body = await request.body()
        async with state.admit():
            def work():
                frames = _frames_from_body(state, ctype, body, q, batch)
                outs = state.engine.run(frames)
                state.metrics.frames.inc(len(outs))
                state.metrics.batch.observe(len(outs))
                return _encode(state, outs, media, batch)

            content, headers = await state.run(work)
            state.sync_stable_metric()
        return Response(content, media_type=media, headers=headers)

    @app.post("/v1/clothe", tags=["clothe"], summary="Clothe one posed body", responses=schemas.CLOTHE_RESPONSES,
              openapi_extra=schemas.clothe_request_body(batch=False))
    async def clothe(request: Request):
        return await _clothe(request, batch=False)

    @app.post("/v1/clothe/batch", tags=["clothe"], summary="Clothe several bodies in one batched inference",
              responses=schemas.BATCH_RESPONSES, openapi_extra=schemas.clothe_request_body(batch=True))
    async def clothe_batch(request: Request):
        return await _clothe(request, batch=True)

    @app.websocket("/v1/stream")
    async def stream(ws: WebSocket):
        await _stream(ws, state)

    from .oip import register_oip

    register_oip(app, state)
    _install_openapi(app)
    return app


# ------------------------------------------------------------------------------------ WebSocket
class _StreamConfig:
    def __init__(self, state: ServiceState, query):
        self.state = state
        self.garment_spec = _garment_query(query.get("garment"))
        self.num_points = _num_points_query(query.get("num_points"))
        self.selection = query.get("selection") or "stable"
        try:
            self.smoothing = float(query.get("smoothing") or 0.0)
        except ValueError:
            raise bad(f"smoothing must be a number in [0, 1), got {query.get('smoothing')!r}") from None
        self.canonical = None
        self.apply({})

    def apply(self, msg: dict) -> None:
        eng = self.state.engine
        allowed = {"type", "garment", "num_points", "selection", "smoothing", "canonical_vertices"}
        extra = set(msg) - allowed
        if extra:
            raise bad(f"unknown config fields {sorted(extra)}; expected {', '.join(sorted(allowed - {'type'}))}")
        spec = msg.get("garment", self.garment_spec)
        garment = eng.resolve_garment(spec)
        n = msg.get("num_points", self.num_points)
        n = eng.check_num_points(n, garment)
        sel = msg.get("selection", self.selection)
        if sel not in ("stable", "fps"):
            raise bad(f"selection must be stable or fps, got {sel!r}")
        sm = msg.get("smoothing", self.smoothing)
        if isinstance(sm, bool) or not isinstance(sm, (int, float)) or not (0.0 <= sm < 1.0) or not math.isfinite(sm):
            raise bad(f"smoothing must be a number in [0, 1) (weight of the previous frame's generated points), got {sm!r}")
        if sm > 0 and sel != "stable":
            raise bad("smoothing needs selection 'stable' (same index = same point across frames)")
        cano = self.canonical
        if "canonical_vertices" in msg:
            from .inference import as_array

            cano = None if msg["canonical_vertices"] is None else as_array(msg["canonical_vertices"], (eng.V, 3),
                                                                             "canonical_vertices")
        self.garment_spec, self.garment, self.num_points, self.selection = spec, garment, n, sel
        self.smoothing, self.canonical = float(sm), cano
        self.prev = None
        self.version = getattr(self, "version", 0) + 1

    def describe(self) -> dict:
        return {"type": "config", "ok": True, "garment": self.garment.label, "num_points": self.num_points,
                "selection": self.selection, "smoothing": self.smoothing,
                "custom_body": self.canonical is not None, "vertices": self.state.engine.V}


async def _stream(ws: WebSocket, state: ServiceState) -> None:
    await ws.accept()
    if state.engine is None:
        await ws.send_text(json.dumps({"type": "error", "frame_id": None, "error": "not ready",
                                       "detail": state.not_ready_reason()}))
        await ws.close(1013)
        return
    state.metrics.streams.inc()
    eng = state.engine
    pending: dict = {"msg": None}
    wake = asyncio.Event()
    closed = asyncio.Event()

    async def send_json(d):
        await ws.send_text(json.dumps(d))

    try:
        cfg = _StreamConfig(state, ws.query_params)
    except ApiError as e:
        await send_json({"type": "error", "frame_id": None, **e.body()})
        await ws.close(1008)
        state.metrics.streams.dec()
        return
    await send_json(cfg.describe())

    def infer(fid: int, msg: bytes, snap: dict):
        _, verts = fm.ws_decode_request(msg, eng.V)
        f = eng.validate_frame(FrameInput(verts, snap["garment"], snap["canonical"], None, snap["num_points"],
                                          snap["selection"]))
        o = eng.run([f])[0]
        pts, nml = o.points, o.normals
        a, prev = snap["smoothing"], snap["prev"]
        if a > 0 and prev is not None and prev[0].shape == pts.shape:
            g = o.labels == 2
            pts = pts.copy()
            nml = nml.copy()
            pts[g] = a * prev[0][g] + (1 - a) * pts[g]
            nn = a * prev[1][g] + (1 - a) * nml[g]
            nml[g] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
        state.metrics.frames.inc()
        return fm.ws_encode_response(fid, pts, nml, o.labels, snap["selection"] == "stable"), (pts, nml)

    async def worker():
        while True:
            await wake.wait()
            wake.clear()
            msg, pending["msg"] = pending["msg"], None
            if msg is None:
                if closed.is_set():
                    return
                continue
            fid = int.from_bytes(msg[4:8], "little") if len(msg) >= 8 else 0
            snap = {"garment": cfg.garment, "canonical": cfg.canonical, "num_points": cfg.num_points,
                    "selection": cfg.selection, "smoothing": cfg.smoothing, "prev": cfg.prev, "version": cfg.version}
            try:
                async with state.admit():
                    out, last = await state.run(infer, fid, msg, snap)
                if snap["smoothing"] > 0 and cfg.version == snap["version"]:
                    cfg.prev = last
                await ws.send_bytes(out)
            except ApiError as e:
                await send_json({"type": "error", "frame_id": fid, **e.body()})
            except (WebSocketDisconnect, RuntimeError):
                return
            except Exception as e:  # noqa: BLE001 - report, keep the connection
                log.exception("stream frame failed")
                await send_json({"type": "error", "frame_id": fid, "error": "internal error",
                                 "detail": f"{type(e).__name__}; request id {request_id_var.get()}"})

    task = asyncio.create_task(worker())
    try:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            if msg.get("bytes") is not None:
                data = msg["bytes"]
                if len(data) > state.settings.max_body_bytes:
                    await send_json({"type": "error", "frame_id": None, "error": "frame too large",
                                     "detail": f"frames are limited to {state.settings.max_body_bytes} bytes"})
                    continue
                if pending["msg"] is not None:  # latest frame wins
                    old = pending["msg"]
                    state.metrics.dropped.inc()
                    await send_json({"type": "dropped", "frame_id": int.from_bytes(old[4:8], "little")
                                     if len(old) >= 8 else None, "detail": "replaced by a newer frame"})
                pending["msg"] = data
                wake.set()
            elif msg.get("text") is not None:
                try:
                    obj = json.loads(msg["text"])
                    if not isinstance(obj, dict) or obj.get("type") != "config":
                        raise bad("text messages must be {\"type\": \"config\", ...}")
                    cfg.apply(obj)
                    await send_json(cfg.describe())
                except json.JSONDecodeError as e:
                    await send_json({"type": "error", "frame_id": None, "error": "invalid request",
                                     "detail": f"text message is not JSON: {e}"})
                except ApiError as e:
                    await send_json({"type": "error", "frame_id": None, **e.body()})
    except WebSocketDisconnect:
        pass
    finally:
        closed.set()
        wake.set()
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception):  # noqa: BLE001
            pass
        state.metrics.streams.dec()


# ------------------------------------------------------------------------------------ OpenAPI
def _install_openapi(app: FastAPI) -> None:
    """The served OpenAPI document: FastAPI's, plus the schemas of the hand-parsed bodies."""

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, summary=app.summary, description=app.description,
                          routes=app.routes, tags=schemas.TAGS)
        schemas.complete(doc)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi


def openapi_document() -> dict:
    """The OpenAPI document (bundle-independent; no lifespan needed)."""
    return create_app(Settings(_env_file=None)).openapi()


def write_openapi(path: str | Path) -> Path:
    """Write openapi.yaml (what the app serves)."""
    import yaml

    path = Path(path)
    path.write_text(yaml.safe_dump(openapi_document(), sort_keys=False, allow_unicode=True, width=110))
    return path
