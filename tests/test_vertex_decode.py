"""Decoding at the mesh vertices (drape.vertex_decode, graph_rewrite.vertex_points, the engine's
vertex path) against the exact per-point decoder, its reference."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from drape.vertex_decode import DEFAULT_RULE, VertexPlan, VertexRule, parse_rule, vertex_faces, vertex_tables

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from drape.graph_rewrite import POINT_IDX, gather_points, vertex_points  # noqa: E402
from drape.template import face_normals, vertex_normals  # noqa: E402
from export.rewrite import rewrite_bundle  # noqa: E402
from export.testing import make_smoke_bundle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "models" / "bundles" / "default"


def _session(model):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def _grid_mesh(n=6, seed=0):
    """A bumpy (n x n)-vertex sheet: verts (n*n, 3), faces (2 (n-1)^2, 3)."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), 0.3 * rng.normal(size=n * n)], 1).astype(np.float64)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            f += [(a, b, c), (a, c, d)]
    return verts, np.array(f, np.int64)


def test_vertex_faces_pick_the_incident_face_nearest_the_vertex_normal():
    verts, faces = _grid_mesh()
    vf, vc = vertex_faces(verts, faces)
    assert (faces[vf, vc] == np.arange(len(verts))).all()
    vn, fn = vertex_normals(verts, faces), face_normals(verts, faces)
    for v in range(len(verts)):  # brute force over the incident faces
        inc = np.flatnonzero((faces == v).any(1))
        best = inc[np.argmax(fn[inc] @ vn[v])]
        assert np.isclose(fn[vf[v]] @ vn[v], fn[best] @ vn[v])
    tri, bary = vertex_tables(verts, faces)
    assert tri.shape == (len(verts), 3) and (bary.sum(1) == 1).all() and (tri[np.arange(len(verts)), vc] == np.arange(len(verts))).all()


def _rotations(rng, n):
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng).as_matrix()


def _plan(verts, faces, rng, P=300, n=120):
    pface = rng.integers(0, len(faces), P)
    bary = rng.dirichlet([1, 1, 1], P).astype(np.float32)
    idx = np.sort(rng.choice(P, n, replace=False))
    return VertexPlan(faces, pface, bary, idx, vertex_faces(verts, faces)[0]), pface, bary, idx


def test_plan_blend_equals_the_plain_weighted_sum():
    verts, faces = _grid_mesh(8)
    rng = np.random.default_rng(1)
    plan, pface, bary, idx = _plan(verts, faces, rng)
    assert set(plan.verts) == set(np.unique(faces[pface[idx]]))
    assert (plan.verts[plan.corner] == faces[pface[idx]]).all()
    pts = rng.normal(size=(2, len(plan.verts), 3)).astype(np.float32)
    nml = rng.normal(size=(2, len(plan.verts), 3)).astype(np.float32)
    cano = np.stack([verts, verts * 1.1]).astype(np.float32)
    vt = np.stack([_rotations(rng, len(verts)) for _ in range(2)]).astype(np.float32)
    got, ref = plan.interpolate(pts, nml, cano, vt), plan.interpolate_reference(pts, nml, cano, vt)
    np.testing.assert_allclose(got[0], ref[0], atol=1e-5)
    np.testing.assert_allclose(got[1], ref[1], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got[1], axis=-1), 1, atol=1e-6)
    # the blend of the posed vertices is the posed surface point
    posed = rng.normal(size=(2, len(verts), 3)).astype(np.float32)
    surf = (posed[:, faces[pface[idx]]] * bary[idx][None, :, :, None]).sum(2)
    np.testing.assert_allclose(plan.interpolate(posed[:, plan.verts], nml, cano, vt)[0], surf, atol=1e-5)


