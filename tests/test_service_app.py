"""The service through its ASGI app (Starlette TestClient): every route, every format, bad input,
limits, auth, back-pressure, the WebSocket stream and the OIP facade.  Bundle: the exporter's
smoke bundle (tests/service_fixtures.py)."""

from __future__ import annotations

import io
import json
import threading

from pathlib import Path

import numpy as np
import pytest

from service import formats as fm
from tests.service_fixtures import bundle_dir, fake_bundle_dir, make_client  # noqa: F401

OCT = {"content-type": fm.OCTET}


@pytest.fixture(scope="module")
def client(bundle_dir):  # noqa: F811
    with make_client(bundle_dir) as c:
        yield c


@pytest.fixture(scope="module")
def bundle(bundle_dir):  # noqa: F811
    from service.bundle import Bundle

    return Bundle.load(bundle_dir)


@pytest.fixture(scope="module")
def example(client):
    name = client.get("/v1/examples").json()["examples"][0]
    return client.get(f"/v1/examples/{name}").json()


def _verts(example):
    return np.asarray(example["vertices"], np.float32)


def _error(r, status, *needles):
    assert r.status_code == status, (r.status_code, r.text[:300])
    d = r.json()
    assert set(d) >= {"error", "detail"}, d
    text = (d["error"] + " " + d["detail"]).lower()
    for n in needles:
        assert n.lower() in text, (n, d)
    return d


# ------------------------------------------------------------------------------------ info and ops
def test_probes_and_info(client, bundle):
    assert client.get("/healthz").json()["status"] == "alive"
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"
    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    g = client.get("/v1/garments").json()
    assert [x["name"] for x in g["garments"]] == bundle.garment_names and g["default"] == bundle.garment_names[0]
    for x in g["garments"]:
        assert sum(x["cut_map"].values()) == bundle.template.num_points
    t = client.get("/v1/template").json()
    assert (t["num_verts"], t["num_points"], t["up_axis"], t["units"]) == (
        bundle.template.num_verts, bundle.template.num_points, "+z", "m")
    m = client.get("/v1/model").json()
    from service.backends import auto_openvino

    if auto_openvino("fp32"):  # DRAPE_BACKEND=auto: OpenVINO when installed on x86
        assert m["backend"]["name"] == "openvino" and m["backend"]["providers"] == ["openvino:CPU"]
    else:
        assert m["backend"]["name"] == "onnxruntime-cpu" and m["backend"]["providers"] == ["CPUExecutionProvider"]
    assert m["name"] == bundle.name and m["ready"] is True and "api_key" not in m["settings"]
    # DRAPE_CONCURRENT's setting, and with auto on 2+ threads what the warm-up chose (service.state)
    assert m["concurrency"]["setting"] == m["settings"]["concurrent"]
    if "chosen" in m["concurrency"]:
        assert m["concurrency"]["chosen"] == ("concurrent" if m["engine"]["concurrent"] else "sequential")
    else:  # chosen after every warm-up of auto on 2+ threads
        assert not (m["settings"]["concurrent"] == "auto" and m["settings"]["intra_op_threads"] >= 2
                    and m["warmup_s"] is not None), m["concurrency"]
    assert set(m["engine"]["graphs"]) == set(bundle.graphs)
    from threadpoolctl import threadpool_info

    blas = [i for i in threadpool_info() if i["user_api"] == "blas"]  # DRAPE_NUMPY_THREADS, default 1
    assert blas and all(i["num_threads"] == 1 for i in blas) and m["settings"]["numpy_threads"] == 1


