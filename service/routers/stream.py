"""The WebSocket /v1/stream: binary frames in, clothed frames out, latest frame wins.

Protocol (docs/SERVICE.md): the connection's query (``garment``, ``num_points``, ``selection``,
``smoothing``) and later ``{"type": "config", ...}`` text messages are
:class:`service.requests.StreamConfig`; each binary message is one frame (``fm.ws_decode_request``),
answered by ``fm.ws_encode_response`` or a JSON ``{"type": "error" | "dropped", "frame_id": ...}``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math

import numpy as np
from fastapi import APIRouter, Depends, WebSocket
from starlette.websockets import WebSocketDisconnect

from .. import formats as fm
from ..errors import ApiError, bad
from ..inference import PreparedFrame, as_array
from ..logs import request_id_var
from ..middleware import WS_PROTOCOL
from ..requests import StreamConfig, check_single
from ..state import ServiceState, ws_state

log = logging.getLogger("drape.service")
router = APIRouter()


class StreamSettings:
    """A connection's current options (applied on the event loop, snapshotted per frame)."""

    def __init__(self, state: ServiceState, query):
        self.state = state
        check_single(query)
        q = {k: query.get(k) for k in ("garment", "num_points", "selection", "smoothing", "fps", "template", "layout")
             if query.get(k) is not None}
        start = StreamConfig.parse(q, text=True)
        self.garment_spec = start.garment
        self.num_points = start.num_points
        self.selection = start.selection or state.settings.default_selection
        self.smoothing = start.smoothing if "smoothing" in start.model_fields_set else 0.0
        self.fps = start.fps
        self.layout = start.layout
        #: (frame id, vertices in the bundle's template) of the last answered frames, oldest first: a
        #: motion bundle's previous body (the last one, or the one ``model.motion_lag`` back)
        self.bodies: tuple = ()
        self.canonical = None
        self.template, self.adapter = start.template, None
        self.version = 0
        self.apply(StreamConfig())

    def apply(self, cfg: StreamConfig) -> None:
        """Apply a validated config message (fields it does not set keep their values)."""
        eng = self.state.engine
        given = cfg.model_fields_set
        spec = cfg.garment if "garment" in given else self.garment_spec
        garment = eng.resolve_garment(spec)
        n = eng.check_num_points(cfg.num_points if "num_points" in given else self.num_points, garment)
        sel = (cfg.selection or self.state.settings.default_selection) if "selection" in given else self.selection
        sm = cfg.smoothing if "smoothing" in given else self.smoothing
        fps = cfg.fps if "fps" in given else self.fps
        layout = cfg.layout if "layout" in given else self.layout
        if sm > 0 and sel != "stable":
            raise bad("smoothing needs selection 'stable' (same index = same point across frames)")
        tname = cfg.template if "template" in given else self.template
        try:  # frames of another template: all of them (template named), else each matched by its count
            ad = self.state.adapters.resolve(tname, -1) if tname is not None else None
        except ValueError as e:
            raise bad(str(e), error="unknown template") from None
        cano = self.canonical if tname == self.template else None
        if "canonical_vertices" in given:
            Vs = ad.num_verts if ad is not None else eng.V
            cano = None if cfg.canonical_vertices is None else as_array(cfg.canonical_vertices, (Vs, 3),
                                                                         "canonical_vertices")
            cano = ad.to_anny(cano) if ad is not None and cano is not None else cano
        self.garment_spec, self.garment, self.num_points, self.selection = spec, garment, n, sel
        self.smoothing, self.canonical, self.template, self.adapter = float(sm), cano, tname, ad
        self.fps = float(fps)
        self.layout = layout
        self.prev = None
        self.bodies = ()
        self.version += 1

    def remember(self, body: tuple) -> None:
        """Keep an answered frame's (frame id, vertices) for the frames after it: as many as
        :func:`previous_body` can still pick (two lags back at the connection's fps; just the last
        one for a bundle that reads the frame before).  A frame id at or below a kept one (the client
        counting again) drops those."""
        keep = history_length(self.state.engine.motion_lag, self.fps)
        self.bodies = tuple(b for b in self.bodies if b[0] < body[0])[-(keep - 1):] + (body,) if keep > 1 else (body,)

    def describe(self) -> dict:
        return {"type": "config", "ok": True, "garment": self.garment.label, "num_points": self.num_points,
                "selection": self.selection, "smoothing": self.smoothing, "fps": self.fps, "layout": self.layout,
                "motion": bool(self.state.engine.motion),
                "custom_body": self.canonical is not None, "template": self.template,
                "vertices": self.adapter.num_verts if self.adapter is not None else self.state.engine.V}

    def snapshot(self) -> dict:
        return {"garment": self.garment, "canonical": self.canonical, "num_points": self.num_points,
                "selection": self.selection, "smoothing": self.smoothing, "prev": self.prev, "version": self.version,
                "adapter": self.adapter, "template": self.template, "fps": self.fps, "bodies": self.bodies,
                "layout": self.layout}


