"""``drape bench --smoke`` runs end to end on the smoke bundle (no timing is asserted)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")

from export.testing import make_smoke_bundle  # noqa: E402


def test_bench_smoke_writes_the_documented_json(tmp_path):
    from drape.cli import main

    from export.rewrite import rewrite_bundle

    # rewritten as the default bundle is (export.rewrite): the decoder gathers the served points and
    # the pose encoder codes only the vertices under them, so PyTorch gets the same work
    bundle = make_smoke_bundle(tmp_path / "b", exporter="dynamo")
    rewrite_bundle(bundle, log=lambda m: None)
    out = tmp_path / "bench.json"
    assert main(["bench", "--smoke", "--bundle", str(bundle), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert {"machine", "gemm_peak_gflops", "default"} <= set(r)
    d = r["default"]
    for k in ("torch_ms", "torch_bf16_ms", "ort_fp32_ms", "ort_int8_ms"):
        assert d[k] > 0
    assert set(d["per_graph_ms"]["ort_fp32"]) >= {"pose_encoder", "shape_decoder", "model"}
    assert 0 < d["decoded_points"] < d["served_points"] and 0 < d["encoded_vertices"]
    assert d["accuracy_vs_ort_fp32"]["ort_int8"]["frames"] >= 2
    s = d["service"]
    assert s["binary_fps"] > 0 and s["json_fps"] > 0 and "temporal" in s
    assert s["binary_raw_client_fps"] > 0 and s["outside_model_share_raw_client"] < 1  # the bare-socket client
    assert s["binary_httpx_fps"] > 0 and s["outside_model_share_httpx"] < 1  # the same frames through httpx
    assert s["ws_pipelined_fps"] > 0 and s["interleaved_c1"]["transports"][0] == "binary"
    assert s["tcp_fps"] > 0 and s["outside_model_share_tcp"] < 1  # the TCP stream, its stages from the engine
    assert s["tcp_server_stages_ms"]["total"] > 0
    assert s["tcp_compact_fps"] > 0 and s["tcp_answer_bytes"]["compact"] < s["tcp_answer_bytes"]["float32"] / 2


def test_the_pytorch_model_is_the_bundles_architecture(tmp_path):
    """The exporter records the model's architecture, and drape bench's PyTorch model takes it: a
    distilled bundle's narrower generator is compared with the same generator, not its preset's."""
    import copy

    from export.bench import torch_model
    from models.config import PRESETS
    from service.bundle import Bundle

    b = Bundle.load(make_smoke_bundle(tmp_path / "b"))
    rec = b.manifest["training"]["model"]
    assert tuple(rec["generator"]["widths"]) == PRESETS["smoke"]().model.generator.widths
    m, cfg = torch_model("smoke", b)
    assert tuple(m.generator.patches[0].widths) == tuple(rec["generator"]["widths"])
    narrow = copy.deepcopy(b.manifest)
    narrow["training"]["model"]["generator"]["widths"] = [max(1, w // 2) for w in rec["generator"]["widths"]]
    b.manifest = narrow
    m, cfg = torch_model("smoke", b)
    assert list(m.generator.patches[0].widths) == narrow["training"]["model"]["generator"]["widths"]
    assert cfg.model.generator.widths == tuple(narrow["training"]["model"]["generator"]["widths"])
    del narrow["training"]["model"]  # a bundle exported before the record: its preset's model
    m, _ = torch_model("smoke", b)
    assert tuple(m.generator.patches[0].widths) == PRESETS["smoke"]().model.generator.widths


def test_the_answers_restore_counts_once_wherever_the_engine_placed_it():
    """A concurrent engine's frame restores its answer beside the coverage test (restore_overlap) or
    at the end (restore_direct), one or the other: the bench reads their per-frame sum, so medians
    over a mix of frames count it once, in merge + selection and outside the model."""
    from statistics import median

    from export.bench import MERGE_SELECT, with_restore_answer

    frames = [{"total": 30.0, "restore_overlap": 1.2}, {"total": 29.0, "restore_direct": 0.7},
              {"total": 31.0, "restore_direct": 0.8}, {"total": 28.0}]
    rows = [with_restore_answer(f) for f in frames]
    assert [r["restore_answer"] for r in rows] == [1.2, 0.7, 0.8, 0.0]
    assert median(r["restore_answer"] for r in rows) == 0.75
    assert "restore_answer" in MERGE_SELECT and not {"restore_overlap", "restore_direct"} & set(MERGE_SELECT)
    assert frames[0] == {"total": 30.0, "restore_overlap": 1.2}  # the frame's own timings are left as they are


def test_the_roofline_counts_every_product_pytorch_runs(tmp_path):
    """``counted_flops`` (PyTorch's FlopCounterMode over the bench's own calls) against two references:
    forward hooks on every Linear layer, and the closed forms of the encoder and decoder.  The
    generator's count includes its part encoder, which the patch decoders' closed form left out."""
    import numpy as np
    from torch import nn

    from export.bench import (STAGES, _torch_stage_fns, counted_flops, decoder_flops, encoder_flops,
                              engine_frame_inputs, linear_flops_reference, make_engine, torch_model, walk_frames)
    from export.rewrite import rewrite_bundle
    from service.bundle import Bundle
    from service.inference import PreparedFrame

    path = make_smoke_bundle(tmp_path / "b", exporter="dynamo")
    rewrite_bundle(path, log=lambda m: None)
    b = Bundle.load(path)
    e = make_engine(b, "cpu", "fp32", 1)
    g = e.garment(0)
    frame = walk_frames(b, 4)[0].astype(np.float32)
    served = e.served(e.validate_frame(PreparedFrame(frame.copy(), g, num_points=-1)))
    tm, _ = torch_model("smoke", b)
    x = engine_frame_inputs(e, frame, g)
    rows, vrows = e.decoder_rows(served), e.encoder_rows
    m_grid = g.num_generated // e.K
    fl = counted_flops(tm, x, rows, vrows, m_grid)
    fns = _torch_stage_fns(tm, x, rows, vrows, m_grid)
    for s in STAGES:
        assert fl[s] == pytest.approx(linear_flops_reference(tm, fns[s]), rel=1e-3), s
    n_enc = len(vrows) if vrows is not None else b.template.num_verts
    assert fl["pose_encoder"] == pytest.approx(encoder_flops(tm, n_enc), rel=1e-6)
    assert fl["shape_decoder"] == pytest.approx(decoder_flops(tm, len(rows)), rel=1e-6)
    gen = tm.generator
    patches = 2.0 * g.num_generated * sum(l.in_features * l.out_features for l in gen.patches[0].modules()
                                          if isinstance(l, nn.Linear))
    assert fl["generator"] > patches  # the part encoder is counted too
    # fewer rows, fewer decoder FLOPs, the rest unchanged
    half = counted_flops(tm, x, rows[: len(rows) // 2], vrows, m_grid, stages=("shape_decoder",))
    assert set(half) == {"shape_decoder"}
    assert half["shape_decoder"] == pytest.approx(decoder_flops(tm, len(rows) // 2), rel=1e-6)
