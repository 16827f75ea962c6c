"""Open Inference Protocol (KServe v2 / Triton HTTP) facade, with the binary tensor extension.

Model ``drape`` (version ``1``):

* inputs: ``vertices`` FP32 [B, V, 3] (or [V, 3]); optional ``canonical_vertices`` FP32 [V, 3] or
  [B, V, 3], ``vtransf`` FP32 [B, V, 3, 3] (or [V, 3, 3]), ``garment`` BYTES [B] or [1] (a garment
  name or a JSON garment object per frame);
* request parameters: ``garment`` (string; name or JSON object), ``num_points`` (integer, null or
  ``"all"``), ``selection`` (``stable`` | ``fps``), ``binary_data_output`` (bool) -- the options
  of :class:`service.requests.FrameOptions`, read by the same rules as every other transport;
* outputs: ``points`` FP32 [B, N, 3], ``normals`` FP32 [B, N, 3], ``labels`` UINT8 [B, N]
  (request a subset with ``outputs``; ``parameters.binary_data: true`` per output for raw bytes).

Binary tensor extension (Triton ``binary_tensor_data``): the body is the JSON request followed by
the raw little-endian tensors of the inputs that carry ``parameters.binary_data_size``, in input
order; ``Inference-Header-Content-Length`` gives the JSON part's length.  Binary outputs come back
the same way (``Content-Type: application/octet-stream`` and the same header).  Errors are
``{"error": ..., "detail": ...}`` (``error`` is what OIP clients read) with a 4xx status.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from pydantic import field_validator

from .. import API_VERSION, schemas
from .. import formats as fm
from ..errors import ApiError, bad
from ..inference import PreparedFrame, _has_bool
from ..requests import FrameInput, FrameOptions, accepted_counts, check_batch, to_source_frame
from ..state import ServiceState, get_state

MODEL_NAME = "drape"
MODEL_VERSION = "1"
DTYPES = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"), "FP16": np.dtype("<f2"), "UINT8": np.dtype("u1"),
          "INT8": np.dtype("i1"), "INT16": np.dtype("<i2"), "INT32": np.dtype("<i4"), "INT64": np.dtype("<i8"),
          "UINT16": np.dtype("<u2"), "UINT32": np.dtype("<u4"), "UINT64": np.dtype("<u8"), "BOOL": np.dtype("?")}
OUTPUTS = ("points", "normals", "labels")
router = APIRouter(tags=["oip"])


def _split(body: bytes, header_len: str | None) -> tuple[bytes, bytes]:
    if header_len is None:
        return body, b""
    try:
        n = int(header_len)
    except ValueError:
        raise bad(f"Inference-Header-Content-Length must be an integer, got {header_len!r}") from None
    if not 0 < n <= len(body):
        raise bad(f"Inference-Header-Content-Length {n} must be in 1..{len(body)} (the body length)")
    return body[:n], body[n:]


def _decode_bytes_tensor(raw: bytes, count: int, name: str) -> list[str]:
    out, i = [], 0
    for _ in range(count):
        if i + 4 > len(raw):
            raise bad(f"input {name!r}: BYTES data ends early (each element is a 4-byte length + bytes)")
        n = int.from_bytes(raw[i:i + 4], "little")
        i += 4
        try:
            out.append(raw[i:i + n].decode("utf-8"))
        except UnicodeDecodeError:
            raise bad(f"input {name!r}: BYTES element {len(out)} is not UTF-8 text") from None
        i += n
    if i != len(raw):
        raise bad(f"input {name!r}: {len(raw) - i} bytes left over after {count} BYTES elements")
    return out


def _json_numbers(data, name: str, dt: str) -> np.ndarray:
    """JSON ``data`` of a numeric input: numbers only (no strings or booleans read as numbers, except
    for BOOL), integers only for the integer datatypes (1.5 is refused, not truncated)."""
    try:
        a = np.asarray(data)
    except (ValueError, TypeError):
        a = None
    if dt == "BOOL":
        if a is None or a.dtype.kind != "b":
            raise bad(f"input {name!r}: BOOL data must be true/false")
        return a
    kinds = "iuf" if dt.startswith("FP") else "iu"
    if a is None or a.dtype.kind not in kinds or _has_bool(data, a.ndim):
        what = "numbers" if dt.startswith("FP") else "integers"
        raise bad(f"input {name!r}: {dt} data must be JSON {what} (flat or nested, row-major), got "
                  f"{'a ragged or non-numeric array' if a is None else a.dtype.kind + ' values'}")
    return a.astype(np.float64 if dt.startswith("FP") else np.int64)


def _tensors(req: dict, tail: bytes) -> dict[str, np.ndarray | list[str]]:
    """Parse ``inputs`` (JSON data or binary) into arrays; ApiError naming the input."""
    inputs = req.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise bad("request must have a non-empty 'inputs' list of {name, shape, datatype, data}")
    out, offset = {}, 0
    for i, t in enumerate(inputs):
        if not isinstance(t, dict):
            raise bad(f"inputs[{i}] must be an object")
        name, shape, dt = t.get("name"), t.get("shape"), t.get("datatype")
        if not isinstance(name, str) or not isinstance(shape, list) or not all(
                isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape) or not isinstance(dt, str):
            raise bad(f"inputs[{i}] must have name (string), shape (list of non-negative ints) and datatype")
        if name in out:
            raise bad(f"input {name!r} given twice")
        count = math.prod(shape)  # Python ints: no overflow for absurd shapes
        params = t.get("parameters") or {}
        if not isinstance(params, dict):
            raise bad(f"input {name!r}: parameters must be an object, got {type(params).__name__}")
        size = params.get("binary_data_size")
        if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 0):
            raise bad(f"input {name!r}: binary_data_size must be a non-negative integer, got {size!r:.40}")
        if dt == "BYTES":
            if size is not None:
                raw = tail[offset:offset + size]
                if len(raw) != size:
                    raise bad(f"input {name!r}: binary_data_size {size} but only {len(tail) - offset} bytes remain")
                offset += size
                out[name] = _decode_bytes_tensor(raw, count, name)
            else:
                data = t.get("data")
                flat = np.asarray(data, dtype=object).ravel().tolist() if data is not None else []
                if len(flat) != count or not all(isinstance(x, str) for x in flat):
                    raise bad(f"input {name!r}: BYTES data must be {count} strings for shape {shape}")
                out[name] = flat
            continue
        if dt not in DTYPES:
            raise bad(f"input {name!r}: datatype must be one of {', '.join(DTYPES)} or BYTES, got {dt!r}")
        if size is not None:
            want = count * DTYPES[dt].itemsize
            if size != want:
                raise bad(f"input {name!r}: binary_data_size must be {want} for shape {shape} {dt}, got {size}")
            raw = tail[offset:offset + size]
            if len(raw) != size:
                raise bad(f"input {name!r}: binary_data_size {size} but only {len(tail) - offset} bytes follow "
                          f"the JSON header (check Inference-Header-Content-Length)")
            offset += size
            a = np.frombuffer(raw, DTYPES[dt]).reshape(shape)
        else:
            data = t.get("data")
            if data is None:
                raise bad(f"input {name!r}: needs 'data' or parameters.binary_data_size")
            a = _json_numbers(data, name, dt)
            if a.size != count:
                raise bad(f"input {name!r}: data has {a.size} elements, shape {shape} needs {count}")
            a = a.reshape(shape).astype(DTYPES[dt])
        out[name] = a
    if offset != len(tail):
        raise bad(f"{len(tail) - offset} bytes after the JSON header are not claimed by any binary_data_size")
    return out


def _float_input(tensors, name: str, per_frame: tuple, B: int | None) -> list[np.ndarray] | None:
    """An FP32 input of shape per_frame or (B,) + per_frame -> list of B arrays (or one shared)."""
    if name not in tensors:
        return None
    a = tensors[name]
    if isinstance(a, list) or a.dtype != np.float32:
        raise bad(f"input {name!r} must be FP32")
    if a.shape == per_frame:
        return [a] * (B or 1)
    if a.ndim == len(per_frame) + 1 and a.shape[1:] == per_frame and (B is None or a.shape[0] == B):
        return list(a)
    want = f"[{', '.join(map(str, per_frame))}] or [B, {', '.join(map(str, per_frame))}]"
    raise bad(f"input {name!r} must be FP32 {want}" + (f" with B = {B}" if B else "") + f", got {list(a.shape)}")



class OipParameters(FrameOptions):
    """An OIP request's ``parameters``."""

    what: ClassVar[str] = "parameters"

    binary_data_output: Any = False  # read as bool(...) by respond()
    template: Any = None  # an adapter's name (GET /v1/templates); None: matched by the vertex count

    @field_validator("template", mode="before")
    @classmethod
    def _template(cls, v):
        return FrameInput._template(v)


