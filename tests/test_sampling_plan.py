"""Sampling plans (issue 9: generated spacing): the plan graph against the plain generator, the
statistics grid, choosing and packing a plan, the bundle that carries plans (export parity, the
engine serving them, a raw code still on the regular grid, a broken plans file refused), and the
area-weighted training term against its loop twin."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drape.bundle_format import unit_grid
from drape.sampling import Plan, load, midpoint_lattice, save, stats_grid

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _generator():
    from export.testing import random_generator

    return random_generator(0)


def test_plan_graph_on_the_tiled_grid_is_the_generator():
    """forward_plan with the grid as statistics and as every patch's query rows gives the PyTorch
    generator's points; rows in another order give the same points in that order, and a query
    point's position does not depend on the other query points."""
    import torch

    gen, fg, tpl, cfg = _generator()
    B, K = 2, fg.K
    posed = torch.randn(B, tpl.num_verts, 3) * 0.3
    code = torch.randn(B, cfg.codes.global_dim)
    grid = torch.from_numpy(unit_grid(24))
    with torch.no_grad():
        p0, n0 = gen(posed, posed, code, grid)
        p1, n1 = fg.forward_plan(posed, posed, code, grid, grid[None].expand(K, -1, -1).contiguous(), torch.arange(K))
        assert p1.shape == (B, K * 24, 3)
        assert float((p1 - p0).abs().max()) < 1e-5 and float((n1 - n0).abs().max()) < 1e-4
        order = torch.arange(K).flip(0)
        p2, _ = fg.forward_plan(posed, posed, code, grid, grid[None].expand(K, -1, -1).contiguous(), order)
        assert float((p2.reshape(B, K, 24, 3) - p0.reshape(B, K, 24, 3)[:, order]).abs().max()) < 1e-5
        q = torch.rand(1, 7, 2) * 2 - 1
        a, _ = fg.forward_plan(posed, posed, code, grid, q, torch.tensor([1]))
        b, _ = fg.forward_plan(posed, posed, code, grid, q[:, :3], torch.tensor([1]))
        assert float((a[:, :3] - b).abs().max()) < 1e-6


def test_the_training_plan_forward_is_the_exported_one_and_learns():
    """models.networks.Generator.forward_plan (train.plan_sampling) gives FusedGenerator.forward_plan's
    points and normals on a plan with rows of mixed patches in any order (the patch decoders'
    BatchNorm reads its running statistics, in train mode too), and its gradient reaches every
    patch it decodes and no other."""
    import torch

    gen, fg, tpl, cfg = _generator()
    B, K = 2, fg.K
    posed = torch.randn(B, tpl.num_verts, 3) * 0.3
    code = torch.randn(B, cfg.codes.global_dim)
    stats = torch.from_numpy(unit_grid(24))
    q = torch.rand(5, 9, 2) * 2 - 1
    qp = torch.tensor([3, 0, 3, K - 1, 1])
    with torch.no_grad():
        ref_p, ref_n = fg.forward_plan(posed, posed, code, stats, q, qp)
    gen.eval()
    p, n = gen.forward_plan(posed, posed, code, stats, q, qp)
    assert p.shape == ref_p.shape == (B, 45, 3)
    assert float((p - ref_p).abs().max()) < 1e-5 and float((n - ref_n).abs().max()) < 1e-4
    # train mode: the part encoder's BatchNorm takes batch statistics, the patches' do not
    gen.train()
    for d in gen.patches:
        d.train(False)
    gen.part_encoder.eval()
    p2, _ = gen.forward_plan(posed, posed, code, stats, q, qp)
    assert float((p2 - ref_p).abs().max()) < 1e-5
    gen.train()
    for bn in (b for d in gen.patches for b in d.bns):
        bn.train()
    before = [b.running_mean.clone() for d in gen.patches for b in d.bns]
    p, _ = gen.forward_plan(posed, posed, code, stats, q, qp)
    assert all(torch.equal(a, b.running_mean) for a, b in zip(before, (b for d in gen.patches for b in d.bns)))
    p.sum().backward()
    for k in range(K):
        g = gen.patches[k].linears[0].weight.grad
        assert (g is not None and float(g.abs().sum()) > 0) == (k in qp.tolist()), k


