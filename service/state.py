"""Per-app state and the dependencies that hand it to the routes.

:class:`ServiceState` holds the settings, the :class:`service.inference.Engine`, the metrics and
the admission counter; :func:`load` and :func:`warm_up` fill it (the lifespan calls them in a
worker thread).  Routes reach it through ``Depends(get_state)`` (HTTP) or :func:`ws_state`
(WebSocket), never through a closure.
"""

from __future__ import annotations

import contextvars
import logging
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
from fastapi import Request, WebSocket

from drape.adapter import AdapterSet, load_adapters

from .errors import ApiError
from .bundle import Bundle
from .inference import Engine
from .metrics import Metrics
from .settings import Settings

log = logging.getLogger("drape.service")


class ServiceState:
    """Per-app state: settings, engine, metrics, admission counter."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.engine: Engine | None = None
        self.bundle = None
        self.rig = None
        self.rig_error = "the bundle is not loaded"
        self.adapters = AdapterSet()
        self.inflight = 0
        self._admission = threading.Lock()  # the TCP stream's threads admit beside the event loop
        self.limiter: anyio.CapacityLimiter | None = None
        #: the process's inference lanes (DRAPE_LANES), held around every inference: the HTTP routes
        #: reach it through :meth:`run` (whose thread limiter is the same size, so it never waits there),
        #: the TCP stream's connection threads directly (service/tcp.py)
        self.lanes = threading.BoundedSemaphore(settings.lanes)
        self.tcp = None  # the TCP stream's server (service/tcp.py), when DRAPE_TCP_PORT is set
        self.draining = False
        self.warmup_s: float | None = None
        self.warmup_error: str | None = None
        #: how the graphs of one inference run and why (choose_concurrency; DRAPE_CONCURRENT on / off: the setting)
        self.concurrency: dict = {"setting": settings.concurrent}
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

    def try_admit(self) -> None:
        """Take one admission slot (thread-safe), or ApiError 503 busy when DRAPE_MAX_IN_FLIGHT are in;
        :meth:`release` gives it back."""
        self.require_engine()
        with self._admission:
            if self.inflight >= self.settings.max_in_flight:
                self.metrics.rejected.labels("busy").inc()
                raise ApiError(503, "busy", f"{self.inflight} requests in flight (DRAPE_MAX_IN_FLIGHT="
                               f"{self.settings.max_in_flight}); retry after {self.settings.retry_after_s} s",
                               {"Retry-After": str(self.settings.retry_after_s)})
            self.inflight += 1
            self.metrics.inflight.set(self.inflight)

    def release(self) -> None:
        with self._admission:
            self.inflight -= 1
            self.metrics.inflight.set(self.inflight)

    @asynccontextmanager
    async def admit(self):
        """Admission control: 503 + Retry-After at once when DRAPE_MAX_IN_FLIGHT are in."""
        self.try_admit()
        try:
            yield
        finally:
            self.release()

    async def run(self, fn, *args):
        """Run blocking work in a worker thread, at most DRAPE_LANES at a time."""
        ctx = contextvars.copy_context()

        def laned():
            with self.lanes:
                return ctx.run(fn, *args)
        return await anyio.to_thread.run_sync(laned, limiter=self.limiter)


def load(state: ServiceState) -> None:
    """Bundle -> backend -> engine (blocking; the lifespan calls it)."""
    from threadpoolctl import threadpool_limits

    from .posing import PoseError, Rig

    s = state.settings
    t0 = time.perf_counter()
    threadpool_limits(s.numpy_threads, user_api="blas")  # process-wide from here on
    bundle = Bundle.load(s.bundle)
    engine = build_engine(state, bundle, s.concurrent_graphs)
    backend = engine.backend
    try:
        state.rig, state.rig_error = Rig(bundle.template), ""
    except PoseError as e:
        state.rig, state.rig_error = None, str(e)
    state.adapters = load_adapter_set(s, bundle)
    state.bundle, state.engine = bundle, engine
    log.info("bundle loaded", extra={"fields": {"bundle": str(s.bundle), "name": bundle.name,
                                                "backend": backend.describe(), "seconds": round(time.perf_counter() - t0, 3)}})


def build_engine(state: ServiceState, bundle, concurrent: bool) -> Engine:
    """The engine of ``state``'s settings on ``bundle``: its graphs side by side (``concurrent``, each
    on half the lane's threads) or one after the other (each on all of them)."""
    from .backends import create_backend

    s = state.settings
    backend = create_backend(s.backend, s.threads_per_graph(concurrent), s.precision)
    m = state.metrics

    def observe(stage, sec):
        m.observe_stage(stage, sec)

    engine = Engine(bundle, backend, backend.precision, observe=observe, max_generated=s.max_generated,
                    stable_cache=s.stable_cache, coverage=s.coverage, concurrent=concurrent,
                    fixed_points=s.fixed_points, kept_reach=s.coverage_reach, vertex_decode=s.vertex_rule)
    for name, sess in engine.sessions.items():
        m.session_load.labels(name).set(sess.load_seconds)
    return engine


