"""Export: parity in the export itself, ONNX Runtime vs PyTorch on other inputs, static graphs,
atomic writes, the int8 variant within its recorded error, and the dynamo path through the CLI."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import pytest

from export import onnx_export, parity
from export.testing import make_smoke_bundle, make_smoke_run
from service.bundle import Bundle, unit_grid


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def run_onnx(sessions: dict, x: dict[str, np.ndarray], grid: np.ndarray | None) -> dict[str, np.ndarray]:
    """The three graphs chained on normalised inputs, outside the engine: the graph-level checks."""
    out = {"pose_code": sessions["pose_encoder"].run(None, _feed(sessions["pose_encoder"], x))[0]}
    x = dict(x, pose_code=out["pose_code"])
    out["points"], out["normals"] = sessions["shape_decoder"].run(None, _feed(sessions["shape_decoder"], x))
    if "generator" in sessions and grid is not None:
        x["grid"] = grid
        out["gen_points"], out["gen_normals"] = sessions["generator"].run(None, _feed(sessions["generator"], x))
    return out


def _feed(sess, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {i.name: values[i.name] for i in sess.get_inputs()}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> Path:
    return make_smoke_bundle(tmp_path_factory.mktemp("export"))


@pytest.fixture(scope="module")
def run_folder(smoke) -> tuple[Path, Path]:
    """The smoke bundle's own run and data (in this process's cache)."""
    m = json.loads((smoke / "manifest.json").read_text())
    return Path(m["training"]["data"]), Path(m["training"]["checkpoint"]).parent


def test_smoke_bundle_passes_parity(smoke):
    m = json.loads((smoke / "manifest.json").read_text())
    p = m["parity"]
    assert p["passed"] and p["max_abs_points_m"] <= 1e-4 and p["max_abs_normals"] <= 1e-3
    assert max(p["batch_sizes"]) >= 2 and 1 in p["batch_sizes"]
    assert "test split" in p["source"] and len(p["frames"]) == 2
    assert set(p["graphs_alone"]) == {"pose_encoder", "shape_decoder", "generator"}
    assert m["opset"] >= 18 and m["training"]["preset"] == "smoke" and m["training"]["step"] == 2
    assert [g["name"] for g in m["garments"]] == ["dress", "skirt"]
    for g in m["garments"]:
        assert g["description"] == f"toy {g['name']}" and g["num_generated"] > 0 and g["length"] > 0
    for f in ("manifest.json", "template.npz", "garments.npz", "examples.npz", "pose_encoder.onnx",
              "shape_decoder.onnx", "generator.onnx", "int8/shape_decoder.onnx"):
        assert (smoke / f).is_file(), f
    assert not list(smoke.parent.glob(".smoke.tmp-*"))


def _random_inputs(tpl, b: Bundle, B: int, seed: int):
    rng = np.random.default_rng(seed)
    V = tpl.num_verts
    cano = np.repeat(tpl.verts[None], B, 0) * rng.uniform(0.95, 1.05, (B, 1, 1))
    posed = cano + rng.normal(0, 0.02, cano.shape)
    q, _ = np.linalg.qr(rng.normal(size=(B, V, 3, 3)))
    q *= np.sign(np.linalg.det(q))[..., None, None]  # proper rotations
    g = rng.integers(0, len(b.garments), B)
    w = rng.uniform(0, 1, (B, 1))  # code mixes: not only the stored codes
    code_g = w * b.code_global[g] + (1 - w) * b.code_global[::-1][g]
    code_l = w[..., None] * b.code_local[g] + (1 - w[..., None]) * b.code_local[::-1][g]
    f32 = np.float32
    return {"cano_verts": cano.astype(f32), "posed_verts": posed.astype(f32), "vtransf": q.astype(f32),
            "code_global": code_g.astype(f32), "code_local": code_l.astype(f32)}


@pytest.mark.parametrize("B, M", [(1, 5), (3, 24)])
def test_onnx_runtime_matches_pytorch_on_new_inputs(smoke, run_folder, B, M):
    from models.train import load_run

    model, ckpt = load_run(run_folder[1])
    b = Bundle.load(smoke)
    x = _random_inputs(ckpt["template"], b, B, seed=B)
    grid = unit_grid(M)
    ref = parity.run_torch(model, x, grid)
    out = run_onnx(b.sessions(), x, grid)
    assert out["gen_points"].shape == (B, b.num_patches * M, 3)
    for k in ("points", "gen_points"):
        np.testing.assert_allclose(out[k], ref[k], atol=1e-4, rtol=0)
    for k in ("normals", "gen_normals"):
        np.testing.assert_allclose(out[k], ref[k], atol=1e-3, rtol=0)
    np.testing.assert_allclose(out["pose_code"], ref["pose_code"], atol=1e-4, rtol=1e-4)
    # deterministic: bit-identical on a second run
    again = run_onnx(b.sessions(), x, grid)
    for k in out:
        np.testing.assert_array_equal(out[k], again[k])


def test_graphs_are_static_and_folded(smoke):
    import onnx

    b = Bundle.load(smoke)
    for g, info in b.graphs.items():
        m = onnx.load(str(info.file))
        onnx.checker.check_model(m, full_check=True)
        ops = {n.op_type for n in m.graph.node}
        assert not ops & {"Loop", "If", "Scan", "BatchNormalization", "Softplus", "RandomNormal", "RandomUniform",
                          "NonZero", "TopK", "ScatterND"}, (g, ops)
        assert {o.domain for o in m.opset_import} <= {"", "ai.onnx"}
        assert all(n.domain in ("", "ai.onnx") for n in m.graph.node)
        # template index tables are constants of the graph, not inputs
        assert [i.name for i in m.graph.input if i.name not in {t.name for t in m.graph.initializer}] == \
            info.input_names
        assert any(t.data_type == onnx.TensorProto.INT64 and np.prod(t.dims) > 100 for t in m.graph.initializer)
    # the K patch decoders are one batched decoder: no per-patch copies of the MatMuls
    gen = onnx.load(str(b.graphs["generator"].file))
    weights = {t.name: list(t.dims) for t in gen.graph.initializer}
    mm = [n for n in gen.graph.node if n.op_type in ("MatMul", "Gemm")]
    stacked = [weights[n.input[1]] for n in mm if len(weights.get(n.input[1], [])) == 3]
    assert stacked and all(d[0] == b.num_patches for d in stacked)  # (K, C_in, C_out) per layer
    assert len(mm) < b.num_patches * len(stacked)  # unrolled patches alone would need K x that


def test_int8_variant_loads_and_stays_within_its_recorded_error(smoke):
    b = Bundle.load(smoke)
    rec = b.variant_info["int8"]
    assert rec["cd_change"] is not None and np.isfinite(rec["cd_change"]) and rec["speed_ratio"] > 0
    assert rec["max_abs_points_m"] > 0  # it did change something: the weights are int8
    from service.backends import create_backend
    from service.inference import Engine, PreparedFrame

    fp32, int8 = (Engine(b, create_backend("cpu", threads=1), precision=p) for p in ("fp32", "int8"))
    ex = b.examples
    worst_p = worst_n = 0.0
    for e in range(len(ex["vertices"])):  # the examples are the frames the export measured on
        g = b.garment_index(str(ex["garments"][e]))
        a, q = ([eng.run([eng.validate_frame(PreparedFrame(ex["vertices"][e], eng.garment(g), ex["rest_verts"][e],
                                                             ex["vtransf"][e], num_points=None))])[0]
                 for eng in (fp32, int8)])
        worst_p = max(worst_p, float(np.abs(a.points - q.points).max()))
        worst_n = max(worst_n, float(np.abs(a.normals - q.normals).max()))
    assert worst_p <= rec["max_abs_points_m"] * (1 + 1e-5) + 1e-7
    assert worst_n <= rec["max_abs_normals"] * (1 + 1e-5) + 1e-7
    assert worst_p < 0.01  # and that recorded error is small: millimetres on a smoke model


def test_fp16_variant_is_a_checked_gpu_variant(tmp_path):
    import onnx

    b = Bundle.load(make_smoke_bundle(tmp_path, fp16=True))
    rec = b.variant_info["fp16"]
    assert rec["device"] == "gpu" and rec["speed_ratio"] is None and "CPU provider" in rec["note"]
    assert 0 < rec["max_abs_points_m"] < 5e-3 and set(b.variants["fp16"]) == set(b.graphs)
    for g, info in b.variants["fp16"].items():
        m = onnx.load(str(info.file))
        assert [i.type.tensor_type.elem_type for i in m.graph.input] == [onnx.TensorProto.FLOAT] * len(m.graph.input)
        halves = {t.name for t in m.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16}
        assert halves and all(n.op_type in ("MatMul", "Gemm") for n in m.graph.node if set(n.input) & halves)
    x = parity.batch_inputs(parity.frames_from_examples(b.examples, b.template, len(b.garments)), b.code_global,
                            b.code_local)
    a = run_onnx(b.sessions("fp32"), x, b.grid())
    h = run_onnx(b.sessions("fp16"), x, b.grid())
    assert np.abs(a["points"] - h["points"]).max() <= rec["max_abs_points_m"] + 1e-3


def test_failed_parity_writes_nothing(run_folder, tmp_path, monkeypatch):
    data, run = run_folder
    monkeypatch.setattr(parity, "TOL_POINTS_M", 0.0)
    out = tmp_path / "bundle"
    with pytest.raises(onnx_export.ExportError, match="parity failed"):
        onnx_export.export_bundle(run, out, data=data, exporter="torchscript", frames=2, log=lambda m: None)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_existing_bundle_needs_force(smoke, run_folder, tmp_path):
    data, run = run_folder
    out = tmp_path / "b"
    out.mkdir()
    (out / "keep").write_text("x")
    with pytest.raises(FileExistsError, match="--force"):
        onnx_export.export_bundle(run, out, exporter="torchscript", log=lambda m: None)
    assert (out / "keep").exists()
    before = {g["name"]: g["num_generated"] for g in json.loads((smoke / "manifest.json").read_text())["garments"]}
    K = json.loads((smoke / "manifest.json").read_text())["generator"]["patches"]
    m = onnx_export.export_bundle(run, out, exporter="torchscript", force=True, frames=2, log=lambda m: None,
                                  generated={"dress": 2 * K})
    assert not (out / "keep").exists() and Bundle.load(out).name == "b"
    # without --data: the examples are the canonical body at rest and turned + moved
    assert m["parity"]["source"].startswith("example bodies") and m["examples"]["count"] == 2
    # --generated: the bundle's own generator count for a garment, parity checked on its grid
    counts = {g["name"]: g["num_generated"] for g in m["garments"]}
    assert counts == {**before, "dress": 2 * K} and m["parity"]["passed"]
    assert m["export"]["generated"] == {"dress": {"checkpoint": before["dress"], "bundle": 2 * K}}
    assert Bundle.load(out).garment("dress").num_generated == 2 * K
    # a plain folder's mode, not the staging folder's 0700: the image's drape user reads a mounted bundle
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask


def test_generated_counts_are_checked():
    recs = [{"name": "dress", "num_generated": 64}, {"name": "skirt", "num_generated": 32}]
    out, changed = onnx_export.with_generated(recs, {"dress": 48, "skirt": 32}, 8)
    assert [g["num_generated"] for g in out] == [48, 32] and changed == {"dress": {"checkpoint": 64, "bundle": 48}}
    assert recs[0]["num_generated"] == 64  # the checkpoint's records are not changed
    for bad, msg in (({"coat": 8}, "unknown garments"), ({"dress": 12}, "multiple of the 8"),
                     ({"dress": 0}, "multiple of the 8")):
        with pytest.raises(ValueError, match=msg):
            onnx_export.with_generated(recs, bad, 8)
    with pytest.raises(ValueError, match="no generator"):
        onnx_export.with_generated(recs, {"dress": 8}, 0)
    assert onnx_export.parse_generated(["dress=48", " skirt = 16"]) == {"dress": 48, "skirt": 16}
    for bad in ("dress", "dress=", "=8", "dress=-8", "dress=1.5"):
        with pytest.raises(ValueError, match="GARMENT=POINTS"):
            onnx_export.parse_generated([bad])


@pytest.mark.slow
def test_drape_export_cli_dynamo(tmp_path):
    """The production path: ``drape export`` with the dynamo exporter on a fresh smoke run (~30 s)."""
    from drape.cli import main

    data, run = make_smoke_run(tmp_path / "work", train_steps=1)
    (run / "eval.json").write_text(json.dumps({"overall": {"cd": 1.5, "nml": 2.0}, "step": 1, "split": "test"}))
    out = tmp_path / "bundle"
    assert main(["export", str(run), "--out", str(out), "--data", str(data), "--threads", "1", "--frames", "1"]) == 0
    b = Bundle.load(out)
    m = b.manifest
    assert m["export"]["exporter"] == "dynamo" and m["parity"]["passed"]
    assert m["training"]["metrics"]["overall"] == {"cd": 1.5, "nml": 2.0}
    assert b.variant_names == ["fp32"] and b.garment_names == ["dress", "skirt"]
    assert main(["export", str(run), "--out", str(out)]) == 1  # exists, no --force


def test_cli_arguments():
    p = argparse.ArgumentParser()
    onnx_export.add_arguments(p)
    a = p.parse_args(["RUN", "--out", "B", "--int8", "--fp16", "--data", "D"])
    assert (a.run, a.out, a.int8, a.fp16, a.data, a.exporter, a.opset) == ("RUN", "B", True, True, "D", "dynamo", 18)


def test_realtime_decoder_shape_exports_with_parity(tmp_path):
    """The realtime preset's decoder knobs (fewer layers, ReLU) export and pass the parity check,
    and the graph has what they promise: no exp/log of a softplus, 2 + 1 + 2 x (1 + 1) matmuls,
    and the rotation of the local offsets / normals as a multiply-sum (no batched 3x3 MatMul)."""
    import onnx

    from models.config import realtime

    rt = realtime().model.decoder
    assert (rt.trunk_layers, rt.head_layers, rt.activation) == (2, 1, "relu")
    b = make_smoke_bundle(tmp_path, int8=False, name="rtsmoke",
                          sets=("model.decoder.trunk_layers=2", "model.decoder.head_layers=1",
                                "model.decoder.activation=relu"))
    m = json.loads((b / "manifest.json").read_text())
    assert m["parity"]["passed"] and m["training"]["preset"] == "smoke"
    dec = onnx.load(str(Bundle.load(b).graphs["shape_decoder"].file))
    ops = [n.op_type for n in dec.graph.node]
    assert not {"Exp", "Log", "Softplus"} & set(ops), sorted(set(ops))
    weights = {t.name: list(t.dims) for t in dec.graph.initializer}
    dense = [n for n in dec.graph.node if n.op_type in ("MatMul", "Gemm") and len(weights.get(n.input[1], [])) == 2]
    assert len(dense) == 2 + 1 + 2 * (1 + 1), len(dense)
    # every MatMul is a dense layer (a 2-D weight); the rotation is no (3 x 3) @ (3 x 1) MatMul
    assert all(len(weights.get(n.input[1], ())) == 2 for n in dec.graph.node if n.op_type == "MatMul")


def test_generator_first_layer_closed_form_equals_the_plain_layer():
    """The exported generator's layer 0 (a linear map of the 2-D grid, so its instance-norm statistics
    follow from the grid's mean and 2 x 2 covariance) equals the plain Linear -> AdaIN -> BN -> SE ->
    ReLU on random weights, on regular and irregular grids, and the whole fused generator equals the
    PyTorch generator it was made from."""
    import torch

    from export.testing import random_generator
    from models.networks import unit_grid as torch_grid

    gen, fg, tpl, cfg = random_generator(0)
    B, K, C0 = 2, fg.K, fg.widths[0]
    mean, std = torch.randn(B, K, C0), torch.rand(B, K, C0) + 0.5
    for grid in (torch_grid(64), torch_grid(37), torch.rand(50, 2) * 2 - 1, torch.rand(1, 2)):
        with torch.no_grad():
            a, b = fg._first_layer(grid, mean, std), fg._first_layer_reference(grid, mean, std)
        assert a.shape == b.shape == (B, K, len(grid), C0)
        assert float((a - b).abs().max()) <= 1e-4 * max(1.0, float(b.abs().max())), float((a - b).abs().max())
    posed = torch.randn(B, tpl.num_verts, 3) * 0.3
    code = torch.randn(B, cfg.codes.global_dim)
    with torch.no_grad():
        p1, n1 = fg(posed, posed, code, torch_grid(16))
        p0, n0 = gen(posed, posed, code, torch_grid(16))
    assert p1.shape == (B, K * 16, 3)
    assert float((p1 - p0).abs().max()) < 1e-5 and float((n1 - n0).abs().max()) < 1e-4


def test_stable_subsets_chosen_at_export_are_served_by_every_backend(smoke, tmp_path):
    """Export chooses the default body's stable subsets once (ORT fp32); ONNX Runtime and OpenVINO
    engines then serve the same indices, which a bundle without them does not promise."""
    import shutil

    from export.stable import add_to_bundle, choose_subsets
    from service.backends import create_backend
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(smoke)
    stored = b.stable_subsets
    fresh, n = choose_subsets(Engine(_without_stable(smoke, tmp_path), create_backend("cpu", 1), precision="fp32"))
    assert n == b.num_output_points and fresh.keys() == stored.keys()
    for k in stored:
        np.testing.assert_array_equal(fresh[k], stored[k])  # what export wrote is the reference engine's FPS
    body = b.examples["vertices"][0]
    answers = {}
    for kind, precision in (("cpu", "fp32"), ("openvino", "fp32"), ("openvino", "bf16")):
        e = Engine(b, create_backend(kind, 1), precision=precision)
        for i, name in enumerate(e.names):
            g = e.garment(i)
            out = e.run([e.validate_frame(PreparedFrame(body.copy(), g))])[0]
            every = e.run([e.validate_frame(PreparedFrame(body.copy(), g, num_points=None))])[0]
            idx = stored[name]
            assert len(out.points) == len(idx) < len(every.points)
            np.testing.assert_array_equal(out.labels, every.labels[idx])  # the stored subset, nothing else
            np.testing.assert_allclose(out.points, every.points[idx], atol=1e-5)
            answers.setdefault(name, []).append(out)
    for name, outs in answers.items():
        for o in outs[1:]:  # same indices: same labels, and points within each backend's precision
            np.testing.assert_array_equal(o.labels, outs[0].labels)
            assert np.abs(o.points - outs[0].points).max() < 0.05
    # the engine serves whatever subset the bundle ships, not its own choice: a random one
    from drape.bundle_format import sha256_file

    rng = np.random.default_rng(0)
    mine = tmp_path / "mine"
    shutil.copytree(smoke, mine)
    from drape.merge import merged_count

    totals = {g.name: merged_count(b.cut_maps[g.index], g.num_generated, b.model_variant) for g in b.garments}
    picked = {k: np.sort(rng.choice(totals[k], len(v), replace=False)).astype(np.int32) for k, v in stored.items()}
    np.savez(mine / "stable.npz", **picked)
    m = json.loads((mine / "manifest.json").read_text())
    m["stable"]["sha256"] = sha256_file(mine / "stable.npz")
    (mine / "manifest.json").write_text(json.dumps(m, indent=1))
    e = Engine(Bundle.load(mine), create_backend("openvino", 1), precision="fp32")
    for i, name in enumerate(e.names):
        g = e.garment(i)
        out = e.run([e.validate_frame(PreparedFrame(body.copy(), g))])[0]
        every = e.run([e.validate_frame(PreparedFrame(body.copy(), g, num_points=None))])[0]
        assert not np.array_equal(picked[name], stored[name])
        np.testing.assert_array_equal(out.labels, every.labels[picked[name]])
        np.testing.assert_allclose(out.points, every.points[picked[name]], atol=1e-5)
    # a bundle exported before gets them added (and the same ones)
    old = tmp_path / "old"
    shutil.copytree(smoke, old)
    _without_stable(old, None)
    entry = add_to_bundle(old, log=lambda m: None)
    assert entry["num_points"] == n and Bundle.load(old).stable_subsets.keys() == stored.keys()
    for k in stored:
        np.testing.assert_array_equal(Bundle.load(old).stable_subsets[k], stored[k])


def _without_stable(bundle: Path, tmp_path: Path | None) -> Bundle:
    """``bundle`` (a copy under ``tmp_path`` unless None) with no stable subsets; loaded."""
    import shutil

    if tmp_path is not None:
        shutil.copytree(bundle, tmp_path / "bare")
        bundle = tmp_path / "bare"
    m = json.loads((bundle / "manifest.json").read_text())
    m.pop("stable", None)
    (bundle / "manifest.json").write_text(json.dumps(m, indent=1))
    (bundle / "stable.npz").unlink(missing_ok=True)
    return Bundle.load(bundle)
