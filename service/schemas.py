"""OpenAPI description of the service: pydantic models of the JSON bodies, binary bodies,
examples, tags.

The request bodies are documented by the models that parse them, :class:`service.requests.FrameInput`
and :class:`service.requests.BatchInput` (one model for every transport: JSON, raw float32, .npy,
OIP and the stream share its rules); the response bodies are described here.
"""

from __future__ import annotations

import copy
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from drape.bundle_format import GarmentSpec

from .requests import MIX_RULE, BatchInput, CodeGarment, FrameInput, MixGarment, Pose, Vec3  # noqa: F401

API_DESCRIPTION = """\
drape dresses a posed human body in a garment and returns the clothed body as a point cloud:
points (N, 3) float32 metres, unit normals (N, 3) and a label per point (0 unclothed body,
1 deformed body, 2 generated garment).

**Input.** `vertices`: the posed body in the bundle template's vertex order (`GET /v1/template`),
(V, 3) float32 metres, anywhere in the world and facing any way; the output follows the input's
translation and yaw exactly. Optional: `canonical_vertices` (the same body in its rest pose),
`vtransf` (per-vertex local-to-world rotations, else estimated), or `pose` instead of vertices
(Anny rig rotations + root translation, for bundles on the Anny template). A motion bundle
(`GET /v1/model`: `engine.motion`) also reads how the body moves: send `previous_vertices` (the
body a frame before, or `engine.motion_lag_s` before where the bundle has that lag) and `dt`
(seconds, default that lag, else 1/30), or over the WebSocket and TCP streams nothing at all (the
stream keeps the last answered frames; `fps` says what the frame ids count); without them a frame
is a still pose.

**Bodies.** `application/json`; `application/octet-stream` = raw little-endian float32 V x 3
(B x V x 3 for a batch) with the options as query parameters; `application/x-npy` = one `.npy`
array. **Responses** by `Accept` (or `?format=`): `application/json`,
`application/octet-stream` (points f32 N x 3 | normals f32 N x 3 | labels u8 N; counts in
`X-Drape-Points`), `application/x-npy` (f32 N x 7: x y z nx ny nz label), `model/ply`
(binary little-endian, normals, colours and labels; trimesh, Open3D, Unity Pcx),
`model/gltf-binary` (a POINTS primitive).

**Errors.** Every refused request gets `{"error": ..., "detail": ...}` with a 4xx status
(413 for too large bodies, 503 + `Retry-After` when the service is busy or not ready).
**Auth.** With `DRAPE_API_KEY` set, every route except the probes, `/metrics` and this document
needs `Authorization: Bearer <key>`.
"""

TAGS = [
    {"name": "clothe", "description": "Clothe posed bodies (one frame, a batch; the WebSocket `/v1/stream` "
                                      "is described in docs/SERVICE.md)"},
    {"name": "info", "description": "Garments, body template, model bundle, example bodies"},
    {"name": "oip", "description": "Open Inference Protocol (KServe v2) facade, JSON and binary tensors"},
    {"name": "ops", "description": "Probes and metrics"},
]



class Error(BaseModel):
    """Every 4xx/5xx body."""

    error: str = Field(description="what is wrong, short")
    detail: str = Field(description="what was received and what was expected")
    model_config = ConfigDict(json_schema_extra={"example": {
        "error": "invalid request", "detail": "vertices must be (13718, 3) float32, got (100, 3)"}})




class FrameInfo(BaseModel):
    root: Vec3 = Field(description="world position of the body root (removed before inference, restored after)")
    yaw_deg: float = Field(description="yaw of the body about the up axis (undone before inference)")


class Clothed(BaseModel):
    num_points: int
    merged_points: int = Field(description="points before selection")
    coverage_points: int = Field(0, description="the last coverage_points points are the per-frame coverage rule's "
                                                "(DRAPE_COVERAGE=stable, the default): loose-region body points the "
                                                "garment leaves bare this frame, label 1; the num_points - "
                                                "coverage_points before them are the selection, in its order")
    garment: str
    selection: str
    points: list[Vec3]
    normals: list[Vec3]
    labels: list[int] = Field(description="0 unclothed body, 1 deformed body, 2 generated garment")
    frame: FrameInfo
    timings_ms: dict[str, float] = Field(description="per stage (normalise, vtransf, pose_encoder, shape_decoder, "
                                                     "generator, merge, select, restore, total)")