def test_normal_correction_vanishes_on_a_flat_body_and_follows_the_rest_face():
    verts, faces = _grid_mesh(8)
    rng = np.random.default_rng(3)
    plan, pface, bary, idx = _plan(verts, faces, rng)
    nml = rng.normal(size=(1, len(plan.verts), 3)).astype(np.float32)
    pts = np.zeros_like(nml)
    flat = verts.copy()
    flat[:, 2] = 0
    eye = np.broadcast_to(np.eye(3, dtype=np.float32), (1, len(verts), 3, 3))
    n = (nml[:, plan.corner] * plan.weight[None, :, :, None]).sum(2)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    np.testing.assert_allclose(plan.interpolate(pts, nml, flat[None].astype(np.float32), eye)[1], n, atol=1e-5)
    # a decoder whose normal is its rest-face normal: the corrected blend gives each point its own face's
    from drape.template import face_normals
    bumpy = verts[None].astype(np.float32)
    vf = vertex_faces(verts, faces)[0]
    dec = face_normals(verts, faces)[vf[plan.verts]][None].astype(np.float32)
    want = face_normals(verts, faces)[pface[idx]]
    np.testing.assert_allclose(plan.interpolate(pts, dec, bumpy, eye)[1][0], want, atol=1e-5)


def test_rough_faces_by_the_rule():
    verts, faces = _grid_mesh(6)
    rng = np.random.default_rng(2)
    P = 200
    pface = rng.integers(0, len(faces), P)
    bary = rng.dirichlet([1, 1, 1], P).astype(np.float32)
    plan = VertexPlan(faces, pface, bary, np.arange(P), vertex_faces(verts, faces)[0])
    posed = rng.normal(size=(1, len(verts), 3)).astype(np.float32)
    off = np.zeros((1, len(plan.verts), 3), np.float32)
    nml = np.tile(np.float32([0, 0, 1]), (1, len(plan.verts), 1))
    assert not plan.rough(posed[:, plan.verts] + off, nml, posed, VertexRule(0.0, 1.0)).any()  # all equal
    off[0, 0] = [0.01, 0, 0]  # one vertex 1 cm off: its faces, by 2/3 cm from their mean
    r = plan.rough(posed[:, plan.verts] + off, nml, posed, VertexRule(0.006, -1.0))[0]
    onv = (plan.corner == 0).any(1)
    assert (r == onv).all() and r.any()
    assert not plan.rough(posed[:, plan.verts] + off, nml, posed, VertexRule(0.007, -1.0)).any()
    nml2 = nml.copy()
    nml2[0, 1] = [0, 1, 0]  # one normal turned 90 degrees
    r = plan.rough(posed[:, plan.verts], nml2, posed, VertexRule(1.0, 0.97))[0]
    assert (r == (plan.corner == 1).any(1)).all()
    # the sparse corner-minus-mean product against the face-by-face reference
    pts = posed[:, plan.verts] + rng.normal(0, 0.006, (1, len(plan.verts), 3)).astype(np.float32)
    share = []
    for sp in (0.002, 0.008, 0.02):
        got = plan.rough(pts, nml, posed, VertexRule(sp, -1.0))
        assert (got == plan.rough_reference(pts, posed, VertexRule(sp, -1.0))).all()
        share.append(got.mean())
    assert share[0] > share[1] > share[2] and 0 < share[1] < 1
    with pytest.raises(ValueError, match="spread"):
        VertexRule(-1.0)
    assert parse_rule("off") is None and parse_rule("0.008,0.97") == VertexRule(0.008, 0.97)
    assert parse_rule("0.01") == VertexRule(0.01, -1.0) and parse_rule(None) == DEFAULT_RULE
    with pytest.raises(ValueError, match="SPREAD"):
        parse_rule("a,b,c")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return make_smoke_bundle(tmp_path_factory.mktemp("vertex"), exporter="dynamo")


