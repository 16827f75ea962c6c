"""Unit tests of service.formats (negotiation, codecs), service.settings and service.backends."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest

from service import formats as fm
from service.inference import ApiError


def _cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    q = rng.normal(size=(n, 3)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return p, q, rng.integers(0, 3, n).astype(np.uint8)


@pytest.mark.parametrize("accept,fmt,want", [
    (None, None, fm.JSON), ("", None, fm.JSON), ("*/*", None, fm.JSON), ("application/octet-stream", None, fm.OCTET),
    ("model/ply;q=0.5, application/x-npy", None, fm.NPY), ("application/x-ply", None, fm.PLY),
    ("text/html, model/gltf-binary;q=0.9, */*;q=0.1", None, fm.GLB), ("image/png, */*;q=0.2", None, fm.JSON),
    ("application/json", "ply", fm.PLY), (None, "bin", fm.OCTET), ("model/*", None, fm.PLY)])
def test_negotiate(accept, fmt, want):
    assert fm.negotiate(accept, fmt) == want


def test_negotiate_refusals():
    with pytest.raises(ApiError) as e:
        fm.negotiate("image/png", None)
    assert e.value.status == 406 and "model/ply" in e.value.detail
    with pytest.raises(ApiError) as e:
        fm.negotiate(None, "xml")
    assert e.value.status == 422
    with pytest.raises(ApiError) as e:
        fm.negotiate(fm.PLY, None, allowed=(fm.JSON, fm.OCTET))
    assert e.value.status == 406
    with pytest.raises(ApiError) as e:
        fm.request_type("text/csv; charset=utf-8")
    assert e.value.status == 415
    assert fm.request_type("application/json; charset=utf-8") == fm.JSON
    assert fm.request_type(None) == fm.JSON


def test_octet_npy_round_trip():
    p, q, lab = _cloud()
    buf = fm.encode_octet(p, q, lab)
    assert len(buf) == 25 * len(p)
    a, b, c = fm.decode_octet(buf, len(p))
    np.testing.assert_array_equal(a, p)
    np.testing.assert_array_equal(b, q)
    np.testing.assert_array_equal(c, lab)
    arr = np.load(io.BytesIO(fm.encode_npy(fm.packed(p, q, lab))), allow_pickle=False)
    assert arr.shape == (50, 7) and arr.dtype == np.float32
    np.testing.assert_array_equal(arr[:, 6].astype(np.uint8), lab)
    v = p[:10]
    np.testing.assert_array_equal(fm.decode_raw(v.tobytes(), 10), v)
    np.testing.assert_array_equal(fm.decode_raw(np.stack([v, v]).tobytes(), 10, batch=True)[1], v)
    with pytest.raises(ApiError, match="120 bytes"):
        fm.decode_raw(v.tobytes()[:-1], 10)
    with pytest.raises(ApiError, match="multiple of 120"):
        fm.decode_raw(v.tobytes() + b"x", 10, batch=True)


def test_octet_body_is_encode_octet():
    """The engine's answer buffer is sent as it is; anything else is encoded by the reference."""
    p, q, lab = _cloud()
    want = fm.encode_octet(p, q, lab)
    P, Q, L = fm.answer_block(len(p))
    P[...], Q[...], L[...] = p, q, lab
    body = fm.octet_body(P, Q, L)
    assert isinstance(body, memoryview) and bytes(body) == want  # no copy: the block itself
    P[0, 0] = 7.0  # ... so it is the block's memory, not a snapshot
    assert np.frombuffer(body, "<f4", 1)[0] == 7.0
    P[0, 0] = p[0, 0]
    # not the block's views in order (a copy, a subset, swapped, a replaced array): encoded by copying
    for args in ((P.copy(), Q, L), (P[:10], Q[:10], L[:10]), (Q, P, L), (P, Q, lab), (P[::-1], Q, L)):
        out = fm.octet_body(*args)
        assert isinstance(out, bytes) and out == fm.encode_octet(*args)
    # float64 input: converted like encode_octet does
    assert fm.octet_body(p.astype(np.float64), q, lab) == want
    assert fm.octet_body(*fm.answer_block(0)) == b""
    fid, a, b, c, flags = fm.ws_decode_response(fm.ws_encode_response(3, P, Q, L, True))
    assert fid == 3 and flags == 1
    # the coverage points' count rides in bits 8-31 of the flags
    assert fm.ws_decode_response(fm.ws_encode_response(3, P, Q, L, True, 2))[4] == 1 | (2 << 8)
    with pytest.raises(ValueError, match="coverage_points"):
        fm.ws_encode_response(3, P, Q, L, True, len(P) + 1)
    np.testing.assert_array_equal(a, p)
    np.testing.assert_array_equal(b, q)
    np.testing.assert_array_equal(c, lab)