#: the most bodies a stream keeps for a motion bundle's previous frame
MAX_HISTORY = 64


def history_length(lag: float, fps: float) -> int:
    """Bodies a stream keeps: 1 for a bundle that reads the frame before (``lag`` 0), else enough
    for two lags at ``fps`` (at most :data:`MAX_HISTORY`)."""
    if lag <= 0 or not fps:
        return 1
    return int(min(MAX_HISTORY, math.ceil(2 * lag * fps) + 1))


def previous_body(snap: dict, fid: int, verts: np.ndarray, lag: float = 0.0) -> tuple[np.ndarray | None, float]:
    """The stream's previous body for a motion bundle and the seconds since it (frame ids at
    ``snap["fps"]``), from the connection's kept bodies (:meth:`StreamSettings.remember`).

    ``lag`` 0 (the bundle reads the frame before): the last answered frame, when it is (0, 1] s
    back.  ``lag`` > 0 (``model.motion_lag`` seconds): the kept body nearest to ``lag`` back, when
    it is between half and twice that (and at most 1 s).  Else (None, 0): a still pose, as the
    model was trained at the start of a sequence."""
    bodies, fps = snap.get("bodies") or (), snap.get("fps", 0.0)
    if not fps:
        return None, 0.0
    if lag <= 0:
        lo, hi = 0.0, 1.0
        bodies = bodies[-1:]
    else:
        lo, hi = 0.5 * lag, min(2.0 * lag, 1.0)
    best = None
    for bid, body in bodies:
        dt = (fid - bid) / fps
        if lo < dt <= hi and body.shape == verts.shape and (best is None or abs(dt - lag) < abs(best[1] - lag)):
            best = (body, dt)
    return best if best is not None else (None, 0.0)