def _overwrite_rows(model, k, tri, bary, point_tri, point_bary):
    """A copy of a gathered decoder whose first ``k`` body points are the vertex rows ``tri[:k]``,
    ``bary[:k]`` (P rows kept): written row by row into whichever table form holds them."""
    m = onnx.load_from_string(model.SerializeToString())
    P = len(point_tri)
    for t in m.graph.initializer:
        a = onnx.numpy_helper.to_array(t).copy()
        if P in a.shape:
            v = np.moveaxis(a, a.shape.index(P), 0)  # a view: writes go to a
            flat = v.reshape(P, -1)
            if flat.shape[1] == 3 and a.dtype.kind in "iu":
                v[:k] = tri[:k].reshape((k,) + v.shape[1:])
            elif flat.shape[1] == 3:
                v[:k] = bary[:k].reshape((k,) + v.shape[1:])
            elif flat.shape[1] == 1:
                v[:k] = flat.max()
            else:
                continue
        elif a.ndim == 1 and a.size == 3 * P and a.dtype.kind in "iu":
            a[:3 * k] = tri[:k].ravel()
        else:
            continue
        t.CopyFrom(onnx.numpy_helper.from_array(a, t.name))
    return m


@pytest.mark.parametrize("variant", ["", "int8/"])
def test_vertex_rows_decode_at_the_vertices(smoke, variant):
    """The rewritten decoder at rows P + v against the same decoder whose first body points were
    overwritten with those vertex rows (the exporter folds the tables into several forms here)."""
    from drape.template import BodyTemplate

    tpl = BodyTemplate.load(smoke / "template.npz")
    P, V = tpl.num_points, tpl.num_verts
    tri, bary = vertex_tables(tpl.verts, tpl.faces)
    ptri, pbary = tpl.faces[tpl.point_face], tpl.point_bary
    src = onnx.load(str(smoke / f"{variant}shape_decoder.onnx"))
    gathered = gather_points(onnx.load_from_string(src.SerializeToString()))
    k = min(P, V, 500)
    ref = _session(_overwrite_rows(gathered, k, tri, bary, ptri, pbary))
    new, n = vertex_points(onnx.load_from_string(gathered.SerializeToString()), tri, bary, ptri, pbary)
    assert n == V
    assert vertex_points(new, tri, bary, ptri, pbary)[1] == 0  # idempotent
    q = _session(new)
    rng = np.random.default_rng(0)
    feeds = {}
    for i in ref.get_inputs():
        if i.name == POINT_IDX:
            continue
        shape = [2 if isinstance(d, str) or d is None else d for d in i.shape]
        feeds[i.name] = rng.normal(0, 0.3, shape).astype(np.float32)
    feeds["vtransf"] = (np.eye(3, dtype=np.float32) + 0.1 * feeds["vtransf"]).astype(np.float32)
    want = ref.run(None, {**feeds, POINT_IDX: np.arange(k, dtype=np.int64)})
    got = q.run(None, {**feeds, POINT_IDX: (P + np.arange(k)).astype(np.int64)})
    tol = 2e-6 if not variant else 2e-2  # int8: activations quantised per call
    np.testing.assert_allclose(got[0], want[0], atol=tol)
    np.testing.assert_allclose(got[1], want[1], atol=tol)
    # the body points' rows are untouched
    plain = _session(gathered)
    idx = np.arange(0, P, 7).astype(np.int64)
    for a, b in zip(q.run(None, {**feeds, POINT_IDX: idx}), plain.run(None, {**feeds, POINT_IDX: idx})):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="gather_points"):
        vertex_points(onnx.load(str(smoke / "shape_decoder.onnx")), tri, bary, ptri, pbary)


@pytest.fixture(scope="module")
def smoke_vertex(smoke, tmp_path_factory):
    out = tmp_path_factory.mktemp("vertex_bundle") / "b"
    shutil.copytree(smoke, out)
    rewrite_bundle(out, log=lambda *a: None)
    return out


def test_rest_delta_cache_is_exact_for_bodies_sharing_its_sample():
    """rest_delta is cached by a sample of the body's rows (drape.vertex_decode.sample_key) and a
    full comparison: a body that differs off the sampled rows gets its own deltas, the same body
    again (a new array) the cached ones."""
    from drape.vertex_decode import sample_key

    verts, faces = _grid_mesh(8)
    rng = np.random.default_rng(5)
    plan, *_ = _plan(verts, faces, rng)
    body = verts.astype(np.float32)
    other = body.copy()
    free = np.setdiff1d(np.arange(len(body)), np.linspace(0, len(body) - 1, 16).astype(np.int64))
    other[free] += rng.normal(0, 0.05, (len(free), 3)).astype(np.float32)
    assert sample_key(other) == sample_key(body)
    d1 = plan.rest_delta(body)
    assert plan.rest_delta(body.copy()) is d1  # found again
    d2 = plan.rest_delta(other)  # the same key: not taken for body's
    assert not np.allclose(d1, d2)
    np.testing.assert_array_equal(plan.rest_delta(body), d1)
    fresh, *_ = _plan(verts, faces, np.random.default_rng(5))  # the same plan, no cache
    np.testing.assert_array_equal(fresh.rest_delta(other), d2)