def test_ply_and_glb_read_back():
    import trimesh

    p, q, lab = _cloud()
    pc = trimesh.load(io.BytesIO(fm.encode_ply(p, q, lab)), file_type="ply")
    np.testing.assert_allclose(np.asarray(pc.vertices), p, atol=1e-7)
    raw = pc.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(raw["label"], lab)
    np.testing.assert_array_equal(np.stack([raw["red"], raw["green"], raw["blue"]], 1), fm.LABEL_COLOURS[lab])
    glb = fm.encode_glb(p, q, lab)
    magic, version, total = struct.unpack_from("<4sII", glb)
    assert (magic, version, total) == (b"glTF", 2, len(glb))
    jlen, jtype = struct.unpack_from("<I4s", glb, 12)
    assert jtype == b"JSON" and jlen % 4 == 0
    doc = json.loads(glb[20:20 + jlen])
    blen, btype = struct.unpack_from("<I4s", glb, 20 + jlen)
    assert btype == b"BIN\x00" and blen == doc["buffers"][0]["byteLength"] == 50 * (12 + 12 + 4 + 4)
    assert doc["nodes"][0]["rotation"] == pytest.approx([-0.5 ** 0.5, 0, 0, 0.5 ** 0.5])  # +z up -> glTF +y up
    prim = doc["meshes"][0]["primitives"][0]
    assert prim["mode"] == 0 and set(prim["attributes"]) == {"POSITION", "NORMAL", "COLOR_0", "_LABEL"}
    acc = doc["accessors"][prim["attributes"]["POSITION"]]
    assert acc["min"] == pytest.approx(p.min(0).tolist()) and acc["max"] == pytest.approx(p.max(0).tolist())
    for v in doc["bufferViews"]:
        assert v["byteOffset"] % 4 == 0 and v["byteLength"] % 4 == 0
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    g = list(scene.geometry.values())[0]
    np.testing.assert_allclose(np.asarray(g.vertices), p, atol=1e-7)
    world = np.asarray(scene.to_geometry().vertices)  # with the node transform: (x, y, z) -> (x, z, -y)
    np.testing.assert_allclose(world, p[:, [0, 2, 1]] * [1, 1, -1], atol=1e-6)
    mesh = trimesh.load(io.BytesIO(fm.encode_mesh_ply(p[:4], np.array([[0, 1, 2], [0, 2, 3]]))), file_type="ply",
                        process=False)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_ws_frames():
    p, q, lab = _cloud(20)
    msg = fm.ws_encode_request(5, p)
    assert len(msg) == 16 + 240 and msg[:4] == b"DRQ1"
    fid, v = fm.ws_decode_request(msg, 20)
    assert fid == 5
    np.testing.assert_array_equal(v, p)
    for bad, needle in [(msg[:10], "16-byte header"), (b"XXXX" + msg[4:], "magic"), (msg[:-4], "must be 256 bytes")]:
        with pytest.raises(ApiError, match=needle):
            fm.ws_decode_request(bad, 20)
    with pytest.raises(ApiError, match="vertex count must be 21"):
        fm.ws_decode_request(msg, 21)
    out = fm.ws_encode_response(5, p, q, lab, True)
    fid, a, b, c, flags = fm.ws_decode_response(out)
    assert (fid, flags) == (5, 1) and (c == lab).all()
    small = fm.ws_encode_response(5, p, q, lab, True, coverage_points=3, compact=True)
    fid, a, b, c, flags = fm.ws_decode_response(small)
    assert len(small) == 16 + 16 + 10 * 20 and flags == 1 | fm.FLAG_COMPACT | (3 << 8) and (c == lab).all()
    np.testing.assert_allclose(a, p, atol=1e-4)


@pytest.mark.parametrize("n", [0, 1, 2, 57, 1000])
def test_compact_layout_equals_its_reference_and_keeps_the_cloud(n):
    rng = np.random.default_rng(n)
    p = (rng.standard_normal((n, 3)) * [0.3, 0.25, 0.9] + [0.2, -0.1, 1.0]).astype(np.float32)  # a body's extent
    q = rng.standard_normal((n, 3)).astype(np.float32)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-9)
    lab = rng.integers(0, 3, n).astype(np.uint8)
    enc = bytes(fm.encode_compact(p, q, lab))
    assert enc == fm.encode_compact_reference(p, q, lab)  # bit for bit
    assert len(enc) == 16 + 10 * n
    P, Q, L = fm.decode_compact(enc, n)
    assert P.dtype == Q.dtype == np.float32 and P.shape == Q.shape == (n, 3) and (L == lab).all()
    if n:
        half = float((p.max(0) - p.min(0)).max()) / 2
        assert np.abs(P - p).max() <= half / 32767 * 0.51 + 1e-7  # half a step of the int16 grid
        np.testing.assert_allclose(np.linalg.norm(Q, axis=1), 1, atol=1e-5)
        assert np.degrees(np.arccos(np.clip((Q * q).sum(1), -1, 1))).max() < 0.5
    with pytest.raises(ValueError, match="compact points"):
        fm.decode_compact(enc + b"x", n)


