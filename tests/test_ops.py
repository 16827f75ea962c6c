"""Point ops against their readable references, and the precomputed template tables."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models import ops
from models.config import preset
from models.precompute import compute_tables, load_or_compute
from models.toy import make_toy_template



pytestmark = pytest.mark.usefixtures("torch_one_thread")

@pytest.fixture(scope="module")
def toy_template():
    return make_toy_template()


@pytest.fixture(scope="module")
def cloud():
    return np.random.default_rng(0).random((500, 3)).astype(np.float32)


def test_fps_matches_reference(cloud):
    fast = ops.farthest_point_sample(cloud, 64, start=3)
    ref = ops.farthest_point_sample_reference(cloud, 64, start=3)
    np.testing.assert_array_equal(fast, ref)
    assert fast[0] == 3 and len(set(fast.tolist())) == 64


def test_fps_hand_case():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [0.9, 0, 0]], np.float32)
    np.testing.assert_array_equal(ops.farthest_point_sample_reference(pts, 3), [0, 1, 3])
    np.testing.assert_array_equal(ops.farthest_point_sample(pts, 3), [0, 1, 3])
    np.testing.assert_array_equal(ops.farthest_point_sample(pts, 5), ops.farthest_point_sample_reference(pts, 5))


def test_fps_fast_is_a_spread_subset(cloud):
    idx = ops.farthest_point_sample_fast(cloud, 100)
    assert len(np.unique(idx)) == 100
    with pytest.raises(ValueError, match="n <="):
        ops.farthest_point_sample(cloud, 501)


def test_ball_query_matches_reference(cloud):
    centres = cloud[ops.farthest_point_sample(cloud, 32)]
    for r, k in ((0.1, 8), (0.3, 16), (2.0, 4)):
        fast = ops.ball_query(cloud, centres, r, k)
        ref = ops.ball_query_reference(cloud, centres, r, k)
        # compare the distances (ties may order differently), and the in-ball property
        d = lambda i: np.linalg.norm(cloud[i] - centres[:, None], axis=-1)  # noqa: E731
        np.testing.assert_allclose(d(fast), d(ref), atol=1e-6)
        assert (d(fast) <= r + 1e-6).all()
        assert (fast[:, 0] == ref[:, 0]).all()


def test_three_nn_matches_reference(cloud):
    known = cloud[:50]
    i, w = ops.three_nn_weights(cloud, known)
    ir, wr = ops.three_nn_weights_reference(cloud, known)
    np.testing.assert_array_equal(i, ir)
    np.testing.assert_allclose(w, wr, rtol=1e-5)
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=1e-5)
    # a known point interpolates to itself
    assert (w[:50, 0] > 0.999).all() and (i[:50, 0] == np.arange(50)).all()


def test_gathers_match_reference():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 10, 4, generator=g)
    idx = torch.randint(0, 10, (5, 3), generator=g)
    torch.testing.assert_close(ops.gather(x, idx), ops.gather_reference(x, idx))
    torch.testing.assert_close(ops.group(x, idx), ops.gather_reference(x, idx))
    bidx = torch.randint(0, 10, (2, 7, 3), generator=g)
    torch.testing.assert_close(ops.batch_gather(x, bidx), ops.gather_reference(x, bidx, per_sample=True))
    w = torch.rand(5, 3, generator=g)
    torch.testing.assert_close(ops.interpolate(x, idx, w), ops.interpolate_reference(x, idx, w))
    xf = torch.randn(2, 10, 3, 3, generator=g)  # frames interpolate the same way
    torch.testing.assert_close(ops.interpolate(xf, idx, w), ops.interpolate_reference(xf, idx, w))


@pytest.mark.parametrize("method", ["kdtree", "cdist"])
def test_nearest_neighbours_match_reference(method):
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(2, 300, 3, generator=g), torch.rand(2, 200, 3, generator=g)
    ab, ba = ops.nearest_neighbours(a, b, chunk=64, method=method)
    rab, rba = ops.nearest_neighbours_reference(a, b)

    def dist(p, q, i):
        return (p - ops.batch_gather(q, i)).norm(dim=-1)

    torch.testing.assert_close(dist(a, b, ab), dist(a, b, rab), atol=1e-5, rtol=0)
    torch.testing.assert_close(dist(b, a, ba), dist(b, a, rba), atol=1e-5, rtol=0)
    one = ops.nearest_one_way(a, b, chunk=64, method=method)
    torch.testing.assert_close(dist(a, b, one), dist(a, b, rab), atol=1e-5, rtol=0)


def test_tables_shapes_and_ranges(toy_template, tmp_path):
    cfg = preset("smoke").model
    t = compute_tables(toy_template, cfg)
    V, P = toy_template.num_verts, toy_template.num_points
    assert t["point_tri"].shape == (P, 3) and t["point_tri"].max() < V
    prev = V
    for l, n in enumerate(cfg.pose.sa_points):
        assert t[f"pose_sa{l}_vidx"].shape == (n,)
        assert t[f"pose_sa{l}_nbr"].shape == (n, cfg.pose.sa_nsample)
        assert t[f"pose_sa{l}_nbr"].max() < prev
        np.testing.assert_array_equal(t[f"pose_sa{l}_nbr_vidx"][:, 0], t[f"pose_sa{l}_vidx"])  # centre first
        assert t[f"pose_fp{l}_idx"].shape == (prev, 3) and t[f"pose_fp{l}_idx"].max() < n
        prev = n
    M = cfg.parts.points_per_part
    assert t["part_tri"].shape == (4 * M, 3)
    prev = M
    for l, n in enumerate(cfg.parts.sa_points):
        nbr = t[f"part_sa{l}_nbr"]
        assert nbr.shape == (4 * n, cfg.parts.sa_nsample)
        # each part's neighbours stay inside that part's block
        part_of_row = np.repeat(np.arange(4), n)[:, None]
        assert (nbr // prev == part_of_row).all()
        prev = n
    # the unclothed mask zeroes exactly the head / hands / feet points
    from drape.template import UNCLOTHED_PARTS

    np.testing.assert_array_equal(t["point_free"] == 0, toy_template.part_mask(UNCLOTHED_PARTS, points=True))
    # deterministic, and the cache round-trips
    t2 = load_or_compute(toy_template, cfg, tmp_path / "tables.npz")
    t3 = load_or_compute(toy_template, cfg, tmp_path / "tables.npz")
    for k in t:
        np.testing.assert_array_equal(t[k], t2[k])
        np.testing.assert_array_equal(t[k], t3[k])


def test_tables_refuse_too_many_centroids(toy_template):
    cfg = preset("smoke").model
    cfg.pose.sa_points = (10 ** 6, 8, 4, 2)
    with pytest.raises(ValueError, match="centroids"):
        compute_tables(toy_template, cfg)
