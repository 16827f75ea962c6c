"""The concurrent engine (the generator beside the vtransf estimate, pose encoder and decoder; the
decoder in chunks that a pool thread joins once the generator is done) returns what the sequential
one does, and DRAPE_CONCURRENT decides it as documented."""

from __future__ import annotations

import numpy as np
import pytest

from tests.service_fixtures import fake_bundle_dir  # noqa: F401


@pytest.mark.parametrize("coverage", [False, True])
def test_concurrent_engine_matches_the_sequential_one(fake_bundle_dir, coverage):  # noqa: F811
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(fake_bundle_dir)
    seq = Engine(b, create_backend("cpu", 1), coverage=coverage)
    con = Engine(b, create_backend("cpu", 1), coverage=coverage, concurrent=True)
    assert con.describe()["concurrent"] and not seq.describe()["concurrent"]
    vs = [v.astype(np.float32) for v in b.examples["vertices"][:2]]

    def frames(e):  # a batch of two bodies, two garments, both selections
        return [e.validate_frame(PreparedFrame(vs[0].copy(), e.garment(0))),
                e.validate_frame(PreparedFrame(vs[1 % len(vs)].copy(), e.garment(len(e.names) - 1),
                                               num_points=None, selection="fps"))]

    for _ in range(2):  # the first run also builds the stable subsets (through the same path)
        a, c = seq.run(frames(seq)), con.run(frames(con))
        for x, y in zip(a, c):
            np.testing.assert_allclose(y.points, x.points, atol=1e-6)
            np.testing.assert_allclose(y.normals, x.normals, atol=1e-5)
            np.testing.assert_array_equal(y.labels, x.labels)
            for stage in ("vtransf", "pose_encoder", "shape_decoder", "generator", "merge", "total"):
                assert stage in y.timings_ms, (stage, y.timings_ms)
    con._pool.shutdown()


def test_split_decoder_matches_the_whole_decode():
    """The default bundle (a gathering decoder): the concurrent engine decodes the served body points
    in chunks shared with a pool thread; the clouds equal one whole decode."""
    from pathlib import Path

    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(Path(__file__).resolve().parents[1] / "models" / "bundles" / "default")
    con = Engine(b, create_backend("cpu", 1), concurrent=True)
    assert con.gathers and con.split_decoder
    sizes = []
    dec = con.sessions["shape_decoder"]
    run = dec.run

    def counted(feeds):
        sizes.append(len(feeds["point_idx"]))
        return run(feeds)

    dec.run = counted
    v = b.examples["vertices"][0].astype(np.float32)
    con.run([con.validate_frame(PreparedFrame(v.copy(), con.garment(0)))])  # builds the stable subset first
    out = {}
    for split in (False, True, False, True):
        con.split_decoder = split
        sizes.clear()
        out[split] = con.run([con.validate_frame(PreparedFrame(v.copy(), con.garment(0)))])[0]
        if split:  # decode_chunks chunks, sizes differing by at most one
            assert len(sizes) == con.decode_chunks and max(sizes) - min(sizes) <= 1, sizes
            assert sum(sizes) >= 2 * con.min_split, sizes
        else:
            assert len(sizes) == 1, sizes
    np.testing.assert_allclose(out[True].points, out[False].points, atol=1e-6)
    np.testing.assert_allclose(out[True].normals, out[False].normals, atol=1e-5)
    np.testing.assert_array_equal(out[True].labels, out[False].labels)
    con._pool.shutdown()


def test_the_pool_thread_joins_the_decoder_only_after_the_generator():
    """While the generator runs (made slow here), the calling thread decodes every chunk itself and
    the pose encoder runs in the calling thread too: two threads on two cores, never three graphs."""
    import threading
    import time
    from pathlib import Path

    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(Path(__file__).resolve().parents[1] / "models" / "bundles" / "default")
    con = Engine(b, create_backend("cpu", 1), concurrent=True, coverage="stable")
    v = b.examples["vertices"][0].astype(np.float32)
    con.run([con.validate_frame(PreparedFrame(v.copy(), con.garment(0)))])  # the stable subset first
    where = []
    for name in ("shape_decoder", "pose_encoder", "generator"):
        sess = con.sessions[name]

        def traced(feeds, _run=sess.run, _name=name):
            if _name == "generator":
                time.sleep(1.0)  # far longer than the calling thread needs for every chunk
            where.append((_name, threading.current_thread() is threading.main_thread(), len(feeds.get("point_idx", []))))
            return _run(feeds)

        sess.run = traced
    out = con.run([con.validate_frame(PreparedFrame(v.copy(), con.garment(0)))])[0]
    chunks = [w for w in where if w[0] == "shape_decoder" and w[1]]
    assert len(chunks) == con.decode_chunks, where  # every chunk on the calling thread
    assert ("pose_encoder", True, 0) in where and ("generator", False, 0) in where, where
    assert len(out.points) > 0
    con._pool.shutdown()