def test_compact_layout_extremes():
    p = np.array([[0, 0, 0], [0, 0, 0]], np.float32)  # one point twice: no extent, no division by zero
    q = np.array([[1, 0, 0], [0, 0, -1.0000001]], np.float32)  # a normal a little over unit length
    P, Q, _ = fm.decode_compact(bytes(fm.encode_compact(p, q, np.zeros(2, np.uint8))), 2)
    np.testing.assert_allclose(P, p, atol=1e-8)
    np.testing.assert_allclose(Q, [[1, 0, 0], [0, 0, -1]], atol=1e-6)


def test_settings(tmp_path, monkeypatch):
    from service.settings import Settings, SettingsError, available_cpus

    monkeypatch.setenv("DRAPE_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("DRAPE_API_KEY", "s3cr3t-value")
    monkeypatch.setenv("DRAPE_LOG_LEVEL", "WARNING")
    s = Settings(_env_file=None)
    assert s.cors_origins == ["http://a.example", "http://b.example"] and s.log_level == "warning"
    assert s.api_key.get_secret_value() == "s3cr3t-value" and "s3cr3t" not in json.dumps(s.public())
    with pytest.raises(SettingsError, match="DRAPE_BUNDLE"):
        Settings(_env_file=None, bundle=tmp_path).check()
    (tmp_path / "manifest.json").write_text("{}")
    cpus = available_cpus()
    with pytest.raises(SettingsError, match="exceed the"):
        Settings(_env_file=None, bundle=tmp_path, threads=cpus + 1).check()
    with pytest.raises(SettingsError, match="DRAPE_MAX_IN_FLIGHT"):
        Settings(_env_file=None, bundle=tmp_path, lanes=min(2, cpus), max_in_flight=1, threads=1).check() \
            if cpus >= 2 else (_ for _ in ()).throw(SettingsError("DRAPE_MAX_IN_FLIGHT (1 CPU here)"))
    ok = Settings(_env_file=None, bundle=tmp_path).check()
    assert ok.intra_op_threads * ok.workers * ok.lanes <= cpus
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        Settings(_env_file=None, backend="gpu")


def test_backends():
    from service.backends import BackendUnavailable, auto_openvino, available, create_backend

    av = available()
    assert av["cpu"] is True
    b = create_backend("cpu", threads=1)
    assert b.describe()["name"] == "onnxruntime-cpu"
    for kind in ("cuda", "tensorrt", "openvino"):
        if not av[kind]:
            with pytest.raises(BackendUnavailable):
                create_backend(kind)
    with pytest.raises(BackendUnavailable, match="unknown backend"):
        create_backend("abacus")
    auto = create_backend("auto").describe()["name"]
    if av["cuda"]:
        assert auto == "onnxruntime-cuda"
    elif auto_openvino("fp32"):
        assert auto in ("openvino", "onnxruntime-openvino")
        assert create_backend("auto", precision="int8").describe()["name"] == "onnxruntime-cpu"
    else:
        assert auto == "onnxruntime-cpu"


def test_auto_openvino_opt_out(monkeypatch):
    from service.backends import auto_openvino

    monkeypatch.setenv("DRAPE_AUTO_OPENVINO", "0")
    assert not auto_openvino("fp32")
    monkeypatch.delenv("DRAPE_AUTO_OPENVINO")
    assert not auto_openvino("int8")


def test_server_timing_parses_what_the_service_writes():
    """``parse_server_timing`` reads back the header the routes write (``_server_timing``); the
    benches and scripts all read it through this one parser."""
    from service.formats import parse_server_timing
    from service.routers.clothe import _server_timing

    t = {"normalise": 0.45, "shape_decoder": 10.96, "total": 19.86}
    assert parse_server_timing(_server_timing(t)) == t
    assert parse_server_timing(None) == {} and parse_server_timing("") == {}
    assert parse_server_timing("total;dur=3.5, cache, merge;dur=0.25") == {"total": 3.5, "merge": 0.25}