def _engines(bundle, rule, share=None):
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine

    b = Bundle.load(bundle)
    vx = Engine(b, create_backend("cpu", 1), "fp32", coverage="stable", vertex_decode=rule)
    if share is not None:
        vx.vertex_max_share = share
    return Engine(b, create_backend("cpu", 1), "fp32", coverage="stable"), vx


def _frames(bundle, n=3, seed=0):
    from service.bundle import Bundle

    tpl = Bundle.load(bundle).template
    rng = np.random.default_rng(seed)
    return [(tpl.verts + rng.normal(0, 0.004, tpl.verts.shape)).astype(np.float32) for _ in range(n)]


def _serve(eng, verts, g):
    from service.inference import PreparedFrame

    return eng.run([eng.validate_frame(PreparedFrame(verts.copy(), g, num_points=-1, selection="stable"))])[0]


def test_engine_vertex_path_with_every_face_rough_is_the_exact_decoder(smoke_vertex):
    ex, vx = _engines(smoke_vertex, VertexRule(0.0, 1.0), share=np.inf)  # the toy body: fewer points than vertices
    assert vx.vertex_rule is not None and ex.vertex_rule is None
    for v in _frames(smoke_vertex):
        for gi in range(len(ex.names)):
            a, b = _serve(ex, v, ex.garment(gi)), _serve(vx, v, vx.garment(gi))
            np.testing.assert_allclose(b.points, a.points, atol=1e-5)
            np.testing.assert_allclose(b.normals, a.normals, atol=1e-5)
            np.testing.assert_array_equal(b.labels, a.labels)


def test_engine_vertex_path_blends_the_vertex_decodes(smoke_vertex):
    """With no face rough, every decoded point is the blend of the decoder at its face's corners."""
    ex, vx = _engines(smoke_vertex, VertexRule(np.inf, -1.0), share=np.inf)
    calls = []
    run = vx.sessions["shape_decoder"].run
    vx.sessions["shape_decoder"].run = lambda feeds: calls.append(feeds[POINT_IDX].copy()) or run(feeds)
    cap = {}
    orig = vx._decode_vertices

    def spy(feeds, idx, timings, after=None, split=True):
        cap["feeds"], cap["idx"] = feeds, idx.copy()
        out = orig(feeds, idx, timings, after, split)
        cap["out"] = out
        return out

    vx._decode_vertices = spy
    g = vx.garment(0)
    _serve(vx, _frames(smoke_vertex)[0], g)
    P = vx.P
    assert any((c >= P).all() for c in calls)  # the vertex rows (the coverage points are decoded exactly)
    plan = vx.vertex_plan(cap["idx"])
    at_v = ex.sessions["shape_decoder"].run({**cap["feeds"], POINT_IDX: (P + plan.verts).astype(np.int64)})
    want = plan.interpolate_reference(at_v["points"], at_v["normals"], cap["feeds"]["cano_verts"],
                                      cap["feeds"]["vtransf"])
    np.testing.assert_allclose(cap["out"]["points"], want[0], atol=1e-5)
    np.testing.assert_allclose(cap["out"]["normals"], want[1], atol=1e-5)
    # as shipped, the engine decodes the toy body's points (it has more vertices under them)
    assert len(plan.verts) > 0.5 * len(cap["idx"])
    calls.clear()
    vx.vertex_max_share = 0.5
    _serve(vx, _frames(smoke_vertex)[0], g)
    assert not any((c >= P).any() for c in calls)