def test_template_ply(client, bundle):
    import trimesh

    r = client.get("/v1/template", headers={"accept": "model/ply"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("model/ply")
    mesh = trimesh.load(io.BytesIO(r.content), file_type="ply", process=False)
    np.testing.assert_allclose(mesh.vertices, bundle.template.verts, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, bundle.template.faces)
    assert client.get("/v1/template?format=ply").content == r.content


def test_examples(client, bundle):
    names = client.get("/v1/examples").json()["examples"]
    assert len(names) == len(bundle.examples["vertices"])
    v = np.asarray(client.get(f"/v1/examples/{names[0]}").json()["vertices"], np.float32)
    np.testing.assert_allclose(v, bundle.examples["vertices"][0])
    raw = client.get(f"/v1/examples/{names[0]}", headers={"accept": fm.OCTET}).content
    np.testing.assert_array_equal(np.frombuffer(raw, "<f4").reshape(-1, 3), bundle.examples["vertices"][0])
    npy = np.load(io.BytesIO(client.get(f"/v1/examples/{names[0]}?format=npy").content))
    np.testing.assert_array_equal(npy, bundle.examples["vertices"][0])
    _error(client.get("/v1/examples/nope"), 404, "unknown example", names[0])


def test_metrics_and_request_id(client, example):
    r = client.post("/v1/clothe", json=example, headers={"x-request-id": "abc-123"})
    assert r.status_code == 200 and r.headers["x-request-id"] == "abc-123"
    assert len(client.get("/healthz").headers["x-request-id"]) == 16
    text = client.get("/metrics").text
    for name in ("drape_http_requests_total", "drape_http_request_duration_seconds_bucket",
                 'drape_inference_duration_seconds_count{stage="shape_decoder"}', "drape_inflight_requests",
                 'drape_rejected_requests_total{reason="busy"}', "drape_ready 1.0"):
        assert name in text, name
    assert 'route="/v1/clothe",status="200"' in text
    computed = client.app.state.drape.engine.stable.computed
    assert f"drape_stable_subsets_computed_total {float(computed)}" in text


# ------------------------------------------------------------------------------------ clothe
def test_clothe_json(client, bundle, example):
    r = client.post("/v1/clothe", json=example)
    assert r.status_code == 200, r.text[:300]
    d = r.json()
    P, N = np.asarray(d["points"]), np.asarray(d["normals"])
    lab = np.asarray(d["labels"])
    assert P.shape == N.shape == (d["num_points"], 3) and lab.shape == (d["num_points"],)
    assert d["num_points"] == min(bundle.num_output_points, d["merged_points"])
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-4)
    assert set(np.unique(lab)) <= {0, 1, 2} and (lab == 2).any() and (lab == 0).any()
    assert d["selection"] == "stable" and d["garment"] == example["garment"]
    assert {"pose_encoder", "shape_decoder", "generator", "total"} <= set(d["timings_ms"])
    # the output sits on the body: every point within 30 cm of some input vertex
    from scipy.spatial import cKDTree

    assert cKDTree(_verts(example)).query(P)[0].max() < 0.3


def test_clothe_formats_agree(client, example):
    import trimesh

    q = f"?garment={example['garment']}"
    v = _verts(example)
    body = {k: example[k] for k in ("vertices", "garment")}  # the binary bodies carry no canonical pose
    ref = client.post("/v1/clothe", json=body).json()
    P, N, L = (np.asarray(ref[k]) for k in ("points", "normals", "labels"))
    # raw float32 in, raw out
    r = client.post("/v1/clothe" + q, content=v.tobytes(), headers={**OCT, "accept": fm.OCTET})
    assert r.status_code == 200 and r.headers["x-drape-layout"] == fm.LAYOUT
    n = int(r.headers["x-drape-points"])
    p, nn, lab = fm.decode_octet(r.content, n)
    np.testing.assert_allclose(p, P, atol=1e-6)
    np.testing.assert_array_equal(lab, L)
    # npy in, npy out
    buf = io.BytesIO()
    np.save(buf, v)
    r = client.post("/v1/clothe" + q, content=buf.getvalue(), headers={"content-type": fm.NPY, "accept": fm.NPY})
    a = np.load(io.BytesIO(r.content))
    assert a.shape == (n, 7) and a.dtype == np.float32
    np.testing.assert_allclose(a[:, :3], P, atol=1e-6)
    np.testing.assert_allclose(a[:, 3:6], N, atol=1e-6)
    np.testing.assert_array_equal(a[:, 6], L)
    # PLY (trimesh reads points, the Pcx header rules hold)
    r = client.post("/v1/clothe" + q, content=v.tobytes(), headers={**OCT, "accept": "model/ply"})
    assert r.headers["content-type"].startswith("model/ply")
    pc = trimesh.load(io.BytesIO(r.content), file_type="ply")
    np.testing.assert_allclose(np.asarray(pc.vertices), P, atol=1e-6)
    raw = pc.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(raw["label"], L)
    np.testing.assert_allclose(np.stack([raw["nx"], raw["ny"], raw["nz"]], 1), N, atol=1e-6)
    _check_pcx_header(r.content, n)
    # glb (a POINTS primitive)
    r = client.post("/v1/clothe" + q + "&format=glb", content=v.tobytes(), headers=OCT)
    assert r.headers["content-type"] == fm.GLB and r.content[:4] == b"glTF"
    scene = trimesh.load(io.BytesIO(r.content), file_type="glb")
    geom = list(scene.geometry.values())[0]
    assert isinstance(geom, trimesh.PointCloud)
    np.testing.assert_allclose(np.asarray(geom.vertices), P, atol=1e-6)
    head = json.loads(r.content[20:20 + int.from_bytes(r.content[12:16], "little")])
    assert head["meshes"][0]["primitives"][0]["mode"] == 0
    assert head["accessors"][0]["min"] == pytest.approx(P.min(0).tolist(), abs=1e-6)


def _check_pcx_header(content: bytes, n: int) -> None:
    """What keijiro/Pcx's PlyImporter accepts: 'ply', the exact binary_little_endian line, LF ends,
    property types it knows, and the vertex count."""
    head = content[:content.index(b"end_header\n") + len(b"end_header\n")].decode("ascii")
    lines = head.split("\n")
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0" and "\r" not in head
    props = [ln.split() for ln in lines if ln.startswith("property")]
    assert all(p[1] in ("float", "uchar") for p in props)
    assert [p[2] for p in props[:3]] == ["x", "y", "z"]
    assert f"element vertex {n}" in lines
    stride = sum(4 if p[1] == "float" else 1 for p in props)
    assert len(content) - len(head) == stride * n


def test_num_points_and_selection(client, example):
    d = client.post("/v1/clothe", json={**example, "num_points": None}).json()
    assert d["num_points"] == d["merged_points"]
    for sel in ("stable", "fps"):
        d = client.post("/v1/clothe", json={**example, "num_points": 100, "selection": sel}).json()
        assert d["num_points"] == 100 and d["selection"] == sel
    r = client.post(f"/v1/clothe?num_points=all&garment={example['garment']}", content=_verts(example).tobytes(),
                    headers=OCT)
    assert r.json()["num_points"] == r.json()["merged_points"]


def test_stable_selection_is_reused(client, example):
    """Stable: the same subset for every pose of one garment and body (labels identical, points move)."""
    v = _verts(example)
    a = client.post("/v1/clothe", json={**example, "num_points": 200}).json()
    moved = example | {"vertices": (v + np.array([0, 0, 0.01], np.float32) * (v[:, 2:] > 0)).tolist()}
    b = client.post("/v1/clothe", json={**moved, "num_points": 200}).json()
    assert a["labels"] == b["labels"]
    assert not np.allclose(a["points"], b["points"])


def test_garment_mix_and_code(client, bundle, example):
    v = _verts(example).tolist()
    names = bundle.garment_names
    one = client.post("/v1/clothe", json={"vertices": v, "garment": names[0], "num_points": None}).json()
    mix1 = client.post("/v1/clothe", json={"vertices": v, "garment": {"mix": {names[0]: 3.0}}, "num_points": None}).json()
    assert mix1["points"] == one["points"] and mix1["garment"] == names[0]
    if len(names) > 1:
        both = client.post("/v1/clothe", json={"vertices": v, "num_points": None,
                                               "garment": {"mix": {names[0]: 1, names[1]: 1}}}).json()
        cut = np.maximum(bundle.cut_maps[0], bundle.cut_maps[1])
        assert np.bincount(both["labels"], minlength=3)[:2].sum() == (cut != 2).sum()
        assert both["garment"].startswith("mix(")
    # a raw code equal to a garment's (with its local code and cut map) gives that garment's result
    code = {"code": bundle.code_global[0].tolist(), "local_code": bundle.code_local[0].tolist(), "cut_map": names[0]}
    raw = client.post("/v1/clothe", json={"vertices": v, "garment": code, "num_points": None}).json()
    np.testing.assert_allclose(raw["points"], one["points"], atol=1e-6)
    # default local code (zeros) and nearest garment's cut map
    raw = client.post("/v1/clothe", json={"vertices": v, "garment": {"code": bundle.code_global[0].tolist()},
                                          "num_points": None}).json()
    assert raw["merged_points"] == one["merged_points"] and raw["garment"].startswith("code:")


def test_batch_is_the_frames(client, bundle, example):
    v = _verts(example)
    v2 = v + np.float32([0.3, -0.2, 0.05])
    frames = [{"vertices": v.tolist()}, {"vertices": v2.tolist(), "garment": bundle.garment_names[-1]}]
    r = client.post("/v1/clothe/batch", json={"frames": frames, "num_points": 150})
    assert r.status_code == 200, r.text[:300]
    out = r.json()["frames"]
    assert [len(f["points"]) for f in out] == [150, 150]
    for f, o in zip(frames, out):
        single = client.post("/v1/clothe", json={**f, "num_points": 150}).json()
        np.testing.assert_allclose(o["points"], single["points"], atol=2e-5)
        assert o["labels"] == single["labels"]
    # binary batch: B x V x 3 in, frames back to back out
    r = client.post("/v1/clothe/batch?num_points=150", content=np.stack([v, v2]).tobytes(),
                    headers={**OCT, "accept": fm.OCTET})
    assert r.headers["x-drape-points"] == "150,150" and r.headers["x-drape-frames"] == "2"
    p0 = fm.decode_octet(r.content[:25 * 150], 150)[0]
    np.testing.assert_allclose(p0, out[0]["points"], atol=2e-5)
    a = np.load(io.BytesIO(client.post("/v1/clothe/batch?num_points=150&format=npy", content=np.stack([v, v2]).tobytes(),
                                       headers=OCT).content))
    assert a.shape == (2, 150, 7)
    _error(client.post("/v1/clothe/batch", json={"frames": []}), 422, "1..8 frames")
    _error(client.post("/v1/clothe/batch", json={"frames": [{"vertices": v[:5].tolist()}]}), 422, "frames[0]",
           f"({len(v)}, 3)")
    _error(client.post("/v1/clothe/batch?format=ply", content=v.tobytes(), headers=OCT), 422, "format must be")


# ------------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def bad_requests(example, bundle):
    V = bundle.template.num_verts
    v = _verts(example)
    nan = v.copy()
    nan[3, 1] = np.nan
    big = {"vertices": v.tolist()}
    return [
        ({"json": {"vertices": v[:100].tolist()}}, 422, [f"vertices must be ({V}, 3) float32, got (100, 3)"]),
        ({"content": nan.tobytes(), "headers": OCT}, 422, ["finite", "row 3"]),
        ({"content": json.dumps({"vertices": nan.tolist()}), "headers": {"content-type": fm.JSON}}, 422,
         ["not valid json"]),
        ({"content": json.dumps({"vertices": v.tolist()}).replace("]", ", 1e999]", 1),
          "headers": {"content-type": fm.JSON}}, 422, ["infinity"]),
        ({"content": json.dumps({"vertices": [[0, 0]] * V}), "headers": {"content-type": fm.JSON}}, 422, ["(", "3)"]),
        ({"json": {"vertices": [[0, 0, "x"]] * V}}, 422, ["numbers"]),
        ({"json": {"vertices": [[0, 0, 0], [1, 2]]}}, 422, ["ragged"]),
        ({"json": {**big, "garment": "nope"}}, 422, ["unknown garment", bundle.garment_names[0]]),
        ({"json": {**big, "garment": {"mix": {bundle.garment_names[0]: -1}}}}, 422, ["bad mix weights", ">= 0"]),
        ({"json": {**big, "garment": {"mix": {bundle.garment_names[0]: 0}}}}, 422, ["sum to more than 0"]),
        ({"json": {**big, "garment": {"mix": {}}}}, 422, ["non-empty"]),
        ({"json": {**big, "garment": {"mix": {"nope": 1}}}}, 422, ["unknown garment"]),
        ({"json": {**big, "garment": {"code": [0.0, 1.0]}}}, 422, ["garment code must be"]),
        ({"json": {**big, "garment": {"colour": 1}}}, 422, ["'mix' or 'code'"]),
        ({"json": {**big, "garment": 7}}, 422, ["garment must be"]),
        ({"json": {**big, "num_points": 0}}, 422, ["num_points", "1.."]),
        ({"json": {**big, "num_points": 10 ** 9}}, 422, ["num_points out of range"]),
        ({"json": {**big, "num_points": "many"}}, 422, ["num_points"]),
        ({"json": {**big, "selection": "random"}}, 422, ["selection must be one of stable, fps"]),
        ({"json": {**big, "colour": "red"}}, 422, ["unknown fields", "colour"]),
        ({"json": {}}, 422, ["exactly one of 'vertices'"]),
        ({"json": [1, 2]}, 422, ["json object"]),
        ({"content": b"{not json", "headers": {"content-type": fm.JSON}}, 422, ["not valid json"]),
        ({"content": b"", "headers": {"content-type": fm.JSON}}, 422, ["empty body"]),
        ({"json": {**big, "vtransf": np.ones((V, 3, 3)).tolist()}}, 422, ["rotation matrices"]),
        ({"json": {**big, "vtransf": np.ones((V, 3)).tolist()}}, 422, [f"vtransf must be ({V}, 3, 3)"]),
        ({"json": {**big, "canonical_vertices": v[:-1].tolist()}}, 422, ["canonical_vertices must be"]),
        ({"json": {"pose": {"rotations": {}}}}, 422, ["cannot pose"]),
        ({"json": {**big, "vertices": (v * 1e6).tolist()}}, 422, ["metres within"]),
        ({"content": v.tobytes()[:-4], "headers": OCT}, 422, [f"= {12 * V} bytes, got {12 * V - 4} bytes"]),
        ({"content": v.astype(np.float64).tobytes(), "headers": OCT}, 422, [f"{24 * V} bytes"]),
        ({"content": _npy(v.astype(np.float64)), "headers": {"content-type": fm.NPY}}, 422, ["dtype float64"]),
        ({"content": _npy(v[:10]), "headers": {"content-type": fm.NPY}}, 422, ["got (10, 3)"]),
        ({"content": b"\x93NUMPY garbage", "headers": {"content-type": fm.NPY}}, 422, ["could not read"]),
        ({"content": _npy(np.array([{"a": 1}], dtype=object)), "headers": {"content-type": fm.NPY}}, 422,
         ["could not read"]),
        ({"content": b"1,2,3", "headers": {"content-type": "text/csv"}}, 415, ["application/octet-stream", "text/csv"]),
        ({"json": big, "headers": {"accept": "image/png"}}, 406, ["model/ply"]),
        ({"json": big, "params": {"format": "xml"}}, 422, ["format must be"]),
        ({"json": big, "params": {"garment": "skirt"}}, 422, ["in the body, not the query"]),
        ({"content": v.tobytes(), "headers": OCT, "params": {"num_points": "x"}}, 422, ["num_points"]),
        ({"content": v.tobytes(), "headers": OCT, "params": {"colour": "red"}}, 422, ["unknown query parameters"]),
        ({"content": v.tobytes(), "headers": OCT, "params": {"garment": '{"mix": 3}'}}, 422, ["mix"]),
        ({"content": v.tobytes(), "headers": OCT, "params": {"garment": '{"mix": '}}, 422, ["not valid json"]),
    ]


def _npy(a):
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=True)
    return buf.getvalue()