def test_stats_grid_has_the_moments_of_the_training_grid():
    """A 16 x 32 midpoint lattice on the unit grid's extended square has its per-axis variance within
    0.5 %, where a 16 x 32 unit grid is 4-6 % off."""
    ref = unit_grid(2048)  # 32 x 64
    s = stats_grid(2048)
    assert s.shape == (512, 2) and s.dtype == np.float32
    assert np.allclose(s.mean(0), 0, atol=1e-6)
    rv, sv, uv = ref.var(0), s.var(0), unit_grid(512).var(0)
    assert np.all(np.abs(sv / rv - 1) < 0.005), (sv, rv)
    assert np.all(np.abs(uv / rv - 1) > 0.02), (uv, rv)
    assert stats_grid(2048, 8).shape == (8 * 16, 2)


def test_a_plan_evens_an_uneven_map_and_packs_by_patch():
    """Two patches of one square, one squeezed into a tenth of its width: on a regular grid the
    squeezed one is ten times as dense; the plan gives each patch points in proportion to its area
    and an even spacing, in rows of one patch each, with the padding left out of ``keep``."""
    from drape.metrics import spacing_cv
    from export.sampling_plan import choose

    lat = midpoint_lattice(64, 64)
    K, C = 2, len(lat)
    uv = np.tile(lat, (K, 1))
    cand_patch = np.repeat(np.arange(K), C)
    pos = np.zeros((1, K * C, 3), np.float32)
    pos[0, :C, 0] = (lat[:, 0] + 1) / 2 * 0.9  # patch 0: x in [0, 0.9]
    pos[0, C:, 0] = 0.9 + (lat[:, 0] + 1) / 2 * 0.1  # patch 1: x in [0.9, 1.0]
    pos[0, :, 1] = (uv[:, 1] + 1) / 2
    grid_pts = np.concatenate([pos[0, :C][::16], pos[0, C:][::16]])  # a regular grid: 256 per patch
    plan = choose(pos, uv, cand_patch, 512, K, row=100)
    assert plan.n == 512 and plan.query.shape[1] == 100 and len(plan.query) == len(plan.query_patch)
    counts = np.bincount(plan.patch, minlength=K)
    assert 0.85 < counts[0] / 512 < 0.95, counts
    assert len(plan.keep) == len(np.unique(plan.keep)) and np.all(np.diff(plan.keep) > 0)
    rows_patch = np.repeat(plan.query_patch, plan.query.shape[1])[plan.keep]
    assert np.array_equal(rows_patch, plan.patch)
    where = {(int(k), float(a), float(b)): i for i, (k, (a, b)) in enumerate(zip(cand_patch, uv))}
    chosen = pos[0][[where[(int(k), float(a), float(b))]
                     for k, (a, b) in zip(plan.patch, plan.query.reshape(-1, 2)[plan.keep])]]
    assert len({tuple(x) for x in chosen}) == 512
    assert spacing_cv(chosen) < 0.5 * spacing_cv(grid_pts), (spacing_cv(chosen), spacing_cv(grid_pts))


def test_plans_file_round_trip_and_checks(tmp_path):
    p = Plan(np.zeros((2, 4, 2), np.float32), np.array([0, 1]), np.array([0, 1, 2, 4]))
    save(tmp_path / "plans.npz", {"skirt": p})
    q = load(tmp_path / "plans.npz")["skirt"]
    assert np.array_equal(q.keep, p.keep) and np.array_equal(q.patch, [0, 0, 0, 1]) and q.n == 4
    np.savez(tmp_path / "bad.npz", **{"skirt.query": np.zeros((2, 4, 2), np.float32),
                                      "skirt.query_patch": np.array([0, 1]), "skirt.keep": np.array([3, 2])})
    with pytest.raises(ValueError, match="ascending"):
        load(tmp_path / "bad.npz")


