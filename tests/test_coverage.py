"""Per-frame coverage: the fast rule against its brute-force twin, and the engine applying it."""

from __future__ import annotations

import numpy as np
import pytest

from tests.service_fixtures import fake_bundle_dir  # noqa: F401

from drape.coverage import CoverageRule, inside_body, inside_body_reference, uncovered, uncovered_reference


def _sphere(n, r, rng):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * r, d


def test_uncovered_matches_reference_and_means_what_it_says():
    rng = np.random.default_rng(0)
    gen, gn = _sphere(800, 0.3, rng)  # a garment shell of radius 30 cm, normals outward
    inner, _ = _sphere(200, 0.2, rng)  # a body inside it: behind the garment, covered
    outer, _ = _sphere(200, 0.5, rng)  # a leg that left it: in front of it, uncovered
    cand = np.concatenate([inner, outer])
    rule = CoverageRule()
    got = uncovered(cand, gen, gn, rule)
    np.testing.assert_array_equal(got, uncovered_reference(cand, gen, gn, rule))
    assert not got[:200].any() and got[200:].all()
    assert uncovered(cand, gen[:0], gn[:0]).all()


def test_inside_body_matches_reference_and_keeps_the_outside():
    rng = np.random.default_rng(1)
    body, bn = _sphere(3000, 0.1, rng)
    deep, _ = _sphere(100, 0.08, rng)  # 2 cm inside: dropped
    shallow, _ = _sphere(100, 0.098, rng)  # 2 mm inside: within the tolerance, kept
    out, _ = _sphere(100, 0.13, rng)
    g = np.concatenate([deep, shallow, out])
    got = inside_body(g, body, bn)
    np.testing.assert_array_equal(got, inside_body_reference(g, body, bn))
    assert got[:100].all() and not got[100:].any()


def test_engine_applies_the_rule(fake_bundle_dir):  # noqa: F811
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(fake_bundle_dir)
    off = Engine(b, create_backend("cpu", 1), coverage="off")
    on = Engine(b, create_backend("cpu", 1), coverage=True)
    assert (off.coverage, on.coverage) == ("off", "on")
    v = b.examples["vertices"][0].astype(np.float32)
    g = off.names[-1]
    a = off.run([off.validate_frame(PreparedFrame(v.copy(), off.garment(off._index[g]), num_points=None))])[0]
    c = on.run([on.validate_frame(PreparedFrame(v.copy(), on.garment(on._index[g]), num_points=None))])[0]
    # random weights: the generated garment covers little, so uncovered loose points come back
    assert (a.labels == 1).sum() < (c.labels == 1).sum()
    assert (c.labels == 2).sum() <= (a.labels == 2).sum()
    assert len(c.points) == len(c.normals) == len(c.labels)
    assert a.coverage_points == c.coverage_points == 0  # "on" interleaves them: no stable prefix to name