CLOTHED_EXAMPLE = {"num_points": 3, "merged_points": 49311, "coverage_points": 0, "garment": "knee_skirt",
                   "selection": "stable",
                   "points": [[0.012, -0.101, 1.02], [0.2, 0.05, 0.61], [-0.11, 0.2, 0.55]],
                   "normals": [[0.0, -1.0, 0.0], [0.9, 0.1, -0.4], [-0.3, 0.95, 0.0]], "labels": [0, 1, 2],
                   "frame": {"root": [0.0, 0.0, 0.95], "yaw_deg": 12.5},
                   "timings_ms": {"normalise": 0.4, "vtransf": 21.0, "pose_encoder": 60.2, "shape_decoder": 310.5,
                                  "generator": 40.1, "merge": 0.9, "select": 0.3, "restore": 1.1, "total": 436.0}}


class BatchResponse(BaseModel):
    frames: list[Clothed]
    timings_ms: dict[str, float]


class Health(BaseModel):
    status: Literal["alive"]
    uptime_s: float
    model_config = ConfigDict(json_schema_extra={"example": {"status": "alive", "uptime_s": 12.3}})


class Ready(BaseModel):
    status: Literal["ready"]
    bundle: str
    warmup_s: float
    model_config = ConfigDict(json_schema_extra={"example": {"status": "ready", "bundle": "default", "warmup_s": 2.1}})


class GarmentItem(GarmentSpec):
    """A garment as the manifest declares it (:class:`drape.bundle_format.GarmentSpec`), plus what
    the service makes of it."""

    model_config = ConfigDict(extra="forbid", strict=False)
    merged_points: int
    cut_map: dict[str, int]


class Garments(BaseModel):
    default: str | None
    garments: list[GarmentItem]
    code: dict[str, int]
    mix_rule: str
    model_config = ConfigDict(json_schema_extra={"example": {
        "default": "knee_skirt",
        "garments": [{"name": "knee_skirt", "index": 0, "description": "knee-length A-line skirt", "length": 0.55,
                      "flare": 0.35, "tightness": 0.2, "num_generated": 4096, "merged_points": 41000,
                      "cut_map": {"unclothed": 13240, "deformed": 27900, "generated": 6771}}],
        "code": {"global_dim": 64, "local_dim": 32}, "mix_rule": MIX_RULE}})


class Template(BaseModel):
    id: str
    num_verts: int
    num_faces: int
    num_points: int
    units: str
    up_axis: str
    front_axis: str
    left_axis: str | None
    vertex_order: str
    has_skinning: bool
    pose_input: bool
    pose_input_note: str | None
    bones: list[str]
    model_config = ConfigDict(json_schema_extra={"example": {
        "id": "anny-default", "num_verts": 13718, "num_faces": 27420, "num_points": 47911, "units": "m",
        "up_axis": "+z", "front_axis": "-y", "left_axis": "+x",
        "vertex_order": "the rows of the bundle's template.npz 'verts' (the canonical mesh served as PLY)",
        "has_skinning": True, "pose_input": True, "pose_input_note": None, "bones": ["root", "pelvis.L", "..."]}})


class TemplateEntry(BaseModel):
    name: str
    num_verts: int
    num_faces: int | None
    up: str
    front: str
    units: str
    adapter: bool
    template_id: str


class Templates(BaseModel):
    """GET /v1/templates: the bundle's own template and every verified adapter."""

    default: str
    templates: list[TemplateEntry]
    model_config = ConfigDict(json_schema_extra={"example": {
        "default": "anny-default",
        "templates": [{"name": "anny-default", "num_verts": 13718, "num_faces": 27420, "up": "z", "front": "-y",
                       "units": "m", "adapter": False, "template_id": "anny-default"},
                      {"name": "soma", "num_verts": 18056, "num_faces": 36108, "up": "z", "front": "-y",
                       "units": "m", "adapter": True, "template_id": "anny-default"}]}})


