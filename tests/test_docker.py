"""The image and compose for real (``make docker-test``; skipped in ``make test``).

scripts/docker-test.sh starts a private Docker daemon (no bridge, no iptables), makes the base image
and an nginx image, then runs this module with DRAPE_DOCKER_TEST=1.  Every container here uses the
host network and listens on 127.0.0.1 only.  Figures (image size, build and start times, the
request through nginx) go to DRAPE_DOCKER_REPORT as JSON; docs/DEPLOY.md records a run.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.deploy_checks import golden_over_binary_http
from tests.live import free_port

pytestmark = pytest.mark.skipif(os.environ.get("DRAPE_DOCKER_TEST") != "1",
                                reason="needs the private Docker daemon of make docker-test")

ROOT = Path(__file__).resolve().parents[1]
DOCKER = os.environ.get("DRAPE_DOCKER_CLI", "docker")
BASE = os.environ.get("DRAPE_DOCKER_BASE", "python:3.11-slim")
NGINX = os.environ.get("DRAPE_DOCKER_NGINX", "drape-test-nginx:latest")
WORK = Path(os.environ.get("DRAPE_DOCKER_WORK", "/tmp"))
IMAGE = "drape:test"
REPORT: dict = {}


def _report(**kv) -> None:
    REPORT.update(kv)
    path = os.environ.get("DRAPE_DOCKER_REPORT")
    if path:
        Path(path).write_text(json.dumps(REPORT, indent=1) + "\n")
    print("\n[report]", json.dumps(kv))


def docker(*args, check=True, timeout=600, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([DOCKER, *args], capture_output=True, text=True, timeout=timeout, **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"docker {' '.join(args[:3])} ... failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return r


def _wait_ready(url: str, timeout: float = 180, container: str | None = None) -> float:
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return time.time() - t0
        except httpx.HTTPError:
            pass
        if container and docker("inspect", "-f", "{{.State.Running}}", container).stdout.strip() != "true":
            raise AssertionError(f"{container} stopped:\n{docker('logs', container, check=False).stderr[-3000:]}")
        time.sleep(0.2)
    raise AssertionError(f"{url} not ready after {timeout} s")


def _wait_health(container: str, timeout: float = 180) -> float:
    t0 = time.time()
    while time.time() - t0 < timeout:
        s = docker("inspect", "-f", "{{.State.Health.Status}}", container).stdout.strip()
        if s == "healthy":
            return time.time() - t0
        if s == "unhealthy":
            raise AssertionError(f"{container} unhealthy: {docker('inspect', '-f', '{{json .State.Health}}', container).stdout}")
        time.sleep(0.5)
    raise AssertionError(f"{container} not healthy after {timeout} s")


@pytest.fixture(scope="module")
def image():
    t0 = time.time()
    docker("build", "--network", "host", "-f", "docker/Dockerfile", "--target", "runtime",
           "--build-arg", f"BASE_IMAGE={BASE}", "-t", IMAGE, ".", cwd=ROOT, timeout=1800)
    size = int(docker("image", "inspect", "-f", "{{.Size}}", IMAGE).stdout)
    base = int(docker("image", "inspect", "-f", "{{.Size}}", BASE).stdout)
    _report(build_s=round(time.time() - t0, 1), image=IMAGE, base=BASE, image_bytes=size, base_bytes=base,
            image_mb=round(size / 1e6, 1), added_over_base_mb=round((size - base) / 1e6, 1))
    return IMAGE


def _run(name: str, port: int, *extra: str, env: dict | None = None) -> str:
    args = ["run", "-d", "--name", name, "--network", "host"]
    for k, v in (env or {}).items():
        args += ["-e", f"{k}={v}"]
    docker(*args, *extra, IMAGE, "--host", "127.0.0.1", "--port", str(port))
    return name


def _rm(name: str) -> None:
    docker("rm", "-f", name, check=False)


def test_image_config(image):
    cfg = json.loads(docker("image", "inspect", "-f", "{{json .Config}}", image).stdout)
    assert cfg["User"] == "drape"
    assert cfg["Entrypoint"][:2] == ["drape", "serve"]
    assert cfg["Healthcheck"]["Test"] == ["CMD", "python3", "/opt/drape/healthcheck.py"]
    assert "DRAPE_BUNDLE=/opt/drape/bundles/default" in cfg["Env"]
    r = docker("run", "--rm", "--network", "host", "--entrypoint", "python3", image, "-c",
               "import os, importlib.util as u; print(os.getuid(), u.find_spec('torch') is None, "
               "u.find_spec('models') is None, u.find_spec('onnxruntime') is not None, "
               "u.find_spec('openvino') is not None)")
    # OPENVINO=auto (the default build): the openvino extra on x86_64, the fast path there
    assert r.stdout.split() == ["10001", "True", "True", "True", str(X86)], r.stdout


X86 = os.uname().machine == "x86_64"


def test_default_container_serves_the_fast_path_close_to_fp32(image):
    """At its defaults the image runs OpenVINO on x86 (bf16 where the CPU has it: the image sees the
    host's CPU), and its answer stays within bf16's error of the fp32 golden file: the selection's
    points in the same order, a mean displacement under 2 mm and 99 % of them within 1 cm."""
    from service.backends import cpu_has_bf16
    from tests.deploy_checks import oip_binary_outputs, oip_binary_request
    from tests.test_service_golden import GOLDEN

    port = free_port()
    name = _run("drape-t-default", port)
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_ready(url + "/readyz", container=name)
        backend = httpx.get(url + "/v1/model", timeout=10).json()["backend"]
        if X86:
            assert backend["name"] == "openvino", backend
            assert backend["precision"] == ("bf16" if cpu_has_bf16() else "fp32"), backend
        ex_name = httpx.get(url + "/v1/examples", timeout=10).json()["examples"][0]
        ex = httpx.get(url + f"/v1/examples/{ex_name}", timeout=10).json()
        body, headers = oip_binary_request(np.asarray(ex["vertices"], np.float32),
                                           np.asarray(ex["canonical_vertices"], np.float32)
                                           if ex.get("canonical_vertices") is not None else None, ex.get("garment"))
        r = httpx.post(url + "/v2/models/drape/infer", content=body, headers=headers, timeout=120)
        assert r.status_code == 200, r.text[:300]
        out = oip_binary_outputs(r)
        with np.load(GOLDEN / f"default_{ex_name}.npz") as g:
            # the selection: up to the last generated point; the coverage points after it are tested per
            # frame, and bf16's few millimetres may tip a candidate either way
            k = int(np.flatnonzero(g["labels"] == 2)[-1]) + 1
            ref = g["points"][:k]
            assert len(out["points"]) >= k and np.array_equal(out["labels"][:k], g["labels"][:k])
        d = np.linalg.norm(out["points"][:k] - ref, axis=1)
        _report(default_backend=backend["name"], default_precision=backend["precision"],
                default_vs_fp32_mean_mm=round(float(d.mean()) * 1e3, 3),
                default_vs_fp32_p99_mm=round(float(np.quantile(d, 0.99)) * 1e3, 3))
        assert d.mean() < 2e-3 and np.quantile(d, 0.99) < 1e-2, (d.mean(), np.quantile(d, 0.99), d.max())
    finally:
        _rm(name)


def test_container_healthy_and_golden_over_binary_http(image):
    port = free_port()
    # the golden file is the fp32 reference (DRAPE_PRECISION=auto is bf16 in the OpenVINO image on AMX)
    name = _run("drape-t-run", port, env={"DRAPE_PRECISION": "fp32"})
    try:
        t0 = time.time()
        ready = _wait_ready(f"http://127.0.0.1:{port}/readyz", container=name)
        healthy = _wait_health(name) + ready
        t1 = time.time()
        example = golden_over_binary_http(f"http://127.0.0.1:{port}")
        _report(start_to_ready_s=round(ready, 1), start_to_docker_healthy_s=round(healthy, 1),
                golden_example=example, golden_request_s=round(time.time() - t1, 2))
        assert time.time() - t0 < 180
    finally:
        _rm(name)


def test_sigterm_during_request_completes_and_bundle_volume_replaces_default(image):
    """A bundle mounted as a volume + DRAPE_BUNDLE; SIGTERM while a batch runs: it completes."""
    port = free_port()
    bundle = ROOT / "models" / "bundles" / "default"
    name = _run("drape-t-term", port, "-v", f"{bundle}:/bundle:ro", env={"DRAPE_BUNDLE": "/bundle", "DRAPE_DRAIN_S": "2"})
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_ready(url + "/readyz", container=name)
        assert httpx.get(url + "/v1/model", timeout=10).json()["settings"]["bundle"] == "/bundle"
        verts = np.frombuffer(httpx.get(url + "/v1/examples/" + httpx.get(url + "/v1/examples").json()["examples"][0],
                                        headers={"Accept": "application/octet-stream"}).content, "<f4")
        body = np.tile(verts, 4).tobytes()  # a batch of 4 frames: a few seconds of work
        result: dict = {}

        def request():
            t = time.time()
            try:
                r = httpx.post(url + "/v1/clothe/batch", params={"num_points": 1000}, content=body, timeout=120,
                               headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})
                result.update(status=r.status_code, frames=r.headers.get("X-Drape-Frames"), s=time.time() - t)
            except httpx.HTTPError as e:
                result.update(error=repr(e))

        th = threading.Thread(target=request)
        th.start()
        deadline = time.time() + 30
        while time.time() < deadline:
            m = httpx.get(url + "/metrics", timeout=5).text
            if any(l.startswith("drape_inflight_requests ") and float(l.split()[1]) >= 1 for l in m.splitlines()):
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the batch request never got in flight")
        t_term = time.time()
        docker("kill", "--signal", "TERM", name)
        time.sleep(0.3)
        draining = httpx.get(url + "/readyz", timeout=5).status_code
        th.join(120)
        assert result.get("status") == 200 and result.get("frames") == "4", result
        exit_code = docker("wait", name, timeout=60).stdout.strip()
        stopped = time.time() - t_term
        assert draining == 503, "readyz must turn 503 while draining"
        assert exit_code == "0", docker("logs", name, check=False).stderr[-2000:]
        _report(sigterm_request_s=round(result["s"], 2), sigterm_to_exit_s=round(stopped, 1),
                sigterm_exit_code=int(exit_code), readyz_while_draining=draining)
    finally:
        _rm(name)


def _replica_counts(url: str, route: str) -> int:
    n = 0
    for line in httpx.get(url + "/metrics", timeout=5).text.splitlines():
        if line.startswith("drape_http_requests_total{") and f'route="{route}"' in line:
            n += int(float(line.rsplit(" ", 1)[1]))
    return n


def test_compose_two_replicas_behind_nginx(image):
    import sys

    sys.path.insert(0, str(ROOT / "docker"))
    from render_nginx import render

    pa, pb, plb = free_port(), free_port(), free_port()
    conf = WORK / "nginx-compose.conf"
    conf.write_text(render((ROOT / "docker" / "nginx.conf").read_text(), f"127.0.0.1:{plb}",
                           [f"127.0.0.1:{pa}", f"127.0.0.1:{pb}"], prefix="/tmp"))
    env = {**os.environ, "DRAPE_IMAGE": IMAGE, "DRAPE_NGINX_IMAGE": NGINX, "DRAPE_TEST_NGINX_CONF": str(conf),
           "DRAPE_TEST_PORT_A": str(pa), "DRAPE_TEST_PORT_B": str(pb), "DRAPE_TEST_PORT_LB": str(plb)}
    compose = ["docker-compose", "-p", "drapetest", "-f", "docker/compose.yaml", "-f", "docker/compose.test.yaml"]
    t0 = time.time()
    up = subprocess.run(compose + ["up", "-d", "--no-build"], cwd=ROOT, env=env, capture_output=True, text=True,
                        timeout=600)
    try:
        assert up.returncode == 0, up.stderr[-3000:]
        lb = f"http://127.0.0.1:{plb}"
        _wait_ready(lb + "/readyz", timeout=120)
        up_s = time.time() - t0
        ps = subprocess.run(compose + ["ps"], cwd=ROOT, env=env, capture_output=True, text=True).stdout
        # nothing on Docker's networks: the project made none, containers are on the host's
        nets = docker("network", "ls", "--format", "{{.Name}}").stdout.split()
        assert not [n for n in nets if n.startswith("drapetest")], nets
        modes = {docker("inspect", "-f", "{{.HostConfig.NetworkMode}}", c).stdout.strip()
                 for c in docker("ps", "-q", "--filter", "label=com.docker.compose.project=drapetest").stdout.split()}
        assert modes == {"host"}, modes
        before = [_replica_counts(f"http://127.0.0.1:{p}", "/v1/garments") for p in (pa, pb)]
        for _ in range(6):
            assert httpx.get(lb + "/v1/garments", timeout=30).status_code == 200
        after = [_replica_counts(f"http://127.0.0.1:{p}", "/v1/garments") for p in (pa, pb)]
        spread = [x - y for x, y in zip(after, before)]
        assert sum(spread) == 6 and min(spread) >= 1, spread
        # the WebSocket stream through nginx into the image (uvicorn needs a WebSocket library there)
        from service.client import DrapeClient

        with DrapeClient(lb) as c, c.stream(num_points=300) as st:
            cloud = st.send(c.example(c.examples()[0]))
            assert cloud.selected == 300  # then the frame's coverage points (DRAPE_COVERAGE=stable)
        t1 = time.time()
        example = golden_over_binary_http(lb)
        _report(compose_up_to_ready_s=round(up_s, 1), nginx_golden_example=example,
                nginx_golden_request_s=round(time.time() - t1, 2), nginx_spread=spread, compose_ps=ps.strip().splitlines())
    finally:
        down = subprocess.run(compose + ["down", "--timeout", "30"], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=300)
        print(down.stderr[-1500:])
