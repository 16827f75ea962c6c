"""Graph rewrites (export.rewrite) against the graphs they start from, and the served-point merge
(drape.merge.served_set / merge_served) against merge + take."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from drape.merge import merge, merge_served, served_set  # noqa: E402
from drape.graph_rewrite import (POINT_IDX, VERTEX_IDX, affine_instance_norm, drop_se_means,  # noqa: E402
                                 fuse_softplus, _static_shapes, gather_points, gather_vertices,
                                 global_code_bias, matmul_before_gather, rewrite_generator, split_corner_sums,
                                 split_skip_concat)
from export.rewrite import rewrite_bundle  # noqa: E402
from export.testing import make_smoke_bundle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "models" / "bundles" / "default"


def _session(model) -> "ort.InferenceSession":
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def _decoder_feeds(sess, rng, B=2):
    feeds = {}
    for i in sess.get_inputs():
        if i.name == POINT_IDX:
            continue
        shape = [B if isinstance(d, str) or d is None else d for d in i.shape]
        feeds[i.name] = rng.normal(0, 0.3, shape).astype(np.float32)
    if "vtransf" in feeds:  # rotations-ish: identity + noise
        feeds["vtransf"] = (np.eye(3, dtype=np.float32) + 0.1 * feeds["vtransf"]).astype(np.float32)
    return feeds


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    # the dynamo exporter, as the default bundle (the torchscript one folds the point tables away)
    return make_smoke_bundle(tmp_path_factory.mktemp("rewrite"), exporter="dynamo")


@pytest.mark.parametrize("variant", ["", "int8/"])
def test_gather_points_equals_the_rows_of_the_full_decoder(smoke, variant):
    src = onnx.load(str(smoke / f"{variant}shape_decoder.onnx"))
    full = _session(src)
    new = gather_points(onnx.load(str(smoke / f"{variant}shape_decoder.onnx")))
    assert [i.name for i in new.graph.input][-1] == POINT_IDX or POINT_IDX in [i.name for i in new.graph.input]
    q = _session(new)
    rng = np.random.default_rng(0)
    feeds = _decoder_feeds(full, rng)
    ref = full.run(None, feeds)
    P = ref[0].shape[1]
    for idx in (np.arange(P), np.sort(rng.choice(P, P // 3, replace=False)), np.array([5, 1, 1, P - 1])):
        # int8: activations are quantised per tensor at run time, so a subset of rows gets its own
        # scale (up to 5e-3 for 4 rows here; the int8 variant itself is about 1e-2 off fp32)
        tol = 2e-6 if not variant or len(idx) == P else 2e-2
        out = q.run(None, {**feeds, POINT_IDX: idx.astype(np.int64)})
        assert out[0].shape == (2, len(idx), 3)
        np.testing.assert_allclose(out[0], ref[0][:, idx], atol=tol)
        np.testing.assert_allclose(out[1], ref[1][:, idx], atol=tol)
    with pytest.raises(ValueError, match="already"):
        gather_points(new)


def test_fuse_softplus_matches_the_exported_form(smoke):
    # the smoke preset's decoder keeps POP's softplus (the default bundle's realtime decoder is ReLU:
    # nothing to fuse there)
    assert fuse_softplus(onnx.load(str(DEFAULT / "shape_decoder.onnx")))[1] == 0
    m = gather_points(onnx.load(str(smoke / "shape_decoder.onnx")))
    ref = _session(m)
    fused, n = fuse_softplus(onnx.load_from_string(m.SerializeToString()))
    assert n == 9  # 4 trunk + skip + 2 x 2 head layers
    ops = [x.op_type for x in fused.graph.node]
    assert ops.count("Softplus") == 9 and "Log" not in ops
    s = _session(fused)
    rng = np.random.default_rng(1)
    feeds = _decoder_feeds(ref, rng, B=1)
    from service.bundle import Bundle

    P = Bundle.load(smoke).template.num_points
    feeds[POINT_IDX] = np.sort(rng.choice(P, min(2000, P // 2), replace=False)).astype(np.int64)
    for a, b in zip(ref.run(None, feeds), s.run(None, feeds)):
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("variant", ["", "int8/"])
def test_gather_vertices_equals_the_rows_of_the_full_encoder(smoke, variant):
    """gather_vertices (after split_corner_sums, as export.rewrite applies them): the pose encoder's
    last propagation on the vertices asked for equals those rows of the full encoder's output,
    exactly; a second time is refused."""
    for src in (split_corner_sums(onnx.load(str(smoke / f"{variant}pose_encoder.onnx")))[0],
                onnx.load(str(DEFAULT / f"{variant}pose_encoder.onnx")) if not variant else None):
        if src is None:
            continue
        if any(i.name == VERTEX_IDX for i in src.graph.input):  # the default bundle, already rewritten
            continue
        full = _session(src)
        V = [d.dim_value for d in src.graph.output[0].type.tensor_type.shape.dim][1]
        new = gather_vertices(onnx.load_from_string(src.SerializeToString()))
        assert VERTEX_IDX in [i.name for i in new.graph.input]
        assert new.graph.output[0].type.tensor_type.shape.dim[1].dim_param == "N"
        s = _session(new)
        rng = np.random.default_rng(1)
        for B in (1, 2):
            feeds = {i.name: rng.normal(0, 0.3, [B if isinstance(d, str) or d is None else d for d in i.shape]
                                        ).astype(np.float32) for i in full.get_inputs()}
            ref = full.run(None, feeds)[0]
            for idx in (np.arange(V), np.sort(rng.choice(V, V // 3, replace=False)), np.array([4, 4, 0])):
                out = s.run(None, {**feeds, VERTEX_IDX: idx.astype(np.int64)})[0]
                # int8: the rows feed a dynamically quantised MatMul whose scale follows its input rows
                np.testing.assert_allclose(out, ref[:, idx], atol=0 if not variant else 5e-2)
        with pytest.raises(ValueError, match="already takes vertex_idx"):
            gather_vertices(new)
    with pytest.raises(ValueError, match="pose encoder"):
        gather_vertices(onnx.load(str(smoke / "generator.onnx")))


def test_rewritten_bundle_serves_the_same_clouds(smoke, tmp_path):
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    dst = tmp_path / "gathered"
    shutil.copytree(smoke, dst)
    done = rewrite_bundle(dst, log=lambda m: None)
    assert set(done) == {"shape_decoder.onnx", "int8/shape_decoder.onnx", "generator.onnx", "pose_encoder.onnx",
                         "int8/pose_encoder.onnx"}
    assert done["pose_encoder.onnx"]["rewrites"]["split_corner_sums"] >= 1  # its feature propagations
    assert done["pose_encoder.onnx"]["rewrites"]["gather_vertices"] == 1
    assert done["pose_encoder.onnx"]["rewrites"]["matmul_before_gather"] >= 1
    V = Bundle.load(smoke).template.num_verts
    assert done["shape_decoder.onnx"]["rewrites"] == {"gather_points": 1, "split_corner_sums": 5, "global_code_bias": 2,
                                                      "split_skip_concat": 1, "vertex_points": V}
    assert done["int8/shape_decoder.onnx"]["rewrites"] == {"gather_points": 1, "split_corner_sums": 5, "vertex_points": V}
    assert rewrite_bundle(dst, log=lambda m: None) == {}  # nothing left to do the second time
    assert Bundle.load(dst).manifest["rewrites"]["generator"]["files"]["generator.onnx"]["rewrites"]
    # both with the default fixed_points="surface": the full decoder's engine overwrites the same rows
    engines = {k: Engine(Bundle.load(p), create_backend("cpu", 1)) for k, p in (("old", smoke), ("new", dst))}
    assert not engines["old"].gathers and engines["new"].gathers
    body = engines["old"]._canon_default * np.float32(1.01)
    for sel, n in (("stable", -1), ("fps", 100), ("stable", None)):
        outs = {}
        for k, e in engines.items():
            f = e.validate_frame(PreparedFrame(body.copy(), e.garment(1), num_points=n, selection=sel))
            outs[k] = e.run([f, e.validate_frame(PreparedFrame(body.copy(), e.garment(0), num_points=n,
                                                               selection=sel))])
        for a, b in zip(outs["old"], outs["new"]):
            np.testing.assert_allclose(a.points, b.points, atol=1e-5)
            np.testing.assert_allclose(a.normals, b.normals, atol=1e-4)
            np.testing.assert_array_equal(a.labels, b.labels)
            assert a.merged == b.merged
    # the service's coverage mode: the gathered decoder decodes the uncovered points in the generator's
    # thread (concurrent) or after it; the full decoder's rows are taken -- the same clouds
    stable = {k: Engine(Bundle.load(p), create_backend("cpu", 1), coverage="stable", concurrent=(k == "new"))
              for k, p in (("old", smoke), ("new", dst))}
    outs = {k: e.run([e.validate_frame(PreparedFrame(body.copy(), e.garment(g), num_points=-1, selection="stable"))
                      for g in (1, 0)]) for k, e in stable.items()}
    for a, b in zip(outs["old"], outs["new"]):
        # the rewritten generator's points differ by ~1e-6 m: a candidate lying on one of the rule's
        # thresholds could tip, so the counts may differ by one; the rest is the same
        assert abs(a.coverage_points - b.coverage_points) <= 1
        ka, kb = len(a.points) - a.coverage_points, len(b.points) - b.coverage_points
        assert ka == kb
        np.testing.assert_allclose(a.points[:ka], b.points[:kb], atol=1e-5)
        np.testing.assert_array_equal(a.labels[:ka], b.labels[:kb])
        if a.coverage_points == b.coverage_points:  # then the coverage points too
            np.testing.assert_allclose(a.points, b.points, atol=1e-5)
            np.testing.assert_array_equal(a.labels, b.labels)


def _generator_feeds(sess, rng, B, M):
    from drape.bundle_format import unit_grid

    feeds = {}
    for i in sess.get_inputs():
        if i.name == "grid":
            feeds[i.name] = unit_grid(M)
        else:
            shape = [B if isinstance(d, str) or d is None else d for d in i.shape]
            feeds[i.name] = rng.normal(0, 0.3 if "verts" in i.name else 1.0, shape).astype(np.float32)
    return feeds


@pytest.fixture(scope="module")
def smoke_plain_layer0(tmp_path_factory):
    """The smoke bundle as exported before the generator's layer 0 was written in closed form
    (export.graphs.FusedGenerator._first_layer): bundles made then are still rewritten by
    affine_instance_norm."""
    from export.graphs import FusedGenerator

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(FusedGenerator, "_first_layer", FusedGenerator._first_layer_reference)
        return make_smoke_bundle(tmp_path_factory.mktemp("rewrite_plain"), exporter="dynamo", int8=False,
                                 cache=False, name="smoke_plain")


@pytest.mark.parametrize("form", ["closed", "plain"])
def test_generator_rewrites_match_the_exported_graph(smoke, smoke_plain_layer0, form):
    """rewrite_generator against the exported generator (the reference twin), within ~2x the graph's
    own float32 noise (its output moves by ~6e-7 / 6e-6 when the grid moves by 1e-7).

    ``closed``: today's export, whose layer 0 is already in closed form (no instance norm, no SE mean
    over the grid's features): the second layer's SE mean reads the AdaIN shift, its norm goes by
    moments and its scale / shift / gate chain collapses.  ``plain``: a bundle exported before that:
    the first instance norm also comes from the grid's covariance (affine_instance_norm) and both
    layers' chains collapse."""
    bundle = smoke if form == "closed" else smoke_plain_layer0
    src = onnx.load(str(bundle / "generator.onnx"))
    ref = _session(src)
    new, counts = rewrite_generator(onnx.load(str(bundle / "generator.onnx")))
    if form == "closed":
        assert counts == {"affine_instance_norm": 0, "drop_se_means": 1, "moment_variance": 1,
                          "collapse_affine_chains": 1}
        # the SE mean goes; the norm's two means stay (mean(X), mean(X^2))
        assert [n.op_type for n in new.graph.node].count("ReduceMean") == \
            [n.op_type for n in src.graph.node].count("ReduceMean") - 1
    else:
        assert counts == {"affine_instance_norm": 1, "drop_se_means": 2, "moment_variance": 1,
                          "collapse_affine_chains": 2}
        # 2 SE means and the first norm's mean and variance go; 2 means over the (M, 2) grid come in
        assert [n.op_type for n in new.graph.node].count("ReduceMean") == \
            [n.op_type for n in src.graph.node].count("ReduceMean") - 2
    # fewer passes over the (B, K, M, C) activations: the second layer's bias Add, its centring Sub
    # and the scale / gate Muls fold into one Mul + Add (per layer with a norm)
    big = {t for t, d in _static_shapes(new).items() if len(d) == 4 and d[2] not in (1, None) and d[3] not in (1, 3, 6)}
    big_src = {t for t, d in _static_shapes(src).items() if len(d) == 4 and d[2] not in (1, None) and d[3] not in (1, 3, 6)}
    elementwise = ("Mul", "Add", "Sub")
    n_new = sum(n.op_type in elementwise and n.output[0] in big for n in new.graph.node)
    n_src = sum(n.op_type in elementwise and n.output[0] in big_src for n in src.graph.node)
    assert n_new <= n_src - (4 if form == "plain" else 2), (n_new, n_src)
    s = _session(new)
    rng = np.random.default_rng(3)
    for B, M in ((1, 64), (2, 333), (1, 4096)):
        feeds = _generator_feeds(ref, rng, B, M)
        for name, a, b in zip(("points", "normals"), ref.run(None, feeds), s.run(None, feeds)):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, atol=5e-6 if name == "points" else 1e-4, err_msg=name)
    assert not any(rewrite_generator(new)[1].values())  # nothing left the second time