class ModelInfo(BaseModel):
    name: str
    format_version: int
    bundle: str
    template: dict[str, Any]
    garments: list[str]
    num_output_points: int
    opset: int
    onnxruntime_version_exported: str | None
    training: dict[str, Any]
    parity: dict[str, Any]
    variants: dict[str, Any]
    backend: dict[str, Any] = Field(description="the backend that runs: name, runtime, providers, precision, threads")
    engine: dict[str, Any]
    backends_available: dict[str, bool]
    ready: bool
    warmup_s: float | None
    concurrency: dict[str, Any] = Field(description=(
        "how one inference runs its graphs: DRAPE_CONCURRENT's setting, and with auto what was chosen "
        "(concurrent or sequential) from the measured balance of the two threads (lane_balance) and, "
        "below balanced_at, both modes timed (concurrent_ms, sequential_ms; trial_error where the trial "
        "failed and the first engine serves on)"))
    settings: dict[str, Any]
    service_version: str
    model_config = ConfigDict(json_schema_extra={"example": {
        "name": "default", "format_version": 1, "bundle": "models/bundles/default",
        "template": {"id": "anny-default", "num_verts": 13718}, "garments": ["knee_skirt", "floor_dress"],
        "num_output_points": 47911, "opset": 18, "onnxruntime_version_exported": "1.32.0",
        "training": {"preset": "cpu", "variant": "hybrid"}, "parity": {"max_abs_points_m": 1e-6},
        "variants": {"fp32": {}, "int8": {"cd_change": 0.004, "speed_ratio": 2.1}},
        "backend": {"name": "onnxruntime-cpu", "runtime": "onnxruntime 1.32.0", "providers": ["CPUExecutionProvider"],
                    "precision": "fp32", "intra_op_threads": 2},
        "engine": {"variant": "hybrid", "precision": "fp32", "graph_set": "fp32", "concurrent": True, "coverage": "stable", "patches": 8},
        "backends_available": {"cpu": True, "openvino": False, "cuda": False, "tensorrt": False},
        "ready": True, "warmup_s": 2.1,
        "concurrency": {"setting": "auto", "lane_balance": 0.93, "balanced_at": 0.7, "concurrent_ms": 18.4,
                        "chosen": "concurrent"},
        "settings": {"max_in_flight": 4}, "service_version": "1.0.0"}})


class Examples(BaseModel):
    examples: list[str]
    model_config = ConfigDict(json_schema_extra={"example": {"examples": ["walk_000", "sit_000"]}})


class ExampleBody(BaseModel):
    vertices: list[Vec3]
    canonical_vertices: list[Vec3] | None = Field(None, description="the example body's rest pose (when the "
                                                                    "bundle has it)")
    garment: str | None
    model_config = ConfigDict(json_schema_extra={"example": {"vertices": [[0.01, -0.02, 0.95], "..."],
                                                             "garment": "knee_skirt"}})


# ------------------------------------------------------------------------------------ OIP
class OipTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str = Field(description="FP32, UINT8, BYTES, ...")
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = Field(None, description="row-major, flat or nested; absent with binary_data_size")


class OipRequestOutput(BaseModel):
    name: str
    parameters: dict[str, Any] | None = None


class OipRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] | None = Field(None, description="garment, num_points, selection, "
                                                                "binary_data_output")
    inputs: list[OipTensor]
    outputs: list[OipRequestOutput] | None = None
    model_config = ConfigDict(json_schema_extra={"example": {
        "id": "42", "parameters": {"garment": "knee_skirt", "num_points": 20000},
        "inputs": [{"name": "vertices", "shape": [1, 13718, 3], "datatype": "FP32", "data": [0.01, -0.02, 0.95]}],
        "outputs": [{"name": "points"}, {"name": "labels"}]}})


class OipResponse(BaseModel):
    model_name: str
    model_version: str | None = None
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[OipTensor]
    model_config = ConfigDict(json_schema_extra={"example": {
        "model_name": "drape", "model_version": "1", "id": "42",
        "outputs": [{"name": "points", "shape": [1, 2, 3], "datatype": "FP32", "data": [0.0, 0.1, 1.0, 0.2, 0.0, 0.9]},
                    {"name": "labels", "shape": [1, 2], "datatype": "UINT8", "data": [0, 2]}]}})


