"""The model bundle format (docs/BUNDLE.md), written once: export writes it, the service reads it.

numpy + hashlib + pydantic only (no torch, no onnx, no web framework), so ``export/`` and ``service/`` both
import it and neither owns it:

* file and graph names, the format version, the graph variants and which extra operator domains
  each may use;
* the point labels and the model variants;
* :class:`TensorInfo` and :func:`expected_graph_specs`: the documented inputs and outputs of each
  graph for a template and code sizes (``B`` batch, ``M`` grid points, ``KM`` generated points);
* :func:`unit_grid` / :func:`grid_shape`: the generator's patch grid (the torch twin is
  ``models.networks.unit_grid``, tested equal);
* :func:`sha256_file` / :func:`sha256_bytes`: the manifest's checksums;
* :class:`Manifest` / :func:`parse_manifest`: ``manifest.json`` as a pydantic model (strict types,
  unknown fields kept) and its validation with messages that name the field.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: the three graphs, in pipeline order
GRAPH_NAMES = ("pose_encoder", "shape_decoder", "generator")
BASE_VARIANT = "fp32"
#: extra operator domains a variant's graphs may use (dynamic quantisation may emit contrib ops)
VARIANT_DOMAINS = {"int8": {"com.microsoft"}, "fp16": set()}
CONTROL_FLOW = {"Loop", "If", "Scan"}

#: per-point labels of a clothed cloud (and the regions of a cut map)
LABEL_UNCLOTHED, LABEL_DEFORMED, LABEL_GENERATED = 0, 1, 2
LABEL_NAMES = {LABEL_UNCLOTHED: "unclothed", LABEL_DEFORMED: "deformed", LABEL_GENERATED: "generated"}
#: model variants (manifest ``training.variant``): the hybrid model and the two ablations
MODEL_VARIANTS = ("hybrid", "deform-only", "no-cutmap")


@dataclass(frozen=True)
class TensorInfo:
    """A graph input or output.  ``shape`` holds ints and dimension names ("B", "M", "KM")."""

    name: str
    shape: tuple
    dtype: str = "float32"

    def to_json(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


def expected_graph_specs(V: int, P: int, pose_dim: int, global_dim: int, local_dim: int,
                         decoder_point_idx: bool = False, encoder_vertex_idx: bool = False,
                         motion: bool = False, generator_plan: bool = False) -> dict:
    """The documented inputs/outputs of each graph: name -> {"inputs": [...], "outputs": [...]}
    of (name, shape, dtype, optional) tuples.  V vertices, P body points.

    ``decoder_point_idx``: the shape decoder takes ``point_idx`` (Q,) int64, the body points to
    decode (gathered before its MLP, ``export.rewrite.gather_points``), and gives (B, Q, 3)
    outputs; without it the decoder decodes all P points.  ``encoder_vertex_idx``: the pose encoder
    takes ``vertex_idx`` (N,) int64, the vertices whose code it computes
    (``drape.graph_rewrite.gather_vertices``), and gives (B, N, C).  ``motion``: the pose encoder
    and the generator also take ``velocity`` (B, V, 3) float32, the body's vertex velocity in m/s in
    the normalised frame (``models.data.body_velocity``; zeros for a still pose), after the vertices
    (the pose encoder) or the grid (the generator).  ``generator_plan``: the generator decodes
    sampling-plan rows (:meth:`export.graphs.FusedGenerator.forward_plan`): ``grid`` (S, 2) only sets
    the instance norms' statistics, ``query`` (R, Mq, 2) are the UV points it decodes, row r by
    patch ``query_patch[r]`` (R,) int64, and the R*Mq points come out (:mod:`drape.sampling`)."""
    B = "B"
    f = "float32"
    Pout = "Q" if decoder_point_idx else P
    verts = [("cano_verts", [B, V, 3], f, False), ("posed_verts", [B, V, 3], f, False)]
    vel = [("velocity", [B, V, 3], f, False)] if motion else []
    return {
        "pose_encoder": {"inputs": verts + vel + ([("vertex_idx", ["N"], "int64", False)] if encoder_vertex_idx else []),
                         "outputs": [("pose_code", [B, "N" if encoder_vertex_idx else V, pose_dim], f, False)]},
        "shape_decoder": {
            "inputs": [("pose_code", [B, V, pose_dim], f, False), *verts, ("vtransf", [B, V, 3, 3], f, False),
                       ("code_global", [B, global_dim], f, False), ("code_local", [B, V, local_dim], f, False),
                       *([("point_idx", ["Q"], "int64", False)] if decoder_point_idx else [])],
            "outputs": [("points", [B, Pout, 3], f, False), ("normals", [B, Pout, 3], f, False)]},
        # the generator does not use cano_verts (grouping is baked); a graph may leave it out
        "generator": {
            "inputs": [("cano_verts", [B, V, 3], f, True), ("posed_verts", [B, V, 3], f, False),
                       ("code_global", [B, global_dim], f, False), ("grid", ["M", 2], f, False),
                       *([("query", ["R", "Mq", 2], f, False), ("query_patch", ["R"], "int64", False)]
                         if generator_plan else []), *vel],
            "outputs": [("points", [B, "RMq" if generator_plan else "KM", 3], f, False),
                        ("normals", [B, "RMq" if generator_plan else "KM", 3], f, False)]},
    }


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) of :func:`unit_grid` (n): powers of two give ``2^floor(log2 n / 2) x
    2^ceil(log2 n / 2)``, other counts ``round(sqrt n) x ceil(n / rows)``."""
    n = int(n)
    if n < 1:
        raise ValueError(f"unit_grid: need n >= 1, got {n}")
    rows = 2 ** int(math.floor(math.log2(n) / 2)) if n & (n - 1) == 0 else max(int(round(math.sqrt(n))), 1)
    return rows, int(math.ceil(n / rows))