def infer_frame(state: ServiceState, fid: int, msg: bytes, snap: dict, join: bool = True):
    """One binary stream message -> (encoded response, (points, normals) for smoothing, (frame id,
    vertices in the bundle's template): the next frame's previous body, the engine's stage timings
    {stage: ms}).  ``join=False``: the response as (header, body) (:func:`fm.ws_response_parts`)."""
    eng, adapters = state.engine, state.adapters
    ad = snap["adapter"]
    counts = [ad.num_verts] if ad is not None else adapters.counts()
    fid, verts = fm.ws_decode_request(msg, counts)
    cano = snap["canonical"]
    if ad is None and snap["template"] is None and len(verts) != eng.V:  # another template, by its count
        try:
            ad = adapters.resolve(None, len(verts))
        except ValueError as e:
            raise ApiError(422, "invalid frame", f"frame {fid}: {e}") from None
        cano = None  # the connection's rest pose is in the bundle's template
    if ad is not None:
        verts, cano = ad.to_anny(verts), ad.canonical if cano is None else cano
    # the options were validated when the config arrived; only the body is new
    f = PreparedFrame(verts, snap["garment"], cano, None, snap["num_points"], snap["selection"])
    if eng.motion:
        prev, dt = previous_body(snap, fid, np.asarray(verts), eng.motion_lag)
        if prev is not None:
            f.previous, f.dt = prev, dt
    o = eng.run([eng.validate_frame(f)])[0]
    pts, nml = o.points, o.normals
    if ad is not None:  # the answer in the source's axes and units
        pts, nml = ad.points_to_source(pts), ad.dirs_to_source(nml)
    a, prev = snap["smoothing"], snap["prev"]
    n = len(pts) - o.coverage_points  # the selection; the coverage points after it vary per frame
    if a > 0 and prev is not None and prev[0].shape == (n, 3):
        g = np.flatnonzero(o.labels[:n] == 2)
        pts = pts.copy()
        nml = nml.copy()
        pts[g] = a * prev[0][g] + (1 - a) * pts[g]
        nn = a * prev[1][g] + (1 - a) * nml[g]
        nml[g] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
    state.metrics.frames.inc()
    parts = fm.ws_response_parts(fid, pts, nml, o.labels, snap["selection"] == "stable", o.coverage_points,
                                 compact=snap["layout"] == "compact")
    return b"".join(parts) if join else parts, (pts[:n], nml[:n]), (fid, f.vertices), o.timings_ms


@router.websocket("/v1/stream")
async def stream(ws: WebSocket, state: ServiceState = Depends(ws_state)) -> None:
    # a browser that passed its key as a subprotocol offered drape.v1 too: select it (else it drops us)
    await ws.accept(subprotocol=WS_PROTOCOL if WS_PROTOCOL in (ws.scope.get("subprotocols") or []) else None)
    if state.engine is None:
        await ws.send_text(json.dumps({"type": "error", "frame_id": None, "error": "not ready",
                                       "detail": state.not_ready_reason()}))
        await ws.close(1013)
        return
    state.metrics.streams.inc()
    pending: dict = {"msg": None}
    wake = asyncio.Event()
    closed = asyncio.Event()

    async def send_json(d):
        await ws.send_text(json.dumps(d))

    try:
        cfg = StreamSettings(state, ws.query_params)
    except ApiError as e:
        await send_json({"type": "error", "frame_id": None, **e.body()})
        await ws.close(1008)
        state.metrics.streams.dec()
        return
    await send_json(cfg.describe())

    async def worker():
        msg = None  # the frame this worker runs next (taken from ``pending``)
        while True:
            if msg is None:
                await wake.wait()
                wake.clear()
                msg, pending["msg"] = pending["msg"], None
                if msg is None:
                    if closed.is_set():
                        return
                    continue
            cur, msg = msg, None
            fid = fm.ws_frame_id(cur) or 0
            snap = cfg.snapshot()
            try:
                async with state.admit():
                    out, last, body, _ = await state.run(infer_frame, state, fid, cur, snap)
                if snap["smoothing"] > 0 and cfg.version == snap["version"]:
                    cfg.prev = last
                if cfg.version == snap["version"]:
                    cfg.remember(body)
                # the waiting frame is taken before this answer goes out: one that arrives while the
                # answer is being sent then waits beside it instead of replacing the one taken (a
                # client one frame ahead, Stream.submit / receive, loses none)
                msg, pending["msg"] = pending["msg"], None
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
                    await send_json({"type": "dropped", "frame_id": fm.ws_frame_id(old),
                                     "detail": "replaced by a newer frame"})
                pending["msg"] = data
                wake.set()
                # let an idle worker take it now: a frame already buffered right behind it (a client
                # one frame ahead) then waits beside it instead of replacing it before it ran
                await asyncio.sleep(0)
            elif msg.get("text") is not None:
                try:
                    obj = json.loads(msg["text"])
                    if not isinstance(obj, dict) or obj.get("type") != "config":
                        raise bad("text messages must be {\"type\": \"config\", ...}")
                    cfg.apply(StreamConfig.parse(obj))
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