def test_generator_rewrites_leave_other_graphs_alone(smoke):
    for name in ("pose_encoder", "shape_decoder"):
        m = onnx.load(str(smoke / f"{name}.onnx"))
        assert drop_se_means(m)[1] == 0 and affine_instance_norm(m)[1] == 0


@pytest.mark.parametrize("variant", ["", "int8/"])
def test_split_corner_sums_equals_the_gathered_decoder(smoke, variant):
    src = gather_points(onnx.load(str(smoke / f"{variant}shape_decoder.onnx")))
    ref = _session(src)
    new, n = split_corner_sums(gather_points(onnx.load(str(smoke / f"{variant}shape_decoder.onnx"))))
    assert n == 5  # pose code, cano and posed points, vtransf, local code
    assert [x.op_type for x in new.graph.node].count("ReduceSum") < [x.op_type for x in src.graph.node].count("ReduceSum")
    s = _session(new)
    rng = np.random.default_rng(4)
    feeds = _decoder_feeds(ref, rng)
    for idx in (np.arange(50), np.array([7, 3, 3, 0])):
        f = {**feeds, POINT_IDX: idx.astype(np.int64)}
        for a, b in zip(ref.run(None, f), s.run(None, f)):
            # int8: the corner sums feed a dynamically quantised MatMul, whose scale can move by an ulp
            np.testing.assert_allclose(a, b, atol=1e-5 if not variant else 1e-2)
    assert split_corner_sums(new)[1] == 0


