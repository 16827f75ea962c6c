"""Security (issue 14, SECURITY.md): with DRAPE_API_KEY every route but the health probes and the
viewer's page and static files needs the bearer token; the viewer passes it on; the WebSocket takes
it as a subprotocol or ``?token=``; CORS only for configured origins; size limits before parsing;
nothing in the project unpickles outside the restricted ReSynth reader; the container is non-root.
"""

from __future__ import annotations

import base64
import hmac
import json
import re
from pathlib import Path

import pytest
from starlette.websockets import WebSocketDisconnect

from service import middleware
from tests.service_fixtures import fake_bundle_dir, make_client  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
KEY = "k3y-/+==.~x"  # not a plain token: base64 and URL specials travel too


def _fill(path: str) -> str:
    """A concrete URL for a route path (path parameters filled with plausible values)."""
    return (path.replace("{model_name}", "drape").replace("{version}", "1").replace("{name}", "x")
            .replace("{path:path}", "viewer.js"))


def routes(app_routes):
    """Every route of the app, included routers opened (FastAPI wraps them)."""
    for r in app_routes:
        inner = getattr(r, "original_router", None)
        if inner is not None:
            yield from routes(inner.routes)
        else:
            yield r


@pytest.fixture(scope="module")
def client(fake_bundle_dir):  # noqa: F811
    with make_client(fake_bundle_dir, api_key=KEY, cors_origins=["http://viewer.example"]) as c:
        yield c