def check_model(name: str, version: str | None = None) -> None:
    if name != MODEL_NAME:
        raise ApiError(404, "unknown model", f"unknown model {name!r}; this server has {MODEL_NAME!r}")
    if version is not None and version != MODEL_VERSION:
        raise ApiError(404, "unknown model version", f"model {name!r} has version {MODEL_VERSION!r}, not {version!r}")


def metadata(state: ServiceState) -> dict:
    eng = state.require_engine()
    V = eng.V
    return {"name": MODEL_NAME, "versions": [MODEL_VERSION], "platform": "drape_onnxruntime",
            "inputs": [{"name": "vertices", "datatype": "FP32", "shape": [-1, V, 3]},
                       {"name": "canonical_vertices", "datatype": "FP32", "shape": [-1, V, 3]},
                       {"name": "vtransf", "datatype": "FP32", "shape": [-1, V, 3, 3]},
                       {"name": "garment", "datatype": "BYTES", "shape": [-1]}],
            "outputs": [{"name": "points", "datatype": "FP32", "shape": [-1, -1, 3]},
                        {"name": "normals", "datatype": "FP32", "shape": [-1, -1, 3]},
                        {"name": "labels", "datatype": "UINT8", "shape": [-1, -1]}],
            "parameters": {"garments": eng.names, "default_garment": eng.default_garment,
                           "num_output_points": eng.data.num_output_points,
                           "optional_inputs": ["canonical_vertices", "vtransf", "garment"],
                           "request_parameters": ["garment", "num_points", "selection", "binary_data_output", "template"],
                           "templates": {eng.tpl.template_id: V, **{n: a.num_verts for n, a in state.adapters.adapters.items()}}}}


