"""Shared fixtures.  The real Anny body is built once per session (about a minute the first time,
cached under ANNY_CACHE_DIR afterwards); tests that need it are marked ``slow`` only by cost,
they always run."""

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
