"""The concurrent engine (generator and pose encoder beside the vtransf estimate and the decoder)
returns what the sequential one does, and DRAPE_CONCURRENT decides it as documented."""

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


@pytest.mark.parametrize("threads,setting,on,per_graph", [
    (2, "auto", True, 1), (4, "auto", True, 2), (1, "auto", False, 1), (2, "off", False, 2), (1, "on", True, 1)])
def test_drape_concurrent_setting(fake_bundle_dir, threads, setting, on, per_graph):  # noqa: F811
    from service.settings import Settings

    s = Settings(bundle=fake_bundle_dir, threads=threads, concurrent=setting)
    assert (s.concurrent_graphs, s.graph_threads) == (on, per_graph)
