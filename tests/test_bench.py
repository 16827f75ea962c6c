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