def test_split_corner_sums_on_the_default_decoder_is_exact_on_ort():
    m = onnx.load(str(DEFAULT / "shape_decoder.onnx"))
    if not any(i.name == POINT_IDX for i in m.graph.input):
        pytest.skip("the default bundle's decoder is not gathered")
    new, n = split_corner_sums(onnx.load(str(DEFAULT / "shape_decoder.onnx")))
    if n == 0:  # already rewritten (python -m export.rewrite): the manifest says so
        import json

        man = json.loads((DEFAULT / "manifest.json").read_text())
        assert man["rewrites"]["shape_decoder"]["files"]["shape_decoder.onnx"]["rewrites"]["split_corner_sums"] == 5
        return
    _same_on_default_points(m, new, seed=5, atol=1e-6)


def _same_on_default_points(ref_model, new_model, seed: int, atol: float) -> None:
    """Two forms of the default decoder give the same outputs on 3,000 of its body points."""
    ref, s = _session(ref_model), _session(new_model)
    rng = np.random.default_rng(seed)
    feeds = _decoder_feeds(ref, rng, B=1)
    feeds[POINT_IDX] = np.sort(rng.choice(47911, 3000, replace=False)).astype(np.int64)
    for a, b in zip(ref.run(None, feeds), s.run(None, feeds)):
        np.testing.assert_allclose(b, a, atol=atol)


