"""Bundles for the service tests.

:func:`service_bundle` returns a complete bundle folder (docs/BUNDLE.md):

* ``export.testing.make_smoke_bundle`` (the exporter's smoke model on the toy template) when that
  module exists;
* otherwise :func:`make_fake_bundle`: the same files with small hand-written ONNX graphs (built
  with ``onnx.helper``, no torch) that have the bundle's exact input/output names and shapes and
  behave like the real graphs where the service's guarantees depend on it: points follow the posed
  body, offsets are rotated by the interpolated ``vtransf``, the garment codes change the result,
  and region-0 offsets are zero.

The fake bundle is also handy where a test needs garments with known cut maps.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from models.toy import GARMENTS, cut_map, make_toy_template, pose_body

K_PATCHES = 8
POSE_DIM, GLOBAL_DIM, LOCAL_DIM = 8, 6, 4
FAKE_GARMENTS = ("skirt", "dress", "short-skirt")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


_BUNDLES: dict[str, Path] = {}


def service_bundle(tmp_dir: Path, prefer_smoke: bool | None = None) -> Path:
    """A bundle folder under ``tmp_dir``: the exporter's smoke bundle if available, else the fake one.

    Built once per process (later calls return the same folder).  ``DRAPE_TEST_FAKE_BUNDLE=1``
    forces the fake bundle.
    """
    if prefer_smoke is None:
        prefer_smoke = os.environ.get("DRAPE_TEST_FAKE_BUNDLE", "") not in ("1", "true")
    kind = "smoke" if prefer_smoke else "fake"
    if kind in _BUNDLES and (_BUNDLES[kind] / "manifest.json").exists():
        return _BUNDLES[kind]
    path = None
    if prefer_smoke:
        try:
            from export.testing import make_smoke_bundle
        except ImportError:
            pass
        else:
            path = Path(make_smoke_bundle(Path(tmp_dir)))
    if path is None:
        kind = "fake"
        path = make_fake_bundle(Path(tmp_dir) / "fake_bundle")
    _BUNDLES[kind] = path
    return path


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    """The service tests' bundle (smoke bundle when the exporter is present)."""
    return service_bundle(tmp_path_factory.getbasetemp() / "service_bundle")


@pytest.fixture(scope="session")
def fake_bundle_dir(tmp_path_factory) -> Path:
    """The fake bundle (three garments with known cut maps, hand-written graphs)."""
    return make_fake_bundle(tmp_path_factory.getbasetemp() / "service_fake_bundle")