@pytest.fixture(scope="module")
def even_bundle(tmp_path_factory) -> Path:
    from export.testing import make_smoke_bundle

    return make_smoke_bundle(tmp_path_factory.mktemp("even"), even=True, int8=False, name="even")


def test_even_bundle_passes_parity_and_serves_its_plans(even_bundle):
    """The exported plan graph passes the export's parity (against the generator on the same plan
    rows); the engine serves each garment's plan (num_generated points, patches as the plan says)
    and a raw code on the regular grid; the rewrite leaves the plan graph alone."""
    from drape.bundle_format import LABEL_GENERATED
    from export.rewrite import rewrite_bundle
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    m = json.loads((even_bundle / "manifest.json").read_text())
    assert m["parity"]["passed"] and m["parity"]["max_abs_points_m"] <= 1e-4
    assert {t["name"] for t in m["graphs"]["generator"]["inputs"]} >= {"grid", "query", "query_patch"}
    assert m["generator"]["stats_grid"]["rows"] == 16 and m["generator"]["plans"]["file"] == "plans.npz"
    changed = rewrite_bundle(even_bundle, log=lambda *a: None)
    assert "generator.onnx" not in changed
    b = Bundle.load(even_bundle)
    assert b.generator_plan and set(b.plans) == set(b.garment_names)
    eng = Engine(b, create_backend("cpu", 1))
    for name in b.garment_names:
        g = eng.garment(eng._index[name])
        plan = b.plans[name]
        assert plan.n == g.num_generated
        inputs, keep = eng.generator_inputs(g)
        assert inputs["query"] is plan.query and np.array_equal(keep, plan.keep)
        assert np.array_equal(eng.generated_patch(g), plan.patch)
        v = b.examples["vertices"][0]
        o = eng.run([eng.validate_frame(PreparedFrame(v, g, num_points=-1))])[0]
        assert np.isfinite(o.points).all() and (o.labels == LABEL_GENERATED).sum() > 0
    raw = eng.resolve_garment({"code": b.code_global[0].tolist(), "num_generated": 2 * eng.K})
    inputs, keep = eng.generator_inputs(raw)
    assert keep is None and inputs["query"].shape == (eng.K, 2, 2) and np.array_equal(inputs["grid"], unit_grid(2))
    # made once per grid size, read-only, not tiled again every frame
    again, _ = eng.generator_inputs(raw)
    assert again["query"] is inputs["query"] and not inputs["query"].flags.writeable


def test_a_broken_plans_file_is_refused_with_its_name(even_bundle, tmp_path):
    import shutil

    from drape.bundle_format import sha256_file
    from service.bundle import Bundle, BundleError

    dst = tmp_path / "b"
    shutil.copytree(even_bundle, dst)
    with np.load(dst / "plans.npz") as z:
        arrays = dict(z)
    name = sorted(k for k in arrays if k.endswith(".keep"))[0]
    arrays[name] = arrays[name][:-1]
    np.savez(dst / "plans.npz", **arrays)
    m = json.loads((dst / "manifest.json").read_text())
    m["generator"]["plans"]["sha256"] = sha256_file(dst / "plans.npz")
    (dst / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"plans.npz.*keep must hold num_generated"):
        Bundle.load(dst)


def test_area_weights_equal_their_loop_twin_and_weight_the_stretched_cells():
    import torch

    from models.losses import lattice_point_weights, lattice_point_weights_reference

    torch.manual_seed(0)
    g = torch.randn(2, 2 * 3 * 4, 3)
    assert torch.allclose(lattice_point_weights(g, 2, 3, 4), lattice_point_weights_reference(g, 2, 3, 4), atol=1e-5)
    u, v = torch.meshgrid(torch.linspace(0, 1, 4), torch.linspace(0, 1, 4), indexing="ij")
    flat = torch.stack([u, v * torch.where(v > 0.5, 3.0, 1.0), torch.zeros_like(u)], -1).reshape(1, 16, 3)
    w = lattice_point_weights(flat, 1, 4, 4)
    assert abs(float(w.mean()) - 1) < 1e-6 and float(w[0, 2]) > float(w[0, 0])