def _gathered(path):
    return split_corner_sums(gather_points(onnx.load(str(path))))[0]


def test_global_code_bias_and_split_skip_equal_the_gathered_decoder(smoke):
    src = _gathered(smoke / "shape_decoder.onnx")
    ref = _session(src)
    new, n = global_code_bias(_gathered(smoke / "shape_decoder.onnx"))
    assert n == 2  # the first layer and the skip layer read the input
    ops = [x.op_type for x in new.graph.node]
    assert "Expand" not in ops  # the code is no longer broadcast to every point
    both, m = split_skip_concat(global_code_bias(_gathered(smoke / "shape_decoder.onnx"))[0])
    assert m == 1
    assert [x.op_type for x in both.graph.node].count("Concat") < ops.count("Concat")
    rng = np.random.default_rng(6)
    feeds = _decoder_feeds(ref, rng)
    for idx in (np.arange(60), np.array([9, 2, 2, 0])):
        f = {**feeds, POINT_IDX: idx.astype(np.int64)}
        want = ref.run(None, f)
        for g in (new, both):
            for a, b in zip(want, _session(g).run(None, f)):
                assert a.shape == b.shape
                np.testing.assert_allclose(b, a, atol=1e-5)
    # another garment code per sample moves the points as the broadcast form did
    f = {**feeds, POINT_IDX: np.arange(60, dtype=np.int64), "code_global": feeds["code_global"][::-1].copy()}
    for a, b in zip(ref.run(None, f), _session(both).run(None, f)):
        np.testing.assert_allclose(b, a, atol=1e-5)
    assert global_code_bias(both)[1] == 0 and split_skip_concat(both)[1] == 0  # nothing left to do
    # the OpenVINO backend's softplus fusion still finds all 9 chains (the smoke decoder keeps softplus)
    fused, k = fuse_softplus(onnx.load_from_string(both.SerializeToString()))
    assert k == 9
    f = {**feeds, POINT_IDX: np.arange(60, dtype=np.int64)}
    for a, b in zip(ref.run(None, f), _session(fused).run(None, f)):
        np.testing.assert_allclose(b, a, atol=1e-5)