def test_engine_vertex_plans_are_found_again_and_told_apart(smoke_vertex):
    """Engine.vertex_plan and Engine._fixed_split: an equal set of points (another array) finds its
    entry; a set that differs off the sampled ids gets its own."""
    from drape.vertex_decode import sample_key

    _, vx = _engines(smoke_vertex, DEFAULT_RULE)
    P = vx.tpl.num_points
    a = np.arange(0, P, 2, dtype=np.int64)
    b = a.copy()
    rows = np.linspace(0, len(a) - 1, 16).astype(np.int64)
    k = next(i for i in range(len(a)) if i not in set(rows) and a[i] + 1 < P and (i + 1 >= len(a) or a[i + 1] > a[i] + 1))
    b[k] += 1  # still ascending, still unique, the same sample
    assert sample_key(a) == sample_key(b)
    pa = vx.vertex_plan(a)
    assert vx.vertex_plan(a.copy()) is pa
    pb = vx.vertex_plan(b)
    assert pb is not pa and np.array_equal(pb.idx, b) and np.array_equal(vx.vertex_plan(a).idx, a)
    # the split into decoded and fixed points (Engine._fixed_split), cached the same way
    vx._fixed = np.zeros(P, bool)
    vx._fixed[::3] = True
    sa = vx._fixed_split(a)
    assert vx._fixed_split(a.copy()) is sa
    for ids, sp in ((a, sa), (b, vx._fixed_split(b))):
        fixed = vx._fixed[ids]
        np.testing.assert_array_equal(sp.moved, ids[~fixed])
        np.testing.assert_array_equal(sp.at, ids[fixed])
        np.testing.assert_array_equal(np.concatenate([sp.moved, sp.at])[sp.order], ids)
        np.testing.assert_array_equal(sp.tables[0], vx.tpl.faces[vx.tpl.point_face[ids[fixed]]])
    assert vx._fixed_split(b) is not sa and vx._fixed_split(a, cache=False) is not sa


def test_engine_without_vertex_rows_decodes_every_point(smoke):
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine

    eng = Engine(Bundle.load(smoke), create_backend("cpu", 1), "fp32", vertex_decode=VertexRule())
    assert not eng.vertex_rows and eng.vertex_rule is None


@pytest.mark.skipif(not (DEFAULT / "manifest.json").exists(), reason="no default bundle")
def test_default_bundle_vertex_decode_is_close_to_exact():
    """The committed default bundle (trained weights), its rule against the exact decoder on posed
    frames of the walk the bench uses: what the service's fast path moves, in millimetres."""
    man = json.loads((DEFAULT / "manifest.json").read_text())
    assert man["vertex_points"] == {**man["vertex_points"], "first_row": man["template"]["num_points"],
                                    "rows": man["template"]["num_verts"]}
    from export.bench import walk_frames
    from service.bundle import Bundle

    rule = DEFAULT_RULE or VertexRule()
    ex, vx = _engines(DEFAULT, rule)
    frames = walk_frames(Bundle.load(DEFAULT), 4)
    for gi in range(len(ex.names)):
        g = ex.garment(gi)
        for v in frames[::2]:
            a, b = _serve(ex, v, g), _serve(vx, v, vx.garment(gi))
            assert a.points.shape == b.points.shape
            d = np.linalg.norm(a.points - b.points, axis=1)
            assert d.mean() < 5e-4 and d.max() < 0.03, (g.label, d.mean(), d.max())
            cos = (a.normals * b.normals).sum(1)
            assert cos.mean() > 0.99, (g.label, cos.mean())
    # a batch answers each frame as alone: every sample's own rough faces are decoded exactly
    from service.inference import PreparedFrame

    g = vx.garment(1)
    mk = lambda v: vx.validate_frame(PreparedFrame(v.copy(), g, num_points=-1, selection="stable"))  # noqa: E731
    both = vx.run([mk(frames[0]), mk(frames[3])])
    for out, v in zip(both, (frames[0], frames[3])):
        alone = vx.run([mk(v)])[0]
        np.testing.assert_allclose(out.points, alone.points, atol=1e-5)
        np.testing.assert_allclose(out.normals, alone.normals, atol=1e-4)