def test_bad_requests_are_4xx_with_reasons(client, bad_requests):
    for kwargs, status, needles in bad_requests:
        r = client.post("/v1/clothe", **kwargs)
        _error(r, status, *needles)
    # and the service still works
    assert client.get("/readyz").status_code == 200


def test_unknown_routes_and_methods(client):
    _error(client.get("/v1/nope"), 404, "no route")
    _error(client.get("/v1/clothe"), 405, "not allowed")


def test_body_limit_413(bundle_dir):  # noqa: F811
    with make_client(bundle_dir, max_body_bytes=4096) as c:
        _error(c.post("/v1/clothe", content=b"x" * 5000, headers=OCT), 413, "limited to 4096 bytes")

        def chunks():  # no Content-Length: counted while streaming
            for _ in range(10):
                yield b"y" * 1000

        _error(c.post("/v1/clothe", content=chunks(), headers=OCT), 413, "limited to 4096")
        assert 'drape_rejected_requests_total{reason="too_large"} 2.0' in c.get("/metrics").text


def test_bearer_auth(bundle_dir, example):  # noqa: F811
    with make_client(bundle_dir, api_key="s3cret") as c:
        _error(c.get("/v1/garments"), 401, "bearer")
        _error(c.get("/v1/garments", headers={"authorization": "Bearer wrong"}), 401)
        assert c.get("/v1/garments", headers={"authorization": "Bearer s3cret"}).status_code == 200
        assert c.post("/v1/clothe", json=example, headers={"authorization": "bearer s3cret"}).status_code == 200
        for public in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"):
            assert c.get(public).status_code == 200, public
        for private in ("/metrics", "/openapi.json", "/v2"):  # only the probes are public (issue 14)
            assert c.get(private).status_code == 401, private
        from starlette.websockets import WebSocketDisconnect

        with pytest.raises(WebSocketDisconnect):
            with c.websocket_connect("/v1/stream") as ws:
                ws.receive_text()
        with c.websocket_connect("/v1/stream?token=s3cret") as ws:
            assert json.loads(ws.receive_text())["type"] == "config"


