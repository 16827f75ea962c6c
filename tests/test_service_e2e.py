"""End to end: ``drape serve`` as a real uvicorn process on loopback, called with the typed client
(JSON, binary, PLY, batch, WebSocket, OIP), then SIGTERM with draining.  Also: serving never
imports torch (a fresh interpreter serves a request through the app and checks sys.modules)."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.live import LiveServer
from tests.service_fixtures import bundle_dir  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def server(bundle_dir):  # noqa: F811
    """A real ``drape serve`` on loopback (:class:`tests.live.LiveServer`), JSON logs, 6 s drain."""
    with LiveServer(bundle_dir, timeout=90, warmup="blocking", threads=0, log_format="json", log_level="info",
                    drain_s=6) as srv:
        if srv.proc.poll() is not None:
            pytest.fail(f"server exited with {srv.proc.returncode}:\n{srv.log()[-3000:]}")
        yield {"url": srv.url, "proc": srv.proc, "srv": srv}


def test_e2e_client_all_transports(server):
    import trimesh

    from service.client import DrapeClient

    with DrapeClient(server["url"]) as c:
        assert c.ready()
        garments = c.garments()
        name = c.examples()[0]
        v = c.example(name)
        V = c.template()["num_verts"]
        assert v.shape == (V, 3)
        js = c.clothe(v, garment=garments[0], num_points=100, binary=False)
        bn = c.clothe(v, garment=garments[0], num_points=100)
        assert len(js) == len(bn) == 100
        np.testing.assert_allclose(js.points, bn.points, atol=1e-6)
        np.testing.assert_array_equal(js.labels, bn.labels)
        assert np.allclose(np.linalg.norm(bn.normals, axis=1), 1, atol=1e-4)
        # PLY straight from the socket, read back with trimesh
        r = c.http.post("/v1/clothe", params={"garment": garments[0], "num_points": 100},
                        content=v.tobytes(), headers={"Content-Type": "application/octet-stream", "Accept": "model/ply"})
        pc = trimesh.load(io.BytesIO(r.content), file_type="ply")
        np.testing.assert_allclose(np.asarray(pc.vertices), bn.points, atol=1e-6)
        # batch: one batched call equals the single calls
        frames = c.clothe_batch([v, v + np.float32([1, 2, 0])], garment=garments[0], num_points=100)
        np.testing.assert_allclose(frames[0].points, bn.points, atol=2e-5)
        np.testing.assert_allclose(frames[1].points, bn.points + [1, 2, 0], atol=1e-4)
        jb = c.clothe_batch([v], garment={"mix": {garments[0]: 1}}, num_points=100, binary=False)
        np.testing.assert_allclose(jb[0].points, bn.points, atol=2e-5)
        # WebSocket stream: same points as HTTP (stable selection), frame ids echoed
        with c.stream(garment=garments[0], num_points=100) as s:
            assert s.config["selection"] == "stable"
            for k in range(3):
                out = s.send(v + np.float32([0.1 * k, 0, 0]))
                assert out.frame_id == k
                np.testing.assert_allclose(out.points, bn.points + [0.1 * k, 0, 0], atol=1e-4)
            s.configure(num_points=50)
            assert len(s.send(v)) == 50
        # OIP infer (JSON tensors) with plain httpx
        req = {"parameters": {"garment": garments[0], "num_points": 100},
               "inputs": [{"name": "vertices", "shape": [1, V, 3], "datatype": "FP32", "data": v.ravel().tolist()}]}
        d = httpx.post(server["url"] + "/v2/models/drape/infer", json=req, timeout=60).json()
        pts = np.reshape(d["outputs"][0]["data"], (100, 3))
        np.testing.assert_allclose(pts, bn.points, atol=1e-6)
        # errors are JSON 4xx
        from service.client import DrapeError

        with pytest.raises(DrapeError) as e:
            c.clothe(v[:10])
        assert e.value.status == 422 and f"({V}, 3)" in e.value.detail


def test_e2e_server_never_loads_torch(server):
    maps = Path(f"/proc/{server['proc'].pid}/maps")
    if not maps.exists():
        pytest.skip("no /proc")
    assert "libtorch" not in maps.read_text()


def test_e2e_logs_are_structured(server):
    httpx.post(server["url"] + "/v1/clothe", content=b"xx", headers={"content-type": "application/octet-stream",
                                                                      "x-request-id": "e2e-req-1"})
    deadline, mine = time.monotonic() + 15, []
    while not mine and time.monotonic() < deadline:  # the access line is written after the answer
        lines = [json.loads(ln) for ln in server["srv"].log().splitlines() if ln.startswith("{")]
        mine = [ln for ln in lines if ln.get("request_id") == "e2e-req-1"]
        time.sleep(0.05)
    assert mine and mine[-1]["status"] == 422 and mine[-1]["route"] == "/v1/clothe"


def test_e2e_sigterm_drains_then_exits(server):
    """Last in this module: SIGTERM -> /readyz 503 for --drain-s, then a clean exit."""
    proc = server["proc"]
    proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 4  # well inside the 6 s drain, however loaded the machine
    while (r := httpx.get(server["url"] + "/readyz", timeout=2)).status_code == 200 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert r.status_code == 503 and "draining" in r.json()["detail"]
    assert httpx.get(server["url"] + "/healthz", timeout=2).status_code == 200
    # uvicorn re-raises the captured SIGTERM after its graceful shutdown
    assert proc.wait(30) in (0, -signal.SIGTERM)
    assert "shutting down" in server["srv"].log()


def test_serving_does_not_import_torch(bundle_dir):  # noqa: F811
    code = f"""
import sys
from fastapi.testclient import TestClient
from service.app import create_app
from service.settings import Settings
app = create_app(Settings(bundle={str(bundle_dir)!r}, warmup="blocking", log_level="error"))
with TestClient(app) as c:
    ex = c.get("/v1/examples").json()["examples"][0]
    r = c.post("/v1/clothe", json=c.get("/v1/examples/" + ex).json())
    assert r.status_code == 200, r.text
    assert c.get("/v1/template?format=ply").status_code == 200
bad = sorted(m for m in sys.modules if m == "torch" or m.startswith(("torch.", "models", "export")))
print("IMPORTED", bad)
sys.exit(1 if bad else 0)
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
