"""Deployment (docker/): the files are checked against the app, and the load balancer is run for real.

No Docker needed here (``make docker-test`` builds and runs the image):

* ``docker-compose config`` validates docker/compose.yaml and its test and GPU overrides;
* the Dockerfile follows the rules of docs/DEPLOY.md (multi-stage, serving install with the
  constraints, non-root, exec-form entry, HEALTHCHECK on /readyz, bundle baked in);
* the Kubernetes / KServe manifests parse, their probes hit routes of openapi.yaml on the container's
  port, and every DRAPE_* variable they set is a setting of service/settings.py;
* docker/nginx.conf, rendered for loopback by docker/render_nginx.py, runs under Debian's nginx in
  front of two uvicorn replicas of the real service (models/bundles/default): requests spread over
  both, a replica killed during requests costs no failed request, the WebSocket stream works
  through nginx, a large frame passes and an oversized one gets 413.

nginx and docker-compose are Debian packages: ``make test`` installs them
(scripts/install-system-deps.sh).  Everything listens on 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from service.settings import Settings
from tests.live import free_port

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
K8S = DOCKER / "k8s"
BUNDLE = ROOT / "models" / "bundles" / "default"
SETTING_NAMES = {f"DRAPE_{n.upper()}" for n in Settings.model_fields}
MAX_BODY = Settings.model_fields["max_body_bytes"].default
INSTALL_HINT = "run scripts/install-system-deps.sh (make test does)"

sys.path.insert(0, str(DOCKER))
from render_nginx import MARK, render  # noqa: E402


def _tool(name: str) -> str:
    path = shutil.which(name) or (f"/usr/sbin/{name}" if os.path.exists(f"/usr/sbin/{name}") else None)
    if not path:
        pytest.fail(f"{name} is not installed; {INSTALL_HINT}")
    return path


def _openapi_paths() -> set[str]:
    return set(yaml.safe_load((ROOT / "openapi.yaml").read_text())["paths"])


# ------------------------------------------------------------------------------------- compose
def _compose_config(*files: str) -> dict:
    args = [_tool("docker-compose")]
    for f in files:
        args += ["-f", str(DOCKER / f)]
    r = subprocess.run(args + ["config"], capture_output=True, text=True, cwd=ROOT, timeout=60,
                       env={k: v for k, v in os.environ.items() if not k.startswith("DRAPE_")})
    assert r.returncode == 0, f"docker-compose config {files} failed:\n{r.stderr}"
    return yaml.safe_load(r.stdout)


def _env_names(env) -> set[str]:
    if isinstance(env, dict):
        return set(env)
    return {e.split("=", 1)[0] for e in env or []}


def test_compose_validates_and_follows_the_rules():
    cfg = _compose_config("compose.yaml")
    svc, lb = cfg["services"]["drape"], cfg["services"]["nginx"]
    assert int(svc["deploy"]["replicas"]) == 2
    assert "ports" not in svc, "replicas must not publish a host port; only nginx does"
    assert svc["build"]["dockerfile"] == "docker/Dockerfile"
    assert svc["healthcheck"]["test"][-1] == "/opt/drape/healthcheck.py"
    assert lb["depends_on"]["drape"]["condition"] == "service_healthy"
    assert lb["volumes"][0]["target"] == "/etc/nginx/nginx.conf" if isinstance(lb["volumes"][0], dict) \
        else lb["volumes"][0].endswith("/etc/nginx/nginx.conf:ro")
    assert lb["ports"], "nginx is the published entry point"
    assert "healthcheck" in lb
    # the grace period covers draining plus the slowest request
    grace = float(re.fullmatch(r"(\d+)s", svc["stop_grace_period"]).group(1))
    drain = float(svc["environment"]["DRAPE_DRAIN_S"])
    assert grace >= drain + 30
    threads = int(svc["environment"]["DRAPE_THREADS"])
    assert threads == float(svc["deploy"]["resources"]["limits"]["cpus"]), "threads must match the CPU limit"
    for name, s in cfg["services"].items():
        bad = {e for e in _env_names(s.get("environment")) if e.startswith("DRAPE_")} - SETTING_NAMES
        assert not bad, f"compose service {name} sets {bad}, which are not settings (service/settings.py)"


def test_compose_test_override_is_host_network_two_replicas():
    cfg = _compose_config("compose.yaml", "compose.test.yaml")
    s = {n: v for n, v in cfg["services"].items() if not v.get("profiles")}  # what `up` starts
    assert set(cfg["services"]) - set(s) == {"nginx"}, "only the published-port nginx is left out"
    # a service on the default network, even one never started, makes compose create a bridge network
    assert all(v.get("network_mode") == "host" for v in cfg["services"].values())
    replicas = [n for n in s if n.startswith("drape")]
    assert len(replicas) == 2
    ports = set()
    for n in s:
        assert s[n]["network_mode"] == "host", f"{n}: the test override keeps everything on the host network"
        assert not s[n].get("networks") and not s[n].get("ports")
    for n in replicas:
        cmd = s[n]["command"]
        assert cmd[cmd.index("--host") + 1] == "127.0.0.1"
        ports.add(cmd[cmd.index("--port") + 1])
        assert int(s[n].get("deploy", {}).get("replicas", 1)) == 1
        assert "healthcheck" in s[n]
    assert len(ports) == 2
    lb = s["nginx-host"]
    assert set(lb["depends_on"]) == set(replicas)
    assert all(d["condition"] == "service_healthy" for d in lb["depends_on"].values())
    assert any((v["target"] if isinstance(v, dict) else v.split(":")[1]) == "/etc/nginx/nginx.conf" for v in lb["volumes"])
    assert "networks" not in cfg or not cfg["networks"]


def test_compose_gpu_override_reserves_a_gpu():
    cfg = _compose_config("compose.yaml", "compose.gpu.yaml")
    svc = cfg["services"]["drape"]
    dev = svc["deploy"]["resources"]["reservations"]["devices"][0]
    assert dev["driver"] == "nvidia" and dev["capabilities"] == ["gpu"]
    assert svc["build"]["target"] == "gpu"
    assert svc["environment"]["DRAPE_BACKEND"] in ("cuda", "tensorrt")


# ------------------------------------------------------------------------------------ Dockerfile
def _dockerfile() -> list[tuple[str, str]]:
    """(instruction, arguments) pairs, continuation lines joined, comments dropped."""
    out, cur = [], ""
    for line in (DOCKER / "Dockerfile").read_text().splitlines():
        if line.strip().startswith("#") and not cur:
            continue
        cur += line.rstrip("\\").strip() + " " if line.rstrip().endswith("\\") else line.strip()
        if line.rstrip().endswith("\\"):
            continue
        if cur:
            ins, _, rest = cur.partition(" ")
            out.append((ins.upper(), rest.strip()))
        cur = ""
    return out


def _stages(ins: list[tuple[str, str]]) -> dict[str, list[tuple[str, str]]]:
    stages, name = {}, None
    for i, (k, v) in enumerate(ins):
        if k == "FROM":
            parts = v.split()
            name = parts[2] if len(parts) > 2 and parts[1].upper() == "AS" else f"final{i}"
            stages[name] = [(k, v)]
        elif name:
            stages[name].append((k, v))
    return stages


def test_dockerfile_rules():
    ins = _dockerfile()
    first_from = next(i for i, (k, _) in enumerate(ins) if k == "FROM")
    pre = dict(v.split("=", 1) for k, v in ins[:first_from] if k == "ARG")
    assert pre.get("BASE_IMAGE") == "python:3.11-slim", "ARG BASE_IMAGE defaults to the official slim image"
    st = _stages(ins)
    assert {"build", "runtime", "gpu"} <= set(st), f"stages {list(st)}"
    assert st["build"][0][1].startswith("${BASE_IMAGE}") and st["runtime"][0][1].startswith("${BASE_IMAGE}")
    final = list(st.values())[-1]
    assert final[0][1].split()[0] == "runtime", "a plain build makes the CPU runtime image"
    # serving install only, pinned
    runs = " ".join(v for k, v in st["build"] if k == "RUN")
    assert "pip install -c constraints.txt" in runs and "torch" not in runs.replace("'torch' not in", "").replace(
        "import torch", "").replace("torch must not", "")
    assert not re.search(r"\[(train|dev)", runs)
    assert any(k == "ARG" and v.startswith("OPENVINO") for k, v in st["build"]), "OpenVINO as a build argument"
    assert "[openvino]" in runs
    gpu_runs = " ".join(v for k, v in st["build-gpu"] if k == "RUN")
    assert "onnxruntime-gpu" in gpu_runs and "CUDAExecutionProvider" in gpu_runs
    rt = st["runtime"]
    copies = [v for k, v in rt if k == "COPY"]
    assert any(v.startswith("--from=build /opt/venv") for v in copies), "multi-stage: only the venv comes over"
    assert not any("--from=build-gpu" in v for v in copies)
    assert any(v.startswith("models/bundles/default/") for v in copies), "the default bundle is baked in"
    env = " ".join(v for k, v in rt if k == "ENV")
    assert "DRAPE_BUNDLE=/opt/drape/bundles/default" in env
    env_names = set(re.findall(r"\b(DRAPE_[A-Z_]+)=", " ".join(v for k, v in ins if k == "ENV")))
    assert env_names <= SETTING_NAMES, f"{env_names - SETTING_NAMES} are not settings"
    users = [v for k, v in rt if k == "USER"]
    assert users and users[-1] not in ("root", "0"), "the server runs as a non-root user"
    assert [v for k, v in st["gpu"] if k == "USER"][-1] not in ("root", "0")
    entry = [v for k, v in rt if k == "ENTRYPOINT"]
    assert entry, "ENTRYPOINT"
    argv = json.loads(entry[-1])  # exec form: a JSON array, so the server is PID 1 and gets SIGTERM
    assert argv[:2] == ["drape", "serve"]
    from service.cli import add_arguments
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args(argv[2:])
    assert a.host == "0.0.0.0" and a.port == 8000
    expose = [v for k, v in rt if k == "EXPOSE"]
    assert expose == [str(a.port)]
    hc = [v for k, v in ins if k == "HEALTHCHECK"]
    assert len(hc) == 1, "one HEALTHCHECK (only the last counts)"
    cmd = json.loads(hc[0].split(" CMD ", 1)[1])
    assert cmd == ["python3", "/opt/drape/healthcheck.py"]
    script = (DOCKER / "healthcheck.py").read_text()
    assert "urllib.request" in script and "/readyz" in script
    assert any(v.startswith("docker/healthcheck.py /opt/drape/healthcheck.py") for v in copies)


def test_dockerignore_keeps_data_runs_venvs_caches_out():
    rules = [l.strip() for l in (ROOT / ".dockerignore").read_text().splitlines() if l.strip() and not l.startswith("#")]
    for must in (".git", ".venv*", ".cache", "data", "runs*", "**/__pycache__"):
        assert must in rules, f".dockerignore lacks {must}"
    # what the image needs is not ignored: simulate the (last-match-wins) rules on a few paths
    def ignored(path: str) -> bool:
        import fnmatch

        verdict = False
        for r in rules:
            neg = r.startswith("!")
            pat = r[1:] if neg else r
            pat = pat.rstrip("/")
            if fnmatch.fnmatch(path, pat) or fnmatch.fnmatch(path, pat + "/*") or any(
                    fnmatch.fnmatch("/".join(path.split("/")[:i]), pat) for i in range(1, path.count("/") + 1)):
                verdict = not neg
        return verdict

    for need in ("pyproject.toml", "constraints.txt", "README.md", "drape/cli.py", "service/app.py",
                 "docker/healthcheck.py", "models/bundles/default/manifest.json"):
        assert not ignored(need), f"{need} is needed by docker/Dockerfile but .dockerignore drops it"
    for drop in ("data/synth/x.npz", "runs/hybrid/ckpt.pt", ".venv/bin/python", "models/assets/anny_default.npz"):
        assert ignored(drop), f"{drop} should stay out of the build context"


# ---------------------------------------------------------------------------------------- k8s
def _k8s() -> dict[str, dict]:
    docs = {}
    for f in sorted(K8S.glob("*.yaml")):
        for d in yaml.safe_load_all(f.read_text()):
            if d:
                docs[f"{d['kind']}/{f.stem}"] = d
    return docs


def _check_container(c: dict, paths: set[str]) -> int:
    from service.cli import add_arguments
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    port = p.parse_args(c.get("args", [])).port
    named = {pp.get("name"): pp["containerPort"] for pp in c["ports"]}
    assert port in named.values(), f"{c['name']}: containerPort {list(named.values())} != --port {port}"
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        if probe not in c:
            continue
        g = c[probe]["httpGet"]
        assert g["path"] in paths, f"{c['name']} {probe} {g['path']} is no route of openapi.yaml"
        assert named.get(g["port"], g["port"]) == port, f"{c['name']} {probe} port {g['port']}"
    env = {e["name"] for e in c.get("env", [])}
    assert env <= SETTING_NAMES, f"{c['name']}: {env - SETTING_NAMES} are not settings (service/settings.py)"
    return port


def test_k8s_manifests():
    docs = _k8s()
    kinds = {k.split("/")[0] for k in docs}
    assert {"Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget", "InferenceService",
            "Kustomization"} <= kinds
    paths = _openapi_paths()
    dep = docs["Deployment/deployment"]
    pod = dep["spec"]["template"]["spec"]
    c = pod["containers"][0]
    port = _check_container(c, paths)
    assert c["startupProbe"]["httpGet"]["path"] == "/readyz"
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    env = {e["name"]: e["value"] for e in c["env"]}
    cpu = float(c["resources"]["limits"]["cpu"])
    assert float(c["resources"]["requests"]["cpu"]) == cpu
    used = int(env.get("DRAPE_WORKERS", 1)) * int(env.get("DRAPE_LANES", 1)) * int(env["DRAPE_THREADS"])
    assert used == cpu, f"workers x lanes x threads = {used} must equal the CPU limit {cpu}"
    drain = float(env.get("DRAPE_DRAIN_S", 0))
    assert pod["terminationGracePeriodSeconds"] >= drain + 30
    assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] != 0
    # the Service, HPA and PDB point at the Deployment
    labels = dep["spec"]["template"]["metadata"]["labels"]
    svc = docs["Service/service"]
    assert svc["spec"]["selector"].items() <= labels.items()
    assert svc["spec"]["ports"][0]["targetPort"] in ("http", port)
    assert docs["PodDisruptionBudget/pdb"]["spec"]["selector"]["matchLabels"].items() <= labels.items()
    for hpa in ("HorizontalPodAutoscaler/hpa", "HorizontalPodAutoscaler/hpa-inflight"):
        ref = docs[hpa]["spec"]["scaleTargetRef"]
        assert (ref["kind"], ref["name"]) == ("Deployment", dep["metadata"]["name"])
    # the in-flight HPA scales on a gauge the service really exports
    metric = docs["HorizontalPodAutoscaler/hpa-inflight"]["spec"]["metrics"][0]["pods"]["metric"]["name"]
    assert metric in (ROOT / "service" / "metrics.py").read_text()
    kust = docs["Kustomization/kustomization"]
    assert all((K8S / r).exists() for r in kust["resources"])
    # KServe: the OIP facade's health routes on the container's port
    isvc = docs["InferenceService/inferenceservice"]["spec"]["predictor"]
    ic = isvc["containers"][0]
    _check_container(ic, paths)
    assert ic["readinessProbe"]["httpGet"]["path"] == "/v2/health/ready"
    assert ic["livenessProbe"]["httpGet"]["path"] == "/v2/health/live"
    ienv = {e["name"]: e["value"] for e in ic["env"]}
    assert isvc["containerConcurrency"] == int(ienv["DRAPE_MAX_IN_FLIGHT"])


# --------------------------------------------------------------------------------------- nginx
def test_nginx_conf_directives():
    conf = (DOCKER / "nginx.conf").read_text()
    assert re.search(r"^\s*keepalive \d+;", conf, re.M), "upstream keepalive"
    assert "proxy_set_header Upgrade $http_upgrade" in conf and "location = /v1/stream" in conf
    assert "resolver 127.0.0.11" in conf, "Docker's DNS, so scaled replicas are found"
    assert re.search(r"server drape:8000 resolve", conf)
    m = re.search(r"client_max_body_size (\d+)m;", conf)
    assert m and int(m.group(1)) * 1024 * 1024 == MAX_BODY, "nginx's body limit = DRAPE_MAX_BODY_BYTES"
    assert re.search(r"proxy_next_upstream [^;]*\berror\b[^;]*\bhttp_503\b", conf)
    assert int(re.search(r"proxy_read_timeout (\d+)s;", conf).group(1)) >= 60
    r = render(conf, "127.0.0.1:1", ["127.0.0.1:2", "127.0.0.1:3"], prefix="/tmp/x")
    assert "server 127.0.0.1:2 " in r and "server 127.0.0.1:3 " in r and "drape:8000" not in r
    assert "listen 127.0.0.1:1;" in r and "127.0.0.11" not in r and "user nginx" not in r
    # nothing else changed
    changed = [l for l in conf.splitlines() if MARK.match(l)]
    assert len(changed) == 6
    assert all(line in r.splitlines() for line in conf.splitlines() if not MARK.match(line))


class Replica:
    def __init__(self, port: int, log: Path):
        self.port, self.log = port, log
        self.url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "PYTHONPATH": str(ROOT), "DRAPE_API_KEY": "", "DRAPE_LOG_FORMAT": "text",
               "DRAPE_THREADS": "1", "DRAPE_DRAIN_S": "0",
               "DRAPE_PRECISION": "fp32",  # the golden response is the fp32 reference (auto runs bf16 on AMX)
               "DRAPE_WARMUP": "off"}  # the balancer is under test here, not the warm-up (test_service_e2e)
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "--bundle", str(BUNDLE), "--host", "127.0.0.1",
                 "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)

    def counts(self, route: str) -> int:
        """Requests to ``route`` this replica answered (its own /metrics)."""
        text = httpx.get(self.url + "/metrics", timeout=5).text
        n = 0
        for line in text.splitlines():
            if line.startswith("drape_http_requests_total{") and f'route="{route}"' in line:
                n += int(float(line.rsplit(" ", 1)[1]))
        return n

    def inflight(self) -> float:
        for line in httpx.get(self.url + "/metrics", timeout=2).text.splitlines():
            if line.startswith("drape_inflight_requests "):
                return float(line.split()[1])
        return 0.0

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def _wait(url: str, proc: subprocess.Popen, log: Path, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"{url}: process exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    pytest.fail(f"{url} not ready after {timeout} s:\n{log.read_text()[-3000:]}")


@pytest.fixture(scope="module")
def lb():
    """Debian's nginx with docker/nginx.conf (rendered for loopback) in front of two real replicas."""
    if not (BUNDLE / "manifest.json").exists():
        pytest.skip("models/bundles/default is not there")
    nginx = _tool("nginx")
    work = Path(tempfile.mkdtemp(prefix="drape-lb-"))
    work.chmod(0o755)  # nginx's workers (nobody) traverse it to their temp folders
    replicas = [Replica(free_port(), work / f"replica{i}.log") for i in range(2)]
    lb_port = free_port()
    conf = work / "nginx.conf"
    access = work / "access.log"
    conf.write_text(render((DOCKER / "nginx.conf").read_text(), f"127.0.0.1:{lb_port}",
                           [f"127.0.0.1:{r.port}" for r in replicas], prefix=str(work), access_log=str(access)))
    proc = None
    try:
        for r in replicas:
            _wait(r.url + "/readyz", r.proc, r.log)
        nlog = work / "nginx.stderr"
        with open(nlog, "wb") as f:
            proc = subprocess.Popen([nginx, "-c", str(conf), "-e", "stderr", "-g", "daemon off;"],
                                    stdout=f, stderr=subprocess.STDOUT)
        _wait(f"http://127.0.0.1:{lb_port}/nginx-health", proc, nlog, timeout=20)
        yield {"url": f"http://127.0.0.1:{lb_port}", "replicas": replicas, "access": access, "nginx_log": nlog}
    finally:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGQUIT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        for r in replicas:
            r.stop()
        shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(scope="module")