def test_bench_model_level_times_the_plan_rows_in_pytorch_too(even_bundle):
    """drape bench's model level on a plan bundle: PyTorch eager decodes the same plan rows as the
    graphs (FusedGenerator.forward_plan), and the generator's FLOPs are counted on that call (its
    padded rows and the statistics grid's), more than a regular grid of as many points."""
    import torch

    from export.bench import counted_flops, engine_frame_inputs, model_level, torch_model
    from export.graphs import FusedGenerator
    from service.bundle import Bundle
    from service.inference import PreparedFrame, examples_of

    b = Bundle.load(even_bundle)
    ex = list(examples_of(b).values())
    r = model_level(b, "default", 1, 1, ex, ex[:2], "smoke", lambda m: None)
    assert r["torch_ms"] > 0 and r["per_graph_ms"]["torch"]["generator"] > 0
    from service.backends import create_backend
    from service.inference import Engine

    eng = Engine(b, create_backend("cpu", 1))
    g = eng.garment(eng._index[r["garment"]])
    plan = b.plans[g.key[1]]
    assert plan.query.shape[0] * plan.query.shape[1] + eng.K * len(b.stats_grid) > g.num_generated
    tm, _ = torch_model("smoke", b)
    served = eng.served(eng.validate_frame(PreparedFrame(ex[0].copy(), g, num_points=-1)))
    x = engine_frame_inputs(eng, ex[0], g)
    rows, vrows, m_grid = eng.decoder_rows(served), eng.encoder_rows, g.num_generated // eng.K
    pin, _ = eng.generator_inputs(g)
    fused = (FusedGenerator(tm.generator).eval(), {k: torch.from_numpy(np.array(v)) for k, v in pin.items()})
    on_plan = counted_flops(tm, x, rows, vrows, m_grid, fused, stages=("generator",))["generator"]
    on_grid = counted_flops(tm, x, rows, vrows, m_grid, None, stages=("generator",))["generator"]
    assert r["gflops"]["generator"] == round(on_plan / 1e9, 3) and on_plan > on_grid


def test_a_plan_with_a_grid_share_keeps_the_grid_points_and_fills_the_gaps():
    """``grid_share``: the start set (the regular grid's points) is in the plan, and the rest of the
    points go where the start set leaves gaps (farther than its median spacing from it)."""
    from scipy.spatial import cKDTree

    from export.sampling_plan import choose

    lat = midpoint_lattice(48, 48)
    C = len(lat)
    pos = np.zeros((1, C, 3), np.float32)
    pos[0, :, :2] = (lat + 1) / 2
    i, j = np.divmod(np.arange(C), 48)
    start = np.flatnonzero((pos[0, :, 0] < 0.5) & (i % 2 == 0) & (j % 2 == 0))  # the left half, every 2nd point
    plan = choose(pos, lat, np.zeros(C, np.int64), len(start) + 200, 1, row=64, start=start)
    uv = plan.query.reshape(-1, 2)[plan.keep]
    where = {(float(a), float(b)): i for i, (a, b) in enumerate(lat)}
    chosen = np.array([where[(float(a), float(b))] for a, b in uv])
    assert set(start) <= set(chosen.tolist()) and len(chosen) == len(start) + 200
    extra = np.setdiff1d(chosen, start)
    spacing = np.median(cKDTree(pos[0, start]).query(pos[0, start], k=2)[0][:, 1])
    assert (cKDTree(pos[0, start]).query(pos[0, extra])[0] > spacing).all()
    assert (pos[0, extra, 0] >= 0.5).mean() > 0.9  # the gaps are the right half
