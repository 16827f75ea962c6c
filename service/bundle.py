"""Load and verify a model bundle (docs/BUNDLE.md).  numpy + onnxruntime + json + hashlib only.

    from service.bundle import Bundle
    b = Bundle.load("models/bundles/default")          # raises BundleError if anything is off
    sessions = b.sessions("fp32", options=opts, providers=["CPUExecutionProvider"])
    g = b.garment_index("knee_skirt")
    code_global, code_local = b.codes(g)                # (Cg,), (V, Cl)
    grid = b.grid_for(g)                                 # (M, 2) float32 for the generator

:meth:`Bundle.load` checks, before anything is used:

* ``manifest.json``: valid JSON and a :class:`drape.bundle_format.Manifest` (pydantic, strict
  types; ``format_version`` 1), so every required field is present with the right type;
* every file the manifest names (template, codes, examples, each graph of each variant): present,
  inside the bundle folder, and its sha256 equal to the manifest's; each is read once and parsed
  from the bytes that were hashed, and :meth:`Bundle.graph_bytes` gives the runtime the graph's
  bytes checked again (never a path to reopen after the check);
* ``template.npz`` loads as a :class:`drape.template.BodyTemplate` whose id, vertex, face and
  body-point counts and axes are the manifest's; ``garments.npz`` and ``examples.npz`` hold the
  documented arrays with the documented shapes and dtypes (loaded without pickle);
* each ONNX file (read with a small protobuf wire-format reader, no ``onnx`` package): the
  standard-domain opset equals the manifest's ``opset``, no operator domain outside the standard
  one (``com.microsoft`` is allowed in the int8 variant, whose dynamic quantisation may use it), no
  control flow (Loop/If/Scan), and the graph's inputs and outputs (names, order, dtypes, shapes)
  equal the manifest's, which in turn must be the documented ones for this template and these
  codes (``B`` batch, ``M`` grid points, ``KM`` generated points, the rest fixed numbers).

Any failure raises :class:`BundleError` whose message starts with the file and says the problem,
e.g. ``shape_decoder.onnx: sha256 mismatch (manifest 12ab..., file 9f3c...)``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drape.bundle_format import (BASE_VARIANT, CONTROL_FLOW, FORMAT_VERSION, GRAPH_NAMES, LABEL_GENERATED,  # noqa: F401
                                  MANIFEST, VARIANT_DOMAINS, GarmentSpec, GraphSpec, ManifestError, TensorInfo,
                                  TensorSpec,
                                  expected_graph_specs, grid_shape, parse_manifest, sha256_bytes, sha256_file,
                                  unit_grid)
from drape.merge import merged_count
from drape.template import BodyTemplate


# ONNX TensorProto.DataType -> numpy dtype name
_ONNX_DTYPES = {1: "float32", 2: "uint8", 3: "int8", 4: "uint16", 5: "int16", 6: "int32", 7: "int64", 8: "string",
                9: "bool", 10: "float16", 11: "float64", 12: "uint32", 13: "uint64", 16: "bfloat16"}


class BundleError(ValueError):
    """A bundle that must not be served.  ``file`` is the bundle-relative file, ``problem`` the why."""

    def __init__(self, file: str, problem: str):
        super().__init__(f"{file}: {problem}")
        self.file = file
        self.problem = problem


# ------------------------------------------------------------------------------------------ records


@dataclass(frozen=True)
class GraphInfo:
    """One ONNX graph of one variant, as verified."""

    name: str
    variant: str
    file: Path
    sha256: str
    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]
    opsets: dict
    ir_version: int

    @property
    def input_names(self) -> list[str]:
        return [t.name for t in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]


# ------------------------------------------------------------------------------------------ helpers


# --------------------------------------------------------------------- ONNX protobuf (wire format)


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7
        if shift > 70:
            raise ValueError("varint too long")


def _fields(buf: memoryview):
    """Yield (field number, wire type, value) of one message; LEN values are memoryviews."""
    i, n = 0, len(buf)
    while i < n:
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = bytes(buf[i:i + 8]), i + 8
        elif wt == 2:
            ln, i = _varint(buf, i)
            if i + ln > n:
                raise ValueError("truncated field")
            v, i = buf[i:i + ln], i + ln
        elif wt == 5:
            v, i = bytes(buf[i:i + 4]), i + 4
        else:
            raise ValueError(f"unsupported wire type {wt}")
        if i > n:
            raise ValueError("truncated message")
        yield num, wt, v


def _str(v) -> str:
    return bytes(v).decode("utf-8")


def _value_info(buf: memoryview) -> TensorInfo:
    name, dtype, shape = "", "undefined", None
    for num, wt, v in _fields(buf):
        if num == 1 and wt == 2:
            name = _str(v)
        elif num == 2 and wt == 2:  # TypeProto
            for tn, twt, tv in _fields(v):
                if tn == 1 and twt == 2:  # tensor_type
                    for kn, kwt, kv in _fields(tv):
                        if kn == 1 and kwt == 0:
                            dtype = _ONNX_DTYPES.get(kv, f"onnx-type-{kv}")
                        elif kn == 2 and kwt == 2:  # TensorShapeProto
                            shape = []
                            for dn, dwt, dv in _fields(kv):
                                if dn == 1 and dwt == 2:
                                    dim: Any = None
                                    for xn, xwt, xv in _fields(dv):
                                        if xn == 1 and xwt == 0:
                                            dim = xv if xv < 1 << 63 else xv - (1 << 64)
                                        elif xn == 2 and xwt == 2:
                                            dim = _str(xv)
                                    shape.append(dim)
                elif tn in (4, 5, 8, 9):
                    dtype = "non-tensor"
    return TensorInfo(name, tuple(shape) if shape is not None else None, dtype)


def read_onnx_header(data: bytes) -> dict:
    """What the loader checks of an ONNX ModelProto, parsed from its protobuf wire format.

    Returns:
        dict of ir_version (int), opsets ({domain: version}, "" for the standard domain),
        inputs / outputs (lists of :class:`TensorInfo`, initializers excluded), op_types (set of
        (domain, op_type)).
    """
    buf = memoryview(data)
    out = {"ir_version": None, "opsets": {}, "inputs": [], "outputs": [], "op_types": set()}
    graph = None
    for num, wt, v in _fields(buf):
        if num == 1 and wt == 0:
            out["ir_version"] = v
        elif num == 8 and wt == 2:
            domain, version = "", None
            for n2, w2, v2 in _fields(v):
                if n2 == 1 and w2 == 2:
                    domain = _str(v2)
                elif n2 == 2 and w2 == 0:
                    version = v2
            out["opsets"]["" if domain == "ai.onnx" else domain] = version
        elif num == 7 and wt == 2:
            graph = v
    if graph is None:
        raise ValueError("no graph in the model")
    inputs, initializers = [], set()
    for num, wt, v in _fields(graph):
        if num == 1 and wt == 2:  # NodeProto
            op, domain = "", ""
            for n2, w2, v2 in _fields(v):
                if n2 == 4 and w2 == 2:
                    op = _str(v2)
                elif n2 == 7 and w2 == 2:
                    domain = _str(v2)
            out["op_types"].add(("" if domain == "ai.onnx" else domain, op))
        elif num == 5 and wt == 2:  # TensorProto initializer: its name is field 8
            for n2, w2, v2 in _fields(v):
                if n2 == 8 and w2 == 2:
                    initializers.add(_str(v2))
        elif num == 11 and wt == 2:
            inputs.append(_value_info(v))
        elif num == 12 and wt == 2:
            out["outputs"].append(_value_info(v))
    out["inputs"] = [t for t in inputs if t.name not in initializers]
    return out


# ------------------------------------------------------------------------------------------ bundle


class Bundle:
    """A verified model bundle (use :meth:`load`).

    Attributes:
        path: the bundle folder.
        manifest: the parsed manifest.json (dict).
        name, format_version, opset: from the manifest.
        template: the :class:`drape.template.BodyTemplate` the model was trained on.
        garments: the manifest's :class:`GarmentSpec` entries in index order; ``garment_names`` their names.
        code_global: (G, Cg) float32; code_local: (G, V, Cl) float32; cut_maps: (G, P) uint8
            (0 unclothed, 1 deformed, 2 generated) -- row ``garment.index``.
        examples: dict of the examples.npz arrays: vertices (E, V, 3) float32 (world frame),
            cano_verts (V, 3), names (E,) and, in exported bundles, rest_verts (E, V, 3),
            vtransf (E, V, 3, 3), garments (E,).
        graphs: {graph name: :class:`GraphInfo`} of the fp32 graphs.
        variants: {variant name: {graph name: GraphInfo}} for "fp32" and every manifest variant
            (a variant may replace only some graphs; :meth:`graph` falls back to fp32).
        variant_info: {variant name: its manifest entry} (cd_change, speed_ratio, ...).
        model_variant: "hybrid" | "deform-only" | "no-cutmap" (how to merge, docs/BUNDLE.md).
        has_generator: whether a generator graph is present.
        num_patches (K), default_grid ([rows, cols]), num_output_points, pose_dim, global_dim,
        local_dim; training and parity (manifest dicts).
        stable_subsets: {garment name: (n,) int32 ascending indices into its merged cloud}, the
            stable subsets export chose for the default body at ``stable_num_points`` (empty when
            the manifest has no ``stable`` entry; the engine then chooses them itself).
    """

    def __init__(self, path: Path, manifest: dict):
        self.path = path
        self.manifest = manifest

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path) -> "Bundle":
        """Read and verify a bundle folder; raises :class:`BundleError` naming the file and the problem."""
        path = Path(path)
        mpath = path / MANIFEST
        if not path.is_dir():
            raise BundleError(str(path), "not a bundle folder (no such directory)")
        if not mpath.is_file():
            raise BundleError(MANIFEST, f"missing in {path}")
        try:
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise BundleError(MANIFEST, f"not valid JSON ({e})") from None
        if not isinstance(manifest, dict):
            raise BundleError(MANIFEST, "must be a JSON object")
        b = cls(path, manifest)
        b._verify()
        return b

    def _file(self, rel: str, sha: str, what: str) -> bytes:
        """A file the manifest names, read once: its bytes, after checking they hash to ``sha``."""
        if not rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise BundleError(MANIFEST, f"{what}: file must be a relative path inside the bundle, got {rel!r}")
        p = self.path / rel
        if not p.is_file():
            raise BundleError(rel, f"missing (named by {what} in {MANIFEST})")
        if len(sha) != 64 or any(ch not in "0123456789abcdefABCDEF" for ch in sha):
            raise BundleError(MANIFEST, f"{what}: sha256 must be 64 hex digits, got {sha!r:.70}")
        try:
            data = p.read_bytes()
        except OSError as e:
            raise BundleError(rel, f"unreadable ({e})") from None
        actual = sha256_bytes(data)
        if actual != sha.lower():
            raise BundleError(rel, f"sha256 mismatch (manifest {sha[:12]}..., file {actual[:12]}...)")
        return data

    def _verify(self) -> None:
        try:
            spec = parse_manifest(self.manifest)
        except ManifestError as e:
            raise BundleError(MANIFEST, str(e)) from None
        self.spec = spec
        self.format_version, self.name, self.opset = spec.format_version, spec.name, spec.opset
        self.parity, self.training = spec.parity, self.manifest["training"]
        self.model_variant = spec.training.variant
        self.num_output_points = spec.num_output_points

        # template
        t = spec.template
        tdata = self._file(t.file, t.sha256, "template")
        try:
            self.template = BodyTemplate.load(io.BytesIO(tdata))
        except Exception as e:  # noqa: BLE001 - any failure to read is a broken bundle
            raise BundleError(t.file, f"not a valid template ({e})") from None
        tpl = self.template
        for k, actual in (("id", tpl.template_id), ("num_verts", tpl.num_verts), ("num_faces", tpl.num_faces),
                          ("num_points", tpl.num_points), ("up_axis", tpl.up_axis), ("front_axis", tpl.front_axis)):
            if getattr(t, k) != actual:
                raise BundleError(t.file, f"{k} is {actual!r} but the manifest says template.{k} = {getattr(t, k)!r}")
        if t.units != "m":
            raise BundleError(MANIFEST, f"template.units must be 'm', got {t.units!r}")
        V, P = tpl.num_verts, tpl.num_points

        # garments and codes
        infos = list(spec.garments)
        G = len(infos)
        if sorted(g.index for g in infos) != list(range(G)):
            raise BundleError(MANIFEST, f"garment indices must be 0..{G - 1} once each, got {[g.index for g in infos]}")
        if len({g.name for g in infos}) != G:
            raise BundleError(MANIFEST, "garment names must be unique")
        self.garments = sorted(infos, key=lambda g: g.index)
        self.garment_names = [g.name for g in self.garments]

        c = spec.codes
        self.global_dim, self.local_dim = c.global_dim, c.local_dim
        arrays = self._npz(self._file(c.file, c.sha256, "codes"), c.file, {
            "code_global": ((G, self.global_dim), "float32"),
            "code_local": ((G, V, self.local_dim), "float32"),
            "cut_maps": ((G, P), "uint8")})
        if arrays["cut_maps"].size and arrays["cut_maps"].max() > LABEL_GENERATED:
            raise BundleError(c.file, "cut_maps values must be 0, 1 or 2")
        for k in ("code_global", "code_local"):
            if not np.isfinite(arrays[k]).all():
                raise BundleError(c.file, f"{k} has non-finite values")
        self.code_global, self.code_local, self.cut_maps = arrays["code_global"], arrays["code_local"], arrays["cut_maps"]

        # examples
        e = spec.examples
        ex = self._npz(self._file(e.file, e.sha256, "examples"), e.file, {"vertices": ((None, V, 3), "float32"), "cano_verts": ((V, 3), "float32"),
                                       "names": ((None,), "str")}, optional={
            "rest_verts": ((None, V, 3), "float32"), "vtransf": ((None, V, 3, 3), "float32"),
            "garments": ((None,), "str")})
        E = len(ex["vertices"])
        for k, a in ex.items():
            if k != "cano_verts" and len(a) != E:
                raise BundleError(e.file, f"{k} has {len(a)} rows, vertices has {E}")
        self.examples = ex

        # graphs
        graphs = spec.graphs
        for g in ("pose_encoder", "shape_decoder"):
            if g not in graphs:
                raise BundleError(MANIFEST, f"missing field 'graphs.{g}'")
        unknown = set(graphs) - set(GRAPH_NAMES)
        if unknown:
            raise BundleError(MANIFEST, f"unknown graphs {sorted(unknown)} (known: {', '.join(GRAPH_NAMES)})")
        self.has_generator = "generator" in graphs
        if self.model_variant == "deform-only" and self.has_generator:
            raise BundleError(MANIFEST, "a deform-only model has no generator graph")
        if self.model_variant != "deform-only" and not self.has_generator:
            raise BundleError(MANIFEST, f"missing field 'graphs.generator' (training.variant {self.model_variant})")
        if self.has_generator:
            if spec.generator is None:
                raise BundleError(MANIFEST, "missing field 'generator'")
            if not all(x > 0 for x in spec.generator.default_grid):
                raise BundleError(MANIFEST, f"generator.default_grid must be [rows, cols], got {spec.generator.default_grid}")
            self.num_patches, self.default_grid = spec.generator.patches, list(spec.generator.default_grid)
        else:
            self.num_patches, self.default_grid = 0, []
        pe_out = graphs["pose_encoder"].outputs
        if not pe_out or len(pe_out[0].shape) != 3 or not isinstance(pe_out[0].shape[2], int):
            raise BundleError(MANIFEST, f"graphs.pose_encoder.outputs[0] must be pose_code (B, V, C), "
                                        f"got {[t.model_dump() for t in pe_out]!r:.120}")
        self.pose_dim = pe_out[0].shape[2]
        # a shape decoder rewritten to decode only the points asked for (export.rewrite) takes point_idx
        gathered = any(t.name == "point_idx" for t in graphs["shape_decoder"].inputs)
        # a pose encoder rewritten to code only the vertices asked for takes vertex_idx
        coded = any(t.name == "vertex_idx" for t in graphs["pose_encoder"].inputs)
        # a model.motion bundle's pose encoder (and generator) take the body's vertex velocity
        self.motion = any(t.name == "velocity" for t in graphs["pose_encoder"].inputs)
        # how far back the velocity is read (the model's motion_lag, seconds; 0: the frame before)
        lag = ((self.training or {}).get("model") or {}).get("motion_lag", 0.0) if self.motion else 0.0
        if isinstance(lag, bool) or not isinstance(lag, (int, float)) or not 0.0 <= lag <= 1.0:
            raise BundleError(MANIFEST, f"training.model.motion_lag must be seconds in [0, 1], got {lag!r}")
        self.motion_lag = float(lag)
        # a generator that decodes sampling-plan rows (drape.sampling) takes query and query_patch
        self.generator_plan = self.has_generator and any(t.name == "query" for t in graphs["generator"].inputs)
        expected = expected_graph_specs(V, P, self.pose_dim, self.global_dim, self.local_dim, gathered, coded,
                                        self.motion, self.generator_plan)
        self.graphs = {}
        for gname, gspec in graphs.items():
            self.graphs[gname] = self._graph(gname, BASE_VARIANT, gspec, expected[gname], f"graphs.{gname}.")
        self.variants = {BASE_VARIANT: dict(self.graphs)}
        self.variant_info = {BASE_VARIANT: {}}
        for vname, v in spec.variants.items():
            w = f"variants.{vname}."
            if vname == BASE_VARIANT:
                raise BundleError(MANIFEST, f"variant name {BASE_VARIANT!r} is reserved for the graphs")
            bad = set(v.graphs) - set(self.graphs)
            if bad:
                raise BundleError(MANIFEST, f"{w}graphs names graphs the bundle lacks: {sorted(bad)}")
            self.variants[vname] = {}
            for gname, vg in v.graphs.items():
                base = self.graphs[gname]
                full = GraphSpec(file=vg.file, sha256=vg.sha256,
                                 inputs=vg.inputs if vg.inputs is not None else [TensorSpec(**t.to_json()) for t in base.inputs],
                                 outputs=vg.outputs if vg.outputs is not None else [TensorSpec(**t.to_json()) for t in base.outputs])
                self.variants[vname][gname] = self._graph(gname, vname, full, expected[gname], f"{w}graphs.{gname}.")
            self.variant_info[vname] = {k: val for k, val in self.manifest["variants"][vname].items() if k != "graphs"}

        # the sampling plans chosen at export (drape.sampling; a plan graph's statistics grid)
        self.plans: dict = {}
        self.stats_grid = None
        if self.generator_plan:
            self._load_plans(spec.generator.model_extra or {})

        # the stable subsets chosen at export (optional: without them every replica chooses its own)
        self.stable_subsets: dict[str, np.ndarray] = {}
        self.stable_num_points = None
        if spec.stable is not None:
            st = spec.stable
            arrays = self._npz(self._file(st.file, st.sha256, "stable"), st.file,
                               {g.name: ((None,), "int32") for g in self.garments})
            for g in self.garments:
                idx = arrays[g.name]
                total = merged_count(self.cut_maps[g.index], g.num_generated, self.model_variant)
                want = min(st.num_points, total)
                if len(idx) != want:
                    raise BundleError(st.file, f"array '{g.name}' must hold {want} indices (min(num_points "
                                               f"{st.num_points}, {total} merged points)), got {len(idx)}")
                if len(idx) and (idx[0] < 0 or idx[-1] >= total or (np.diff(idx) <= 0).any()):
                    raise BundleError(st.file, f"array '{g.name}' must be ascending distinct indices in "
                                               f"0..{total - 1} (garment {g.name}'s merged points)")
                idx.setflags(write=False)
            self.stable_subsets, self.stable_num_points = {g.name: arrays[g.name] for g in self.garments}, st.num_points

    def _load_plans(self, gen: dict) -> None:
        """``generator.stats_grid`` ({reference, rows, cols}) and ``generator.plans`` ({file, sha256}):
        a plan per garment whose kept points are its ``num_generated``, rows decoded by patches 0..K-1."""
        from drape.sampling import check, stats_grid

        sg = gen.get("stats_grid")
        if not isinstance(sg, dict) or not all(isinstance(sg.get(k), int) and sg.get(k) > 0
                                               for k in ("reference", "rows", "cols")):
            raise BundleError(MANIFEST, f"generator.stats_grid must be {{reference, rows, cols}} positive "
                                        f"integers for a generator with a query input, got {sg!r:.120}")
        self.stats_grid = stats_grid(sg["reference"], sg["rows"], sg["cols"])
        self.stats_grid.setflags(write=False)
        pl = gen.get("plans")
        if pl is None:
            return
        if not isinstance(pl, dict) or not isinstance(pl.get("file"), str) or not isinstance(pl.get("sha256"), str):
            raise BundleError(MANIFEST, f"generator.plans must be {{file, sha256}}, got {pl!r:.120}")
        spec = {}
        for g in self.garments:
            spec.update({f"{g.name}.query": ((None, None, 2), "float32"), f"{g.name}.query_patch": ((None,), "int64"),
                         f"{g.name}.keep": ((None,), "int64")})
        data = self._npz(self._file(pl["file"], pl["sha256"], "generator.plans"), pl["file"], {}, spec)
        for g in self.garments:
            parts = [data.get(f"{g.name}.{k}") for k in ("query", "query_patch", "keep")]
            if all(a is None for a in parts):
                continue
            if any(a is None for a in parts):
                raise BundleError(pl["file"], f"garment {g.name}: needs query, query_patch and keep")
            try:
                plan = check(g.name, *parts, patches=self.num_patches, num_generated=g.num_generated)
            except ValueError as e:
                raise BundleError(pl["file"], str(e)) from None
            for a in (plan.query, plan.query_patch, plan.keep):
                a.setflags(write=False)
            self.plans[g.name] = plan

    def _npz(self, data: bytes, rel: str, required: dict, optional: dict | None = None) -> dict[str, np.ndarray]:
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as e:  # noqa: BLE001
            raise BundleError(rel, f"not a readable .npz ({e})") from None
        out = {}
        with z:
            for key, (shape, dtype) in {**required, **(optional or {})}.items():
                if key not in z.files:
                    if key in required:
                        raise BundleError(rel, f"missing array '{key}'")
                    continue
                try:
                    a = z[key]
                except Exception as e:  # noqa: BLE001
                    raise BundleError(rel, f"array '{key}' unreadable ({e})") from None
                ok_dtype = a.dtype.kind == "U" if dtype == "str" else a.dtype == np.dtype(dtype)
                ok_shape = a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))
                if not (ok_dtype and ok_shape):
                    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
                    raise BundleError(rel, f"array '{key}' must be {want} {dtype}, got {a.shape} {a.dtype}")
                out[key] = a
        return out

    def _graph(self, gname: str, variant: str, spec: GraphSpec, expected: dict, where: str) -> GraphInfo:
        rel, sha = spec.file, spec.sha256
        declared = {side: [TensorInfo(t.name, tuple(t.shape), t.dtype) for t in getattr(spec, side)]
                    for side in ("inputs", "outputs")}
        # the manifest's spec must be the documented one for this template and these codes
        for side in ("inputs", "outputs"):
            exp = {e[0]: e for e in expected[side]}
            names = [t.name for t in declared[side]]
            for t in declared[side]:
                if t.name not in exp:
                    raise BundleError(MANIFEST, f"{where}{side}: unexpected {t.name!r} "
                                                f"(documented: {', '.join(exp)})")
                _, shape, dtype, _ = exp[t.name]
                if list(t.shape) != shape or t.dtype != dtype:
                    raise BundleError(MANIFEST, f"{where}{side}: {t.name} is {list(t.shape)} {t.dtype}, expected "
                                                f"{shape} {dtype} for this template and these codes")
            missing = [e[0] for e in expected[side] if not e[3] and e[0] not in names]
            if missing:
                raise BundleError(MANIFEST, f"{where}{side}: missing {', '.join(missing)}")
            order = [e[0] for e in expected[side] if e[0] in names]
            if names != order:
                raise BundleError(MANIFEST, f"{where}{side}: order must be {order}, got {names}")
        data = self._file(rel, sha, f"{where[:-1]}")
        path = self.path / rel
        try:
            head = read_onnx_header(data)
        except ValueError as e:
            raise BundleError(rel, f"not a readable ONNX model ({e})") from None
        std = head["opsets"].get("")
        if std != self.opset:
            raise BundleError(rel, f"opset {std} but the manifest says opset {self.opset}")
        allowed = {""} | VARIANT_DOMAINS.get(variant, set())
        domains = {d for d, _ in head["op_types"]} | set(head["opsets"])
        if domains - allowed:
            raise BundleError(rel, f"uses operator domains {sorted(domains - allowed)} (allowed here: "
                                   f"{sorted(d or 'ai.onnx' for d in allowed)})")
        loops = {op for _, op in head["op_types"]} & CONTROL_FLOW
        if loops:
            raise BundleError(rel, f"has control flow ({', '.join(sorted(loops))}); bundle graphs must be static")
        for side in ("inputs", "outputs"):
            actual = [(t.name, list(t.shape) if t.shape is not None else None, t.dtype) for t in head[side]]
            want = [(t.name, list(t.shape), t.dtype) for t in declared[side]]
            if actual != want:
                for a, w in zip(actual + [None] * len(want), want + [None] * len(actual)):
                    if a != w:
                        break
                raise BundleError(rel, f"{side} in the file {_fmt(a)} differ from the manifest's {_fmt(w)}")
        return GraphInfo(gname, variant, path, sha.lower(), tuple(declared["inputs"]), tuple(declared["outputs"]),
                         dict(head["opsets"]), head["ir_version"])

    # ------------------------------------------------------------------ garments and codes
    def garment_index(self, garment: str | int) -> int:
        """Index of a garment given by name or index; KeyError listing the known ones."""
        if isinstance(garment, (int, np.integer)) and not isinstance(garment, bool):
            if 0 <= int(garment) < len(self.garments):
                return int(garment)
        elif garment in self.garment_names:
            return self.garment_names.index(garment)
        raise KeyError(f"unknown garment {garment!r}; this bundle has {', '.join(self.garment_names)}")

    def garment(self, garment: str | int) -> GarmentSpec:
        return self.garments[self.garment_index(garment)]

    def codes(self, garment: str | int) -> tuple[np.ndarray, np.ndarray]:
        """(code_global (Cg,), code_local (V, Cl)) float32 of a garment."""
        i = self.garment_index(garment)
        return self.code_global[i], self.code_local[i]

    def cut_map(self, garment: str | int) -> np.ndarray:
        """(P,) uint8 cut map of a garment (0 unclothed, 1 deformed, 2 generated)."""
        return self.cut_maps[self.garment_index(garment)]

    def points_per_patch(self, garment: str | int | None = None) -> int:
        """M for a garment: num_generated // K (at least 1); None: the default grid's rows x cols."""
        if not self.has_generator:
            raise ValueError("this bundle has no generator")
        if garment is None:
            return int(self.default_grid[0] * self.default_grid[1])
        return max(1, self.garment(garment).num_generated // self.num_patches)

    def grid(self, points_per_patch: int | None = None) -> np.ndarray:
        """(M, 2) float32 generator grid (:func:`unit_grid`); None: the default grid."""
        return unit_grid(self.points_per_patch() if points_per_patch is None else points_per_patch)

    def grid_for(self, garment: str | int) -> np.ndarray:
        """The grid that gives a garment its ``num_generated`` points (K * M of them)."""
        return unit_grid(self.points_per_patch(garment))

    # ------------------------------------------------------------------ graphs and sessions
    @property
    def variant_names(self) -> list[str]:
        return list(self.variants)

    def graph(self, name: str, variant: str = BASE_VARIANT) -> GraphInfo:
        """The GraphInfo of a graph in a variant (the fp32 graph where the variant has none)."""
        if variant not in self.variants:
            raise KeyError(f"unknown variant {variant!r}; this bundle has {', '.join(self.variants)}")
        if name not in self.graphs:
            raise KeyError(f"unknown graph {name!r}; this bundle has {', '.join(self.graphs)}")
        return self.variants[variant].get(name, self.graphs[name])

    def session(self, name: str, variant: str = BASE_VARIANT, options=None, providers=None,
                provider_options=None):
        """An ``onnxruntime.InferenceSession`` for one graph of a variant.

        The file is read once more and its sha256 checked again, and the session is built from
        exactly those bytes.

        Args:
            name: "pose_encoder" | "shape_decoder" | "generator".
            variant: "fp32" or a manifest variant (e.g. "int8").
            options: ``onnxruntime.SessionOptions`` (threads, optimisation level, ...) or None.
            providers: e.g. ["CPUExecutionProvider"] (default: that one alone).
            provider_options: passed through to InferenceSession.
        """
        import onnxruntime as ort

        return ort.InferenceSession(self.graph_bytes(name, variant), sess_options=options,
                                    providers=providers or ["CPUExecutionProvider"],
                                    provider_options=provider_options)

    def graph_bytes(self, name: str, variant: str = BASE_VARIANT) -> bytes:
        """The bytes of one graph, read once and checked against the manifest's sha256: build the
        runtime's session from these (not from the path, which could change after the check)."""
        info = self.graph(name, variant)
        rel = str(info.file.relative_to(self.path))
        try:
            data = info.file.read_bytes()
        except OSError as e:
            raise BundleError(rel, f"unreadable ({e})") from None
        actual = sha256_bytes(data)
        if actual != info.sha256:
            raise BundleError(rel, f"sha256 mismatch (manifest {info.sha256[:12]}..., file {actual[:12]}...)")
        return data

    def sessions(self, variant: str = BASE_VARIANT, options=None, providers=None, provider_options=None) -> dict:
        """{graph name: InferenceSession} of every graph of a variant."""
        return {g: self.session(g, variant, options, providers, provider_options) for g in self.graphs}

    def __repr__(self) -> str:
        return (f"Bundle({str(self.path)!r}, name={self.name!r}, template={self.template.template_id!r}, "
                f"garments={self.garment_names}, variants={self.variant_names})")


def _fmt(t) -> str:
    if t is None:
        return "(nothing)"
    name, shape, dtype = t
    return f"{name} {shape} {dtype}"