def test_busy_is_503_at_once(bundle_dir, example):  # noqa: F811
    """With every admission slot taken, the next request is refused immediately with Retry-After."""
    with make_client(bundle_dir, max_in_flight=1, lanes=1, retry_after_s=3) as c:
        eng = c.app.state.drape.engine
        entered, release = threading.Event(), threading.Event()
        real = eng.run

        def slow(frames):
            entered.set()
            release.wait(10)
            return real(frames)

        eng.run = slow
        results = {}
        t = threading.Thread(target=lambda: results.setdefault("first", c.post("/v1/clothe", json=example)))
        t.start()
        assert entered.wait(10)
        import time

        t0 = time.perf_counter()
        r = c.post("/v1/clothe", json=example)
        assert time.perf_counter() - t0 < 2.0
        d = _error(r, 503, "busy", "DRAPE_MAX_IN_FLIGHT=1")
        assert r.headers["retry-after"] == "3" and d
        release.set()
        t.join(10)
        eng.run = real
        assert results["first"].status_code == 200
        assert c.post("/v1/clothe", json=example).status_code == 200
        assert 'drape_rejected_requests_total{reason="busy"} 1.0' in c.get("/metrics").text


# ------------------------------------------------------------------------------------ WebSocket
def test_stream(client, example, bundle):
    v = _verts(example)
    g = example["garment"]
    http = client.post("/v1/clothe", json={"vertices": v.tolist(), "garment": g, "num_points": 120}).json()
    with client.websocket_connect(f"/v1/stream?garment={g}&num_points=120") as ws:
        cfg = json.loads(ws.receive_text())
        assert cfg["type"] == "config" and cfg["selection"] == "stable" and cfg["num_points"] == 120
        ws.send_bytes(fm.ws_encode_request(7, v))
        fid, p, n, lab, flags = fm.ws_decode_response(ws.receive_bytes())
        assert fid == 7 and flags == 1 and p.shape == (120, 3)
        np.testing.assert_allclose(p, http["points"], atol=1e-6)
        np.testing.assert_array_equal(lab, http["labels"])
        # a bad frame is answered with an error message; the connection stays usable
        ws.send_bytes(fm.ws_encode_request(8, v[:10]))
        err = json.loads(ws.receive_text())
        assert err["type"] == "error" and err["frame_id"] == 8 and f"must be {len(v)}" in err["detail"]
        ws.send_bytes(b"xx")
        assert "16-byte header" in json.loads(ws.receive_text())["detail"]
        ws.send_text("not json")
        assert json.loads(ws.receive_text())["type"] == "error"
        ws.send_text(json.dumps({"type": "config", "garment": "nope"}))
        assert "unknown garment" in json.loads(ws.receive_text())["error"]
        ws.send_text(json.dumps({"type": "config", "num_points": 50, "smoothing": 0.5}))
        assert json.loads(ws.receive_text())["smoothing"] == 0.5
        ws.send_bytes(fm.ws_encode_request(9, v))
        fid, p9, _, lab9, _ = fm.ws_decode_response(ws.receive_bytes())
        moved = v + np.float32([0.05, 0, 0])
        ws.send_bytes(fm.ws_encode_request(10, moved))
        fid, p10, _, lab10, _ = fm.ws_decode_response(ws.receive_bytes())
        assert fid == 10 and len(p10) == 50
        gen = lab10 == 2
        # generated points are smoothed half way towards the previous frame; body points are not
        raw = client.post("/v1/clothe", json={"vertices": moved.tolist(), "garment": g, "num_points": 50}).json()
        raw_p = np.asarray(raw["points"])
        np.testing.assert_allclose(p10[~gen], raw_p[~gen], atol=1e-5)
        np.testing.assert_allclose(p10[gen], 0.5 * p9[gen] + 0.5 * raw_p[gen], atol=1e-5)


def test_stream_bad_config_closes_with_message(client):
    with client.websocket_connect("/v1/stream?garment=nope") as ws:
        msg = json.loads(ws.receive_text())
        assert msg["type"] == "error" and "unknown garment" in msg["error"]


