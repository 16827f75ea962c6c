"""tests/conftest.py makes a skip for a missing optional dependency loud: listed at the end of every
run, and a failure of the run under CI=1."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run(tmp_path: Path, ci: bool) -> subprocess.CompletedProcess:
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_dep.py").write_text("import pytest\n\n\ndef test_needs_it():\n"
                                          "    pytest.importorskip('drape_no_such_module')\n\n\n"
                                          "def test_plain_skip():\n    pytest.skip('not today')\n")
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "DRAPE_STRICT_DEPS")}
    if ci:
        env["CI"] = "1"
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


def test_missing_dependency_skip_is_listed_and_fails_under_ci(tmp_path):
    local = _run(tmp_path, ci=False)
    assert local.returncode == 0, local.stdout
    assert "skipped for a missing optional dependency" in local.stdout
    assert "test_needs_it" in local.stdout.split("skipped for a missing optional dependency")[1]
    ci = _run(tmp_path, ci=True)
    assert ci.returncode == 1, ci.stdout
    assert "CI=1: these skips fail the run" in ci.stdout
    # a plain skip is not a missing dependency
    assert "test_plain_skip" not in ci.stdout.split("skipped for a missing optional dependency")[1].split("CI=1")[0]
