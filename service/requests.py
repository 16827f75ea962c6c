"""One request model for every transport: :class:`FrameInput` (a frame), built from a JSON body,
query strings, OIP tensors and parameters or WebSocket messages, and validated here once.

* :class:`FrameOptions` -- ``garment``, ``num_points``, ``selection``: the options every transport
  takes (query strings, batch defaults, OIP request parameters, the stream's config);
* :class:`FrameInput` -- the options plus the body: ``vertices`` (V, 3) or ``pose`` (Anny rig
  parameters), optional ``canonical_vertices`` (V, 3) and ``vtransf`` (V, 3, 3), optional
  ``template`` (an adapter's name, docs/ADAPTERS.md; absent: matched by the vertex count);
* :meth:`FrameInput.prepare` resolves it against the loaded bundle (garment, point count, shapes)
  into the engine's :class:`service.inference.PreparedFrame`.

The rules, the same everywhere:

* ``garment``: a name, a garment object, or that object as a JSON string (query strings, OIP BYTES);
  absent: the batch default, else the bundle's first garment;
* ``num_points``: an integer; ``null`` / ``"all"`` / ``"none"`` / ``"null"``: all merged points;
  absent: the batch default, else the bundle's default N (``-1``);
* ``selection``: ``stable`` | ``fps``; absent: the batch default, else ``DRAPE_DEFAULT_SELECTION``;
* a batch has 1..``DRAPE_MAX_BATCH`` frames (:func:`check_batch`).

Every refusal is an :class:`service.errors.ApiError` (422) that names what was expected; the
validators raise it directly, so the messages are ours, not pydantic's.  The same models document
the JSON bodies in the OpenAPI document: each field is annotated with its JSON type
(:func:`as_sent`) but taken as sent, so that arrays may arrive as nested lists or as numpy arrays
(binary bodies) and our validators, not pydantic's, check them.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, PlainValidator, ValidationError, field_validator, model_validator

from drape.merge import SELECTIONS

from . import formats as fm
from .errors import ApiError, bad
from .inference import PreparedFrame

ALL_POINTS = ("all", "none", "null")


def _as_sent(v):
    return v


def as_sent(json_type):
    """A field documented (OpenAPI, JSON schema) as ``json_type`` but kept as sent: the model's own
    validators check it and name what was expected."""
    return Annotated[Any, PlainValidator(_as_sent, json_schema_input_type=json_type)]


# ------------------------------------------------------------------ the JSON shapes of the parts
Vec3 = list[float]

MIX_RULE = ("weights are normalised to sum 1 and the codes interpolated; a body point is generated (region 2) if "
            "it is region 2 for any garment with weight > 0, deformed if region 1 for any of them, else "
            "unclothed (the element-wise maximum of the cut maps); generator points: the largest num_generated "
            "among them")

class MixGarment(BaseModel):
    mix: dict[str, float] = Field(description="garment name -> weight >= 0 (normalised). " + MIX_RULE)


class CodeGarment(BaseModel):
    code: list[float] = Field(description="raw global garment code (Cg numbers, GET /v1/garments gives Cg)")
    local_code: list[list[float]] | None = Field(None, description="(V, Cl) local code; default zeros")
    cut_map: str | list[int] | None = Field(None, description="a garment name or (P,) region ids 0..2; default: "
                                                              "that of the garment with the nearest global code")
    num_generated: int | None = Field(None, description="generator points (rounded down to a multiple of the "
                                                        "patch count); default: that garment's")


class Pose(BaseModel):
    rotations: dict[str, list[float] | list[list[float]]] | list[list[float]] | list[list[list[float]]] = Field(
        default_factory=dict, description="per bone of Anny's rig: a rotation vector [rx, ry, rz] (radians) or a "
                                          "3x3 matrix, relative to the parent in world-aligned axes at the joint "
                                          "(Anny's local-ref); {bone: rotation} or a list over all bones; the root's "
                                          "is the global rotation")
    translation: Vec3 = Field(default=[0.0, 0.0, 0.0], description="root translation, metres")


Garment = str | MixGarment | CodeGarment


def check_batch(n: int, max_batch: int) -> None:
    """ApiError unless 1 <= n <= max_batch (DRAPE_MAX_BATCH)."""
    if n < 1 or n > max_batch:
        raise bad(f"a batch must have 1..{max_batch} frames (DRAPE_MAX_BATCH), got {n}", error="batch size out of range")


def accepted_counts(adapters, template: str | None) -> list[int]:
    """Vertex counts a body may have: the named template's, else every accepted template's
    (:meth:`drape.adapter.AdapterSet.counts`); ApiError naming the templates for an unknown name."""
    try:
        return adapters.counts(template)
    except ValueError as e:
        raise bad(str(e), error="unknown template") from None


def check_single(q) -> None:
    """ApiError if a query parameter is given twice (which one would win is a guess, so neither)."""
    if hasattr(q, "multi_items"):
        seen = [k for k, _ in q.multi_items()]
        twice = sorted({k for k in seen if seen.count(k) > 1})
        if twice:
            raise bad(f"query parameters {twice} are given more than once; give each at most once")


def garment_spec(v):
    """A garment value as sent -> name | object | None (a JSON object string is parsed)."""
    if isinstance(v, str) and v.lstrip().startswith("{"):
        return fm.loads_json(v.encode())
    if v is not None and not isinstance(v, (str, dict)):
        raise bad(f"garment must be a name, {{\"mix\": {{...}}}} or {{\"code\": [...]}}, got {type(v).__name__}")
    return v


_INT_TEXT = re.compile(r"-?[0-9]{1,18}")


def num_points_value(v, text: bool = False):
    """A num_points value as sent -> int | None (all merged points); -1 stays the bundle default.

    ``text``: the value comes from a query string or OIP parameter, where digits are text
    ("20000"); in a JSON body a number must be a JSON number (``"20000"`` is refused, not read).
    Text is ASCII digits only: no spaces, ``1_000`` or other Unicode digits that ``int()`` accepts.
    """
    if v is None:
        return None
    if isinstance(v, str):
        if v.lower() in ALL_POINTS:
            return None
        if text and _INT_TEXT.fullmatch(v):
            return int(v)
        want = "an integer or 'all'" if text else "a JSON integer, null or \"all\" (not a number in a string)"
        raise bad(f"num_points must be {want}, got {v!r}", error="num_points out of range")
    if isinstance(v, bool) or not isinstance(v, int):
        raise bad(f"num_points must be an integer or null / 'all' (all merged points), got {v!r}",
                  error="num_points out of range")
    return v


class FrameOptions(BaseModel):
    """What to make of a body: garment, point count and selection (None: not given here)."""

    model_config = ConfigDict(arbitrary_types_allowed=True, validate_default=False)
    #: what the error message calls the object ("body", "batch", "config", "query", "parameters")
    what: ClassVar[str] = "options"
    #: keys a transport may carry besides the fields (not validated here)
    passthrough: ClassVar[frozenset] = frozenset()

    garment: as_sent(Garment | None) = Field(None, description="a garment name, {\"mix\": {...}} or {\"code\": "
                                             "[...]}; default: the batch's, else the bundle's first garment")
    num_points: as_sent(int | None) = Field(-1, description="points returned after selection; absent: the batch's, "
                                            "else the bundle's default N; null: all merged points")
    selection: as_sent(Literal["stable", "fps"] | None) = Field(
        None, description="stable (default): the same subset every frame, index i = the same surface point; fps: "
                          "farthest point sampling per frame")

    @model_validator(mode="before")
    @classmethod
    def _known_fields(cls, obj):
        if not isinstance(obj, dict):
            raise bad(f"{cls.what} must be a JSON object with {cls._expected()}, got {type(obj).__name__}")
        extra = set(obj) - set(cls.model_fields) - cls.passthrough
        if extra:
            raise bad(f"unknown fields {sorted(extra)} in the {cls.what}; expected {cls._expected()}")
        return {k: v for k, v in obj.items() if k not in cls.passthrough}

    @classmethod
    def _expected(cls) -> str:
        return ", ".join(sorted(cls.model_fields))

    @field_validator("garment", mode="before")
    @classmethod
    def _garment(cls, v):
        return garment_spec(v)

    @field_validator("num_points", mode="before")
    @classmethod
    def _num_points(cls, v, info):
        return num_points_value(v, text=bool((info.context or {}).get("text")))

    @field_validator("selection", mode="before")
    @classmethod
    def _selection(cls, v):
        if v is not None and v not in SELECTIONS:
            raise bad(f"selection must be one of {', '.join(SELECTIONS)}, got {v!r}")
        return v

    @classmethod
    def parse(cls, obj, where: str = "", text: bool = False):
        """A dict (JSON object, query, parameters) -> the model; ApiError prefixed with ``where``.
        ``text``: values are text (a query string), see :func:`num_points_value`."""
        try:
            return cls.model_validate(obj, context={"text": text})
        except ApiError as e:
            e.detail = where + e.detail
            raise
        except ValidationError as e:  # a type pydantic refused before our validators saw it
            raise bad(f"{where}{cls.what}: {e.errors()[0]['loc']}: {e.errors()[0]['msg']}") from None

    @classmethod
    def from_query(cls, q, allowed_extra: tuple = ("format", "token")) -> FrameOptions:
        """Query parameters (binary bodies, the stream) -> options; unknown names refused."""
        extra = set(q.keys()) - set(FrameOptions.model_fields) - set(allowed_extra)
        if extra:
            raise bad(f"unknown query parameters {sorted(extra)}; expected garment, num_points, selection"
                      + "".join(f", {a}" for a in allowed_extra if a != "token"))
        check_single(q)
        return FrameOptions.parse({k: q.get(k) for k in FrameOptions.model_fields if q.get(k) is not None}, text=True)

    def given(self) -> dict:
        """The options this object sets (for defaults further down)."""
        return {k: getattr(self, k) for k in self.model_fields_set & set(FrameOptions.model_fields)}

    def merged(self, defaults: FrameOptions | None) -> dict:
        """Options with the gaps filled from ``defaults`` (a batch's or a connection's)."""
        out = {"garment": None, "num_points": -1, "selection": None}
        if defaults is not None:
            out.update(defaults.given())
        out.update(self.given())
        return out


class FrameInput(FrameOptions):
    """One body to clothe (world frame)."""

    # arrays are checked against the loaded bundle in prepare()

    what: ClassVar[str] = "body"

    model_config = ConfigDict(json_schema_extra={"example": {
        "vertices": [[0.01, -0.02, 0.95], [0.02, -0.03, 0.96], "... V rows in all"], "garment": "knee_skirt",
        "num_points": 20000, "selection": "stable"}})

    vertices: as_sent(list[Vec3] | None) = Field(None, description="(V, 3) posed vertices, metres, template order")
    pose: as_sent(Pose | None) = Field(None, description="instead of vertices: Anny rig parameters")
    canonical_vertices: as_sent(list[Vec3] | None) = Field(
        None, description="(V, 3) the same body in its rest pose (default: the bundle's default body)")
    vtransf: as_sent(list[list[Vec3]] | None) = Field(
        None, description="(V, 3, 3) local-to-world rotation per vertex; estimated from posed vs canonical when absent")
    template: as_sent(str | None) = Field(
        None, description="the body's template: an adapter's name from GET /v1/templates (vertices, "
                          "canonical_vertices and vtransf in its order, axes and units; the answer comes back in "
                          "them); absent: the template whose vertex count matches")
    previous_vertices: as_sent(list[Vec3] | None) = Field(
        None, description="(V, 3) the same body's vertices in the frame before (same template), so that a "
                          "motion bundle (GET /v1/model: engine.motion) sees how the body moves; a bundle with "
                          "engine.motion_lag_s reads the body that many seconds before. Absent: a still pose. "
                          "Other bundles ignore it")
    dt: as_sent(float | None) = Field(None, description="seconds from previous_vertices to this frame (default: the "
                                                        "bundle's engine.motion_lag_s, else 1/30)")

    @field_validator("template", mode="before")
    @classmethod
    def _template(cls, v):
        if v is not None and not isinstance(v, str):
            raise bad(f"template must be a template name (GET /v1/templates), got {type(v).__name__}")
        return v

    @classmethod
    def _expected(cls) -> str:
        return ", ".join(sorted(cls.model_fields))

    def prepare(self, engine, default_selection: str, defaults: FrameOptions | None = None, rig=None,
                rig_error: str = "", where: str = "", adapters=None) -> PreparedFrame:
        """Resolve against the loaded bundle -> :class:`PreparedFrame`; ApiError prefixed with ``where``.

        A body of another template (``adapters``: :class:`drape.adapter.AdapterSet`) is mapped onto
        the bundle's here; the frame then carries ``adapter`` so the answer goes back into the
        source's frame (:func:`to_source_frame`)."""
        try:
            opts = self.merged(defaults)
            garment = engine.resolve_garment(opts["garment"])
            has_v, has_p = self.vertices is not None, self.pose is not None
            if has_v == has_p:
                raise bad(f"send exactly one of 'vertices' ({engine.V}, 3) or 'pose' (Anny rig parameters)")
            verts, vtransf = self.vertices, self.vtransf
            if has_p:
                from .posing import PoseError

                if rig is None:
                    raise bad(f"this bundle cannot pose bodies: {rig_error}")
                try:
                    verts, vt = rig.pose(self.pose)
                except PoseError as e:
                    raise bad(str(e)) from None
                vtransf = vt if vtransf is None else vtransf
            cano, adapter = self.canonical_vertices, None
            previous = self.previous_vertices
            if previous is not None and not has_v:
                raise bad("previous_vertices goes with 'vertices' (a posed rig has no previous frame here)")
            if self.dt is not None and previous is None:
                raise bad("dt goes with previous_vertices (the seconds between that body and this one)")
            if has_v and (adapters is not None and len(adapters) or self.template is not None):
                verts, cano, vtransf, adapter = self._adapt(engine, adapters, verts, cano, vtransf)
                if previous is not None and adapter is not None:
                    from .inference import as_array

                    previous = adapter.to_anny(as_array(previous, (adapter.num_verts, 3), "previous_vertices"))
            elif has_p and self.template is not None and adapters is not None and \
                    self.template != adapters.template_id:
                raise bad(f"'pose' drives the bundle's own template ({adapters.template_id}); send 'vertices' "
                          f"for template {self.template!r}")
            f = PreparedFrame(verts, garment, cano, vtransf, opts["num_points"],
                              opts["selection"] or default_selection, previous=previous)
            if self.dt is not None:
                f.dt = self.dt
            f = engine.validate_frame(f)
            f.adapter = adapter
            return f
        except ApiError as e:
            e.detail = where + e.detail
            raise


    def _adapt(self, engine, adapters, verts, cano, vtransf):
        """Vertices (+ rest pose, rotations) of an adapter's template -> the bundle template's."""
        from drape.adapter import AdapterSet

        from .inference import as_array

        adapters = adapters if adapters is not None else AdapterSet({}, engine.tpl.template_id, engine.V)
        v = as_array(verts, (None, 3), "vertices")
        try:
            ad = adapters.resolve(self.template, len(v))
        except ValueError as e:
            raise bad(str(e), error="unknown template" if self.template is not None else "bad request") from None
        if ad is None:
            return v, cano, vtransf, None
        Vs = ad.num_verts
        if len(v) != Vs:
            raise bad(f"vertices of template {ad.name!r} must be ({Vs}, 3), got ({len(v)}, 3)")
        out_cano = ad.canonical if cano is None else ad.to_anny(as_array(cano, (Vs, 3), "canonical_vertices"))
        vt = None if vtransf is None else ad.rotations_to_anny(as_array(vtransf, (Vs, 3, 3), "vtransf"))
        return ad.to_anny(v), out_cano, vt, ad