# ------------------------------------------------------------------------------------ OIP
def test_oip_json_and_binary(client, example, bundle):
    v = _verts(example)
    V = len(v)
    meta = client.get("/v2/models/drape").json()
    assert meta["inputs"][0] == {"name": "vertices", "datatype": "FP32", "shape": [-1, V, 3]}
    assert client.get("/v2").json()["extensions"] == ["binary_tensor_data"]
    assert client.get("/v2/models/drape/ready").json() == {"name": "drape", "ready": True}
    http = client.post("/v1/clothe", json={"vertices": v.tolist(), "garment": example["garment"],
                                           "num_points": 64}).json()
    req = {"id": "r1", "parameters": {"garment": example["garment"], "num_points": 64},
           "inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP32", "data": v.ravel().tolist()}]}
    d = client.post("/v2/models/drape/infer", json=req).json()
    assert d["model_name"] == "drape" and d["id"] == "r1"
    out = {o["name"]: o for o in d["outputs"]}
    assert out["points"]["shape"] == [1, 64, 3] and out["labels"]["datatype"] == "UINT8"
    np.testing.assert_allclose(np.reshape(out["points"]["data"], (64, 3)), http["points"], atol=1e-6)
    # binary tensor extension, both ways
    head = json.dumps({"parameters": {"garment": example["garment"], "num_points": 64, "binary_data_output": True},
                       "inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP32",
                                   "parameters": {"binary_data_size": 12 * V}}],
                       "outputs": [{"name": "points"}, {"name": "labels", "parameters": {"binary_data": True}}]}).encode()
    r = client.post("/v2/models/drape/versions/1/infer", content=head + v.tobytes(),
                    headers={"content-type": fm.OCTET, "inference-header-content-length": str(len(head))})
    assert r.status_code == 200, r.text[:300]
    hl = int(r.headers["inference-header-content-length"])
    rh = json.loads(r.content[:hl])
    sizes = [o["parameters"]["binary_data_size"] for o in rh["outputs"]]
    assert sizes == [64 * 12, 64]
    pts = np.frombuffer(r.content[hl:hl + sizes[0]], "<f4").reshape(64, 3)
    np.testing.assert_allclose(pts, http["points"], atol=1e-6)
    np.testing.assert_array_equal(np.frombuffer(r.content[hl + sizes[0]:], "u1"), http["labels"])
    # BYTES garment input per frame, batch of 2
    two = {"parameters": {"num_points": 64}, "inputs": [
        {"name": "vertices", "shape": [2, V, 3], "datatype": "FP32", "data": np.stack([v, v]).ravel().tolist()},
        {"name": "garment", "shape": [2], "datatype": "BYTES", "data": [example["garment"], bundle.garment_names[0]]}]}
    d = client.post("/v2/models/drape/infer", json=two).json()
    assert d["outputs"][0]["shape"] == [2, 64, 3]


def test_oip_errors(client, example):
    v = _verts(example)
    V = len(v)
    url = "/v2/models/drape/infer"
    _error(client.post("/v2/models/other/infer", json={"inputs": []}), 404, "unknown model")
    _error(client.post("/v2/models/drape/versions/9/infer", json={"inputs": []}), 404, "version")
    _error(client.post(url, json={"inputs": []}), 422, "non-empty 'inputs'")
    _error(client.post(url, json={"inputs": [{"name": "vertices", "shape": [1, 5, 3], "datatype": "FP32",
                                              "data": [0.0] * 15}]}), 422, f"[B, {V}, 3]")
    _error(client.post(url, json={"inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP32",
                                              "data": [0.0] * 5}]}), 422, "elements")
    _error(client.post(url, json={"inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP64",
                                              "data": v.ravel().tolist()}]}), 422, "must be FP32")
    _error(client.post(url, json={"inputs": [{"name": "x", "shape": [1], "datatype": "FP32", "data": [1]}]}), 422,
           "unknown inputs")
    head = json.dumps({"inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP32",
                                   "parameters": {"binary_data_size": 12 * V}}]}).encode()
    _error(client.post(url, content=head + v.tobytes()[:100], headers={
        "content-type": fm.OCTET, "inference-header-content-length": str(len(head))}), 422, "bytes")
    _error(client.post(url, content=head + v.tobytes(), headers={"content-type": fm.OCTET}), 422, "not valid json")
    _error(client.post(url, content=head + v.tobytes(), headers={
        "content-type": fm.OCTET, "inference-header-content-length": "abc"}), 422, "integer")
    _error(client.post(url, json={"inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP32",
                                              "data": v.ravel().tolist()}], "parameters": {"num_points": 0}}), 422,
           "num_points")
    _error(client.post(url, content=b"a,b", headers={"content-type": "text/csv"}), 415)


# ------------------------------------------------------------------------------------ three garments
def test_fake_bundle_three_garments(fake_bundle_dir):  # noqa: F811
    """The hand-written bundle: a three-garment mix and per-frame garments in one batch."""
    with make_client(fake_bundle_dir) as c:
        ex = c.get("/v1/examples/stride").json()
        r = c.post("/v1/clothe", json={**ex, "garment": {"mix": {"skirt": 1, "dress": 1, "short-skirt": 2}},
                                       "num_points": None})
        assert r.status_code == 200
        from service.bundle import Bundle

        b = Bundle.load(fake_bundle_dir)
        cut = b.cut_maps.max(0)
        labels = np.asarray(r.json()["labels"])
        assert (labels < 2).sum() == (cut != 2).sum()
        assert (labels == 2).sum() == max(g.num_generated for g in b.garments)
        frames = [{**ex, "garment": g} for g in b.garment_names]
        out = c.post("/v1/clothe/batch", json={"frames": frames, "num_points": None}).json()["frames"]
        assert [f["garment"] for f in out] == b.garment_names
        assert [f["merged_points"] for f in out] == [
            c.get("/v1/garments").json()["garments"][i]["merged_points"] for i in range(3)]