def parse(state: ServiceState, req: dict, tail: bytes) -> list[PreparedFrame]:
    """An OIP request (JSON + binary tail) -> prepared frames; ApiError naming the input."""
    eng = state.engine
    tensors = _tensors(req, tail)
    extra = set(tensors) - {"vertices", "canonical_vertices", "vtransf", "garment"}
    if extra:
        raise bad(f"unknown inputs {sorted(extra)}; expected vertices, canonical_vertices, vtransf, garment")
    if "vertices" not in tensors:
        raise bad(f"input 'vertices' FP32 [B, {eng.V}, 3] is required")
    v = tensors["vertices"]
    if isinstance(v, list) or v.dtype != np.float32:
        raise bad("input 'vertices' must be FP32")
    params = req.get("parameters") or {}
    if not isinstance(params, dict):
        raise bad("parameters must be an object")
    opts = OipParameters.parse(params, text=True)  # OIP parameters often carry numbers as strings
    counts = accepted_counts(state.adapters, opts.template)  # parameters.template, else matched by the count
    if v.ndim == 2 and v.shape[1] == 3 and v.shape[0] in counts:
        v = v[None]
    if v.ndim != 3 or v.shape[2] != 3 or v.shape[1] not in counts:
        raise bad(f"input 'vertices' must be FP32 {' or '.join(f'[B, {c}, 3]' for c in counts)}, got {list(v.shape)}")
    B, Vs = v.shape[:2]
    check_batch(B, state.settings.max_batch)
    cano = _float_input(tensors, "canonical_vertices", (Vs, 3), B)
    vt = _float_input(tensors, "vtransf", (Vs, 3, 3), B)
    specs = [None] * B
    if "garment" in tensors:
        g = tensors["garment"]
        if not isinstance(g, list) or len(g) not in (1, B):
            raise bad(f"input 'garment' must be BYTES [1] or [{B}]")
        specs = g * B if len(g) == 1 else g
    frames = []
    for i in range(B):
        fields = {"vertices": v[i], "canonical_vertices": None if cano is None else cano[i],
                  "vtransf": None if vt is None else vt[i], "template": opts.template}
        if specs[i] is not None:
            fields["garment"] = specs[i]
        where = f"frame {i}: " if B > 1 else ""
        frames.append(FrameInput.parse(fields, where).prepare(eng, state.settings.default_selection, opts,
                                                              where=where, adapters=state.adapters))
    return frames


def respond(req: dict, outs) -> Response:
    """Clothed frames -> the OIP response (JSON, or JSON + binary outputs)."""
    Ns = {len(o.points) for o in outs}
    if len(Ns) > 1:
        raise bad("frames gave different point counts; set parameters.num_points or use one garment",
                  error="ragged output")
    N = Ns.pop()
    B = len(outs)
    arrays = {"points": np.stack([o.points for o in outs]).astype("<f4"),
              "normals": np.stack([o.normals for o in outs]).astype("<f4"),
              "labels": np.stack([o.labels for o in outs]).astype("u1")}
    dtypes = {"points": "FP32", "normals": "FP32", "labels": "UINT8"}
    wanted = req.get("outputs")
    params = req.get("parameters") or {}
    default_binary = bool(params.get("binary_data_output", False)) if isinstance(params, dict) else False
    if wanted is None:
        wanted = [{"name": n} for n in OUTPUTS]
    if not isinstance(wanted, list) or not all(
            isinstance(w, dict) and w.get("name") in OUTPUTS and isinstance(w.get("parameters") or {}, dict)
            for w in wanted):
        raise bad(f"outputs must be a list of {{name, parameters?}} with names in {', '.join(OUTPUTS)}")
    out_json, blobs = [], []
    for w in wanted:
        name = w["name"]
        a = arrays[name]
        binary = bool((w.get("parameters") or {}).get("binary_data", default_binary))
        t = {"name": name, "datatype": dtypes[name], "shape": list(a.shape)}
        if binary:
            raw = a.tobytes()
            t["parameters"] = {"binary_data_size": len(raw)}
            blobs.append(raw)
        else:
            t["data"] = a.reshape(-1)
        out_json.append(t)
    garments = list(dict.fromkeys(o.garment for o in outs))
    resp = {"model_name": MODEL_NAME, "model_version": MODEL_VERSION, "outputs": out_json,
            "parameters": {"garment": ",".join(garments), "num_points": N, "frames": B,
                           "selection": outs[0].selection}}
    if req.get("id") is not None:
        resp["id"] = str(req["id"])
    head = fm.dumps_json(resp)
    if not blobs:
        return Response(head, media_type=fm.JSON)
    return Response(head + b"".join(blobs), media_type=fm.OCTET,
                    headers={"Inference-Header-Content-Length": str(len(head))})