@pytest.mark.parametrize("threads,setting,on,per_graph", [
    (2, "auto", True, 1), (4, "auto", True, 2), (1, "auto", False, 1), (2, "off", False, 2), (1, "on", True, 1)])
def test_drape_concurrent_setting(fake_bundle_dir, threads, setting, on, per_graph):  # noqa: F811
    from service.settings import Settings

    s = Settings(bundle=fake_bundle_dir, threads=threads, concurrent=setting)
    assert (s.concurrent_graphs, s.graph_threads) == (on, per_graph)


def _concurrent_default_engine(example: int, garment: int):
    """A concurrent stable-mode engine on the default bundle (ONNX Runtime, one thread a graph) and a
    zero-argument maker of one frame of its ``example`` body in its ``garment``, its stable subset
    chosen already."""
    from pathlib import Path

    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(Path(__file__).resolve().parents[1] / "models" / "bundles" / "default")
    con = Engine(b, create_backend("cpu", 1), concurrent=True, coverage="stable")
    v = b.examples["vertices"][example].astype(np.float32)

    def frame():
        return [con.validate_frame(PreparedFrame(v.copy(), con.garment(garment)))]

    con.run(frame())  # the stable subset first
    return con, frame


def _follows_the_longer_thread(monkeypatch, con, frame, where: list, key: str) -> None:
    """On "auto", work traced into ``where`` (True: the calling thread) moves to the generator's thread
    while the calling thread is measured the longer one (a pose encoder slowed by 0.15 s), and comes
    back once the generator is the longer path (a slowed generator); ``describe()[key]`` says so."""
    import time

    def slowed(name, seconds):
        sess = con.sessions[name]
        run = sess.run

        def slow(feeds):
            time.sleep(seconds)
            return run(feeds)

        monkeypatch.setattr(sess, "run", slow)
        return lambda: monkeypatch.setattr(sess, "run", run)

    con._lane_slack = con._lane_vt = con._lane_surf = None  # nothing measured yet: the calling thread
    restore = slowed("pose_encoder", 0.15)  # the calling thread is the longer one, by far
    where.clear()
    for _ in range(4):
        con.run(frame())
    assert where[0] is True and where[-1] is False, where  # measured first, then moved
    assert con.describe()[key] == "auto: pool"
    restore()
    slowed("generator", 0.15)  # now the generator's thread is the longer one
    where.clear()
    for _ in range(12):
        con.run(frame())
    assert where[-1] is True, where
    assert con.describe()[key] == "auto: caller"


def test_vtransf_estimate_moves_to_the_generator_thread_when_that_thread_is_shorter(monkeypatch):
    """The estimate runs where the frame's two threads balance: pinned to either thread the answers
    are bit-identical; on "auto" it goes to the generator's thread only while that thread's measured
    work (here: a slow pose encoder on the calling thread) leaves room for it, and comes back when
    the generator is the longer path (here: a slow generator)."""
    import threading

    import service.inference as inf

    con, frame = _concurrent_default_engine(example=1, garment=0)
    where = []
    real = inf.estimate_vtransf

    def traced(*a, **kw):
        where.append(threading.current_thread() is threading.main_thread())
        return real(*a, **kw)

    monkeypatch.setattr(inf, "estimate_vtransf", traced)
    out = {}
    for pin in ("caller", "pool"):
        con.vtransf_thread = pin
        where.clear()
        out[pin] = con.run(frame())[0]
        assert where == [pin == "caller"], (pin, where)
    for k in ("points", "normals", "labels"):
        np.testing.assert_array_equal(getattr(out["pool"], k), getattr(out["caller"], k))

    con.vtransf_thread = "auto"
    _follows_the_longer_thread(monkeypatch, con, frame, where, "vtransf_thread")
    con._pool.shutdown()