# ------------------------------------------------------------------------------------ pose input (Anny)
def test_pose_input_on_the_anny_template(anny_template, tmp_path_factory):
    """A bundle on the Anny template accepts `pose` (rig rotations + root translation) instead of vertices."""
    from service.posing import Rig
    from tests.service_fixtures import make_fake_bundle

    b = make_fake_bundle(tmp_path_factory.mktemp("anny") / "bundle", template=anny_template)
    pose = {"rotations": {"upperleg01.L": [-0.6, 0.0, 0.0], "lowerleg01.L": [0.8, 0, 0], "root": [0, 0, 1.0]},
            "translation": [1.0, 2.0, 0.9]}
    verts, vt = Rig(anny_template).pose(pose)
    with make_client(b) as c:
        t = c.get("/v1/template").json()
        assert t["pose_input"] is True and "upperleg01.L" in t["bones"] and t["num_verts"] == 13718
        by_pose = c.post("/v1/clothe", json={"pose": pose, "num_points": 500})
        assert by_pose.status_code == 200, by_pose.text[:300]
        by_verts = c.post("/v1/clothe", json={"vertices": verts.tolist(), "vtransf": vt.tolist(), "num_points": 500})
        np.testing.assert_allclose(by_pose.json()["points"], by_verts.json()["points"], atol=1e-5)
        _error(c.post("/v1/clothe", json={"pose": {"rotations": {"knee": [0, 0, 0]}}}), 422, "unknown bone")
        _error(c.post("/v1/clothe", json={"pose": pose, "vertices": verts.tolist()}), 422, "exactly one of")


def test_int8_variant_serves(bundle_dir, example, bundle):  # noqa: F811
    if "int8" not in bundle.variants:
        pytest.skip("bundle without an int8 variant")
    with make_client(bundle_dir, precision="int8") as c:
        m = c.get("/v1/model").json()
        assert m["engine"]["graph_set"] == "int8" and m["backend"]["precision"] == "int8"
        files = {g: v["file"] for g, v in m["engine"]["graphs"].items()}
        assert all(files[g].startswith("int8/") for g in bundle.variants["int8"])
        r = c.post("/v1/clothe", json={**example, "num_points": None})
        assert r.status_code == 200


def test_parallel_lanes_give_the_same_answers(bundle_dir, example):  # noqa: F811
    """Two lanes run inferences at once on the shared sessions; results equal the serial ones."""
    from concurrent.futures import ThreadPoolExecutor

    with make_client(bundle_dir, lanes=2, threads=1, max_in_flight=8) as c:
        bodies = [{**example, "vertices": (_verts(example) + np.float32([0.1 * i, 0, 0])).tolist(), "num_points": 100}
                  for i in range(6)]
        serial = [c.post("/v1/clothe", json=b).json()["points"] for b in bodies]
        with ThreadPoolExecutor(6) as ex:
            parallel = list(ex.map(lambda b: c.post("/v1/clothe", json=b), bodies))
        assert all(r.status_code == 200 for r in parallel)
        for s, p in zip(serial, parallel):
            np.testing.assert_allclose(p.json()["points"], s, atol=1e-6)


JUNK_KEYS = ["vertices", "garment", "num_points", "selection", "pose", "mix", "code", "frames", "inputs", "name",
             "shape", "datatype", "data", "parameters", "outputs", "rotations"]


def _junk(rng, depth=0):
    kinds = [lambda: None, lambda: True, lambda: int(rng.integers(-5, 10 ** 6)),
             lambda: float(rng.normal() * 10.0 ** int(rng.integers(0, 40))), lambda: "skirt",
             lambda: "x" * int(rng.integers(0, 5)), lambda: [[0.1, 0.2, 0.3]] * int(rng.integers(0, 3))]
    if depth < 3:
        kinds += [lambda: [_junk(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))],
                  lambda: {str(k): _junk(rng, depth + 1) for k in rng.choice(JUNK_KEYS, int(rng.integers(0, 4)),
                                                                             replace=False)}]
    return kinds[int(rng.integers(0, len(kinds)))]()


def test_random_junk_is_never_a_5xx(client, example):
    """Mutated and random bodies on every POST route and WebSocket config: always a 4xx JSON error."""
    rng = np.random.default_rng(0)
    keys = ["vertices", "garment", "num_points", "selection", "pose", "canonical_vertices", "vtransf"]
    valid_oip = {"inputs": [{"name": "vertices", "shape": [1, 2, 3], "datatype": "FP32", "data": [0.0] * 6}],
                 "parameters": {"num_points": 5}, "outputs": [{"name": "points"}]}
    for i in range(120):
        body = _junk(rng)
        if i % 3 == 0:
            body = {**{k: example[k] for k in ("garment",)}, rng.choice(keys): _junk(rng)}
        if i % 5 == 0:
            body = {**valid_oip, rng.choice(["inputs", "parameters", "outputs", "id"]): _junk(rng)}
        for url in ("/v1/clothe", "/v1/clothe/batch", "/v2/models/drape/infer"):
            r = client.post(url, content=json.dumps(body), headers={"content-type": fm.JSON})
            assert 400 <= r.status_code < 500, (url, body, r.status_code, r.text[:200])
            assert set(r.json()) >= {"error", "detail"}
        r = client.post("/v1/clothe", content=rng.bytes(int(rng.integers(0, 300))), headers=OCT,
                        params={"garment": str(_junk(rng))[:50]})
        assert 400 <= r.status_code < 500
    with client.websocket_connect("/v1/stream") as ws:
        ws.receive_text()
        for _ in range(30):
            ws.send_text(json.dumps({"type": "config", **({} if not isinstance(j := _junk(rng), dict) else j)}))
            msg = json.loads(ws.receive_text())
            assert msg["type"] in ("config", "error")
        ws.send_text(json.dumps({"type": "config", "garment": None, "num_points": 20, "selection": "stable",
                                 "smoothing": 0}))
        assert json.loads(ws.receive_text())["type"] == "config"
        ws.send_bytes(fm.ws_encode_request(1, _verts(example)))
        assert fm.ws_decode_response(ws.receive_bytes())[0] == 1
    with client.websocket_connect("/v1/stream?smoothing=abc") as ws:
        assert "smoothing" in json.loads(ws.receive_text())["detail"]


