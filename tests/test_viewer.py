"""The browser viewer, end to end: the real service (uvicorn on loopback, the fake bundle's three
garments) opened in Debian's headless Chromium through chromedriver (selenium).  The page must draw a
first cloud (a screenshot with enough non-background pixels), draw a different picture after the
garment is switched, colour by label, play the motion clip through the WebSocket, and log no console
errors.  Also: the served files (vendored three.js with its licence, nothing from the network), and
``drape render`` from the same service.

Chromium and chromedriver come from scripts/install-system-deps.sh (called by ``make test``).
"""

from __future__ import annotations

import io
import os
import re
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.live import LiveServer
from tests.service_fixtures import fake_bundle_dir  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
STATIC = ROOT / "service" / "static" / "viewer"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                  # WebGL on the CPU (SwiftShader) without the deprecation warning; the page is our own
                  "--enable-unsafe-swiftshader", "--window-size=1100,760"]


@pytest.fixture(scope="module")
def server(fake_bundle_dir):  # noqa: F811
    """A real ``drape serve`` of the fake bundle on loopback (:class:`tests.live.LiveServer`)."""
    with LiveServer(fake_bundle_dir, timeout=90, warmup="blocking", threads=0) as srv:
        if srv.proc.poll() is not None:
            pytest.fail(f"server exited with {srv.proc.returncode}:\n{srv.log()[-3000:]}")
        yield {"url": srv.url, "proc": srv.proc}


# ------------------------------------------------------------------------------------ the served files
def test_viewer_files_are_served_and_local(server):
    url = server["url"]
    page = httpx.get(url + "/viewer")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "<canvas" not in page.text and 'id="view"' in page.text
    for name in ("viewer.js", "viewer.css", "vendor/three/three.module.js", "vendor/three/three.core.js",
                 "vendor/three/OrbitControls.js"):
        r = httpx.get(f"{url}/viewer/static/{name}")
        assert r.status_code == 200, name
        want = "text/css" if name.endswith(".css") else "text/javascript"
        assert r.headers["content-type"].startswith(want), (name, r.headers["content-type"])
    lic = httpx.get(url + "/viewer/static/vendor/three/LICENSE")
    assert lic.status_code == 200 and "MIT License" in lic.text
    ver = (STATIC / "vendor" / "three" / "VERSION").read_text()
    assert re.match(r"three \d+\.\d+\.\d+ \(npm\)", ver)
    core = httpx.get(url + "/viewer/static/vendor/three/three.core.js").text
    assert f"REVISION = '{ver.split()[1].split('.')[1]}'" in core  # the vendored build is the recorded version
    # our own files load nothing from another host
    for f in ("index.html", "viewer.js", "viewer.css"):
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", (STATIC / f).read_text()), f
    # only shipped files, no way out of the folder
    for bad in ("../viewer.py", "..%2Fviewer.py", "vendor/../../viewer.py", "nope.js"):
        assert httpx.get(f"{url}/viewer/static/{bad}").status_code == 404, bad
    # not part of the API contract
    assert not any(p.startswith("/viewer") for p in httpx.get(url + "/openapi.json").json()["paths"])


def test_viewer_static_files_ship_with_the_package():
    import fnmatch
    import tomllib

    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["service"]
    shipped = [p.relative_to(ROOT / "service").as_posix() for p in STATIC.rglob("*") if p.is_file()]
    assert shipped
    missing = [p for p in shipped if not any(fnmatch.fnmatch(p, g) and p.count("/") == g.count("/") for g in globs)]
    assert not missing, f"not in [tool.setuptools.package-data] service: {missing}"


def test_viewer_motion_without_rig_is_no_content(server):
    r = httpx.get(server["url"] + "/viewer/motion")
    assert r.status_code == 204 and r.content == b"" and "none" in r.headers["x-drape-motion"]


def test_walk_clip_on_the_anny_rig():
    from drape.template import BodyTemplate
    from service.posing import Rig
    from service.viewer import MOTION_FRAMES, walk_clip

    tpl_path = ROOT / "models" / "assets" / "anny_default.npz"
    if not tpl_path.exists():
        pytest.skip("no Anny template")
    rig = Rig(BodyTemplate.load(tpl_path))
    clip = walk_clip(rig)
    assert clip.shape == (MOTION_FRAMES, rig.tpl.num_verts, 3) and clip.dtype == np.float32
    step = np.linalg.norm(np.diff(clip, axis=0), axis=2).max(axis=1)
    assert (step > 1e-3).all() and (step < 0.1).all()  # it moves every frame, smoothly
    assert np.linalg.norm(clip[0] - clip[-1], axis=1).max() < 0.1  # and loops


