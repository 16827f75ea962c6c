"""Probes and metrics: /healthz, /readyz, /metrics."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response

from .. import schemas
from ..state import ServiceState, get_state

router = APIRouter(tags=["ops"])


@router.get("/healthz", summary="Liveness: the process answers", responses=schemas.responses(200, schemas.Health))
async def healthz(state: ServiceState = Depends(get_state)):
    return {"status": "alive", "uptime_s": round(time.time() - state.started, 1)}


@router.get("/readyz", summary="Readiness: bundle verified and warm-up inference done; 503 while draining",
            responses=schemas.responses(200, schemas.Ready, 503))
async def readyz(state: ServiceState = Depends(get_state)):
    if not state.ready:
        return JSONResponse({"error": "not ready", "detail": state.not_ready_reason()}, status_code=503,
                            headers={"Retry-After": str(state.settings.retry_after_s)})
    return {"status": "ready", "bundle": state.bundle.name, "warmup_s": round(state.warmup_s or 0.0, 3)}


@router.get("/metrics", summary="Prometheus metrics", responses=schemas.METRICS_RESPONSE)
async def metrics(state: ServiceState = Depends(get_state)):
    state.sync_stable_metric()
    body, ctype = state.metrics.render()
    return Response(body, media_type=ctype)
