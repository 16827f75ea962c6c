"""The manifest model in the shared core (drape.bundle_format.Manifest): what the service's loader
validates with and what export checks before it writes; and the service building its sessions from
the verified bytes (no reopening by path after the check)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from drape.bundle_format import FORMAT_VERSION, Manifest, ManifestError, parse_manifest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = json.loads((ROOT / "models" / "bundles" / "default" / "manifest.json").read_text())


def test_the_default_manifest_is_a_manifest():
    m = parse_manifest(DEFAULT)
    assert isinstance(m, Manifest) and m.format_version == FORMAT_VERSION
    assert [g.name for g in m.garments] == [g["name"] for g in DEFAULT["garments"]]
    assert m.model_extra["normalisation"] == DEFAULT["normalisation"]  # unknown fields are kept


@pytest.mark.parametrize("change, message", [
    (lambda m: m.update(format_version="1"), "field 'format_version' must be int, got str '1'"),
    (lambda m: m.update(format_version=7), "format_version 7 is not supported (this loader reads 1)"),
    (lambda m: m.update(opset=18.0), "field 'opset' must be int, got float 18.0"),
    (lambda m: m.update(opset=True), "field 'opset' must be int, got bool True"),
    (lambda m: m["garments"][1].pop("index"), "missing field 'garments[1].index'"),
    (lambda m: m["garments"][0].update(length="long"), "field 'garments[0].length' must be number"),
    (lambda m: m["graphs"]["generator"]["inputs"][0].update(shape="B"), "field 'graphs.generator.inputs[0].shape'"),
    (lambda m: m["training"].update(variant="magic"), "field 'training.variant'"),
    (lambda m: m.update(garments=[]), "field 'garments'"),
])
def test_manifest_errors_name_the_field(change, message):
    m = copy.deepcopy(DEFAULT)
    change(m)
    with pytest.raises(ManifestError) as e:
        parse_manifest(m)
    assert str(e.value).startswith(message), str(e.value)


def test_export_refuses_to_write_an_invalid_manifest(tmp_path):
    from export.bundle_writer import write_manifest

    bad = copy.deepcopy(DEFAULT)
    del bad["codes"]["sha256"]
    with pytest.raises(ValueError, match="refusing to write an invalid manifest.json: missing field 'codes.sha256'"):
        write_manifest(bad, tmp_path)
    assert not (tmp_path / "manifest.json").exists()
    assert json.loads(write_manifest(DEFAULT, tmp_path).read_text()) == DEFAULT


def test_sessions_are_built_from_the_verified_bytes(fake_bundle_dir, tmp_path, monkeypatch):  # noqa: F811
    """The engine hands the backend bytes (Bundle.graph_bytes re-hashes them), never a path; a graph
    swapped after the bundle was verified is refused, not loaded."""
    import shutil

    from service.backends import OrtBackend
    from service.bundle import Bundle, BundleError
    from service.inference import Engine

    b = tmp_path / "b"
    shutil.copytree(fake_bundle_dir, b)
    bundle = Bundle.load(b)
    seen = []
    orig = OrtBackend.load

    def spy(self, model, name=None):
        seen.append(type(model))
        return orig(self, model, name)

    monkeypatch.setattr(OrtBackend, "load", spy)
    Engine(bundle, OrtBackend(["CPUExecutionProvider"]))
    assert seen and all(t is bytes for t in seen), seen
    p = b / "generator.onnx"
    raw = bytearray(p.read_bytes())
    raw[-10] ^= 0xFF
    p.write_bytes(bytes(raw))  # swapped after the check
    with pytest.raises(BundleError, match=r"^generator.onnx: sha256 mismatch"):
        Engine(bundle, OrtBackend(["CPUExecutionProvider"]))


from tests.service_fixtures import fake_bundle_dir  # noqa: E402,F401