def example(lb):
    from service.client import DrapeClient

    with DrapeClient(lb["url"]) as c:
        name = c.examples()[0]
        return name, c.example(name)


def test_lb_spreads_requests_and_answers_the_golden_response(lb):
    from tests.deploy_checks import golden_over_binary_http

    a, b = lb["replicas"]
    before = [a.counts("/v1/garments"), b.counts("/v1/garments")]
    with httpx.Client(base_url=lb["url"], timeout=30) as c:
        for _ in range(8):
            assert c.get("/v1/garments").status_code == 200
    got = [a.counts("/v1/garments") - before[0], b.counts("/v1/garments") - before[1]]
    assert sum(got) == 8 and min(got) >= 2, f"requests per replica {got}: not spread"
    # one real frame through nginx, binary in and out, against the stored golden response
    golden_over_binary_http(lb["url"])


def test_lb_websocket_stream(lb, example):
    from service.client import DrapeClient

    _, verts = example
    with DrapeClient(lb["url"]) as c, c.stream(num_points=500) as s:
        assert s.config["type"] == "config" and s.config["num_points"] == 500
        for _ in range(2):
            cloud = s.send(verts)
            # the replicas run the default coverage (stable): the 500 selected points, then the frame's own
            assert cloud.selected == 500 and set(np.unique(cloud.labels)) <= {0, 1, 2}
            assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-3)