#: DRAPE_CONCURRENT=auto keeps the graphs side by side without a trial while the measured balance of
#: the two threads (Engine.lane_balance) is at least this: side by side pays while the graphs'
#: speed-up on two threads stays under 1 + balance, and it is 1.3-1.7 here per graph (docs/PERFORMANCE.md)
BALANCED_LANES = 0.7
#: ... below it, one after the other is timed too, and kept only when faster by this share (noise)
SEQUENTIAL_MARGIN = 0.05
#: frames timed per mode for the choice
CHOICE_FRAMES = 8


def choose_concurrency(state: ServiceState, frames: int = CHOICE_FRAMES) -> dict:
    """DRAPE_CONCURRENT=auto, after the side-by-side engine's warm-up: keep it while its two threads
    are balanced (:data:`BALANCED_LANES`); otherwise (one graph does most of the work: the paper
    preset's generator, 0.78-0.88x side by side in drape bench) time ``frames`` frames of an engine running
    its graphs one after the other on all the threads, warmed up like the first, and serve with it
    when it is faster by :data:`SEQUENTIAL_MARGIN`.  Both give the same answers (tests/
    test_service_concurrent.py), so a request served meanwhile by the first is the same.  A trial that
    fails leaves the first engine serving and says why (``trial_error``).  Returns the record
    ``/v1/model`` shows (``concurrency``), also kept on ``state.concurrency``."""
    e = state.engine
    conc_ms = e.time_frames(frames)
    bal = e.lane_balance()
    rec = {"setting": "auto", "lane_balance": None if bal is None else round(bal, 3),
           "balanced_at": BALANCED_LANES, "concurrent_ms": round(conc_ms, 2), "chosen": "concurrent"}
    if bal is not None and bal < BALANCED_LANES:
        try:
            seq = build_engine(state, state.bundle, concurrent=False)
            seq.warm_up()
            seq_ms = seq.time_frames(frames)
        except Exception as err:  # noqa: BLE001 - the engine that warmed up serves on
            rec["trial_error"] = f"{type(err).__name__}: {err}"
            log.exception("concurrency trial failed; the graphs stay side by side")
        else:
            rec["sequential_ms"] = round(seq_ms, 2)
            if seq_ms < conc_ms * (1 - SEQUENTIAL_MARGIN):
                rec["chosen"] = "sequential"
                # a request running on the first engine finishes there; then its pool threads end
                state._stable_seen = seq.stable.computed
                state.engine = seq
                e.retire()
    state.concurrency = rec
    log.info("concurrency chosen", extra={"fields": rec})
    return rec


def load_adapter_set(s: Settings, bundle) -> AdapterSet:
    """The adapters of DRAPE_ADAPTERS, else of the bundle's ``adapters/`` folder (none: an empty set);
    each verified (sha256, made for this bundle's template) -- a bad one stops the start."""
    tpl = bundle.template
    folder = s.adapters if s.adapters is not None else Path(bundle.path) / "adapters"
    found = {}
    if s.adapters is not None or (Path(folder) / "adapters.json").is_file():
        found = load_adapters(folder, tpl.template_id, tpl.faces)
        log.info("adapters loaded", extra={"fields": {"folder": str(folder), "adapters": sorted(found)}})
    return AdapterSet(found, tpl.template_id, tpl.num_verts)


def warm_up(state: ServiceState) -> None:
    """The warm-up inference; failures are kept for /readyz, not raised."""
    try:
        t0 = time.perf_counter()
        state.engine.warm_up()
        s = state.settings
        if s.concurrent == "auto" and state.engine.concurrent:
            choose_concurrency(state)
        state.warmup_s = time.perf_counter() - t0
        state.metrics.ready.set(1)
        log.info("warm-up done", extra={"fields": {"seconds": round(state.warmup_s, 3)}})
    except Exception as e:  # noqa: BLE001 - reported by /readyz
        state.warmup_error = f"{type(e).__name__}: {e}"
        log.exception("warm-up failed")


async def get_state(request: Request) -> ServiceState:
    """Dependency: the app's :class:`ServiceState`.  ``async``: FastAPI runs a plain ``def``
    dependency in its thread pool, one more thread hop per request (0.06-0.24 ms a frame here)."""
    return request.app.state.drape


async def ws_state(ws: WebSocket) -> ServiceState:
    """Dependency for WebSocket routes: the app's :class:`ServiceState` (``async``, as get_state)."""
    return ws.app.state.drape
