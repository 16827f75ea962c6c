"""drape.merge: merging, farthest point sampling (fpsample vs the reference loop), stable selection."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from drape.merge import (LABEL_DEFORMED, LABEL_GENERATED, LABEL_UNCLOTHED, StableSelector, body_point_mask,
                         farthest_point_sample, farthest_point_sample_fast, farthest_point_sample_reference,
                         farthest_point_sample_tolerant,
                         frame_jitter, merge, merged_count, select_fps)


def _cloud(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def test_merge_labels_and_order():
    rng = np.random.default_rng(0)
    P, G = 50, 16
    cut = rng.integers(0, 3, P).astype(np.uint8)
    bp, bn = _cloud(P, 1), _cloud(P, 2)
    gp, gn = _cloud(G, 3), _cloud(G, 4)
    m = merge(bp, bn, cut, gp, gn)
    keep = cut != 2
    assert len(m) == keep.sum() + G == merged_count(cut, G)
    np.testing.assert_array_equal(m.points[:keep.sum()], bp[keep])  # body points in template order first
    np.testing.assert_array_equal(m.points[keep.sum():], gp)  # then the generator's, in order
    np.testing.assert_array_equal(m.labels[:keep.sum()], np.where(cut[keep] == 0, LABEL_UNCLOTHED, LABEL_DEFORMED))
    assert (m.labels[keep.sum():] == LABEL_GENERATED).all()
    assert m.points.dtype == np.float32 and m.labels.dtype == np.uint8
    # other variants
    d = merge(bp, bn, cut, gp, gn, variant="deform-only")
    assert len(d) == P == merged_count(cut, G, "deform-only") and (d.labels != LABEL_GENERATED).all()
    n = merge(bp, bn, cut, gp, gn, variant="no-cutmap")
    assert len(n) == P + G and (n.labels[:P][cut == 2] == LABEL_DEFORMED).all()
    assert body_point_mask(cut, "no-cutmap").all()
    with pytest.raises(ValueError, match="variant"):
        merge(bp, bn, cut, gp, gn, variant="nope")
    with pytest.raises(ValueError, match="must be"):
        merge(bp[:10], bn, cut)


@pytest.mark.parametrize("N,n,start", [(400, 100, 0), (2500, 700, 0), (300, 299, 5), (50, 1, 3), (60, 60, 0)])
def test_fpsample_equals_reference(N, n, start):
    p = _cloud(N, N)
    a = farthest_point_sample(p, n, start)
    b = farthest_point_sample_reference(p, n, start)
    np.testing.assert_array_equal(a, b)
    assert a[0] == start and len(set(a.tolist())) == n


def _symmetric_patches(k: int = 8, m: int = 6, jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    """k copies of one m x m grid around a circle: FPS distances tie exactly (as in the fake bundle's
    generator); ``jitter`` adds a last-bit-sized perturbation like another backend's rounding."""
    g = np.stack(np.meshgrid(np.linspace(0, 0.08, m), np.linspace(0, 0.15, m)), -1).reshape(-1, 2)
    a = np.linspace(0, 2 * np.pi, k, endpoint=False)
    c = np.stack([0.25 * np.cos(a), 0.25 * np.sin(a), np.full(k, -0.2)], 1)
    p = (c[:, None] + np.concatenate([g, np.zeros((len(g), 1))], 1)[None]).reshape(-1, 3).astype(np.float32)
    if jitter:
        p = p + np.random.default_rng(seed).normal(0, jitter, p.shape).astype(np.float32)
    return p


@pytest.mark.parametrize("N,n,start,tol", [(400, 100, 0, 1e-6), (900, 300, 3, 1e-6), (300, 299, 5, 0.05),
                                           (50, 50, 0, 1e-6), (200, 60, 0, 0.0)])
def test_tolerant_fps_equals_reference(N, n, start, tol):
    for p in (_cloud(N, N), _symmetric_patches()[:N]):
        n1 = min(n, len(p))
        np.testing.assert_array_equal(farthest_point_sample_tolerant(p, n1, start, tol),
                                      farthest_point_sample_reference(p, n1, start, tol))


def test_tolerant_fps_is_exact_fps_on_random_points():
    p = _cloud(1500, 11)
    np.testing.assert_array_equal(farthest_point_sample_tolerant(p, 500), farthest_point_sample(p, 500))


def test_tolerant_fps_ignores_last_bit_differences_at_ties():
    """The OpenVINO golden discrepancy: exact ties broken the other way by a 1e-8 m difference change
    plain FPS's subset; the tolerant one (what select_fps runs) picks the same points."""
    a, b = _symmetric_patches(), _symmetric_patches(jitter=3e-8, seed=1)  # ~1 ulp at 0.3 m
    exact = [farthest_point_sample_reference(x, 120) for x in (a, b)]
    assert (exact[0] != exact[1]).any()  # the failure being fixed
    np.testing.assert_array_equal(farthest_point_sample_tolerant(a, 120), farthest_point_sample_tolerant(b, 120))
    np.testing.assert_array_equal(select_fps(a, 120), select_fps(b, 120))


def test_fps_is_farthest_point_sampling():
    p = _cloud(300, 7)
    idx = farthest_point_sample_reference(p, 30)
    for i in range(1, 30):  # each pick maximises the distance to the picks before it
        d = np.linalg.norm(p[:, None] - p[idx[:i]][None], axis=-1).min(1)
        assert d[idx[i]] == pytest.approx(d.max(), rel=1e-6)


def test_fast_fps_quality():
    from scipy.spatial import cKDTree

    p = np.random.default_rng(3).random((20000, 3)).astype(np.float32)
    for n in (500, 5000):
        fast = farthest_point_sample_fast(p, n)
        exact = farthest_point_sample(p, n)
        assert len(np.unique(fast)) == n and (np.diff(fast) > 0).all()
        cover = [cKDTree(p[s]).query(p)[0].max() for s in (fast, exact)]
        assert cover[0] < 1.1 * cover[1], cover  # covering radius within 10% of exact FPS
    assert (farthest_point_sample_fast(p[:10], 10) == np.arange(10)).all()


def test_select_fps_and_counts():
    p = _cloud(1000)
    assert (select_fps(p, None) == np.arange(1000)).all()
    assert (select_fps(p, 5000) == np.arange(1000)).all()
    s = select_fps(p, 100)
    assert len(s) == 100 and (np.diff(s) > 0).all()
    with pytest.raises(ValueError, match="1 <= n"):
        farthest_point_sample(p, 0)


def test_stable_selector_caches_and_is_thread_safe():
    sel = StableSelector(capacity=2)
    calls = []

    def rest():
        calls.append(1)
        return _cloud(500)

    out = []
    threads = [threading.Thread(target=lambda: out.append(sel.get("g", rest, 50))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and sel.computed == 1
    assert all((o == out[0]).all() for o in out)
    assert not out[0].flags.writeable
    sel.get("g", rest, 60)  # another n is another subset
    sel.get("h", rest, 50)  # evicts the oldest (capacity 2)
    assert len(sel) == 2 and len(calls) == 3
    sel.get("g", rest, 50)
    assert len(calls) == 4


def test_frame_jitter():
    a = np.zeros((10, 3))
    b = a + [0.003, 0.004, 0]
    assert frame_jitter([a, b, a]) == pytest.approx(0.005)
    assert frame_jitter([a]) == 0.0