def test_every_route_but_the_probes_and_viewer_page_needs_the_token(client):
    public = {"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/viewer", "/viewer/",
              "/viewer/static/{path:path}"}
    seen = 0
    for route in routes(client.app.routes):
        methods = sorted(getattr(route, "methods", None) or [])
        if not methods:  # the WebSocket, below
            continue
        for m in methods:
            if m in ("HEAD", "OPTIONS"):
                continue
            url = _fill(route.path)
            r = client.request(m, url)
            seen += 1
            if route.path in public:
                assert r.status_code != 401, (m, url)
            else:
                assert r.status_code == 401, (m, url, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer"
                assert r.json()["error"] == "unauthorized"
                wrong = client.request(m, url, headers={"Authorization": "Bearer " + KEY[:-1]})
                assert wrong.status_code == 401, (m, url)
                right = client.request(m, url, headers={"Authorization": "Bearer " + KEY})
                assert right.status_code != 401, (m, url)
    assert seen >= 20


def test_comparison_is_constant_time():
    """The token is compared with hmac.compare_digest (its time does not depend on where it differs)."""
    src = (ROOT / "service" / "middleware.py").read_text()
    assert "hmac.compare_digest(" in src
    assert not re.search(r"token\s*==|==\s*token|key\.get_secret_value\(\)\s*==", src)
    assert hmac.compare_digest  # noqa: the function the middleware uses


def test_websocket_token_by_subprotocol_or_query(client):
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/v1/stream") as ws:
            ws.receive_text()
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/v1/stream", subprotocols=["drape.v1", "drape.bearer.d3Jvbmc"]) as ws:
            ws.receive_text()
    b64 = base64.urlsafe_b64encode(KEY.encode()).decode().rstrip("=")
    with client.websocket_connect("/v1/stream", subprotocols=[middleware.WS_PROTOCOL,
                                                              middleware.WS_BEARER_PREFIX + b64]) as ws:
        assert ws.accepted_subprotocol == "drape.v1"
        assert json.loads(ws.receive_text())["type"] == "config"
    from urllib.parse import quote

    with client.websocket_connect("/v1/stream?token=" + quote(KEY)) as ws:
        assert json.loads(ws.receive_text())["type"] == "config"


def test_viewer_page_is_public_and_passes_the_key(client):
    page = client.get("/viewer")
    assert page.status_code == 200 and 'name="referrer" content="no-referrer"' in page.text
    js = client.get("/viewer/static/viewer.js")
    assert js.status_code == 200
    # the page reads ?token=, sends it as Authorization on its API calls and as a subprotocol on the stream
    assert 'searchParams.get("token")' in js.text and "Authorization: `Bearer ${TOKEN}`" in js.text
    assert '"drape.v1", `drape.bearer.${b64url(TOKEN)}`' in js.text
    assert js.text.count("auth({") >= 3  # getJSON, getFloats, the clothe POST
    assert client.get("/viewer/motion").status_code == 401  # its data calls are not public
    # public only for the shipped files: a path that climbs out is a 404, not a file
    assert client.get("/viewer/static/%2e%2e/%2e%2e/settings.py").status_code == 404
    assert client.get("/settings.py").status_code == 401


def test_cors_only_for_configured_origins(client):
    ok = client.options("/v1/clothe", headers={"origin": "http://viewer.example", "access-control-request-method": "POST",
                                               "access-control-request-headers": "authorization"})
    assert ok.headers.get("access-control-allow-origin") == "http://viewer.example"
    no = client.options("/v1/clothe", headers={"origin": "http://evil.example", "access-control-request-method": "POST"})
    assert "access-control-allow-origin" not in no.headers
    r = client.get("/healthz", headers={"origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers


def test_no_cors_headers_without_configured_origins(fake_bundle_dir):  # noqa: F811
    with make_client(fake_bundle_dir) as c:
        r = c.get("/healthz", headers={"origin": "http://viewer.example"})
        assert "access-control-allow-origin" not in r.headers


def test_size_limit_before_parsing(fake_bundle_dir, monkeypatch):  # noqa: F811
    """A body over DRAPE_MAX_BODY_BYTES is refused before any decoder runs."""
    from service import formats as fm

    called = []
    for name in ("loads_json", "decode_raw", "decode_npy"):
        orig = getattr(fm, name)
        monkeypatch.setattr(fm, name, lambda *a, _o=orig, _n=name, **k: called.append(_n) or _o(*a, **k))
    with make_client(fake_bundle_dir, max_body_bytes=4096) as c:
        r = c.post("/v1/clothe", content=b"[" * 5000, headers={"Content-Type": "application/json"})
        assert r.status_code == 413 and "DRAPE_MAX_BODY_BYTES" in r.json()["detail"]
        r = c.post("/v1/clothe", content=(b"\0" * 1000 for _ in range(6)),
                   headers={"Content-Type": "application/octet-stream"})  # chunked: no Content-Length
        assert r.status_code == 413
    assert called == []


#: calls that unpickle: (module or object name, function) -> the keyword that makes it safe, if any
_UNPICKLING = {("pickle", "load"), ("pickle", "loads"), ("joblib", "load"), ("dill", "load"), ("dill", "loads"),
               ("cloudpickle", "load"), ("cloudpickle", "loads"), ("pd", "read_pickle"), ("pandas", "read_pickle"),
               ("shelve", "open"), ("marshal", "load"), ("marshal", "loads")}
#: the restricted ReSynth reader: an Unpickler that rebuilds numpy arrays and plain containers only
RESYNTH = "models/resynth.py"


def _unpickling_calls(tree) -> list[tuple[int, str]]:
    import ast

    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and any("Unpickler" in ast.unparse(b) for b in node.bases):
            out.append((node.lineno, f"class {node.name}({', '.join(ast.unparse(b) for b in node.bases)})"))
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = ast.unparse(f)
        kw = {k.arg: k.value for k in node.keywords}
        owner, _, attr = name.rpartition(".")
        if (owner.split(".")[-1], attr) in _UNPICKLING or attr == "Unpickler":
            out.append((node.lineno, name))
        elif attr == "load" and owner in ("np", "numpy"):
            v = kw.get("allow_pickle")
            if v is not None and not (isinstance(v, ast.Constant) and v.value is False):
                out.append((node.lineno, f"{name}(allow_pickle={ast.unparse(v)})"))
        elif attr == "load" and owner == "torch":
            v = kw.get("weights_only")
            if not (isinstance(v, ast.Constant) and v.value is True):
                out.append((node.lineno, f"{name}(weights_only={ast.unparse(v) if v else 'default'})"))
    return out


def test_nothing_unpickles_outside_the_restricted_resynth_reader():
    """Parsed, not grepped: np.load(allow_pickle=...) other than False, torch.load without
    weights_only=True, pickle/joblib/dill/... loads and Unpickler subclasses, anywhere but ReSynth's
    reader (writing a pickle, as the hostile-input tests do, is not loading one)."""
    import ast

    hits = []
    for folder in ("drape", "service", "models", "export", "scripts", "tests", "docker"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            if rel == RESYNTH:
                continue
            for line, what in _unpickling_calls(ast.parse(f.read_text(errors="replace"))):
                hits.append(f"{rel}:{line}: {what}")
    assert hits == [], "pickle loading outside " + RESYNTH + ":\n" + "\n".join(hits)
    found = _unpickling_calls(ast.parse((ROOT / RESYNTH).read_text()))
    assert [w for _, w in found] == ["class _ArraysOnly(pickle.Unpickler)"], found  # the one, and it is restricted
    assert "def find_class" in (ROOT / RESYNTH).read_text()


def test_the_unpickling_scan_can_fail():
    import ast

    src = ("import numpy as np, pickle, torch\nnp.load(f, allow_pickle=True)\npickle.loads(b)\n"
           "torch.load(p)\ntorch.load(p, weights_only=True)\nnp.load(f)\nnp.save(f, a, allow_pickle=True)\n")
    assert [line for line, _ in _unpickling_calls(ast.parse(src))] == [2, 3, 4]


def test_container_runs_as_a_non_root_user():
    df = (ROOT / "docker" / "Dockerfile").read_text()
    stages = re.split(r"(?m)^FROM ", df)
    runtime = next(s for s in stages if s.split()[2:3] == ["runtime"] or " AS runtime" in s.split("\n")[0])
    users = re.findall(r"(?m)^USER (\S+)", runtime)
    assert users and users[-1] not in ("root", "0"), users
    last = stages[-1]  # the default target
    assert "runtime" in last.split("\n")[0]
    for s in stages[1:]:  # every stage that ends up running the server ends as a non-root user
        u = re.findall(r"(?m)^USER (\S+)", s)
        if "ENTRYPOINT" in s or (u and s.split("\n")[0].split()[-1] in ("gpu",)):
            assert u[-1] != "root", s.split("\n")[0]