# ------------------------------------------------------------------------------------ the browser
def _find(*names) -> str | None:
    for n in names:
        p = shutil.which(n) or (n if os.path.exists(n) else None)
        if p:
            return p
    return None


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium = _find("chromium", "/usr/bin/chromium", "chromium-browser")
    driver_bin = _find("chromedriver", "/usr/bin/chromedriver")
    if not chromium or not driver_bin:
        pytest.fail("chromium and chromedriver are needed: run scripts/install-system-deps.sh (make test does)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for f in CHROMIUM_FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(options=opts, service=Service(driver_bin))
    d.set_page_load_timeout(60)
    yield d
    d.quit()


def _frames(d) -> int:
    return int(d.execute_script("return (window.drapeViewer && window.drapeViewer.frames) || 0"))


def _wait(d, cond, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    status = d.execute_script("return document.getElementById('status').textContent")
    pytest.fail(f"timed out waiting for {what}; viewer status: {status!r}; console: {d.get_log('browser')}")


def _shot(d, name: str = "") -> np.ndarray:
    """The canvas as (H, W, 3) int16; DRAPE_VIEWER_SHOTS=DIR also keeps the page's screenshot as DIR/NAME.png."""
    from PIL import Image

    keep = os.environ.get("DRAPE_VIEWER_SHOTS")
    if keep and name:
        Path(keep).mkdir(parents=True, exist_ok=True)
        d.save_screenshot(str(Path(keep) / f"{name}.png"))
    canvas = d.find_element("css selector", "#view canvas")
    return np.asarray(Image.open(io.BytesIO(canvas.screenshot_as_png)).convert("RGB")).astype(np.int16)


def _drawn(img: np.ndarray) -> np.ndarray:
    return (np.abs(img - 255) > 12).any(axis=2)  # not the white background


def _wait_new_frame(d, before: int, garment: str | None = None, timeout: float = 60):
    def ok():
        g = d.execute_script("return window.drapeViewer.garment")
        return _frames(d) > before and (garment is None or g == garment)

    _wait(d, ok, timeout, f"a new frame ({garment or 'any garment'})")
    d.execute_script("return new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")


def test_viewer_in_headless_chromium(server, browser):
    from selenium.webdriver.support.ui import Select

    d = browser
    garments = [g["name"] for g in httpx.get(server["url"] + "/v1/garments").json()["garments"]]
    d.get(server["url"] + "/viewer")
    _wait(d, lambda: _frames(d) >= 1, 60, "the first frame")
    d.execute_script("return new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    first = _shot(d, "first")
    drawn = _drawn(first)
    assert drawn.mean() > 0.005, f"only {drawn.mean():.2%} of the canvas is drawn"
    ys, xs = np.nonzero(drawn)
    assert np.ptp(ys) > 0.5 * drawn.shape[0], "the body should fill most of the height (camera fitted)"

    # the garment picker lists the bundle's garments; switching changes the picture
    sel = Select(d.find_element("id", "garment"))
    assert [o.get_attribute("value") for o in sel.options] == garments
    current = d.execute_script("return window.drapeViewer.garment")
    other = next(g for g in garments if g != current)
    n = _frames(d)
    sel.select_by_value(other)
    _wait_new_frame(d, n, other)
    second = _shot(d, "garment")
    changed = (np.abs(second - first) > 12).any(axis=2)
    assert changed.mean() > 0.002, f"switching {current} -> {other} changed only {changed.mean():.3%} of the pixels"

    # a 50/50 mix is a third picture, labelled as a mix
    partner = Select(d.find_element("id", "garment-b")).first_selected_option.get_attribute("value")
    assert partner != other  # the mix partner is never the garment itself
    n = _frames(d)
    d.execute_script("const m = document.getElementById('mix'); m.value = 50; m.dispatchEvent(new Event('change'))")
    _wait_new_frame(d, n)
    g = d.execute_script("return window.drapeViewer.garment")
    assert g.startswith("mix"), (g, d.execute_script("return document.getElementById('status').textContent"))
    n = _frames(d)
    d.execute_script("const m = document.getElementById('mix'); m.value = 0; m.dispatchEvent(new Event('change'))")
    _wait_new_frame(d, n, other)

    # colour by label: the generated garment's orange appears
    Select(d.find_element("id", "colour")).select_by_value("label")
    d.execute_script("return new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    lab = _shot(d, "labels")
    orange = (np.abs(lab - [237, 115, 41]) < 20).all(axis=2)
    assert orange.sum() > 50, "no generated (orange) points in label colours"
    Select(d.find_element("id", "colour")).select_by_value("normal")

    # the motion clip through the WebSocket: frames keep coming, the readout shows a rate
    n = _frames(d)
    Select(d.find_element("id", "pose")).select_by_value("motion")
    _wait(d, lambda: _frames(d) >= n + 5, 60, "five streamed frames")
    a = _shot(d, "stream")
    _wait(d, lambda: _frames(d) >= n + 10, 60, "ten streamed frames")
    b = _shot(d)
    assert (np.abs(a - b) > 12).any(axis=2).mean() > 0.001, "the streamed body does not move"
    def fps_text():
        return d.execute_script("return document.getElementById('stat-fps').textContent")

    # the rate appears once the viewer has timed a window of frames (a loaded machine takes longer)
    _wait(d, lambda: re.fullmatch(r"\d+(\.\d)?", fps_text()) is not None, 60, "a frame-rate readout")
    fps = fps_text()
    # the viewer paces its sends at MAX_FPS (30); the readout times arrivals, whose jitter over the
    # first few paced frames can read a little above 30 on a fast machine (CI read 31.7 once)
    assert 0 < float(fps) <= 30 * 1.25, fps
    assert "stream" in d.execute_script("return document.getElementById('status').textContent")

    errors = [e for e in d.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
    assert d.execute_script("return window.drapeViewer.errors") == []


# ------------------------------------------------------------------------------------ drape render from the service
def test_drape_render_from_the_service(server, tmp_path):
    from PIL import Image

    from drape.cli import main

    out = tmp_path / "svc.png"
    assert main(["render", server["url"], "--out", str(out), "--size", "96", "--colour", "label"]) == 0
    img = np.asarray(Image.open(out).convert("RGB")).astype(np.int16)
    assert img.shape[1] == 96 and img.shape[0] > 2 * 96
    assert (np.abs(img - [237, 115, 41]) < 20).all(axis=2).sum() > 20  # generated points, label colours

    # a dataset frame's body clothed by the service, its scan beside (one more column)
    ex = httpx.get(server["url"] + "/v1/examples").json()["examples"][0]
    body = np.frombuffer(httpx.get(f"{server['url']}/v1/examples/{ex}",
                                   headers={"Accept": "application/octet-stream"}).content, "<f4").reshape(-1, 3)
    frame = tmp_path / "frame.npz"
    np.savez(frame, body_verts=body, scan_pc=body + [0.3, 0, 0], scan_n=np.tile([[0.0, -1.0, 0.0]], (len(body), 1)))
    out = tmp_path / "pair.png"
    assert main(["render", server["url"], "--body", str(frame), "--out", str(out), "--size", "96"]) == 0
    pair = np.asarray(Image.open(out).convert("RGB")).astype(np.int16)
    assert pair.shape[1] == 2 * 96
    gt = pair[16:16 + 96, 96:]  # the GT's front panel: normals -y, n*127.5+128 = (128, 0.5, 128)
    drawn = (np.abs(gt - 255) > 12).any(axis=2)
    assert drawn.mean() > 0.01 and (np.abs(gt[drawn] - [128, 1, 128]) < 4).all(axis=1).mean() > 0.9


# ------------------------------------------------------------------------------------ with an API key
def test_viewer_with_an_api_key(fake_bundle_dir, browser, tmp_path):  # noqa: F811
    """DRAPE_API_KEY set: the page and its files load without the key; opened as /viewer?token=KEY it
    keeps the key for the tab, drops it from the address bar and sends it on its API calls (header)
    and on the stream (WebSocket subprotocol) -- a cloud is drawn and the motion clip streams."""
    from selenium.webdriver.support.ui import Select

    from tests.live import LiveServer

    key = "viewer-k3y/+="
    with LiveServer(fake_bundle_dir, api_key=key, log_format="json") as srv:
        d = browser
        d.get(srv.url + "/viewer")  # no key: the page loads, its API calls get 401 and it says so
        _wait(d, lambda: d.execute_script("return window.drapeViewer.errors.length") > 0, 60, "the 401 message")
        assert "401" in d.execute_script("return window.drapeViewer.errors.join(' ')")
        from urllib.parse import quote

        d.get(srv.url + "/viewer?token=" + quote(key))
        _wait(d, lambda: _frames(d) >= 1, 60, "the first frame with the key")
        assert "token" not in d.current_url
        n = _frames(d)
        Select(d.find_element("id", "pose")).select_by_value("motion")
        _wait(d, lambda: _frames(d) >= n + 3, 60, "three streamed frames with the key")
        assert d.execute_script("return window.drapeViewer.errors") == []
        assert srv.metric("drape_rejected_requests_total", {"Authorization": f"Bearer {key}"}) >= 1  # the keyless visit
