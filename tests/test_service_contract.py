"""Contract fuzzing (issue 14): schemathesis v4 runs openapi.yaml against a real ``drape serve`` on
loopback -- positive and negative data, every check but one, and the binary bodies of
tests/schemathesis_hooks.py (well-formed and malformed float32 / .npy) -- and must find no 5xx
and no response outside the schema.

The check left out is ``positive_data_acceptance``: openapi.yaml is bundle-independent (the vertex
count, garment names and code sizes are the loaded bundle's), so most schema-valid bodies are
semantically invalid for a given bundle and rightly get a 422 that names what was expected
(which the other checks hold to the Error schema).

Short here (``DRAPE_ST_EXAMPLES`` examples per operation, default 12); ``make soak`` runs more.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.live import ROOT, LiveServer
from tests.service_fixtures import fake_bundle_dir  # noqa: F401

pytest.importorskip("schemathesis", reason="schemathesis (the dev extra) runs the contract fuzzing")


def run_schemathesis(url: str, example: Path, examples: int, out: Path, seed: int = 1,
                     headers: dict | None = None, example_name: str | None = None) -> subprocess.CompletedProcess:
    """``st run`` on openapi.yaml against ``url``; the path parameters the schema cannot know (the
    OIP model name and version, an example's name) come from a schemathesis.toml written to ``out``."""
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or "st"
    out.mkdir(parents=True, exist_ok=True)
    config = out / "schemathesis.toml"
    config.write_text('[parameters]\nmodel_name = "drape"\nversion = "1"\n'
                      + (f'name = "{example_name}"\n' if example_name else ""))
    cmd = [st, "--config-file", str(config), "run", str(ROOT / "openapi.yaml"), "--url", url, "--checks", "all",
           "--exclude-checks", "positive_data_acceptance", "--mode", "all", "-n", str(examples),
           "--seed", str(seed), "--workers", "1", "--no-color", "--request-timeout", "60",
           "--generation-database", "none", "--suppress-health-check", "all",
           "--phases", "examples,coverage,fuzzing", "--report", "junit", "--report-dir", str(out)]
    for k, v in (headers or {}).items():
        cmd += ["-H", f"{k}: {v}"]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.schemathesis_hooks", "DRAPE_ST_EXAMPLE": str(example),
           "PYTHONPATH": str(ROOT)}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


def example_body(url: str, path: Path, headers: dict | None = None) -> tuple[Path, str]:
    """The bundle's first example body as raw float32 at ``path``, and its name."""
    name = httpx.get(url + "/v1/examples", headers=headers).json()["examples"][0]
    path.write_bytes(httpx.get(f"{url}/v1/examples/{name}?format=bin", headers=headers).content)
    return path, name


def junit_counts(report_dir: Path) -> dict:
    """tests / failures / errors of schemathesis' JUnit report."""
    import xml.etree.ElementTree as ET

    (f,) = report_dir.glob("junit*.xml")
    root = ET.parse(f).getroot()
    suites = [root] if root.tag == "testsuite" else list(root)
    return {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors")}


@pytest.mark.parametrize("api_key", [None, "contract-key"])
def test_schemathesis_finds_no_5xx_and_no_schema_violation(fake_bundle_dir, tmp_path, api_key):  # noqa: F811
    settings = {"max_in_flight": 64}
    headers = {}
    if api_key:  # the same contract behind the bearer token (and every 401 must match the schema too)
        settings["api_key"] = api_key
        headers = {"Authorization": f"Bearer {api_key}"}
    with LiveServer(fake_bundle_dir, **settings) as srv:
        ex, name = example_body(srv.url, tmp_path / "example.f32", headers)
        n = int(os.environ.get("DRAPE_ST_EXAMPLES", "12" if api_key is None else "3"))
        r = run_schemathesis(srv.url, ex, n, tmp_path / "report", headers=headers, example_name=name)
        log = srv.log()
    summary = r.stdout[-8000:] + r.stderr[-2000:]
    assert "Traceback" not in log and "Exception" not in log, log[-3000:]
    assert r.returncode == 0, summary
    counts = junit_counts(tmp_path / "report")
    assert counts["tests"] >= 18 and counts["failures"] == 0 and counts["errors"] == 0, (counts, summary)
    assert "Missing test data" not in summary, summary  # every operation was reached, not only its 404s