def to_source_frame(frames: list, outs: list) -> list:
    """Answers of frames that came through an adapter -> the source's axes and units (in place)."""
    for f, o in zip(frames, outs):
        ad = getattr(f, "adapter", None)
        if ad is not None:
            o.points, o.normals = ad.points_to_source(o.points), ad.dirs_to_source(o.normals)
    return outs


class BatchInput(FrameOptions):
    """Several bodies in one request (``frames``), with defaults for the frames that name no garment,
    num_points or selection of their own."""

    what: ClassVar[str] = "batch"
    model_config = ConfigDict(json_schema_extra={"example": {
        "frames": [{"vertices": [[0.01, -0.02, 0.95], "..."]}, {"vertices": [[0.05, 0.0, 0.95], "..."]}],
        "garment": {"mix": {"knee_skirt": 0.5, "floor_dress": 0.5}}}})

    frames: as_sent(list[FrameInput]) = Field(description="1..DRAPE_MAX_BATCH frames; garment, num_points and "
                                                          "selection here are the defaults of the frames without")

    @model_validator(mode="before")
    @classmethod
    def _has_frames(cls, obj):
        if not isinstance(obj, dict) or not isinstance(obj.get("frames"), list):
            raise bad("batch body must be {\"frames\": [{\"vertices\": ...}, ...]} (+ optional garment, num_points, "
                      "selection defaults)")
        return obj

    def frame_inputs(self, max_batch: int) -> list[FrameInput]:
        check_batch(len(self.frames), max_batch)
        return [FrameInput.parse(fr, f"frames[{i}]: ") for i, fr in enumerate(self.frames)]