def test_setting_selects_the_rule(monkeypatch):
    from pydantic import ValidationError

    from service.settings import Settings

    assert Settings(_env_file=None).vertex_rule == DEFAULT_RULE
    monkeypatch.setenv("DRAPE_VERTEX_DECODE", "off")
    assert Settings(_env_file=None).vertex_rule is None
    monkeypatch.setenv("DRAPE_VERTEX_DECODE", "0.004,0.9")
    assert Settings(_env_file=None).vertex_rule == VertexRule(0.004, 0.9)
    monkeypatch.setenv("DRAPE_VERTEX_DECODE", "fast")
    with pytest.raises(ValidationError, match="DRAPE_VERTEX_DECODE must be default, off or SPREAD,COS"):
        Settings(_env_file=None)


@pytest.mark.skipif(not (DEFAULT / "manifest.json").exists(), reason="no default bundle")
def test_service_serves_the_vertex_path_by_default_and_the_exact_one_when_off():
    """Through the app (DRAPE_VERTEX_DECODE): /v1/model reports the rule, and a frame's answer is
    within millimetres of the exact decoder's, with the same labels and count."""
    from tests.service_fixtures import make_client

    ex = np.load(DEFAULT / "examples.npz")
    body = {"vertices": ex["vertices"][0].tolist()}  # the default count: the bundle's own subset
    outs = {}
    for mode in ("default", "off"):
        with make_client(DEFAULT, backend="cpu", vertex_decode=mode) as c:
            engine = c.get("/v1/model").json()["engine"]
            assert (engine["vertex_decode"] is None) == (mode == "off")
            if mode == "default":
                assert engine["vertex_decode"] == {"spread_m": DEFAULT_RULE.spread, "normal_cos": DEFAULT_RULE.normal_cos}
            r = c.post("/v1/clothe", json=body)
            assert r.status_code == 200, r.text
            outs[mode] = r.json()
    a, b = (np.asarray(outs[m]["points"]) for m in ("default", "off"))
    assert a.shape == b.shape and outs["default"]["labels"] == outs["off"]["labels"]
    d = np.linalg.norm(a - b, axis=1)
    assert 0 < d.max() < 0.03 and d.mean() < 1e-3


@pytest.mark.skipif(not (DEFAULT / "manifest.json").exists(), reason="no default bundle")
def test_a_stream_alternating_garments_stops_compiling_on_openvino():
    """OpenVINO compiles one model per input shape (an LRU of 16 per graph).  The point sets that
    change every frame (rough faces, coverage points) round to coarse row buckets, so a client that
    alternates the four garments of the default bundle over a walk reuses its shapes instead of
    recompiling every few frames (139 compiles in 240 frames with the fine buckets); and the
    warm-up (the posed examples too) has compiled those shapes before the first frame."""
    from service import backends

    if not backends.openvino_installed():
        pytest.skip("no openvino")
    from export.bench import walk_frames
    from service.bundle import Bundle
    from service.inference import Engine

    b = Bundle.load(DEFAULT)
    be = backends.create_backend("openvino", 1, "fp32")
    count = {"n": 0}
    compile_model = be.core.compile_model

    def counted(*a, **kw):
        count["n"] += 1
        return compile_model(*a, **kw)

    be.core.compile_model = counted
    eng = Engine(b, be, "fp32", concurrent=True, coverage="stable", vertex_decode=DEFAULT_RULE)
    eng.warm_up()  # the default body and the bundle's posed examples, each garment
    warm = count["n"]
    frames = walk_frames(b, 30)
    n = len(eng.names)
    seen = []
    for half in range(2):  # each garment in turn, a frame each, over the walk: 120 frames
        for k in range(60 * half, 60 * half + 60):
            _serve(eng, frames[(k // n) % len(frames)], eng.garment(k % n))
        seen.append(count["n"])
    eng._pool.shutdown()
    assert seen[1] - seen[0] <= 2, seen  # the second half: (almost) nothing new to compile
    assert seen[1] - warm <= 2, (warm, seen)  # the warm-up compiled (almost) every shape the walk needs