def test_surface_moves_to_the_thread_with_room(monkeypatch):
    """The served set's fixed points (the posed surface) run in the generator's thread, after the
    vtransf estimate there, when pinned so (``surface_thread`` "pool") or, on "auto", while the
    calling thread is measured longer by more than both take; the answers are bit for bit the same
    wherever they run, and the restore at the end (``restore_mode`` "end") is the restore beside the
    coverage test's ("beside")."""
    import threading

    con, frame = _concurrent_default_engine(example=2, garment=1)
    where = []
    real = con.tpl.surface_at

    def traced(*a, **kw):
        where.append(threading.current_thread() is threading.main_thread())
        return real(*a, **kw)

    monkeypatch.setattr(con.tpl, "surface_at", traced)
    out = {}
    con.vtransf_thread = "pool"
    for pin, restore in (("caller", "beside"), ("pool", "end"), ("pool", "beside")):
        con.surface_thread, con.restore_mode = pin, restore
        where.clear()
        out[pin, restore] = con.run(frame())[0]
        assert where == [pin == "caller"], (pin, where)
        assert ("restore_direct" in out[pin, restore].timings_ms) == (restore == "end")
    for k in ("points", "normals", "labels"):
        for key in out:
            np.testing.assert_array_equal(getattr(out[key], k), getattr(out["caller", "beside"], k))
    con.surface_thread = "pool"
    con.vtransf_thread = "caller"  # the surface goes along with the estimate only
    where.clear()
    con.run(frame())
    assert where == [True]
    assert con.describe()["surface_thread"] == "pool"

    con.vtransf_thread = con.surface_thread = con.restore_mode = "auto"
    _follows_the_longer_thread(monkeypatch, con, frame, where, "surface_thread")
    con._pool.shutdown()


@pytest.mark.parametrize("placement", [["--surface-thread", "pool", "--vtransf-thread", "pool", "--restore-mode", "end"],
                                       ["--surface-thread", "caller", "--restore-mode", "beside"]])
