"""Shared fixtures.  The real Anny body is built once per session (about a minute the first time,
cached under ANNY_CACHE_DIR afterwards); tests that need it, and the cloth-simulator ones, are
marked ``slow`` only by cost, they always run (``-m "not slow"`` leaves them out locally).

A test skipped because an optional dependency is missing (``pytest.importorskip``) is listed at
the end of every run; with ``CI=1`` (or ``DRAPE_STRICT_DEPS=1``) such a skip fails the run, so a
CI image that lost a dependency cannot pass silently."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ANNY_CACHE_DIR", str(ROOT / ".cache" / "anny"))
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".cache" / "warp"))


@pytest.fixture(scope="session")
def anny_template():
    """The shipped Anny template (models/assets/anny_default.npz)."""
    from drape.template import BodyTemplate

    return BodyTemplate.load(ROOT / "models" / "assets" / "anny_default.npz")


@pytest.fixture(scope="module")
def torch_one_thread():
    """Toy-sized torch work: one thread (more only add overhead on 2 shared cores)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------------ loud skips
_MISSING: list[str] = []


def _missing_dependency(report) -> str | None:
    """The skip reason if ``report`` is a skip for a module that could not be imported."""
    if not report.skipped or not isinstance(report.longrepr, tuple):
        return None
    reason = str(report.longrepr[2])
    if "could not import" in reason or "No module named" in reason or "(the dev extra)" in reason:
        return reason
    return None


def pytest_runtest_logreport(report):
    reason = _missing_dependency(report)
    if reason is not None:
        _MISSING.append(f"{report.nodeid}: {reason}")


def _strict() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes") or os.environ.get("DRAPE_STRICT_DEPS") == "1"


def pytest_terminal_summary(terminalreporter):
    if _MISSING:
        terminalreporter.section("skipped for a missing optional dependency", sep="!", red=True, bold=True)
        for line in _MISSING:
            terminalreporter.write_line(line)
        if _strict():
            terminalreporter.write_line("CI=1: these skips fail the run (install the dev extra: "
                                        "pip install -c constraints.txt -e '.[train,dev]')", red=True)


def pytest_sessionfinish(session, exitstatus):
    if _MISSING and _strict() and exitstatus == 0:
        session.exitstatus = 1