def test_openvino_backend(bundle_dir, example):  # noqa: F811
    """DRAPE_BACKEND=openvino runs the same graphs (fp32: same points as ONNX Runtime; bf16 close)."""
    pytest.importorskip("openvino")
    body = {**example, "num_points": None}
    with make_client(bundle_dir, backend="cpu") as c:  # ONNX Runtime (auto may pick OpenVINO)
        ref = np.asarray(c.post("/v1/clothe", json=body).json()["points"])
    for precision, tol in (("fp32", 1e-5), ("bf16", 2e-2)):
        with make_client(bundle_dir, backend="openvino", precision=precision) as c:
            m = c.get("/v1/model").json()
            assert m["backend"]["name"] == "openvino" and m["backend"]["precision"] == precision
            per_graph = m["backend"]["graph_inference_precision"]
            if m["backend"]["inference_precision"] == "bf16":  # the generator keeps f32 (backends.py)
                # its norms stay f32; only wide per-patch MLP MatMuls may run bf16 (graph_rewrite.bf16_matmuls)
                assert per_graph.get("generator", "f32").startswith("f32") and per_graph["shape_decoder"] == "bf16"
            else:
                assert set(per_graph.values()) == {"f32"}
            pts = np.asarray(c.post("/v1/clothe", json=body).json()["points"])
            assert np.abs(pts - ref).max() < tol
            two = c.post("/v1/clothe/batch", json={"frames": [body, body]}).json()["frames"]  # another batch shape
            np.testing.assert_allclose(two[1]["points"], pts, atol=tol)


def test_default_precision_is_auto_and_resolves_per_backend(bundle_dir, monkeypatch):  # noqa: F811
    """DRAPE_PRECISION defaults to auto: bf16 on the OpenVINO runtime where the CPU has bf16, fp32 on
    every other backend or CPU; /v1/model reports the resolved one, the settings the asked one."""
    from service import backends
    from service.settings import Settings

    assert Settings(_env_file=None).precision == "auto"
    for kind in ("cpu", "cuda", "tensorrt"):
        assert backends.resolve_precision("auto", kind) == "fp32"
    for p in ("fp32", "int8", "bf16"):
        assert backends.resolve_precision(p, "openvino") == p
    monkeypatch.setattr(backends, "cpu_has_bf16", lambda: False)
    assert backends.resolve_precision("auto", "openvino") == "fp32"
    monkeypatch.undo()
    with make_client(bundle_dir, backend="cpu", precision="auto") as c:
        m = c.get("/v1/model").json()
        assert m["settings"]["precision"] == "auto" and m["backend"]["precision"] == "fp32"
        assert m["engine"]["precision"] == "fp32"
    if backends.openvino_installed() and backends.cpu_has_bf16():
        with make_client(bundle_dir, backend="openvino", precision="auto") as c:
            m = c.get("/v1/model").json()
            assert m["backend"]["precision"] == "bf16" and m["backend"]["inference_precision"] == "bf16"
            assert m["engine"]["precision"] == "bf16"
            assert c.post("/v1/clothe", json={"vertices": c.get("/v1/examples/" + c.get("/v1/examples").json()[
                "examples"][0]).json()["vertices"]}).status_code == 200


def test_fixed_points_surface_equals_the_decoded_points_with_the_body_normals():
    """DRAPE_FIXED_POINTS=surface (the default) against decoder on the default bundle: the same
    points to the bit (the decoder's offset is zero on the head, hands and feet, so its row there is
    the posed point), the same labels and order, the decoded rows' normals unchanged, and on the fixed
    parts the posed body's face normals; the decoder is asked for fewer rows."""
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame
    from drape.template import UNCLOTHED_PARTS

    root = Path(__file__).resolve().parents[1] / "models" / "bundles" / "default"
    if not (root / "manifest.json").exists():
        pytest.skip("models/bundles/default is not there")
    b = Bundle.load(root)
    ex = np.load(root / "examples.npz")
    rows: dict = {}
    eng = {m: Engine(b, create_backend("cpu", 1), "fp32", fixed_points=m) for m in ("surface", "decoder")}
    for m, e in eng.items():
        run = e.sessions["shape_decoder"].run
        e.sessions["shape_decoder"].run = lambda f, run=run, m=m: rows.setdefault(m, len(f["point_idx"])) and run(f)
    with pytest.raises(ValueError, match="fixed_points"):
        Engine(b, create_backend("cpu", 1), "fp32", fixed_points="nope")
    fixed_all = b.template.part_mask(UNCLOTHED_PARTS, points=True)
    for gi in (0, 3):
        outs = {}
        for m, e in eng.items():
            rows.pop(m, None)
            f = e.validate_frame(PreparedFrame(ex["vertices"][gi].astype(np.float32), e.garment(gi), num_points=None))
            outs[m] = e.run([f])[0]
        s, d = outs["surface"], outs["decoder"]
        np.testing.assert_array_equal(s.points, d.points)
        np.testing.assert_array_equal(s.labels, d.labels)
        served = eng["surface"].served(eng["surface"].validate_frame(PreparedFrame(
            ex["vertices"][gi].astype(np.float32), eng["surface"].garment(gi), num_points=None)))
        body = len(served.body_idx)
        fixed = fixed_all[served.body_idx]
        assert fixed.any() and rows["surface"] == int((~fixed).sum()) < rows["decoder"] == body
        np.testing.assert_array_equal(s.normals[:body][~fixed], d.normals[:body][~fixed])
        np.testing.assert_array_equal(s.normals[body:], d.normals[body:])
        np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
        assert "surface" in s.timings_ms and "surface" not in d.timings_ms


