"""The HTTP service: ``create_app(settings)`` assembles the FastAPI app from its parts.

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

Where things are (docs/ARCHITECTURE.md):

============================ ===========================================================
``service.routers.ops``      /healthz, /readyz, /metrics
``service.routers.info``     /v1/garments, /v1/template, /v1/model, /v1/examples
``service.routers.templates`` /v1/templates (the bundle's template and its adapters)
``service.routers.clothe``   /v1/clothe, /v1/clothe/batch (parsing and response encoders)
``service.routers.stream``   the WebSocket /v1/stream
``service.routers.oip``      /v2 (Open Inference Protocol)
``service.requests``         ``FrameInput``: the one request model of every transport
``service.state``            ``ServiceState`` (engine, metrics, admission), its dependencies
``service.middleware``       request id, auth, body limit, access log, HTTP metrics
``service.errors``           ``ApiError`` and the JSON error handlers
``service.logs``             JSON logging with the request id
============================ ===========================================================

Routes: see docs/SERVICE.md and openapi.yaml (the same document the app serves at /openapi.json).
"""

from __future__ import annotations

import importlib.util
import logging
import threading
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi

from . import API_VERSION, schemas
from .errors import install_error_handlers
from .logs import configure_logging
from .middleware import ServiceMiddleware
from .routers import clothe, info, oip, ops, stream, templates
from .settings import Settings
from .state import ServiceState, load, warm_up

__all__ = ["API_VERSION", "create_app", "openapi_document", "write_openapi"]
log = logging.getLogger("drape.service")
EXPOSE_HEADERS = ["X-Drape-Points", "X-Drape-Coverage-Points", "X-Drape-Layout", "X-Drape-Frames", "X-Drape-Garment", "X-Request-ID",
                  "Server-Timing", "Inference-Header-Content-Length"]


def _routers() -> list:
    """The routers in document order (plus the viewer's, when that module is there)."""
    routers = [ops.router, info.router, templates.router, clothe.router, stream.router]
    if importlib.util.find_spec("service.viewer") is not None:  # the browser viewer, when installed
        from . import viewer

        routers.append(viewer.router)
    return routers + [oip.router]


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app.  ``settings`` default: from the environment (DRAPE_*); checked at start."""
    settings = settings or Settings()
    configure_logging(settings)
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.check()
        state.limiter = anyio.CapacityLimiter(settings.lanes)
        await anyio.to_thread.run_sync(load, state)
        if settings.warmup == "blocking":
            await anyio.to_thread.run_sync(warm_up, state)
        elif settings.warmup == "background":
            threading.Thread(target=warm_up, args=(state,), name="drape-warmup", daemon=True).start()
        else:
            state.engine.ready.set()
            state.metrics.ready.set(1)
        if settings.tcp_port is not None:  # the stream over plain TCP, beside the HTTP routes (service/tcp.py)
            from .tcp import TcpStreamServer

            state.tcp = TcpStreamServer(state, settings.tcp_host, settings.tcp_port).start()
        try:
            yield
        finally:
            state.draining = True
            state.metrics.ready.set(0)
            log.info("shutting down")
            if state.tcp is not None:
                state.tcp.stop()

    app = FastAPI(title="drape", version=API_VERSION, lifespan=lifespan,
                  summary="Clothed point clouds for posed human bodies (FreeCloth-style hybrid model on ONNX Runtime)",
                  description=schemas.API_DESCRIPTION)
    app.state.drape = state
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["*"], expose_headers=EXPOSE_HEADERS)
    app.add_middleware(ServiceMiddleware, state=state)
    install_error_handlers(app)
    for r in _routers():
        app.include_router(r)
    _install_openapi(app)
    return app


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