def unit_grid(n: int) -> np.ndarray:
    """The generator's patch grid of ``n`` points on [-1, 1]^2, float32 (n, 2).

    The lattice of :func:`grid_shape`, truncated to ``n`` points; rows vary the first coordinate.
    The same values as ``models.networks.unit_grid`` (tested; equal to 1 ulp, since
    torch.linspace's float32 rounding depends on the CPU's vector width).
    """
    rows, cols = grid_shape(n)
    u = np.linspace(-1.0, 1.0, rows, dtype=np.float32) if rows > 1 else np.zeros(1, np.float32)
    v = np.linspace(-1.0, 1.0, cols, dtype=np.float32) if cols > 1 else np.zeros(1, np.float32)
    g = np.stack(np.meshgrid(u, v, indexing="ij"), -1).reshape(-1, 2)
    return np.ascontiguousarray(g[:int(n)], dtype=np.float32)


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of bytes (a graph read once: checked, then handed to the runtime)."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------------------ the manifest
# manifest.json as a pydantic model (strict types: "1" is not 1), written once: the loader validates
# with it, then checks the files it names.  Unknown fields are kept (a manifest may record more,
# e.g. parity figures, export provenance).


class _Spec(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)


class FileSpec(_Spec):
    """A file of the bundle: a relative path and its sha256 (hex)."""

    file: str
    sha256: str


class TemplateSpec(FileSpec):
    id: str
    num_verts: int
    num_faces: int
    num_points: int
    up_axis: str
    front_axis: str
    units: str


class GarmentSpec(_Spec):
    name: str
    index: int
    description: str
    length: float | None
    flare: float | None
    tightness: float | None
    num_generated: int = Field(ge=0)


class CodesSpec(FileSpec):
    global_dim: int
    local_dim: int


class TensorSpec(_Spec):
    name: str
    shape: list[int | str]
    dtype: str


class GraphSpec(FileSpec):
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]


class VariantGraphSpec(FileSpec):
    """A variant's graph: the file; inputs and outputs default to the fp32 graph's."""

    inputs: list[TensorSpec] | None = None
    outputs: list[TensorSpec] | None = None


class VariantSpec(_Spec):
    graphs: dict[str, VariantGraphSpec]


class GeneratorSpec(_Spec):
    patches: int = Field(ge=1)
    default_grid: list[int] = Field(min_length=2, max_length=2)


class StableSpec(FileSpec):
    """The stable subsets chosen at export (``stable.npz``: one ascending index array per garment
    name into that garment's merged cloud), for the default body at ``num_points``."""

    num_points: int = Field(ge=1)
    body: Literal["default"]


class TrainingSpec(_Spec):
    preset: str
    variant: Literal[MODEL_VARIANTS]  # type: ignore[valid-type]


class Manifest(_Spec):
    """manifest.json, format version :data:`FORMAT_VERSION` (docs/BUNDLE.md)."""

    format_version: int  # == FORMAT_VERSION (checked first, by parse_manifest)
    name: str
    opset: int
    onnxruntime_version: str
    num_output_points: int
    parity: dict
    training: TrainingSpec
    template: TemplateSpec
    garments: list[GarmentSpec] = Field(min_length=1)
    codes: CodesSpec
    examples: FileSpec
    graphs: dict[str, GraphSpec]
    generator: GeneratorSpec | None = None
    variants: dict[str, VariantSpec] = Field(default_factory=dict)
    stable: StableSpec | None = None


class ManifestError(ValueError):
    """manifest.json does not match :class:`Manifest`; the message names the field."""


_TYPE_NAMES = {"int_type": "int", "int_parsing": "int", "string_type": "str", "dict_type": "object",
               "model_type": "object", "list_type": "list", "float_type": "number", "bool_type": "bool",
               "model_attributes_type": "object"}


def _loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("int", "str", "float", "none", "function-after", "nullable") or "[" in str(part):
            continue  # union branch names pydantic adds to the location
        else:
            out += ("." if out else "") + str(part)
    return out


def parse_manifest(obj) -> Manifest:
    """A parsed manifest.json -> :class:`Manifest`, or :class:`ManifestError` naming the first bad field
    (``missing field 'codes.global_dim'``, ``field 'opset' must be int, got str '18'``, ...)."""
    if not isinstance(obj, dict):
        raise ManifestError(f"must be a JSON object, got {type(obj).__name__}")
    v = obj.get("format_version")
    if isinstance(v, int) and not isinstance(v, bool) and v != FORMAT_VERSION:
        raise ManifestError(f"format_version {v} is not supported (this loader reads {FORMAT_VERSION})")
    try:
        return Manifest.model_validate(obj)
    except ValidationError as e:
        err = e.errors(include_url=False)[0]
        where, kind = _loc(err["loc"]), err["type"]
        if kind == "missing":
            raise ManifestError(f"missing field '{where}'") from None
        got = err.get("input")
        if kind in _TYPE_NAMES:
            raise ManifestError(f"field '{where}' must be {_TYPE_NAMES[kind]}, got {type(got).__name__} "
                                f"{got!r:.60}") from None
        raise ManifestError(f"field '{where}': {err['msg']}, got {got!r:.60}") from None