class StreamConfig(FrameOptions):
    """A WebSocket config message (or the connection's query): options, smoothing, rest pose."""

    what: ClassVar[str] = "config"
    passthrough: ClassVar[frozenset] = frozenset({"type"})

    smoothing: as_sent(float) = Field(0.0, description="[0, 1): weight of the previous frame's generated points")
    fps: as_sent(float) = Field(30.0, description="frames a second the frame ids count: a motion bundle's velocity "
                                                  "comes from the last answered frame, (id difference) / fps "
                                                  "seconds before (at most 1 s), or with engine.motion_lag_s from "
                                                  "the kept frame nearest that long before (half to twice it); "
                                                  "0: every frame a still pose")
    canonical_vertices: as_sent(list[Vec3] | None) = None
    template: as_sent(str | None) = None
    layout: as_sent(Literal["float32", "compact"]) = Field(
        "float32", description="the binary replies' body: float32 (25 bytes a point, service.formats.LAYOUT) or "
                               "compact (10 bytes a point: int16 positions, int8 normals; formats.COMPACT_LAYOUT)")

    @field_validator("template", mode="before")
    @classmethod
    def _template(cls, v):
        return FrameInput._template(v)

    @field_validator("layout", mode="before")
    @classmethod
    def _layout(cls, v):
        if v not in ("float32", "compact"):
            raise bad(f"layout must be 'float32' (25 bytes a point) or 'compact' (10 bytes a point), got {v!r}")
        return v

    @field_validator("fps", mode="before")
    @classmethod
    def _fps(cls, v):
        import math

        if isinstance(v, str):
            try:
                v = float(v)
            except ValueError:
                raise bad(f"fps must be a number in [0, 1000], got {v!r}") from None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v <= 1000:
            raise bad(f"fps must be a number in [0, 1000] (frames a second of the frame ids; 0: no motion), got {v!r}")
        return float(v)

    @field_validator("smoothing", mode="before")
    @classmethod
    def _smoothing(cls, v):
        import math

        if isinstance(v, str):
            try:
                v = float(v or 0.0)
            except ValueError:
                raise bad(f"smoothing must be a number in [0, 1), got {v!r}") from None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v < 1.0) or not math.isfinite(v):
            raise bad(f"smoothing must be a number in [0, 1) (weight of the previous frame's generated points), "
                      f"got {v!r}")
        return float(v)