def test_stable_mode_keeps_the_selection_first_and_appends_the_uncovered_points(fake_bundle_dir):  # noqa: F811
    """coverage="stable" (the service's default): the selection's points first, exactly what "off"
    serves (same order, same values), then uncovered region-2 points (label deformed) of at most
    COVERAGE_CANDIDATES candidates, whose test is the rule's on every COVERAGE_GEN_STRIDE-th generated
    point; every generated point stays.  The same on the concurrent engine (test + decoding in the
    generator's thread) and sequentially; a frame served with coverage=False (OIP batches) has none."""
    from drape.coverage import uncovered
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import COVERAGE_CANDIDATES, COVERAGE_GEN_STRIDE, Engine, PreparedFrame

    b = Bundle.load(fake_bundle_dir)
    off = Engine(b, create_backend("cpu", 1), coverage=False)
    v = b.examples["vertices"][0].astype(np.float32)
    g = off.names[-1]
    for n in (None, 300):
        a = off.run([off.validate_frame(PreparedFrame(v.copy(), off.garment(off._index[g]), num_points=n))])[0]
        for concurrent in (False, True):
            st = Engine(b, create_backend("cpu", 1), coverage="stable", concurrent=concurrent)
            f = st.validate_frame(PreparedFrame(v.copy(), st.garment(st._index[g]), num_points=n))
            c = st.run([f])[0]
            k = len(a.points)
            assert c.coverage_points == len(c.points) - k > 0
            np.testing.assert_array_equal(c.points[:k], a.points)
            np.testing.assert_array_equal(c.normals[:k], a.normals)
            np.testing.assert_array_equal(c.labels[:k], a.labels)
            assert (c.labels[k:] == 1).all()
            # the same points as the rule's test on the candidates (the reference: drape.coverage.uncovered)
            s = st.served(f)
            cand = st._candidates(f.garment, s, COVERAGE_CANDIDATES)
            assert len(cand) <= COVERAGE_CANDIDATES
            fr = __import__("drape.normalise", fromlist=["body_frame"]).body_frame(v, st.tpl, st.undo_yaw)
            posed = fr.to_local(v)
            gen = st.sessions["generator"].run({"cano_verts": st._canon_default[None], "posed_verts": posed[None],
                                                "code_global": f.garment.code_global[None].astype(np.float32),
                                                "grid": __import__("drape.bundle_format", fromlist=["unit_grid"]).unit_grid(
                                                    f.garment.num_generated // st.K)})
            rows = (np.arange(f.garment.num_generated) if s.gen_rows is None else s.gen_rows)[::COVERAGE_GEN_STRIDE]
            ids = cand[uncovered(st.tpl.points_on(posed, ids=cand), gen["points"][0][rows], gen["normals"][0][rows])]
            assert len(ids) == c.coverage_points
            # each kept point within kept_reach of its naked posed point (drape.coverage.limit_reach)
            naked = fr.to_world(st.tpl.points_on(posed, ids=ids))
            assert np.linalg.norm(c.points[k:] - naked, axis=1).max() <= st.kept_reach + 1e-5
            assert st.run([f], coverage=False)[0].coverage_points == 0


@pytest.mark.parametrize("mode", ["beside", "end", "auto: pool first", "auto: caller first"])
def test_concurrent_stable_engine_restores_beside_the_coverage_test(monkeypatch, mode):
    """The concurrent engine in the stable mode restores the body and generated points to the world
    frame while the generator's thread runs the coverage test ("beside": Engine._world_blocks; the
    frame's timings carry restore_overlap), or once at the end into the answer's buffer ("end":
    Engine._world_answer, restore_direct), or ("auto") the generator's thread, through first, writes
    its rows into the answer's buffer while the calling thread writes the body's
    (Engine._restore_generated: restore_generated and restore_direct), the calling thread, through
    first, restores beside: every way bit for bit the answers of merging, then restoring, alone and
    in a batch of two garments (the default bundle: a decoder of the points asked for, as served)."""
    import threading
    import time

    from pathlib import Path

    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(Path(__file__).resolve().parents[1] / "models" / "bundles" / "default")
    eng = Engine(b, create_backend("cpu", 1), coverage="stable", concurrent=True)
    eng.restore_mode = mode.split(":")[0]
    stage = {"beside": "restore_overlap", "end": "restore_direct", "auto: pool first": "restore_direct",
             "auto: caller first": "restore_overlap"}[mode]
    if mode.startswith("auto"):  # a slow graph on one side decides which thread is through first
        slow = "shape_decoder" if mode == "auto: pool first" else "generator"
        sess = eng.sessions[slow]
        run = sess.run

        def slowed(feeds, _run=run):
            if slow == "generator" or threading.current_thread() is threading.main_thread():
                time.sleep(0.3)
            return _run(feeds)
        sess.run = slowed
    vs = [b.examples["vertices"][i].astype(np.float32) for i in range(2)]

    def frames():
        return [eng.validate_frame(PreparedFrame(v.copy(), eng.garment(i % len(eng.names)), num_points=n))
                for i, (v, n) in enumerate(zip(vs, (None, 300)))]
    batch = eng.run(frames())
    alone = [eng.run([f])[0] for f in frames()]
    assert all(stage in o.timings_ms for o in batch + alone)
    assert not any(s in o.timings_ms for o in batch + alone for s in ("restore_overlap", "restore_direct") if s != stage)
    assert all(("restore_generated" in o.timings_ms) == (mode == "auto: pool first") for o in batch + alone)
    plain = Engine._forward
    monkeypatch.setattr(Engine, "_forward", lambda self, *a, **kw: plain(self, *a, **{**kw, "world": None}))
    ref = [eng.run([f])[0] for f in frames()]
    assert not any(s in o.timings_ms for o in ref for s in ("restore_overlap", "restore_direct"))
    for x, y, z in zip(batch, alone, ref):
        assert x.coverage_points == y.coverage_points == z.coverage_points
        for a in ("points", "normals", "labels"):
            np.testing.assert_array_equal(getattr(y, a), getattr(z, a))
            np.testing.assert_array_equal(getattr(x, a), getattr(z, a))


def test_coverage_setting_reads_modes_and_booleans(monkeypatch):
    from service.settings import Settings

    assert Settings().coverage == "stable"
    for raw, mode in (("1", "on"), ("true", "on"), ("0", "off"), ("False", "off"), ("stable", "stable"), ("ON", "on")):
        monkeypatch.setenv("DRAPE_COVERAGE", raw)
        assert Settings().coverage == mode
    monkeypatch.setenv("DRAPE_COVERAGE", "sometimes")
    with __import__("pytest").raises(Exception, match="coverage"):
        Settings()


def test_training_loss_sees_the_served_candidates():
    torch = __import__("pytest").importorskip("torch")
    from models.losses import apply_coverage

    rng = np.random.default_rng(3)
    gen, gn = _sphere(500, 0.3, rng)
    inner, _ = _sphere(4, 0.2, rng)  # covered: replaced by generated points
    outer, on = _sphere(4, 0.5, rng)  # uncovered: kept as deformed body points
    body = np.concatenate([rng.normal(size=(6, 3)), inner, outer])
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))[None]  # noqa: E731
    out = {"body_points": t(body).requires_grad_(), "body_normals": t(np.tile([0, 0, 1.0], (14, 1))),
           "body_offsets": t(np.ones((14, 3))), "gen_points": t(gen).requires_grad_(), "gen_normals": t(gn)}
    res = apply_coverage(out, 6)
    bp = res["body_points"][0].detach().numpy()
    assert res["body_points"].shape == (1, 14, 3) and float(res["coverage_kept"]) == 0.5
    np.testing.assert_allclose(bp[:6], body[:6], atol=1e-6)
    # kept: within kept_reach of the naked body (body_points - body_offsets), along the offset
    from drape.coverage import DEFAULT_RULE

    np.testing.assert_allclose(bp[10:], outer - 1 + DEFAULT_RULE.kept_reach / np.sqrt(3), atol=1e-6)
    d = np.linalg.norm(gen[None] - bp[6:10, None], axis=-1).min(1)
    assert d.max() < 1e-6, "covered candidates become their nearest generated points"
    assert (res["body_offsets"][0, 6:10] == 0).all()
    res["body_points"].sum().backward()  # gradients reach both the kept body rows and the generator
    assert out["gen_points"].grad.abs().sum() > 0 and out["body_points"].grad[0, 10:].abs().sum() > 0


def test_limit_reach_matches_reference_and_keeps_near_points():
    from drape.coverage import limit_reach, limit_reach_reference

    rng = np.random.default_rng(4)
    naked = rng.normal(size=(300, 3)).astype(np.float32)
    pts = (naked + rng.normal(scale=0.03, size=(300, 3))).astype(np.float32)
    out = limit_reach(pts, naked, 0.02)
    np.testing.assert_allclose(out, limit_reach_reference(pts, naked, 0.02), atol=1e-6)
    d0, d1 = np.linalg.norm(pts - naked, axis=1), np.linalg.norm(out - naked, axis=1)
    assert (d1 <= 0.02 + 1e-6).all() and np.array_equal(out[d0 <= 0.02], pts[d0 <= 0.02])
    # along the offset: the direction is kept
    far = d0 > 0.02
    cos = ((out - naked)[far] * (pts - naked)[far]).sum(1) / (d0[far] * d1[far])
    assert (cos > 0.9999).all()
    assert limit_reach(pts, naked, 0.0) is not None and np.array_equal(limit_reach(pts, naked, 0.0), pts)
    assert limit_reach(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)).shape == (0, 3)


