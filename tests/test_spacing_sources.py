"""scripts/spacing_sources.py's thinning: one point of each too-close pair goes, the rest stay."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("spacing_sources", ROOT / "scripts" / "spacing_sources.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def test_thinning_drops_one_of_each_close_pair_only():
    m = _module()
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    grid = np.c_[g, np.zeros(len(g))] * 0.01  # a 1 cm lattice: every spacing is the median
    twins = grid[:30] + [0.0005, 0.0, 0.0]  # 30 points 0.5 mm from a lattice point
    pts = np.concatenate([grid, twins])
    keep = m.thinned(pts, 0.3)
    assert keep.sum() == len(grid)  # one of each pair went, nothing else
    assert np.all(keep[30:len(grid)])  # lattice points without a twin all stay
    assert (keep[:30] ^ keep[len(grid):]).all()  # exactly one of each pair
    from drape.metrics import spacing_cv

    assert spacing_cv(pts[keep]) < 0.01 < 0.3 < spacing_cv(pts)  # the lattice again (a twin kept is 0.5 mm off)