def test_lb_large_frame_passes_oversized_gets_413(lb, example):
    _, verts = example
    V = len(verts)
    # a real large frame: vertices, canonical_vertices and vtransf as JSON (about 4 MB; nginx's
    # default limit is 1 MB)
    body = json.dumps({"vertices": verts.tolist(), "canonical_vertices": verts.tolist(),
                       "vtransf": np.broadcast_to(np.eye(3, dtype=np.float32), (V, 3, 3)).tolist(),
                       "num_points": 300}).encode()
    assert len(body) > 2 * 1024 * 1024
    with httpx.Client(base_url=lb["url"], timeout=60) as c:
        r = c.post("/v1/clothe", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 200, r.text[:300]
        assert len(r.json()["points"]) - r.json()["coverage_points"] == 300
        # exactly DRAPE_MAX_BODY_BYTES reaches a replica (which rejects the nonsense body itself) ...
        junk = b"\0" * MAX_BODY
        r = c.post("/v1/clothe", content=junk, headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 422, (r.status_code, r.text[:300])
        assert "error" in r.json()
        # ... one byte more is refused by nginx before any replica sees it
        r = c.post("/v1/clothe", content=junk + b"\0", headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 413 and "nginx" in r.text, (r.status_code, r.text[:300])


def test_lb_healthcheck_script(lb):
    a = lb["replicas"][0]
    hc = [sys.executable, str(DOCKER / "healthcheck.py")]
    assert subprocess.run(hc + [a.url + "/readyz"], capture_output=True, timeout=10).returncode == 0
    dead = subprocess.run(hc + [f"http://127.0.0.1:{free_port()}/readyz"], capture_output=True, timeout=10)
    assert dead.returncode == 1 and b"not ready" in dead.stderr


def test_lb_replica_killed_during_requests_costs_no_failed_request(lb, example):
    """SIGKILL one replica while it is running a request: nginx retries it on the other."""
    a, b = lb["replicas"]
    _, verts = example
    payload = verts.astype("<f4").tobytes()
    statuses: list[int] = []
    errors: list[str] = []
    stop = threading.Event()

    def client():
        with httpx.Client(base_url=lb["url"], timeout=60) as c:
            while not stop.is_set():
                try:
                    r = c.post("/v1/clothe", params={"num_points": 300}, content=payload,
                               headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})
                    statuses.append(r.status_code)
                    if r.status_code != 200:
                        errors.append(r.text[:200])
                except httpx.HTTPError as e:
                    errors.append(repr(e))

    threads = [threading.Thread(target=client, daemon=True) for _ in range(2)]
    for t in threads:
        t.start()
    deadline = time.time() + 30
    while time.time() < deadline and a.inflight() < 1:
        time.sleep(0.02)
    assert a.inflight() >= 1, "replica A never got a request"
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait(10)
    killed_at = len(statuses)
    deadline = time.time() + 40
    while time.time() < deadline and len(statuses) < killed_at + 4:
        time.sleep(0.1)
    stop.set()
    for t in threads:
        t.join(60)
    assert len(statuses) >= killed_at + 4, f"only {len(statuses) - killed_at} requests after the kill"
    assert not errors and set(statuses) == {200}, f"failed requests: {errors[:3]}"
    # the request that A was running was sent again to B (nginx logs both addresses)
    log = lb["access"].read_text()
    retried = [l for l in log.splitlines() if f"127.0.0.1:{a.port}, 127.0.0.1:{b.port}" in l and "/v1/clothe" in l]
    assert retried, f"no retried request in nginx's log:\n{log[-2000:]}"