def test_nearest_within_backends_agree_with_brute_force():
    """pykdtree (served) and scipy's cKDTree (the fallback) give the brute-force nearest point within
    the bound, and inf beyond it; the query adds no OpenMP worker threads."""
    import os
    import threading

    from drape.coverage import nearest_within

    rng = np.random.default_rng(3)
    pts = rng.normal(0, 0.3, (5000, 3)).astype(np.float32)
    q = rng.normal(0, 0.4, (700, 3)).astype(np.float32)
    full = np.linalg.norm(q[:, None, :].astype(np.float64) - pts[None].astype(np.float64), axis=2)
    want_i, want_d = full.argmin(1), full.min(1)
    for backend in ("pykdtree", "scipy"):
        d, i = nearest_within(pts, q, 0.05, backend=backend)
        near = want_d < 0.05
        np.testing.assert_array_equal(np.isfinite(d), near)
        np.testing.assert_array_equal(i[near], want_i[near])
        np.testing.assert_allclose(d[near], want_d[near], rtol=1e-5, atol=1e-7)
        assert i.dtype == np.int64
        d0, _ = nearest_within(pts[:0], q, 0.05, backend=backend)
        assert np.isinf(d0).all()
    if not os.path.isdir("/proc/self/task"):
        return
    counts = []

    def query():  # a fresh thread, as the engine's pool thread: its query is a team of one
        counts.append(len(os.listdir("/proc/self/task")))
        nearest_within(pts, q, 0.05)
        counts.append(len(os.listdir("/proc/self/task")))
    t = threading.Thread(target=query)
    t.start()
    t.join()
    assert counts[1] == counts[0]