class OipServerMeta(BaseModel):
    name: str
    version: str
    extensions: list[str]
    model_config = ConfigDict(json_schema_extra={"example": {"name": "drape", "version": "1.0.0",
                                                             "extensions": ["binary_tensor_data"]}})


class OipTensorMeta(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class OipModelMeta(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[OipTensorMeta]
    outputs: list[OipTensorMeta]
    parameters: dict[str, Any] | None = None
    model_config = ConfigDict(json_schema_extra={"example": {
        "name": "drape", "versions": ["1"], "platform": "drape_onnxruntime",
        "inputs": [{"name": "vertices", "datatype": "FP32", "shape": [-1, 13718, 3]}],
        "outputs": [{"name": "points", "datatype": "FP32", "shape": [-1, -1, 3]}]}})


class OipLive(BaseModel):
    live: bool
    model_config = ConfigDict(json_schema_extra={"example": {"live": True}})


class OipReady(BaseModel):
    ready: bool
    model_config = ConfigDict(json_schema_extra={"example": {"ready": True}})


class OipModelReady(BaseModel):
    name: str
    ready: bool
    model_config = ConfigDict(json_schema_extra={"example": {"name": "drape", "ready": True}})


DOC_MODELS = [Error, FrameInput, BatchInput, Clothed, BatchResponse, OipRequest, OipResponse, Pose,
              MixGarment, CodeGarment]


# ------------------------------------------------------------------------------------ helpers
def _ref(model) -> dict:
    return {"$ref": f"#/components/schemas/{model.__name__}"}


def _error_content(example_detail: str = "vertices must be (13718, 3) float32, got (100, 3)",
                   error: str = "invalid request") -> dict:
    return {"application/json": {"schema": _ref(Error), "example": {"error": error, "detail": example_detail}}}


ERRORS = {
    401: {"description": "DRAPE_API_KEY is set and the bearer token is missing or wrong",
          "content": _error_content("this service needs 'Authorization: Bearer <API key>'", "unauthorized")},
    406: {"description": "no acceptable response type", "content": _error_content(
        "Accept must allow one of application/json, ...", "not acceptable")},
    413: {"description": "body larger than DRAPE_MAX_BODY_BYTES", "content": _error_content(
        "bodies are limited to 33554432 bytes (DRAPE_MAX_BODY_BYTES), Content-Length is 40000000", "request too large")},
    415: {"description": "unsupported Content-Type", "content": _error_content(
        "Content-Type must be one of application/json, application/octet-stream, application/x-npy, got 'text/csv'",
        "unsupported media type")},
    422: {"description": "malformed request: the detail says what was expected", "content": _error_content()},
    503: {"description": "busy (DRAPE_MAX_IN_FLIGHT reached) or not ready; see Retry-After",
          "headers": {"Retry-After": {"schema": {"type": "integer"}, "description": "seconds"}},
          "content": _error_content("4 requests in flight (DRAPE_MAX_IN_FLIGHT=4); retry after 1 s", "busy")},
}


def responses(status: int, model, *errors: int) -> dict:
    ex = (model.model_config.get("json_schema_extra") or {}).get("example")
    out = {status: {"model": model, "content": {"application/json": {"example": ex}}}}
    if ex is None:
        out[status].pop("content")
    for e in errors:
        out[e] = ERRORS[e] if e != 503 else {**ERRORS[503], "content": _error_content(
            "warming up (first inference per garment)", "not ready")}
    return out


BINARY = {"schema": {"type": "string", "format": "binary"}}

POINT_HEADERS = {
    "X-Drape-Points": {"schema": {"type": "string"}, "description": "points per frame (comma-separated for a batch)"},
    "X-Drape-Coverage-Points": {"schema": {"type": "string"}, "description": "per frame, how many of the last points "
                                "are the coverage rule's (DRAPE_COVERAGE=stable): the points before them are the "
                                "selection, same index same point from frame to frame"},
    "X-Drape-Layout": {"schema": {"type": "string"}, "description": "for application/octet-stream: "
                       "points:float32[N,3];normals:float32[N,3];labels:uint8[N]"},
    "X-Drape-Garment": {"schema": {"type": "string"}, "description": "the garment as resolved"},
    "Server-Timing": {"schema": {"type": "string"}, "description": "stage durations, ms"},
    "X-Request-ID": {"schema": {"type": "string"}, "description": "request id (also in the logs)"},
}


def _clothe_ok(batch: bool) -> dict:
    content = {
        "application/json": {"schema": _ref(BatchResponse if batch else Clothed),
                             "example": {"frames": [CLOTHED_EXAMPLE], "timings_ms": CLOTHED_EXAMPLE["timings_ms"]}
                             if batch else CLOTHED_EXAMPLE},
        "application/octet-stream": {**BINARY, "description": "little-endian, per frame: points float32 (N, 3) | "
                                     "normals float32 (N, 3) | labels uint8 (N,) = 25 N bytes; a batch's frames "
                                     "follow each other, N per frame in X-Drape-Points"},
        "application/x-npy": {**BINARY, "description": "float32 (N, 7) = x y z nx ny nz label" +
                              ("; a batch (B, N, 7) (needs equal N)" if batch else "")},
    }
    if not batch:
        content["model/ply"] = {**BINARY, "description": "binary little-endian PLY: float x y z nx ny nz, uchar "
                                "red green blue (label colour), uchar label"}
        content["model/gltf-binary"] = {**BINARY, "description": "glTF 2.0 .glb, one primitive of mode 0 (POINTS): "
                                        "POSITION, NORMAL, COLOR_0, _LABEL"}
    return {200: {"description": "the clothed point cloud" + (" of every frame" if batch else ""),
                  "headers": POINT_HEADERS, "content": content},
            **{k: ERRORS[k] for k in (401, 406, 413, 415, 422, 503)}}


CLOTHE_RESPONSES = _clothe_ok(False)
BATCH_RESPONSES = _clothe_ok(True)

QUERY_PARAMS = [
    {"name": "garment", "in": "query", "required": False, "schema": {"type": "string"},
     "description": "binary bodies only: a garment name, or a JSON garment object ({\"mix\": ...})",
     "example": "knee_skirt"},
    {"name": "num_points", "in": "query", "required": False, "schema": {"type": "string"},
     "description": "binary bodies only: an integer, or 'all'; default: the bundle's N", "example": "20000"},
    {"name": "selection", "in": "query", "required": False, "schema": {"type": "string", "enum": ["stable", "fps"]},
     "description": "binary bodies only"},
    {"name": "template", "in": "query", "required": False, "schema": {"type": "string"},
     "description": "binary bodies only: the body's template (an adapter's name, GET /v1/templates); default: "
                    "matched by the vertex count", "example": "soma"},
    {"name": "format", "in": "query", "required": False,
     "schema": {"type": "string", "enum": ["json", "bin", "npy", "ply", "glb"]},
     "description": "response format, overrides Accept"},
    {"name": "previous", "in": "query", "required": False, "schema": {"type": "boolean"},
     "description": "binary bodies to /v1/clothe only: the body holds 2 bodies, this frame's vertices then the "
                    "frame before's (a motion bundle's velocity)"},
    {"name": "dt", "in": "query", "required": False, "schema": {"type": "number"},
     "description": "with previous=true: seconds between the two bodies (default: the bundle's "
                    "engine.motion_lag_s, else 1/30)", "example": 0.0333},
]


def clothe_request_body(batch: bool) -> dict:
    model = BatchInput if batch else FrameInput
    ex = model.model_config["json_schema_extra"]["example"]
    shape = "B x V x 3" if batch else "V x 3"
    return {"parameters": QUERY_PARAMS, "requestBody": {"required": True, "content": {
        "application/json": {"schema": _ref(model), "example": ex},
        "application/octet-stream": {**BINARY, "description": f"raw little-endian float32 vertices, {shape} "
                                     "(12 bytes a vertex), no header; options as query parameters"},
        "application/x-npy": {**BINARY, "description": f"one .npy array (np.save), float32 ({shape.replace(' x ', ', ')})"},
    }}}


TEMPLATE_RESPONSES = {
    200: {"model": Template, "description": "the template (JSON) or its canonical mesh (PLY, Accept: model/ply or "
          "?format=ply)", "content": {"application/json": {"example": Template.model_config["json_schema_extra"]["example"]},
                                      "model/ply": {**BINARY, "description": "binary little-endian PLY triangle mesh"}}},
    406: ERRORS[406],
}

EXAMPLE_RESPONSES = {
    200: {"model": ExampleBody, "description": "posed vertices: JSON (a valid /v1/clothe body), raw float32 "
          "(Accept: application/octet-stream) or .npy",
          "content": {"application/json": {"example": ExampleBody.model_config["json_schema_extra"]["example"]},
                      "application/octet-stream": {**BINARY, "description": "little-endian float32 V x 3"},
                      "application/x-npy": {**BINARY, "description": "float32 (V, 3)"}}},
    404: {"description": "no such example", "content": _error_content("no example 'x'; examples: walk_000",
                                                                       "unknown example")},
    406: ERRORS[406],
}

METRICS_RESPONSE = {200: {"description": "Prometheus text exposition format", "content": {
    "text/plain": {"schema": {"type": "string"}, "example": "drape_http_requests_total{method=\"POST\","
                   "route=\"/v1/clothe\",status=\"200\"} 12.0\n"}}}}

OIP_INFER_BODY = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": _ref(OipRequest), "example": OipRequest.model_config["json_schema_extra"]["example"]},
    "application/octet-stream": {**BINARY, "description": "binary tensor extension: the JSON request (its length "
                                 "in the Inference-Header-Content-Length header) followed by the raw little-endian "
                                 "tensors named with parameters.binary_data_size, in input order"}}}}