def test_static_shape_backend_pads_rows_and_bounds_its_compiled_shapes():
    """On OpenVINO (a compile per input shape) the decoder's row count is padded to a few sizes
    (row_bucket: at most 1/8 more rows) and each graph keeps at most max_shapes compiled shapes; the
    answers for many point counts equal ONNX Runtime's."""
    pytest.importorskip("openvino")
    from service.backends import OpenVinoBackend, create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame, row_bucket

    for n in (1, 7, 8, 9, 17, 37, 100, 1000, 7561, 15123, 47911):
        m = row_bucket(n)
        assert n <= m <= n + max(1, n // 8) and row_bucket(m) == m
    assert len({row_bucket(n) for n in range(4097, 8193)}) == 8  # one octave: 8 sizes
    root = Path(__file__).resolve().parents[1] / "models" / "bundles" / "default"
    if not (root / "manifest.json").exists():
        pytest.skip("models/bundles/default is not there")
    b = Bundle.load(root)
    ov = OpenVinoBackend(1, "fp32")
    ov.max_shapes = 2
    e_ov = Engine(b, ov, "fp32")
    e_ort = Engine(b, create_backend("cpu", 1), "fp32")
    v = np.load(root / "examples.npz")["vertices"][0].astype(np.float32)
    seen: list = []
    run = e_ov.sessions["shape_decoder"].run
    e_ov.sessions["shape_decoder"].run = lambda f: (seen.append(dict(f)), run(f))[1]
    e_ov.run([e_ov.validate_frame(PreparedFrame(v, e_ov.garment(0), num_points=-1))])
    feeds = {k: x for k, x in seen[0].items() if k != "point_idx"}  # one frame's real decoder inputs
    e_ov.sessions["shape_decoder"].run = run
    rng = np.random.default_rng(0)
    for n in (7561, 7000, 37, 15123, 7561, 3):  # more decoder shapes than the cache keeps
        idx = np.sort(rng.choice(b.template.num_points, n, replace=False)).astype(np.int64)
        a, c = (e._decode_graph(feeds, idx, {}) for e in (e_ov, e_ort))
        assert a["points"].shape == c["points"].shape == (1, n, 3)
        np.testing.assert_allclose(a["points"], c["points"], atol=1e-5)
        np.testing.assert_allclose(a["normals"], c["normals"], atol=1e-4)
    # and whole answers still come for many point counts (their stable subsets may differ by an ulp tie)
    for n in (20000, 20011, 47911):
        o = e_ov.run([e_ov.validate_frame(PreparedFrame(v, e_ov.garment(0), num_points=n))])[0]
        assert len(o.points) == n and np.isfinite(o.points).all()


def test_cors(bundle_dir):  # noqa: F811
    with make_client(bundle_dir, cors_origins=["http://viewer.example"], api_key="k1") as c:
        pre = c.options("/v1/clothe", headers={"origin": "http://viewer.example", "access-control-request-method": "POST",
                                               "access-control-request-headers": "authorization,content-type"})
        assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == "http://viewer.example"
        r = c.get("/v1/garments", headers={"origin": "http://viewer.example", "authorization": "Bearer k1"})
        assert "x-drape-points" in r.headers["access-control-expose-headers"].lower()
        r = c.get("/v1/garments", headers={"origin": "http://elsewhere.example", "authorization": "Bearer k1"})
        assert "access-control-allow-origin" not in r.headers


def test_stream_latest_frame_wins(client, example):
    """While a frame computes, a newer frame replaces a waiting one (reported as dropped)."""
    import time

    eng = client.app.state.drape.engine
    real = eng.run

    def slow(frames):
        time.sleep(0.4)
        return real(frames)

    v = _verts(example)
    eng.run = slow
    try:
        with client.websocket_connect("/v1/stream?num_points=30") as ws:
            ws.receive_text()
            for fid in (1, 2, 3):
                ws.send_bytes(fm.ws_encode_request(fid, v))
                time.sleep(0.05)
            got, dropped = [], []
            while len(got) < 2:
                msg = ws.receive()
                if msg.get("bytes") is not None:
                    got.append(fm.ws_decode_response(msg["bytes"])[0])
                else:
                    d = json.loads(msg["text"])
                    assert d["type"] == "dropped", d
                    dropped.append(d["frame_id"])
            assert got == [1, 3] and dropped == [2]
    finally:
        eng.run = real


def test_stable_coverage_on_every_transport(fake_bundle_dir):  # noqa: F811
    """DRAPE_COVERAGE=stable (the service's default): every transport serves the selection first,
    exactly what coverage off serves, then the frame's coverage points (label 1), and says how many
    (JSON ``coverage_points``, the ``X-Drape-Coverage-Points`` header, bits 8-31 of the WebSocket
    flags); an OIP batch, one rectangular tensor, has none."""
    from service.bundle import Bundle

    b = Bundle.load(fake_bundle_dir)
    v = b.examples["vertices"][0].astype(np.float32)
    V = len(v)
    g = b.garment_names[-1]
    octet = {"Content-Type": fm.OCTET, "Accept": fm.OCTET}
    with make_client(fake_bundle_dir) as off, make_client(fake_bundle_dir, coverage="stable") as on:
        assert on.get("/v1/model").json()["engine"]["coverage"] == "stable"
        ref = off.post("/v1/clothe", json={"vertices": v.tolist(), "garment": g}).json()
        d = on.post("/v1/clothe", json={"vertices": v.tolist(), "garment": g}).json()
        k, e = ref["num_points"], d["coverage_points"]
        assert ref["coverage_points"] == 0 and e > 0 and d["num_points"] == k + e
        np.testing.assert_array_equal(np.float32(d["points"][:k]), np.float32(ref["points"]))
        assert d["labels"][:k] == ref["labels"] and set(d["labels"][k:]) == {1}
        r = on.post("/v1/clothe", params={"garment": g}, content=v.tobytes(), headers=octet)
        n = int(r.headers["X-Drape-Points"])
        assert (n, int(r.headers["X-Drape-Coverage-Points"])) == (k + e, e)
        np.testing.assert_allclose(fm.decode_octet(r.content, n)[0], d["points"], atol=1e-6)
        r = on.post("/v1/clothe/batch", params={"garment": g}, content=v.tobytes() * 2, headers=octet)
        assert r.headers["X-Drape-Points"] == f"{k + e},{k + e}" and r.headers["X-Drape-Coverage-Points"] == f"{e},{e}"
        with on.websocket_connect(f"/v1/stream?garment={g}") as ws:
            json.loads(ws.receive_text())
            ws.send_bytes(fm.ws_encode_request(3, v))
            fid, p, _, lab, flags = fm.ws_decode_response(ws.receive_bytes())
            assert fid == 3 and flags & 1 and flags >> 8 == e and len(p) == k + e
            np.testing.assert_allclose(p, d["points"], atol=1e-6)

        def oip(B):
            req = {"parameters": {"garment": g}, "inputs": [{"name": "vertices", "shape": [B, V, 3], "datatype": "FP32",
                                                             "data": np.tile(v.ravel(), B).tolist()}]}
            r = on.post("/v2/models/drape/infer", json=req)
            assert r.status_code == 200, r.text[:300]
            return {o["name"]: o for o in r.json()["outputs"]}["points"]["shape"]

        assert oip(1) == [1, k + e, 3] and oip(2) == [2, k, 3]


def test_route_dependencies_are_coroutines():
    """FastAPI runs a plain ``def`` dependency in its thread pool: one more thread hop on every
    frame (docs/PERFORMANCE.md, round 9). The service's own dependencies stay ``async``."""
    import inspect

    from service.app import _routers

    seen = 0

    def walk(dep):
        nonlocal seen
        for d in dep.dependencies:
            if d.call is not None and getattr(d.call, "__module__", "").startswith("service."):
                assert inspect.iscoroutinefunction(d.call), f"{d.call.__qualname__} is a plain def dependency"
                seen += 1
            walk(d)

    for router in _routers():
        for r in router.routes:
            if getattr(r, "dependant", None) is not None:
                walk(r.dependant)
    assert seen >= 5