async def infer(request: Request, state: ServiceState, model_name: str, version: str | None) -> Response:
    """One OIP inference.  OIP clients (tritonclient) show only "error": the detail goes in it too."""
    try:
        check_model(model_name, version)
        state.require_engine()
        ctype = fm.media_type(request.headers.get("content-type")) or fm.JSON
        if ctype not in (fm.JSON, fm.OCTET):
            raise ApiError(415, "unsupported media type", f"Content-Type must be application/json or "
                           f"application/octet-stream (binary tensor extension), got {ctype!r}")
        body = await request.body()
        hlen = request.headers.get("inference-header-content-length")
        async with state.admit():
            def work():
                head, tail = _split(body, hlen)
                req = fm.loads_json(head)
                if not isinstance(req, dict):
                    raise bad("request must be a JSON object {inputs: [...]}")
                frames = parse(state, req, tail)
                # a batch's outputs are one (B, N, 3) tensor: no per-frame coverage points (they vary per frame)
                outs = to_source_frame(frames, state.engine.run(frames, coverage=len(frames) == 1))
                state.metrics.frames.inc(len(outs))
                state.metrics.batch.observe(len(outs))
                return respond(req, outs)

            return await state.run(work)
    except ApiError as e:
        if e.detail and e.detail not in e.error:
            e.error = f"{e.error}: {e.detail}"
        raise


# ------------------------------------------------------------------------------------ routes
@router.get("/v2", summary="OIP server metadata", responses=schemas.responses(200, schemas.OipServerMeta))
async def server_meta():
    return {"name": "drape", "version": API_VERSION, "extensions": ["binary_tensor_data"]}


@router.get("/v2/health/live", summary="OIP liveness", responses=schemas.responses(200, schemas.OipLive))
async def live():
    return {"live": True}


@router.get("/v2/health/ready", summary="OIP readiness (as /readyz)",
            responses=schemas.responses(200, schemas.OipReady, 503))
async def ready(state: ServiceState = Depends(get_state)):
    if not state.ready:
        return JSONResponse({"ready": False, "error": "not ready", "detail": state.not_ready_reason()},
                            status_code=503)
    return {"ready": True}


_META = {**schemas.responses(200, schemas.OipModelMeta), 404: schemas.OIP_INFER_RESPONSES[404]}


@router.get("/v2/models/{model_name}", summary="OIP model metadata", responses=_META)
async def model_meta(model_name: str, state: ServiceState = Depends(get_state)):
    check_model(model_name)
    return metadata(state)


@router.get("/v2/models/{model_name}/versions/{version}", summary="OIP model metadata (versioned)", responses=_META)
async def model_meta_v(model_name: str, version: str, state: ServiceState = Depends(get_state)):
    check_model(model_name, version)
    return metadata(state)


@router.get("/v2/models/{model_name}/ready", summary="OIP model readiness",
            responses={**schemas.responses(200, schemas.OipModelReady), 404: schemas.OIP_INFER_RESPONSES[404]})
async def model_ready(model_name: str, state: ServiceState = Depends(get_state)):
    check_model(model_name)
    return JSONResponse({"name": MODEL_NAME, "ready": state.ready}, status_code=200 if state.ready else 503)


@router.post("/v2/models/{model_name}/infer", summary="OIP inference (JSON or binary tensors)",
             responses=schemas.OIP_INFER_RESPONSES, openapi_extra=schemas.OIP_INFER_BODY)
async def infer_route(model_name: str, request: Request, state: ServiceState = Depends(get_state)):
    return await infer(request, state, model_name, None)


@router.post("/v2/models/{model_name}/versions/{version}/infer", summary="OIP inference (versioned)",
             responses=schemas.OIP_INFER_RESPONSES, openapi_extra=schemas.OIP_INFER_BODY)
async def infer_route_v(model_name: str, version: str, request: Request, state: ServiceState = Depends(get_state)):
    return await infer(request, state, model_name, version)