OIP_INFER_RESPONSES = {
    200: {"description": "outputs points (B, N, 3) FP32, normals (B, N, 3) FP32, labels (B, N) UINT8",
          "headers": {"Inference-Header-Content-Length": {"schema": {"type": "integer"},
                                                          "description": "with binary outputs: JSON header length"}},
          "content": {"application/json": {"schema": _ref(OipResponse),
                                            "example": OipResponse.model_config["json_schema_extra"]["example"]},
                      "application/octet-stream": {**BINARY, "description": "binary outputs: JSON header then raw "
                                                   "tensors (binary_data_size per output)"}}},
    **{k: ERRORS[k] for k in (401, 413, 415, 422, 503)},
    404: {"description": "unknown model", "content": _error_content("unknown model 'x'; this server has 'drape'",
                                                                     "unknown model")},
}


PUBLIC_ROUTES = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready")


def _errors_everywhere(doc: dict) -> None:
    """Every 422 is our ``Error`` body (never FastAPI's HTTPValidationError: the error handlers
    answer ``{"error", "detail"}``), and every route but the probes may answer 401 (DRAPE_API_KEY)."""
    for path, ops in doc.get("paths", {}).items():
        for op in ops.values():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            r = op["responses"]
            if "422" in r and "HTTPValidationError" in str(r["422"]):
                r["422"] = copy.deepcopy({k: ERRORS[422][k] for k in ("description", "content")})
            if path not in PUBLIC_ROUTES:
                r.setdefault("401", copy.deepcopy({k: ERRORS[401][k] for k in ("description", "content")}))
    comps = doc.get("components", {}).get("schemas", {})
    if "HTTPValidationError" not in str(doc.get("paths")):
        comps.pop("HTTPValidationError", None)
        comps.pop("ValidationError", None)


def complete(doc: dict) -> dict:
    """Add the documentation-only models to components.schemas (hoisting their $defs); 422 and
    401 responses as the service gives them."""
    _errors_everywhere(doc)
    comps = doc.setdefault("components", {}).setdefault("schemas", {})
    for m in DOC_MODELS:
        s = m.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, d in s.pop("$defs", {}).items():
            comps.setdefault(name, d)
        comps.setdefault(m.__name__, s)
    doc["components"]["schemas"] = dict(sorted(comps.items()))
    return doc