def test_nearest_within_puts_every_openmp_runtime_back():
    """The query holds every loaded OpenMP runtime to one thread (pykdtree's regions may run in a
    runtime loaded before its own, torch's in ``drape eval``) and then restores each one's setting on
    the calling thread, so a later torch op there keeps its threads; in a process that imported torch
    first the query starts no worker either."""
    import subprocess
    import sys
    from pathlib import Path

    import pytest

    from drape.coverage import _openmp_runtimes, nearest_within

    rng = np.random.default_rng(4)
    pts = rng.normal(0, 0.3, (3000, 3)).astype(np.float32)
    nearest_within(pts, pts[:10], 0.05)  # finds the runtimes
    before = [c.num_threads for c in _openmp_runtimes()]
    nearest_within(pts, pts[:500], 0.05)
    assert [c.num_threads for c in _openmp_runtimes()] == before
    pytest.importorskip("torch")
    if not Path("/proc/self/task").is_dir():
        return
    code = (
        "import os, threading, numpy as np, torch\n"
        "from drape.coverage import nearest_within\n"
        "p = np.random.default_rng(0).normal(0, .3, (5000, 3)).astype(np.float32)\n"
        "n = []\n"
        "def q():\n"
        "    n.append(len(os.listdir('/proc/self/task'))); nearest_within(p, p[:700], .05)\n"
        "    n.append(len(os.listdir('/proc/self/task')))\n"
        "t = threading.Thread(target=q); t.start(); t.join(); print(n[1] - n[0], torch.get_num_threads())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1], check=True).stdout.split()
    assert out[0] == "0", out  # no OpenMP worker started by the query