def make_client(bundle: Path, **settings):
    """A TestClient (lifespan run, warm-up done) for a bundle; use as a context manager.

    Precision is fp32 unless a test asks for another: the service's default (``auto``) runs bf16
    where the CPU has it, so a test comparing numbers would depend on the machine; the default
    itself is tested in tests/test_service_app.py (``test_default_precision_*``).  Coverage is off
    unless a test asks: the default (``stable``) appends a number of points that varies per frame,
    which the tests of exact counts and of transports agreeing do not expect; it is tested on every
    transport in tests/test_service_app.py (``test_stable_coverage_*``)."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    kw = {"bundle": bundle, "warmup": "blocking", "log_level": "warning", "precision": "fp32", "coverage": "off",
          **settings}
    return TestClient(create_app(Settings(_env_file=None, **kw)))


# ------------------------------------------------------------------------------------ fake graphs
def _graphs(tpl, seed: int = 0):
    import onnx
    from onnx import TensorProto as T
    from onnx import helper as h
    from onnx import numpy_helper as nh

    rng = np.random.default_rng(seed)
    V, P = tpl.num_verts, tpl.num_points
    tri = tpl.faces[tpl.point_face].astype(np.int64)  # (P, 3)
    bary = tpl.point_bary.astype(np.float32)
    from drape.template import UNCLOTHED_PARTS

    free = (~tpl.part_mask(UNCLOTHED_PARTS, points=True)).astype(np.float32)[:, None]  # (P, 1)
    legs = np.flatnonzero(tpl.part_mask(("left_upper_leg", "right_upper_leg"))).astype(np.int64)

    def const(name, a):
        return nh.from_array(np.asarray(a), name)

    def model(nodes, inputs, outputs, inits, name):
        g = h.make_graph(nodes, name, inputs, outputs, inits)
        m = h.make_model(g, opset_imports=[h.make_opsetid("", 18)], producer_name="drape-tests")
        m.ir_version = 9
        onnx.checker.check_model(m, full_check=True)
        return m

    def vi(name, shape):
        return h.make_tensor_value_info(name, T.FLOAT, shape)

    B = "B"
    cano_in, posed_in = vi("cano_verts", [B, V, 3]), vi("posed_verts", [B, V, 3])

    # (1) pose encoder: tanh(cat(cano, posed) @ W)
    pe = model(
        [h.make_node("Concat", ["cano_verts", "posed_verts"], ["x"], axis=-1),
         h.make_node("MatMul", ["x", "W"], ["y"]),
         h.make_node("Tanh", ["y"], ["pose_code"])],
        [cano_in, posed_in], [vi("pose_code", [B, V, POSE_DIM])],
        [const("W", rng.normal(0, 1, (6, POSE_DIM)).astype(np.float32))], "pose_encoder")

    # (2) shape decoder: interpolate posed points and vtransf at the body points; a local offset
    # from the pose code, the local and the global code, rotated by vtransf, x 0.01, zero on region 0
    nodes = [
        h.make_node("Gather", ["posed_verts", "tri_flat"], ["pc"], axis=1),           # (B, 3P, 3)
        h.make_node("Reshape", ["pc", "shape_p33"], ["pc4"]),                          # (B, P, 3, 3)
        h.make_node("Mul", ["pc4", "bary3"], ["pcw"]),
        h.make_node("ReduceSum", ["pcw", "ax2"], ["posed_pts"], keepdims=0),          # (B, P, 3)
        h.make_node("Gather", ["vtransf", "tri_flat"], ["vt"], axis=1),                # (B, 3P, 3, 3)
        h.make_node("Reshape", ["vt", "shape_p333"], ["vt5"]),                         # (B, P, 3, 3, 3)
        h.make_node("Mul", ["vt5", "bary4"], ["vtw"]),
        h.make_node("ReduceSum", ["vtw", "ax2"], ["transf"], keepdims=0),             # (B, P, 3, 3)
        h.make_node("Gather", ["pose_code", "tri0"], ["pcode"], axis=1),              # (B, P, C)
        h.make_node("Gather", ["code_local", "tri0"], ["lcode"], axis=1),             # (B, P, Cl)
        h.make_node("MatMul", ["pcode", "Wp"], ["a"]),
        h.make_node("MatMul", ["lcode", "Wl"], ["b"]),
        h.make_node("MatMul", ["code_global", "Wg"], ["c2"]),                          # (B, 3)
        h.make_node("Unsqueeze", ["c2", "ax1"], ["c"]),                                # (B, 1, 3)
        h.make_node("Add", ["a", "b"], ["ab"]),
        h.make_node("Add", ["ab", "c"], ["abc"]),
        h.make_node("Tanh", ["abc"], ["off_local"]),                                   # (B, P, 3)
        h.make_node("Unsqueeze", ["off_local", "axm1"], ["off_col"]),                  # (B, P, 3, 1)
        h.make_node("MatMul", ["transf", "off_col"], ["off_w4"]),
        h.make_node("Squeeze", ["off_w4", "axm1"], ["off_w"]),
        h.make_node("Mul", ["off_w", "scale_free"], ["off"]),
        h.make_node("Add", ["posed_pts", "off"], ["points"]),
        h.make_node("Mul", ["off_local", "k01"], ["nl_small"]),
        h.make_node("Add", ["nl_small", "ez"], ["nl"]),
        h.make_node("Unsqueeze", ["nl", "axm1"], ["nl_col"]),
        h.make_node("MatMul", ["transf", "nl_col"], ["nw4"]),
        h.make_node("Squeeze", ["nw4", "axm1"], ["nw"]),
        h.make_node("Mul", ["nw", "nw"], ["nw2"]),
        h.make_node("ReduceSum", ["nw2", "axm1"], ["nn"], keepdims=1),
        h.make_node("Sqrt", ["nn"], ["nlen"]),
        h.make_node("Div", ["nw", "nlen"], ["normals"]),
    ]
    inits = [
        const("tri_flat", tri.reshape(-1)), const("tri0", tri[:, 0].copy()),
        const("shape_p33", np.array([-1, P, 3, 3], np.int64)), const("shape_p333", np.array([-1, P, 3, 3, 3], np.int64)),
        const("bary3", bary[:, :, None]), const("bary4", bary[:, :, None, None]),
        const("ax1", np.array([1], np.int64)), const("ax2", np.array([2], np.int64)),
        const("axm1", np.array([-1], np.int64)),
        const("Wp", rng.normal(0, 0.5, (POSE_DIM, 3)).astype(np.float32)),
        const("Wl", rng.normal(0, 1.0, (LOCAL_DIM, 3)).astype(np.float32)),
        const("Wg", rng.normal(0, 1.0, (GLOBAL_DIM, 3)).astype(np.float32)),
        const("scale_free", (0.01 * free).astype(np.float32)),
        const("k01", np.float32(0.1)), const("ez", np.array([0, 0, 1], np.float32)),
    ]
    sd = model(nodes, [vi("pose_code", [B, V, POSE_DIM]), cano_in, posed_in, vi("vtransf", [B, V, 3, 3]),
                       vi("code_global", [B, GLOBAL_DIM]), vi("code_local", [B, V, LOCAL_DIM])],
               [vi("points", [B, P, 3]), vi("normals", [B, P, 3])], inits, "shape_decoder")

    # (3) generator: K flat patches around the upper legs' centre, scaled by the garment code;
    # the cano input is unused (as in the real graph), so it is left out of the graph's inputs
    centres = np.stack([[0.25 * np.cos(a), 0.25 * np.sin(a), -0.2] for a in
                        np.linspace(0, 2 * np.pi, K_PATCHES, endpoint=False)]).astype(np.float32)
    nodes = [
        h.make_node("MatMul", ["grid", "E"], ["g3"]),                                  # (M, 3)
        h.make_node("Unsqueeze", ["g3", "ax0"], ["g3u"]),                              # (1, M, 3)
        h.make_node("Add", ["g3u", "centres"], ["patches"]),                           # (K, M, 3)
        h.make_node("Reshape", ["patches", "shape_k3"], ["flat"]),                     # (1, KM, 3)
        h.make_node("MatMul", ["code_global", "Ws"], ["s0"]),                          # (B, 1)
        h.make_node("Tanh", ["s0"], ["s1"]),
        h.make_node("Mul", ["s1", "k02"], ["s2"]),
        h.make_node("Add", ["s2", "one"], ["s"]),
        h.make_node("Unsqueeze", ["s", "ax1"], ["s3"]),                                # (B, 1, 1)
        h.make_node("Mul", ["flat", "s3"], ["scaled"]),                                # (B, KM, 3)
        h.make_node("Gather", ["posed_verts", "legs"], ["lp"], axis=1),
        h.make_node("ReduceMean", ["lp", "ax1"], ["anchor"], keepdims=1),             # (B, 1, 3)
        h.make_node("Add", ["scaled", "anchor"], ["points"]),
        h.make_node("Mul", ["flat", "radial"], ["nr"]),
        h.make_node("Add", ["nr", "eps_z"], ["nr2"]),
        h.make_node("Mul", ["nr2", "nr2"], ["nsq"]),
        h.make_node("ReduceSum", ["nsq", "axm1"], ["nsum"], keepdims=1),
        h.make_node("Sqrt", ["nsum"], ["nlen"]),
        h.make_node("Div", ["nr2", "nlen"], ["n1"]),
        h.make_node("Mul", ["n1", "s3"], ["n2"]),  # broadcast to (B, KM, 3); s > 0 keeps the unit length after /|.|
        h.make_node("Mul", ["n2", "n2"], ["n2sq"]),
        h.make_node("ReduceSum", ["n2sq", "axm1"], ["n2sum"], keepdims=1),
        h.make_node("Sqrt", ["n2sum"], ["n2len"]),
        h.make_node("Div", ["n2", "n2len"], ["normals"]),
    ]
    inits = [
        const("E", np.array([[0.08, 0, 0], [0, 0, 0.15]], np.float32)),
        const("centres", centres[:, None, :]), const("shape_k3", np.array([1, -1, 3], np.int64)),
        const("Ws", rng.normal(0, 1, (GLOBAL_DIM, 1)).astype(np.float32)),
        const("k02", np.float32(0.2)), const("one", np.float32(1.0)),
        const("ax0", np.array([0], np.int64)), const("ax1", np.array([1], np.int64)),
        const("axm1", np.array([-1], np.int64)), const("legs", legs),
        const("radial", np.array([1, 1, 0], np.float32)), const("eps_z", np.array([0, 0, 1e-3], np.float32)),
    ]
    gen = model(nodes, [posed_in, vi("code_global", [B, GLOBAL_DIM]), vi("grid", ["M", 2])],
                [vi("points", [B, "KM", 3]), vi("normals", [B, "KM", 3])], inits, "generator")
    return {"pose_encoder": pe, "shape_decoder": sd, "generator": gen}


def _io_spec(m) -> dict:
    def one(v):
        dims = [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
        return {"name": v.name, "shape": dims, "dtype": "float32"}

    return {"inputs": [one(v) for v in m.graph.input], "outputs": [one(v) for v in m.graph.output]}


def make_fake_bundle(out: Path, garments=FAKE_GARMENTS, seed: int = 0, template=None) -> Path:
    """Write the fake bundle (see the module docstring) into ``out`` and return it.

    ``template``: a BodyTemplate to use instead of the toy body (e.g. the Anny template, for the
    ``pose`` input and full-size timings).
    """
    import onnx

    out = Path(out)
    if (out / "manifest.json").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    tpl = template if template is not None else make_toy_template(num_points=2000, seed=seed)
    tpl.save(out / "template.npz")
    rng = np.random.default_rng(seed)
    G = len(garments)
    code_global = rng.normal(0, 1, (G, GLOBAL_DIM)).astype(np.float32)
    code_local = rng.normal(0, 1, (G, tpl.num_verts, LOCAL_DIM)).astype(np.float32)
    cuts = np.stack([cut_map(tpl, g) for g in garments]).astype(np.uint8)
    np.savez(out / "garments.npz", code_global=code_global, code_local=code_local, cut_maps=cuts)
    # example bodies: toy poses (legs swinging, turned, moved)
    poses = [(0.0, 0.0, (0, 0, 0)), (0.6, 0.3, (0.2, -0.1, 0.05)), (-2.0, -0.4, (1.0, 2.0, 0.0))]
    verts = np.stack([pose_body(tpl, tpl.verts, y, s, t)[0] for y, s, t in poses]).astype(np.float32)
    np.savez(out / "examples.npz", vertices=verts, cano_verts=tpl.verts, names=np.array(["rest", "stride", "turned"]))
    graphs = {}
    for name, m in _graphs(tpl, seed).items():
        onnx.save(m, out / f"{name}.onnx")
        graphs[name] = {"file": f"{name}.onnx", "sha256": _sha256(out / f"{name}.onnx"), **_io_spec(m)}
    manifest = {
        "format_version": 1,
        "name": "fake",
        "template": {"id": tpl.template_id, "file": "template.npz", "sha256": _sha256(out / "template.npz"),
                     "num_verts": tpl.num_verts, "num_faces": tpl.num_faces, "num_points": tpl.num_points,
                     "up_axis": tpl.up_axis, "front_axis": tpl.front_axis, "units": "m"},
        "garments": [{"name": g, "description": f"toy {g}", "length": float(GARMENTS[g][0] - GARMENTS[g][2]),
                      "flare": float(GARMENTS[g][3] - GARMENTS[g][1]), "tightness": 0.0,
                      "num_generated": int(GARMENTS[g][4]), "index": i} for i, g in enumerate(garments)],
        "codes": {"file": "garments.npz", "sha256": _sha256(out / "garments.npz"), "global_dim": GLOBAL_DIM,
                  "local_dim": LOCAL_DIM},
        "generator": {"patches": K_PATCHES, "default_grid": [4, 8]},
        "num_output_points": 1800 if template is None else 40000,
        "graphs": graphs,
        "variants": {},
        "opset": 18,
        "onnxruntime_version": "1.32.0",
        "parity": {},
        "training": {"preset": "fake", "variant": "hybrid", "data": "models/toy.py", "checkpoint": None, "metrics": {}},
        "examples": {"file": "examples.npz", "sha256": _sha256(out / "examples.npz")},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out
