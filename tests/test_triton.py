"""``drape export-triton``: every config.pbtxt parses as Triton protobuf text and matches its graph.

The configs are parsed with ``google.protobuf.text_format`` into a subset of Triton's
``inference.ModelConfig`` rebuilt from its descriptor (:func:`export.triton.model_config_class`):
tritonclient / tritonserver are not installed, and a hand-written parser would only check what it
was written to check, whereas text_format rejects unknown fields, wrong enum names and mistyped
values the way Triton's own parser does for these fields.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from export.testing import make_smoke_bundle
from export.triton import model_config_class, parse_config
from service.bundle import Bundle

_TYPES = {1: "TYPE_FP32"}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    return make_smoke_bundle(tmp_path_factory.mktemp("triton"))


@pytest.mark.parametrize("variant", ["fp32", "int8"])
def test_configs_parse_and_match_their_graphs(bundle, tmp_path, variant):
    import onnx

    from drape.cli import main

    repo = tmp_path / "repo"
    assert main(["export-triton", str(bundle), "--out", str(repo), "--variant", variant, "--max-batch-size", "4"]) == 0
    b = Bundle.load(bundle)
    models = sorted(p.name for p in repo.iterdir() if p.is_dir())
    assert models == sorted(b.graphs)
    DataType = model_config_class().DESCRIPTOR.fields_by_name["input"].message_type.fields_by_name["data_type"].enum_type
    for name in models:
        cfg = parse_config((repo / name / "config.pbtxt").read_text())
        assert cfg.name == name and cfg.platform == "onnxruntime_onnx"
        model_file = repo / name / "1" / "model.onnx"
        assert hashlib.sha256(model_file.read_bytes()).hexdigest() == b.graph(name, variant).sha256
        m = onnx.load(str(model_file))
        inits = {i.name for i in m.graph.initializer}
        graph_in = [v for v in m.graph.input if v.name not in inits]
        batched = cfg.max_batch_size > 0
        assert cfg.max_batch_size == (4 if name != "generator" else 0)
        assert cfg.HasField("dynamic_batching") == batched
        for cfg_side, graph_side in ((cfg.input, graph_in), (cfg.output, m.graph.output)):
            assert [t.name for t in cfg_side] == [v.name for v in graph_side]
            for t, v in zip(cfg_side, graph_side):
                assert DataType.values_by_number[t.data_type].name == _TYPES[v.type.tensor_type.elem_type]
                dims = [d.dim_value if d.HasField("dim_value") else -1 for d in v.type.tensor_type.shape.dim]
                if batched:
                    assert v.type.tensor_type.shape.dim[0].dim_param == "B"
                    dims = dims[1:]
                assert list(t.dims) == dims, (name, t.name)
        assert [g.kind for g in cfg.instance_group] == [2]  # KIND_CPU
    readme = (repo / "README.md").read_text()
    for needle in ("body_frame", "estimate_vtransf", "farthest point sampling", "cut_maps", "unit_grid",
                   "to_world", "max_batch_size: 0"):
        assert needle in readme, needle
    assert json.loads((repo / "bundle_manifest.json").read_text())["name"] == b.name
    for f in ("template.npz", "garments.npz", "examples.npz", "stable.npz"):
        assert (repo / f).is_file()


def test_the_parser_is_strict():
    from google.protobuf import text_format

    good = 'name: "m"\nplatform: "onnxruntime_onnx"\nmax_batch_size: 2\ninput [ { name: "x" data_type: TYPE_FP32 dims: [ 3 ] } ]\n'
    assert parse_config(good).input[0].dims == [3]
    for bad in (good.replace("TYPE_FP32", "FP32"), good.replace("dims: [ 3 ]", 'dims: [ "3" ]'),
                good + "max_batchsize: 3\n", good.replace("input [", "inputs [")):
        with pytest.raises(text_format.ParseError):
            parse_config(bad)


def test_refuses_a_broken_bundle_and_an_existing_repo(bundle, tmp_path):
    import shutil

    from drape.cli import main

    broken = tmp_path / "broken"
    shutil.copytree(bundle, broken)
    (broken / "generator.onnx").write_bytes(b"nope")
    assert main(["export-triton", str(broken), "--out", str(tmp_path / "r")]) == 1
    assert not (tmp_path / "r").exists()
    (tmp_path / "r2").mkdir()
    assert main(["export-triton", str(bundle), "--out", str(tmp_path / "r2")]) == 1
    assert main(["export-triton", str(bundle), "--out", str(tmp_path / "r2"), "--force"]) == 0