def test_engine_ab_script_reports_the_frame_and_where_its_work_ran(placement):
    """scripts/engine_ab.py (the A/B of docs/PERFORMANCE.md) on the default bundle: one JSON line with
    the frame's timings and the placements asked for."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "scripts" / "engine_ab.py"), str(root / "models" / "bundles" / "default"),
                          "--frames", "3", "--warm", "1", *placement], capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "DRAPE_BACKEND": "cpu"})
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["frames"] == 3 and r["median_ms"] > 0 and r["stages_ms"]["pose_encoder"] > 0
    assert r["surface_thread"] == placement[1] and r["restore_mode"] == placement[-1]
    assert ("restore_direct" in r["stages_ms"]) == (placement[-1] == "end")
    assert r["vtransf_thread"] in (("pool",) if "--vtransf-thread" in placement else ("auto: pool", "auto: caller"))


def test_lane_balance_is_measured_by_the_concurrent_frames(fake_bundle_dir):  # noqa: F811
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine

    b = Bundle.load(fake_bundle_dir)
    con = Engine(b, create_backend("cpu", 1), concurrent=True)
    assert con.lane_balance() is None  # nothing measured yet
    assert con.time_frames(3) > 0
    bal = con.lane_balance()
    assert bal is not None and 0 < bal <= 1
    con._pool.shutdown()


def _auto_state(bundle, monkeypatch, balance: float, ms: dict):
    """A ServiceState on 2 threads, DRAPE_CONCURRENT=auto, loaded; its engines' measured balance and
    frame times as given (ms: {True: side by side, False: one after the other})."""
    from service import state as S
    from service.inference import Engine
    from service.settings import Settings

    st = S.ServiceState(Settings(bundle=bundle, threads=2, backend="cpu", precision="fp32", concurrent="auto"))
    S.load(st)
    monkeypatch.setattr(Engine, "lane_balance", lambda self: balance)
    monkeypatch.setattr(Engine, "time_frames", lambda self, frames=8: ms[self.concurrent])
    return S, st


def test_auto_keeps_balanced_graphs_side_by_side_without_a_trial(fake_bundle_dir, monkeypatch):  # noqa: F811
    S, st = _auto_state(fake_bundle_dir, monkeypatch, 0.9, {True: 30.0, False: 10.0})
    built = []
    monkeypatch.setattr(S, "build_engine", lambda *a, **k: built.append(a))
    first = st.engine
    S.warm_up(st)
    assert st.warmup_error is None and st.ready
    assert st.engine is first and first.concurrent and not built  # no second engine was made
    assert st.concurrency == {"setting": "auto", "lane_balance": 0.9, "balanced_at": S.BALANCED_LANES,
                              "concurrent_ms": 30.0, "chosen": "concurrent"}


@pytest.mark.parametrize("seq_ms,chosen", [(10.0, "sequential"), (29.0, "concurrent")])
def test_auto_times_unbalanced_graphs_both_ways_and_keeps_the_faster(fake_bundle_dir, monkeypatch, seq_ms,  # noqa: F811
                                                                     chosen):
    from service.inference import PreparedFrame

    S, st = _auto_state(fake_bundle_dir, monkeypatch, 0.3, {True: 30.0, False: seq_ms})
    first = st.engine
    S.warm_up(st)
    assert st.warmup_error is None and st.ready and st.engine.ready.is_set()
    rec = st.concurrency
    assert (rec["chosen"], rec["lane_balance"], rec["concurrent_ms"], rec["sequential_ms"]) == (chosen, 0.3, 30.0, seq_ms)
    e = st.engine
    if chosen == "sequential":  # within the margin (29 against 30) the first engine stays
        assert e is not first and not e.concurrent and e.backend.threads == 2 and first.backend.threads == 1
        assert first._pool is None  # retired: its pool threads ended
        v = st.bundle.examples["vertices"][0].astype(np.float32)
        a = first.run([first.validate_frame(PreparedFrame(v.copy(), first.garment(0)))])[0]
        b = e.run([e.validate_frame(PreparedFrame(v.copy(), e.garment(0)))])[0]
        np.testing.assert_allclose(b.points, a.points, atol=1e-6)
        np.testing.assert_array_equal(b.labels, a.labels)
    else:
        assert e is first and e.concurrent


@pytest.mark.parametrize("setting", ["on", "off"])
def test_a_pinned_concurrency_setting_is_not_second_guessed(fake_bundle_dir, monkeypatch, setting):  # noqa: F811
    from service import state as S
    from service.settings import Settings

    st = S.ServiceState(Settings(bundle=fake_bundle_dir, threads=2, backend="cpu", precision="fp32", concurrent=setting))
    S.load(st)
    monkeypatch.setattr(S, "choose_concurrency", lambda *a: pytest.fail("a pinned setting is not timed"))
    S.warm_up(st)
    assert st.engine.concurrent == (setting == "on") and st.concurrency == {"setting": setting}


def test_a_failed_concurrency_trial_leaves_the_first_engine_serving(fake_bundle_dir, monkeypatch):  # noqa: F811
    S, st = _auto_state(fake_bundle_dir, monkeypatch, 0.3, {True: 30.0, False: 10.0})
    first = st.engine

    def broken(*a, **k):
        raise RuntimeError("no memory for a second engine")

    monkeypatch.setattr(S, "build_engine", broken)
    S.warm_up(st)
    assert st.warmup_error is None and st.ready and st.engine is first
    assert st.concurrency["chosen"] == "concurrent" and "no memory" in st.concurrency["trial_error"]


def test_a_retired_engine_ends_its_pool_threads_once_its_running_frame_is_through(fake_bundle_dir):  # noqa: F811
    """``Engine.retire`` (DRAPE_CONCURRENT=auto swapped in another engine): with a frame running, the
    pool stays until that frame is through, then its threads end; a frame that comes later runs on
    its own thread with the same answer."""
    import threading

    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(fake_bundle_dir)
    con = Engine(b, create_backend("cpu", 1), concurrent=True)
    v = b.examples["vertices"][0].astype(np.float32)

    def frame():
        return [con.validate_frame(PreparedFrame(v.copy(), con.garment(0)))]

    before = con.run(frame())[0]
    pool = con._pool
    threads = list(pool._threads)
    assert threads and all(t.is_alive() for t in threads)
    entered, go, out = threading.Event(), threading.Event(), {}
    inner = con._run

    def held(*a):  # a frame that is running when the engine is retired
        entered.set()
        go.wait(30)
        return inner(*a)

    con._run = held
    t = threading.Thread(target=lambda: out.setdefault("a", con.run(frame())))
    t.start()
    assert entered.wait(30)
    con.retire()
    assert con._pool is pool and not pool._shutdown  # the running frame still has it
    go.set()
    t.join(60)
    assert con._pool is None and pool._shutdown
    for th in threads:
        th.join(10)
        assert not th.is_alive()
    con._run = inner
    after = con.run(frame())[0]  # no pool: one graph after the other, the same answer
    for o in (out["a"][0], after):
        np.testing.assert_allclose(o.points, before.points, atol=1e-6)
        np.testing.assert_array_equal(o.labels, before.labels)
    idle = Engine(b, create_backend("cpu", 1), concurrent=True)
    idle.retire()  # nothing running: at once
    assert idle._pool is None