def test_global_code_bias_leaves_an_int8_decoder_alone(smoke):
    src = _gathered(smoke / "int8" / "shape_decoder.onnx")
    before = src.SerializeToString()
    assert global_code_bias(src)[1] == 0
    assert split_skip_concat(src)[1] == 0
    assert src.SerializeToString() == before


def test_global_code_bias_on_the_default_decoder_is_within_float_rounding():
    m = onnx.load(str(DEFAULT / "shape_decoder.onnx"))
    if not any(i.name == POINT_IDX for i in m.graph.input):
        pytest.skip("the default bundle's decoder is not gathered")
    if not any(n.op_type == "Expand" for n in m.graph.node):
        # already rewritten (python -m export.rewrite): the manifest says so, and the graph has no broadcast
        import json

        man = json.loads((DEFAULT / "manifest.json").read_text())
        steps = man["rewrites"]["shape_decoder"]["files"]["shape_decoder.onnx"]["rewrites"]
        assert steps["global_code_bias"] == 2 and steps["split_skip_concat"] == 1
        return
    new = split_skip_concat(global_code_bias(onnx.load(str(DEFAULT / "shape_decoder.onnx")))[0])[0]
    _same_on_default_points(m, new, seed=7, atol=1e-5)


@pytest.mark.parametrize("variant", ["hybrid", "no-cutmap", "deform-only"])
def test_merge_served_equals_merge_then_take(variant):
    rng = np.random.default_rng(2)
    P, G = 400, 96
    cut = rng.integers(0, 3, P).astype(np.uint8)
    bp, bn = rng.normal(size=(P, 3)).astype(np.float32), rng.normal(size=(P, 3)).astype(np.float32)
    gp, gn = rng.normal(size=(G, 3)).astype(np.float32), rng.normal(size=(G, 3)).astype(np.float32)
    full = merge(bp, bn, cut, gp, gn, variant)
    for sel in (None, np.sort(rng.choice(len(full), len(full) // 2, replace=False))):
        s = served_set(cut, G, variant, sel)
        got = merge_served(bp[s.body_idx], bn[s.body_idx], s, gp, gn)
        want = full if sel is None else full.take(sel)
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.normals, want.normals)
        np.testing.assert_array_equal(got.labels, want.labels)
        assert len(s) == len(want)
    extra = np.flatnonzero(cut == 2)[:5]
    s = served_set(cut, G, variant, None, extra_body=extra)
    assert set(extra) <= set(s.body_idx.tolist())


def test_io_binding_path_equals_plain_run():
    """The CUDA / TensorRT backends run through IO binding; on the CPU provider it is the same graph."""
    from service.backends import OrtBackend

    data = (DEFAULT / "pose_encoder.onnx").read_bytes()
    plain = OrtBackend(["CPUExecutionProvider"], 1).load(data, "pose_encoder")
    bound = OrtBackend(["CPUExecutionProvider"], 1, io_binding=True, device="cpu").load(data, "pose_encoder")
    ex = np.load(DEFAULT / "examples.npz")
    for B in (1, 2):
        feeds = {"cano_verts": ex["rest_verts"][:B].astype(np.float32), "posed_verts": ex["vertices"][:B].astype(np.float32)}
        if "vertex_idx" in plain.input_names:  # the rewritten encoder (export.rewrite)
            feeds["vertex_idx"] = np.arange(0, ex["vertices"].shape[1], 3, dtype=np.int64)
        np.testing.assert_array_equal(plain.run(feeds)["pose_code"], bound.run(feeds)["pose_code"])


def _default_generator_feeds(M: int) -> dict:
    """The default generator's inputs on the bundle's first example body and first garment, an
    (M, 2) patch grid."""
    from drape.bundle_format import unit_grid

    ex = np.load(DEFAULT / "examples.npz")
    cg = np.load(DEFAULT / "garments.npz")["code_global"]
    return {"cano_verts": ex["rest_verts"][:1].astype(np.float32), "posed_verts": ex["vertices"][:1].astype(np.float32),
            "code_global": cg[:1].astype(np.float32), "grid": unit_grid(M)}


def test_bf16_matmuls_cast_only_the_per_patch_mlp():
    """bf16_matmuls on the default generator: the two wide per-patch MLP MatMuls (128 -> 64, 64 -> 32)
    and nothing else run bfloat16; OpenVINO (f32 hint) gives points within a few mm of ONNX Runtime's
    f32 graph (the reference twin)."""
    ov = pytest.importorskip("openvino")
    import tempfile

    from drape.graph_rewrite import bf16_matmuls

    src = onnx.load(str(DEFAULT / "generator.onnx"))
    new, n = bf16_matmuls(onnx.load(str(DEFAULT / "generator.onnx")))
    assert n == 2
    casts = [x for x in new.graph.node if x.op_type == "Cast"]
    assert len(casts) == 6 + [x.op_type for x in src.graph.node].count("Cast")  # 3 per rewritten MatMul
    from service.backends import cpu_has_bf16

    if not cpu_has_bf16():  # the backend applies it only where the CPU has bf16 (AMX / AVX512-BF16)
        pytest.skip("no bf16 on this CPU: the rewrite's structure is checked, its numbers are not")
    feeds = _default_generator_feeds(1024)
    ref = _session(src).run(None, feeds)[0]
    core = ov.Core()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "g.onnx"
        onnx.save(new, str(p))
        m = core.read_model(str(p))
        m.reshape({k: list(v.shape) for k, v in feeds.items()})
        out = core.compile_model(m, "CPU", {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": 1}
                                 ).create_infer_request().infer(feeds)
    pts = np.asarray(out[next(o for o in out.keys() if o.get_any_name() == "points")])
    d = np.linalg.norm(pts - ref, axis=-1)
    assert d.mean() < 2e-3 and d.max() < 2e-2, (d.mean(), d.max())


@pytest.mark.parametrize("variant", ["", "int8/"])
def test_split_corner_sums_equals_the_pose_encoder(smoke, variant):
    """The pose encoder's 3-nearest-neighbour feature propagations (weights without a batch axis, a
    reshape target from a Concat) split into three gathers: the same pose codes."""
    src = onnx.load(str(smoke / f"{variant}pose_encoder.onnx"))
    new, n = split_corner_sums(onnx.load(str(smoke / f"{variant}pose_encoder.onnx")))
    assert n >= 1 and [x.op_type for x in new.graph.node].count("ReduceSum") == \
        [x.op_type for x in src.graph.node].count("ReduceSum") - n
    feeds = _decoder_feeds(_session(src), np.random.default_rng(8))
    a, b = _session(src).run(None, feeds)[0], _session(new).run(None, feeds)[0]
    np.testing.assert_allclose(b, a, atol=1e-5 * max(1.0, np.abs(a).max()))
    assert split_corner_sums(new)[1] == 0


def test_matmul_before_gather_equals_the_pose_encoder(smoke):
    """matmul_before_gather after split_corner_sums and gather_vertices (as export.rewrite applies
    them): the same pose codes within float32 rounding, no Concat left before a first layer, a
    second pass changes nothing; the committed default encoder is rewritten so already."""
    src = gather_vertices(split_corner_sums(onnx.load(str(smoke / "pose_encoder.onnx")))[0])
    new, n = matmul_before_gather(onnx.load_from_string(src.SerializeToString()))
    assert n >= 1
    assert [x.op_type for x in new.graph.node].count("Concat") < [x.op_type for x in src.graph.node].count("Concat")
    V = [d.dim_value for d in onnx.load(str(smoke / "pose_encoder.onnx")).graph.output[0].type.tensor_type.shape.dim][1]
    rng = np.random.default_rng(4)
    a, b = _session(src), _session(new)
    for B in (1, 2):
        feeds = {i.name: rng.normal(0, 0.3, [B if isinstance(d, str) or d is None else d for d in i.shape]
                                    ).astype(np.float32) for i in a.get_inputs() if i.name != VERTEX_IDX}
        for idx in (np.arange(V), np.array([3, 0, 3])):
            ra = a.run(None, {**feeds, VERTEX_IDX: idx.astype(np.int64)})[0]
            rb = b.run(None, {**feeds, VERTEX_IDX: idx.astype(np.int64)})[0]
            np.testing.assert_allclose(rb, ra, atol=1e-5 * max(1.0, np.abs(ra).max()))
    assert matmul_before_gather(new)[1] == 0
    # the int8 encoder's MatMuls are quantised: nothing to do
    assert matmul_before_gather(gather_vertices(split_corner_sums(
        onnx.load(str(smoke / "int8/pose_encoder.onnx")))[0]))[1] == 0
    assert matmul_before_gather(onnx.load(str(DEFAULT / "pose_encoder.onnx")))[1] == 0


def test_matmul_before_gather_equals_the_generator(smoke):
    """The generator's part encoder (its groupings read without a Concat): the same points and normals
    after matmul_before_gather as before, and a second pass changes nothing."""
    src = rewrite_generator(onnx.load(str(smoke / "generator.onnx")))[0]
    new, n = matmul_before_gather(onnx.load_from_string(src.SerializeToString()))
    assert n >= 1
    a, b = _session(src), _session(new)
    rng = np.random.default_rng(5)
    feeds = _generator_feeds(a, rng, B=2, M=64)
    for x, y in zip(a.run(None, feeds), b.run(None, feeds)):
        np.testing.assert_allclose(y, x, atol=1e-5 * max(1.0, np.abs(x).max()))
    assert matmul_before_gather(new)[1] == 0


def test_tanh_by_exp_equals_tanh_at_every_scale():
    """tanh_by_exp on a one-node graph: the Exp chain against numpy's tanh, from 0 to where Exp
    overflows (inf -> 1) and underflows (0 -> -1); nothing left to replace the second time."""
    from onnx import TensorProto, helper

    from drape.graph_rewrite import tanh_by_exp

    g = helper.make_graph([helper.make_node("Tanh", ["x"], ["y"])], "t",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    new, n = tanh_by_exp(onnx.load_from_string(m.SerializeToString()))
    assert n == 1 and "Tanh" not in [x.op_type for x in new.graph.node]
    x = np.concatenate([np.linspace(-12, 12, 20001), [0.0, 1e-8, -1e-8, 44.0, -44.0, 89.0, -89.0, 1e30, -1e30]]
                       ).astype(np.float32)
    y = _session(new).run(None, {"x": x})[0]
    np.testing.assert_allclose(y, np.tanh(x.astype(np.float64)), atol=3e-7, rtol=0)
    assert np.all(np.abs(y) <= 1.0)
    assert tanh_by_exp(new)[1] == 0


def test_openvino_runs_the_generator_with_tanh_by_exp():
    """The OpenVINO backend loads the default generator with its output Tanh as the Exp chain (and
    says so in describe()); its points and normals match ONNX Runtime on the graph as shipped."""
    pytest.importorskip("openvino")
    from drape.graph_rewrite import tanh_by_exp
    from service.backends import create_backend

    src = onnx.load(str(DEFAULT / "generator.onnx"))
    assert tanh_by_exp(onnx.load(str(DEFAULT / "generator.onnx")))[1] == 1
    feeds = _default_generator_feeds(3072)
    ref = _session(src).run(None, feeds)
    be = create_backend("openvino", 1, "fp32")
    s = be.load(DEFAULT / "generator.onnx", "generator")
    assert be.describe()["tanh_by_exp"] == {"generator": 1}
    out = s.run(feeds)
    np.testing.assert_allclose(out["points"], ref[0], atol=2e-5)
    np.testing.assert_allclose(out["normals"], ref[1], atol=2e-4)
