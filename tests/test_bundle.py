"""The bundle loader (service/bundle.py): what it exposes, what it refuses, and that it needs no torch."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from export.testing import make_smoke_bundle
from service.bundle import Bundle, BundleError, grid_shape, read_onnx_header, unit_grid

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def bundle(tmp_path) -> Path:
    return make_smoke_bundle(tmp_path)  # built once per process, copied per test


def _manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def _write_manifest(path: Path, m: dict) -> None:
    (path / "manifest.json").write_text(json.dumps(m, indent=1))


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _flip_byte(p: Path, at: int = -100) -> None:
    b = bytearray(p.read_bytes())
    b[at] ^= 0xFF
    p.write_bytes(bytes(b))


def test_load_exposes_the_bundle(bundle):
    b = Bundle.load(bundle)
    m = b.manifest
    tpl = b.template
    V, P = tpl.num_verts, tpl.num_points
    assert b.name == "smoke" and b.format_version == 1 and b.opset >= 18 and b.model_variant == "hybrid"
    assert b.garment_names == ["dress", "skirt"] and [g.index for g in b.garments] == [0, 1]
    G = len(b.garments)
    assert b.code_global.shape == (G, m["codes"]["global_dim"]) and b.code_global.dtype == np.float32
    assert b.code_local.shape == (G, V, m["codes"]["local_dim"]) and b.cut_maps.shape == (G, P)
    assert set(np.unique(b.cut_maps)) <= {0, 1, 2}
    g, l = b.codes("skirt")
    np.testing.assert_array_equal(g, b.code_global[1])
    assert l.shape == (V, b.local_dim) and b.cut_map(1).shape == (P,)
    assert b.garment_index("dress") == 0 and b.garment_index(1) == 1
    with pytest.raises(KeyError, match="dress, skirt"):
        b.garment_index("kilt")
    assert b.examples["vertices"].shape[1:] == (V, 3) and b.examples["cano_verts"].shape == (V, 3)
    assert len(b.examples["names"]) == len(b.examples["vertices"]) >= 1
    # graphs and variants
    assert set(b.graphs) == {"pose_encoder", "shape_decoder", "generator"} and b.variant_names == ["fp32", "int8"]
    assert b.graph("shape_decoder").input_names == ["pose_code", "cano_verts", "posed_verts", "vtransf",
                                                    "code_global", "code_local"]
    assert b.graph("shape_decoder", "int8").file.name == "shape_decoder.onnx"
    assert b.graph("shape_decoder", "int8").file.parent.name == "int8"
    assert b.variant_info["int8"]["cd_change"] is not None
    # the generator grid
    K = b.num_patches
    assert b.points_per_patch("skirt") == b.garment("skirt").num_generated // K
    assert b.grid_for("skirt").shape == (b.points_per_patch("skirt"), 2)
    assert list(grid_shape(b.points_per_patch())) == b.default_grid


def test_sessions_run_with_options(bundle):
    import onnxruntime as ort

    b = Bundle.load(bundle)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    for variant in b.variant_names:
        s = b.sessions(variant, options=opts, providers=["CPUExecutionProvider"])
        assert set(s) == set(b.graphs)
        for name, sess in s.items():
            assert [i.name for i in sess.get_inputs()] == b.graph(name, variant).input_names
            assert [o.name for o in sess.get_outputs()] == b.graph(name, variant).output_names


def test_onnx_header_reader_agrees_with_onnx(bundle):
    import onnx

    b = Bundle.load(bundle)
    for variant in b.variant_names:
        for g in b.graphs:
            info = b.graph(g, variant)
            m = onnx.load(str(info.file))
            head = read_onnx_header(info.file.read_bytes())
            inits = {i.name for i in m.graph.initializer}

            def spec(v):
                return (v.name, tuple(d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim))

            assert [(t.name, t.shape) for t in head["inputs"]] == [spec(v) for v in m.graph.input if v.name not in inits]
            assert [(t.name, t.shape) for t in head["outputs"]] == [spec(v) for v in m.graph.output]
            assert head["opsets"] == {("" if o.domain == "ai.onnx" else o.domain): o.version for o in m.opset_import}
            assert head["op_types"] == {(n.domain, n.op_type) for n in m.graph.node}
            assert head["ir_version"] == m.ir_version


def test_unit_grid_matches_the_model():
    torch = pytest.importorskip("torch")
    from models.networks import unit_grid as torch_grid

    for n in (1, 2, 3, 7, 16, 24, 48, 100, 512, 2048, 4096):
        # torch.linspace's float32 rounding depends on the CPU's vector width: equal to 1 ulp
        np.testing.assert_allclose(unit_grid(n), torch_grid(n).numpy(), rtol=0, atol=1e-7)
        rows, cols = grid_shape(n)
        assert rows * cols >= n and len(np.unique(unit_grid(n)[:, 0])) == rows
    assert torch.is_tensor(torch_grid(4))


# ------------------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("rel", ["shape_decoder.onnx", "garments.npz", "template.npz", "examples.npz",
                                 "int8/pose_encoder.onnx"])
def test_rejects_a_tampered_file(bundle, rel):
    before = _sha(bundle / rel)
    _flip_byte(bundle / rel)
    with pytest.raises(BundleError) as e:
        Bundle.load(bundle)
    after = _sha(bundle / rel)
    assert str(e.value) == f"{rel}: sha256 mismatch (manifest {before[:12]}..., file {after[:12]}...)"
    assert e.value.file == rel


def test_session_rechecks_the_file(bundle):
    b = Bundle.load(bundle)
    _flip_byte(bundle / "pose_encoder.onnx")
    with pytest.raises(BundleError, match=r"^pose_encoder.onnx: sha256 mismatch"):
        b.session("pose_encoder")


def test_rejects_a_missing_file(bundle):
    (bundle / "examples.npz").unlink()
    with pytest.raises(BundleError, match=r"^examples.npz: missing"):
        Bundle.load(bundle)


def _mutate(bundle, fn):
    m = _manifest(bundle)
    fn(m)
    _write_manifest(bundle, m)
    with pytest.raises(BundleError) as e:
        Bundle.load(bundle)
    return str(e.value)


@pytest.mark.parametrize("path, field", [
    (("codes", "global_dim"), "codes.global_dim"), (("template", "sha256"), "template.sha256"),
    (("graphs", "generator", "inputs"), "graphs.generator.inputs"),
    (("garments", 0, "num_generated"), "garments[0].num_generated"), (("opset",), "opset"),
    (("examples",), "examples"), (("training", "variant"), "training.variant")])
def test_rejects_a_missing_field(bundle, path, field):
    def drop(m):
        d = m
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]

    assert _mutate(bundle, drop) == f"manifest.json: missing field '{field}'"


def test_rejects_a_wrong_format_version(bundle):
    msg = _mutate(bundle, lambda m: m.update(format_version=2))
    assert msg == "manifest.json: format_version 2 is not supported (this loader reads 1)"
    msg = _mutate(bundle, lambda m: m.update(format_version="1"))
    assert msg.startswith("manifest.json: field 'format_version' must be int")


def test_rejects_a_wrong_shape(bundle):
    V = _manifest(bundle)["template"]["num_verts"]

    def grow(m):
        m["graphs"]["pose_encoder"]["inputs"][0]["shape"] = ["B", V + 1, 3]

    msg = _mutate(bundle, grow)
    assert msg.startswith("manifest.json: graphs.pose_encoder.inputs: cano_verts is ['B', %d, 3]" % (V + 1)), msg
    assert "expected ['B', %d, 3]" % V in msg


def test_rejects_a_graph_whose_file_differs_from_the_manifest(bundle):
    import onnx

    p = bundle / "generator.onnx"
    m = onnx.load(str(p))
    m.graph.output[0].type.tensor_type.shape.dim[1].dim_param = "N"
    onnx.save(m, str(p))
    man = _manifest(bundle)
    man["graphs"]["generator"]["sha256"] = _sha(p)
    _write_manifest(bundle, man)
    with pytest.raises(BundleError, match=r"^generator.onnx: outputs in the file points \['B', 'N', 3\] float32 "
                                          r"differ from the manifest's points \['B', 'KM', 3\] float32"):
        Bundle.load(bundle)


def test_rejects_wrong_opset_and_custom_domains(bundle):
    msg = _mutate(bundle, lambda m: m.update(opset=19))
    assert msg == "pose_encoder.onnx: opset 18 but the manifest says opset 19"
    import onnx

    p = bundle / "pose_encoder.onnx"
    m = onnx.load(str(p))
    m.graph.node[0].domain = "my.custom"
    m.opset_import.append(onnx.helper.make_opsetid("my.custom", 1))
    onnx.save(m, str(p))
    man = _manifest(bundle)
    man["opset"] = 18
    man["graphs"]["pose_encoder"]["sha256"] = _sha(p)
    _write_manifest(bundle, man)
    with pytest.raises(BundleError, match=r"^pose_encoder.onnx: uses operator domains \['my.custom'\]"):
        Bundle.load(bundle)


def test_rejects_wrong_arrays_and_template_fields(bundle):
    with np.load(bundle / "garments.npz") as z:
        arrays = dict(z)
    arrays["code_global"] = arrays["code_global"].astype(np.float64)
    np.savez(bundle / "garments.npz", **arrays)
    man = _manifest(bundle)
    man["codes"]["sha256"] = _sha(bundle / "garments.npz")
    _write_manifest(bundle, man)
    with pytest.raises(BundleError, match=r"^garments.npz: array 'code_global' must be \(2, 8\) float32, "
                                          r"got \(2, 8\) float64"):
        Bundle.load(bundle)
    msg = _mutate(bundle, lambda m: m["template"].update(num_points=5))
    assert msg.startswith("template.npz: num_points is 2000 but the manifest says template.num_points = 5")


def test_rejects_files_outside_the_bundle_and_bad_json(bundle):
    msg = _mutate(bundle, lambda m: m["examples"].update(file="../examples.npz"))
    assert msg.startswith("manifest.json: examples: file must be a relative path inside the bundle")
    (bundle / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match=r"^manifest.json: not valid JSON"):
        Bundle.load(bundle)


def test_loader_does_not_import_torch(bundle):
    code = (
        "import sys\n"
        "from service.bundle import Bundle\n"
        f"b = Bundle.load({str(bundle)!r})\n"
        "for v in b.variant_names:\n"
        "    b.sessions(v)\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'models', 'export', 'onnx.')))\n"
        "bad += [m for m in ('onnx', 'onnxscript', 'scipy') if m in sys.modules]\n"
        "print('BAD', bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_stable_subsets_are_loaded_and_checked(bundle):
    from drape.merge import merged_count

    b = Bundle.load(bundle)
    assert set(b.stable_subsets) == set(b.garment_names) and b.stable_num_points == b.num_output_points
    for g in b.garments:
        idx = b.stable_subsets[g.name]
        total = merged_count(b.cut_maps[g.index], g.num_generated, b.model_variant)
        assert idx.dtype == np.int32 and len(idx) == min(b.num_output_points, total)
        assert (np.diff(idx) > 0).all() and 0 <= idx[0] and idx[-1] < total
    with np.load(bundle / "stable.npz") as z:
        good = dict(z)
    name = b.garment_names[0]

    def refused(fn) -> str:
        arrays = {k: v.copy() for k, v in good.items()}
        fn(arrays)
        np.savez(bundle / "stable.npz", **arrays)
        man = _manifest(bundle)
        man["stable"]["sha256"] = _sha(bundle / "stable.npz")
        _write_manifest(bundle, man)
        with pytest.raises(BundleError) as e:
            Bundle.load(bundle)
        return str(e.value)

    assert refused(lambda a: a.update({name: a[name][:-1]})).startswith(
        f"stable.npz: array '{name}' must hold {len(good[name])} indices")
    assert refused(lambda a: a[name].__setitem__(-1, 10 ** 6)).startswith(
        f"stable.npz: array '{name}' must be ascending distinct indices")
    assert refused(lambda a: a[name].__setitem__(1, a[name][0])).startswith(
        f"stable.npz: array '{name}' must be ascending distinct indices")
    assert refused(lambda a: a.update({name: a[name].astype(np.int64)})).startswith(
        f"stable.npz: array '{name}' must be (N) int32, got ({len(good[name])},) int64")
    assert refused(lambda a: a.pop(name)) == f"stable.npz: missing array '{name}'"
    np.savez(bundle / "stable.npz", **good)
    man = _manifest(bundle)
    man["stable"]["sha256"] = _sha(bundle / "stable.npz")
    _write_manifest(bundle, man)
    assert Bundle.load(bundle).stable_subsets.keys() == good.keys()
    msg = _mutate(bundle, lambda m: m["stable"].update(body="custom"))
    assert msg.startswith("manifest.json: field 'stable.body'"), msg
    # a bundle without them loads (the engine then chooses its own)
    man = _manifest(bundle)
    del man["stable"]
    _write_manifest(bundle, man)
    assert Bundle.load(bundle).stable_subsets == {}
