"""Clothe posed bodies: POST /v1/clothe (one frame) and /v1/clothe/batch (several, one batched
inference).  Bodies: JSON (:class:`service.requests.FrameInput` / ``BatchInput``), raw float32
or .npy with the options as query parameters; responses by ``Accept`` or ``?format=``."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from .. import formats as fm
from .. import schemas
from ..errors import bad
from ..inference import FrameOutput, PreparedFrame
from ..requests import BatchInput, FrameInput, FrameOptions, accepted_counts, check_batch, to_source_frame
from ..state import ServiceState, get_state

router = APIRouter(tags=["clothe"])


# ------------------------------------------------------------------------------------ parsing
def frames_from_body(state: ServiceState, ctype: str, body: bytes, query, batch: bool) -> list[PreparedFrame]:
    """A request body (+ query) -> prepared frames; ApiError naming what was expected."""
    eng, s = state.engine, state.settings
    sel = s.default_selection
    if ctype == fm.JSON:
        if query.get("garment") or query.get("num_points") or query.get("selection"):
            raise bad("with a JSON body, put garment, num_points and selection in the body, not the query")
        obj = fm.loads_json(body)
        if not batch:
            return [FrameInput.parse(obj).prepare(eng, sel, rig=state.rig, rig_error=state.rig_error,
                                                  adapters=state.adapters)]
        b = BatchInput.parse(obj)
        return [f.prepare(eng, sel, b, state.rig, state.rig_error, f"frames[{i}]: ", adapters=state.adapters)
                for i, f in enumerate(b.frame_inputs(s.max_batch))]
    opts = FrameOptions.from_query(query, allowed_extra=("format", "token", "template", "previous", "dt"))
    template = query.get("template")  # a body of another template (an adapter's name); else by vertex count
    counts = accepted_counts(state.adapters, template)
    previous, dt = previous_query(query, batch)
    if previous:  # the body holds this frame's vertices, then the frame before's
        arr = fm.decode_raw(body, counts, True) if ctype == fm.OCTET else fm.decode_npy(body, counts, True)
        if len(arr) != 2:
            raise bad(f"with previous=true the body must be 2 bodies (this frame's vertices, then the frame "
                      f"before's), got {len(arr)}")
        return [FrameInput(vertices=arr[0], previous_vertices=arr[1], dt=dt, template=template).prepare(
            eng, sel, opts, adapters=state.adapters)]
    arr = fm.decode_raw(body, counts, batch) if ctype == fm.OCTET else fm.decode_npy(body, counts, batch)
    arrs = list(arr) if batch else [arr]
    if batch:
        check_batch(len(arrs), s.max_batch)
    return [FrameInput(vertices=a, template=template).prepare(eng, sel, opts, adapters=state.adapters,
                                                              where=f"frames[{i}]: " if batch else "")
            for i, a in enumerate(arrs)]


def previous_query(query, batch: bool) -> tuple[bool, float | None]:
    """A binary body's ``?previous=true&dt=S`` -> (previous, dt); ApiError on other values."""
    p, dt = query.get("previous"), query.get("dt")
    if p is not None and p.lower() not in ("true", "false", "1", "0"):
        raise bad(f"previous must be true or false, got {p!r}")
    previous = p is not None and p.lower() in ("true", "1")
    if previous and batch:
        raise bad("previous=true is for POST /v1/clothe; a batch sends previous_vertices per frame in JSON")
    if dt is not None:
        try:
            dt = float(dt)  # its range is the engine's to check (Engine.validate_frame)
        except ValueError:
            raise bad(f"dt must be the seconds since the previous frame, got {dt!r}") from None
        if not previous:
            raise bad("dt goes with previous=true")
    return previous, dt


# ------------------------------------------------------------------------------------ encoding
def _yaw_deg(o: FrameOutput, up: np.ndarray) -> float:
    R = o.frame.rotation
    a = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    b = R @ a
    return float(np.degrees(np.arctan2(np.cross(a, b) @ up, a @ b)))


def _frame_json(o: FrameOutput, up: np.ndarray) -> dict:
    return {"num_points": len(o.points), "merged_points": o.merged, "coverage_points": o.coverage_points,
            "garment": o.garment, "selection": o.selection,
            "points": o.points, "normals": o.normals, "labels": o.labels,
            "frame": {"root": o.frame.root.astype(np.float32), "yaw_deg": round(_yaw_deg(o, up), 4)},
            "timings_ms": o.timings_ms}


def _server_timing(t: dict) -> str:
    return ", ".join(f"{k};dur={v:.2f}" for k, v in t.items())


def encode(state: ServiceState, outs: list[FrameOutput], media: str, batch: bool) -> tuple[bytes | memoryview, dict]:
    """Clothed frames -> (body, headers) in ``media``."""
    up = state.engine.tpl.up.astype(np.float64)
    t = outs[0].timings_ms
    headers = {"Server-Timing": _server_timing(t), "X-Drape-Garment": ",".join(dict.fromkeys(o.garment for o in outs)),
               "X-Drape-Points": ",".join(str(len(o.points)) for o in outs),
               "X-Drape-Coverage-Points": ",".join(str(o.coverage_points) for o in outs)}
    if media == fm.JSON:
        body = {"frames": [_frame_json(o, up) for o in outs], "timings_ms": t} if batch else _frame_json(outs[0], up)
        return fm.dumps_json(body), headers
    if media == fm.OCTET:
        headers["X-Drape-Layout"] = fm.LAYOUT
        headers["X-Drape-Frames"] = str(len(outs))
        if len(outs) == 1:  # the engine's answer buffer as it is (fm.octet_body)
            return fm.octet_body(outs[0].points, outs[0].normals, outs[0].labels), headers
        return b"".join(fm.octet_body(o.points, o.normals, o.labels) for o in outs), headers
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


# ------------------------------------------------------------------------------------ routes
async def _clothe(request: Request, state: ServiceState, batch: bool) -> Response:
    state.require_engine()
    ctype = fm.request_type(request.headers.get("content-type"))
    q = request.query_params
    allowed = (fm.JSON, fm.OCTET, fm.NPY) if batch else fm.RESPONSE_TYPES
    media = fm.negotiate(request.headers.get("accept"), q.get("format"), allowed=allowed)
    body = await request.body()
    async with state.admit():
        def work():
            frames = frames_from_body(state, ctype, body, q, batch)
            outs = to_source_frame(frames, state.engine.run(frames))
            state.metrics.frames.inc(len(outs))
            state.metrics.batch.observe(len(outs))
            return encode(state, outs, media, batch)

        content, headers = await state.run(work)
        state.sync_stable_metric()
    return Response(content, media_type=media, headers=headers)


@router.post("/v1/clothe", summary="Clothe one posed body", responses=schemas.CLOTHE_RESPONSES,
             openapi_extra=schemas.clothe_request_body(batch=False))
async def clothe(request: Request, state: ServiceState = Depends(get_state)):
    return await _clothe(request, state, batch=False)


@router.post("/v1/clothe/batch", summary="Clothe several bodies in one batched inference",
             responses=schemas.BATCH_RESPONSES, openapi_extra=schemas.clothe_request_body(batch=True))
async def clothe_batch(request: Request, state: ServiceState = Depends(get_state)):
    return await _clothe(request, state, batch=True)
