"""Networks: shapes, determinism, region masks, variants, exportable pieces, losses, data flip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drape.template import LEG_PARTS, PART, UNCLOTHED_PARTS, mirror_part_ids
from models.config import from_dict, preset, to_dict
from models.data import FrameDataset, collate, flip_sample, normalise, read_frame
from models.losses import (balance_loss, balance_loss_reference, chamfer_terms, collision_loss, expansion_loss,
                           expansion_loss_reference, far_loss, far_loss_reference, patch_areas, spacing_loss,
                           spacing_loss_reference, total_loss, _self_nearest)
from models.networks import (
    DrapeModel,
    adain,
    count_parameters,
    fold_batchnorm_,
    softplus,
    unit_grid,
)
from models.precompute import compute_tables
from models.toy import make_toy_template, write_toy_dataset



pytestmark = pytest.mark.usefixtures("torch_one_thread")

@pytest.fixture(scope="module")
def tpl():
    return make_toy_template()


@pytest.fixture(scope="module")
def tables(tpl):
    return compute_tables(tpl, preset("smoke").model)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "data", frames=2, test_frames=1)


def make_model(tpl, tables, variant="hybrid", garments=2, seed=0):
    torch.manual_seed(seed)
    cfg = preset("smoke").model
    labels = np.ones((garments, tpl.num_points), np.uint8)
    labels[:, tpl.part_mask(UNCLOTHED_PARTS, points=True)] = 0
    labels[:, tpl.part_mask(LEG_PARTS, points=True)] = 2
    return DrapeModel(cfg, tables, tpl.num_verts, labels, [64] * garments, variant)


def inputs(tpl, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    cano = torch.as_tensor(tpl.verts)[None].repeat(B, 1, 1)
    posed = cano + 0.02 * torch.randn(cano.shape, generator=g)
    vt = torch.linalg.qr(torch.randn(B, tpl.num_verts, 3, 3, generator=g))[0]
    return cano, posed, vt


def test_softplus_and_adain_match_torch():
    x = torch.linspace(-50, 50, 1001)
    torch.testing.assert_close(softplus(x), torch.nn.functional.softplus(x))
    x = torch.randn(3, 40, 8)
    mean, std = torch.randn(3, 8), torch.rand(3, 8)
    ref = torch.nn.functional.instance_norm(x.transpose(1, 2), eps=1e-5).transpose(1, 2) * std[:, None] + mean[:, None]
    torch.testing.assert_close(adain(x, mean, std), ref, atol=1e-5, rtol=1e-5)


def test_unit_grid():
    g = unit_grid(2048)
    assert g.shape == (2048, 2) and g.min() == -1 and g.max() == 1
    assert len(torch.unique(g[:, 0])) == 32 and len(torch.unique(g[:, 1])) == 64  # reference 32 x 64
    assert unit_grid(100).shape == (100, 2) and unit_grid(1).shape == (1, 2)


def test_forward_shapes_and_determinism(tpl, tables):
    model = make_model(tpl, tables).eval()
    cano, posed, vt = inputs(tpl)
    grid = unit_grid(16)
    garment = torch.tensor([0, 1])
    a = model(cano, posed, vt, garment, None, grid)
    b = model(cano, posed, vt, garment, None, grid)
    P, K = tpl.num_points, model.cfg.generator.num_patches
    assert a["body_points"].shape == (2, P, 3) and a["body_normals"].shape == (2, P, 3)
    assert a["gen_points"].shape == (2, K * 16, 3) and a["gen_normals"].shape == (2, K * 16, 3)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    torch.testing.assert_close(a["body_normals"].norm(dim=-1), torch.ones(2, P))
    torch.testing.assert_close(a["gen_normals"].norm(dim=-1), torch.ones(2, K * 16))
    assert a["gen_points"].abs().max() <= 1.0  # tanh-bounded posed coordinates


def test_pose_encoder_on_a_vertex_subset_equals_those_rows(tpl, tables):
    """PoseEncoder(vertex_idx=...) (the reference of the service's gathered graph) equals the rows
    of the full pose code."""
    model = make_model(tpl, tables).eval()
    cano, posed, _ = inputs(tpl)
    with torch.no_grad():
        full = model.pose_encoder(cano, posed)
        for idx in (torch.arange(tpl.num_verts), torch.tensor([7, 0, 7, 3]), torch.randperm(tpl.num_verts)[:50]):
            torch.testing.assert_close(model.pose_encoder(cano, posed, idx), full[:, idx], rtol=0, atol=1e-6)


def test_region0_offsets_are_zero(tpl, tables):
    model = make_model(tpl, tables).eval()
    cano, posed, vt = inputs(tpl)
    out = model(cano, posed, vt, torch.tensor([0, 1]))
    unclothed = torch.as_tensor(tpl.part_mask(UNCLOTHED_PARTS, points=True))
    body_on_posed = torch.as_tensor(tpl.points_on(posed.numpy()))
    torch.testing.assert_close(out["body_points"][:, unclothed], body_on_posed[:, unclothed])
    assert out["body_offsets"][:, unclothed].abs().max() == 0
    assert out["body_offsets"][:, ~unclothed].abs().max() > 0


def test_subset_decoding_matches_full(tpl, tables):
    model = make_model(tpl, tables).eval()
    cano, posed, vt = inputs(tpl)
    garment = torch.tensor([0, 1])
    full = model(cano, posed, vt, garment)
    idx = torch.stack([torch.arange(0, 300), torch.arange(500, 800)])
    sub = model(cano, posed, vt, garment, idx)
    for b in range(2):
        torch.testing.assert_close(sub["body_points"][b], full["body_points"][b, idx[b]], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(sub["body_normals"][b], full["body_normals"][b, idx[b]], atol=1e-6, rtol=1e-5)


def test_exportable_modules_standalone(tpl, tables):
    """The three graphs an exporter sees: plain tensors in, plain tensors out."""
    model = make_model(tpl, tables).eval()
    cano, posed, vt = inputs(tpl)
    garment = torch.tensor([0, 1])
    code_g, code_l = model.codes(garment)
    pose_code = model.pose_encoder(cano, posed)
    assert pose_code.shape == (2, tpl.num_verts, model.pose_encoder.code_dim)
    pts, nml = model.decoder(pose_code, cano, posed, vt, code_g, code_l)
    grid = unit_grid(16)
    gp, gn = model.generator(cano, posed, code_g, grid)
    gp2, gn2 = model.generator(cano, posed, code_g, grid[None].repeat(2, 1, 1))
    full = model(cano, posed, vt, garment, None, grid)
    torch.testing.assert_close(pts, full["body_points"])
    torch.testing.assert_close(gp, full["gen_points"])
    torch.testing.assert_close(gp, gp2)
    torch.testing.assert_close(gn, gn2)
    # the garment code conditions the generator
    assert not torch.allclose(gp[0], model.generator(cano, posed, code_g.flip(0), grid)[0][0])
    # batch independence in eval mode
    one = model.generator(cano[:1], posed[:1], code_g[:1], grid)[0]
    torch.testing.assert_close(one[0], gp[0], atol=1e-5, rtol=1e-4)


def test_fold_batchnorm_keeps_outputs(tpl, tables):
    model = make_model(tpl, tables)
    cano, posed, vt = inputs(tpl)
    model.train()
    with torch.no_grad():  # populate running statistics
        for _ in range(3):
            model(cano, posed, vt, torch.tensor([0, 1]), None, unit_grid(16))
    model.eval()
    ref = model(cano, posed, vt, torch.tensor([0, 1]), None, unit_grid(16))
    fold_batchnorm_(model)
    out = model(cano, posed, vt, torch.tensor([0, 1]), None, unit_grid(16))
    for k in ("body_points", "body_normals", "gen_points"):
        torch.testing.assert_close(out[k], ref[k], atol=1e-4, rtol=1e-4)


def test_variants(tpl, tables):
    cano, posed, vt = inputs(tpl)
    g = torch.tensor([0, 1])
    deform = make_model(tpl, tables, "deform-only").eval()
    assert deform.generator is None and "gen_points" not in deform(cano, posed, vt, g, None, unit_grid(8))
    assert deform.body_point_mask(g).all()
    hybrid = make_model(tpl, tables, "hybrid")
    legs = torch.as_tensor(tpl.part_mask(LEG_PARTS, points=True))
    assert (hybrid.body_point_mask(g) == ~legs).all()
    assert make_model(tpl, tables, "no-cutmap").body_point_mask(g).all()
    groups = hybrid.param_groups()
    assert sum(p.numel() for ps in groups.values() for p in ps) == count_parameters(hybrid)
    with pytest.raises(ValueError, match="variant"):
        make_model(tpl, tables, "nope")


def test_paper_preset_parameter_count():
    """The reference's architecture: 10,826,644 parameters without codes (paper: 10.83 M)."""
    from models.info import describe

    d = describe("paper", condition_on_garment=False)
    assert d["params_without_codes"] == 10_826_644
    assert abs(d["gflops_total"] / 78.82 - 1) < 0.02
    d = describe("cpu", num_garments=4, deformed_points=6000)
    size_mb = (d["params_without_codes"] * 1.25 + d["params"]["codes"]) * 4 / 2 ** 20  # fp32 + int8 + codes
    assert size_mb < 30


def test_config_round_trip():
    for name in ("paper", "cpu", "smoke"):
        cfg = preset(name)
        assert from_dict(to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknown"):
        from_dict({"nope": 1})


def test_chamfer_terms_against_brute_force():
    g = torch.Generator().manual_seed(0)
    pred, gt = torch.rand(2, 50, 3, generator=g), torch.rand(2, 60, 3, generator=g)
    pn = torch.nn.functional.normalize(torch.randn(2, 50, 3, generator=g), dim=-1)
    gn = torch.nn.functional.normalize(torch.randn(2, 60, 3, generator=g), dim=-1)
    t = chamfer_terms(pred, pn, gt, gn, bidirectional_normals=False)
    d = ((pred[:, :, None] - gt[:, None]) ** 2).sum(-1)
    i = d.argmin(2)
    gi = torch.gather(gt, 1, i[..., None].expand(-1, -1, 3))
    gni = torch.gather(gn, 1, i[..., None].expand(-1, -1, 3))
    torch.testing.assert_close(t["m2s"], (((gi - pred) * gni).sum(-1) ** 2).mean())
    torch.testing.assert_close(t["s2m"], d.min(1).values.mean())
    torch.testing.assert_close(t["nml"], (pn - gni).abs().mean())
    # gradients flow to the prediction
    pred.requires_grad_(True)
    chamfer_terms(pred, pn, gt, gn)["s2m"].backward()
    assert pred.grad.abs().sum() > 0


def test_collision_loss_penalises_deep_points_only():
    verts = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    normals = torch.tensor([[[0.0, 0, 1], [0.0, 0, 1]]])
    pts = torch.tensor([[[0.0, 0, 0.1], [0.0, 0, -0.003], [1.0, 0, -0.02]]])  # outside, shallow, deep
    torch.testing.assert_close(collision_loss(pts, verts, normals, margin=0.005), torch.tensor(0.02))


def test_expansion_loss_matches_the_edge_loop_and_pulls_stretched_edges():
    """The lattice expansion penalty equals its plain loop twin; only edges longer than factor x the
    patch mean count, and their gradient shortens them."""
    g = torch.randn(2, 3 * 4 * 5, 3, dtype=torch.float64)
    torch.testing.assert_close(expansion_loss(g, 3, 4, 5), torch.tensor(expansion_loss_reference(g, 3, 4, 5),
                                                                         dtype=torch.float64))
    r, c = torch.meshgrid(torch.arange(4.0), torch.arange(5.0), indexing="ij")
    flat = torch.stack([r, c, torch.zeros_like(r)], -1).reshape(1, 20, 3) * 0.01  # an even 1 cm lattice
    assert float(expansion_loss(flat, 1, 4, 5)) == 0.0
    stretched = flat.clone()
    stretched[0, 19, 0] += 0.05  # one corner point pulled 5 cm away
    stretched.requires_grad_(True)
    loss = expansion_loss(stretched, 1, 4, 5)
    assert float(loss) > 0
    loss.backward()
    assert stretched.grad[0, 19, 0] > 0  # descending moves it back


def test_balance_loss_matches_the_cell_loop_and_evens_patch_areas():
    """The patch balance term equals its plain loop twin, is zero for patches of one area, and its
    gradient grows the small patch and shrinks the large one."""
    g = torch.randn(2, 3 * 4 * 5, 3, dtype=torch.float64)
    torch.testing.assert_close(balance_loss(g, 3, 4, 5), torch.tensor(balance_loss_reference(g, 3, 4, 5),
                                                                       dtype=torch.float64))
    r, c = torch.meshgrid(torch.arange(4.0), torch.arange(5.0), indexing="ij")
    flat = torch.stack([r, c, torch.zeros_like(r)], -1).reshape(1, 20, 3) * 0.01  # a 1 cm lattice: 12 cm^2
    torch.testing.assert_close(patch_areas(flat, 1, 4, 5), torch.tensor([[12e-4]]))
    two = torch.cat([flat, flat + 1.0], 1)  # two patches of one area
    assert float(balance_loss(two, 2, 4, 5)) < 1e-12
    uneven = torch.cat([flat, 3 * flat + 1.0], 1).requires_grad_(True)  # the second 9x the area
    loss = balance_loss(uneven, 2, 4, 5)
    assert float(loss) > 0
    loss.backward()
    # descending moves the small patch's last row outwards (point (3, 0) is index 15) and the large one's in
    assert uneven.grad[0, 15, 0] < 0 and uneven.grad[0, 35, 0] > 0


def test_spacing_loss_matches_the_matrix_twin_and_pushes_crowded_points_apart():
    """The repulsion term equals its full-matrix twin on both neighbour searches (KD-tree and the
    masked cdist the GPU takes), with gradients; an even lattice costs nothing; a duplicate is found
    as its twin's neighbour; descending pushes a crowded pair apart."""
    g = torch.randn(3, 200, 3, dtype=torch.float64)
    ref_in = g.clone().requires_grad_(True)
    ref = spacing_loss_reference(ref_in)
    ref.backward()
    for method in ("kdtree", "cdist"):
        x = g.clone().requires_grad_(True)
        loss = spacing_loss(x, chunk=64, method=method)
        torch.testing.assert_close(loss, ref)
        loss.backward()
        torch.testing.assert_close(x.grad, ref_in.grad)
    dup = g.clone()
    dup[1, 7] = dup[1, 8]  # an exact duplicate: each is the other's neighbour, on both searches
    for method in ("kdtree", "cdist"):
        nn = _self_nearest(dup, chunk=64, method=method)
        assert int(nn[1, 7]) == 8 and int(nn[1, 8]) == 7
    torch.testing.assert_close(spacing_loss(dup), spacing_loss_reference(dup))
    r, c = torch.meshgrid(torch.arange(6.0), torch.arange(6.0), indexing="ij")
    even = torch.stack([r, c, torch.zeros_like(r)], -1).reshape(1, 36, 3) * 0.01
    assert float(spacing_loss(even)) == 0.0
    crowded = even.clone()
    crowded[0, 14] = crowded[0, 15] + torch.tensor([-0.002, 0.0, 0.0])  # 2 mm from its neighbour
    crowded.requires_grad_(True)
    loss = spacing_loss(crowded)
    assert float(loss) > 0
    loss.backward()
    assert crowded.grad[0, 14, 0] > 0 and crowded.grad[0, 15, 0] < 0  # descending moves them apart

def test_far_loss_matches_the_matrix_twin_and_pulls_escaped_points_back():
    """The far-point hinge equals its full-matrix twin (values and gradients), is zero within the
    margin, and pulls a point beyond it back towards the scan."""
    g = 0.1 * torch.randn(2, 150, 3, dtype=torch.float64)
    scan = 0.1 * torch.randn(2, 120, 3, dtype=torch.float64)
    a, b = g.clone().requires_grad_(True), g.clone().requires_grad_(True)
    la, lb = far_loss(a, scan, margin=0.02, chunk=50), far_loss_reference(b, scan, margin=0.02)
    torch.testing.assert_close(la, lb)
    la.backward()
    lb.backward()
    torch.testing.assert_close(a.grad, b.grad)
    scan1 = torch.zeros(1, 1, 3)
    near = torch.tensor([[[0.01, 0.0, 0.0]]])
    assert float(far_loss(near, scan1, margin=0.015)) == 0.0
    far = torch.tensor([[[0.05, 0.0, 0.0]]], requires_grad=True)
    loss = far_loss(far, scan1, margin=0.015)
    torch.testing.assert_close(loss, torch.tensor(0.035 ** 2))
    loss.backward()
    assert far.grad[0, 0, 0] > 0

def test_patch_areas_equal_the_numpy_twin():
    """The training term's areas (torch) and the evaluation's (drape.metrics.lattice_areas) agree."""
    from drape.metrics import lattice_areas

    g = torch.randn(2, 3 * 4 * 5, 3, dtype=torch.float64)
    for b in range(2):
        np.testing.assert_allclose(patch_areas(g, 3, 4, 5)[b].numpy(), lattice_areas(g[b].numpy(), 3, 4, 5))


def test_total_loss_terms(tpl, tables, data):
    model = make_model(tpl, tables)
    ds = FrameDataset(data, "train", gt_points=256, body_points=128)
    batch = collate([ds[0], ds[1]])
    out = model(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"],
                batch["point_idx"], unit_grid(16))
    cfg = preset("smoke").loss
    cfg.w_expansion = 10.0
    cfg.w_balance = 1.0
    cfg.w_spacing = 1.0
    cfg.w_far = 1e4
    loss, logs = total_loss(out, batch, cfg, progress=0.0, lattice=(model.generator.num_patches if hasattr(
        model.generator, "num_patches") else len(model.generator.patches), 4, 4))
    assert torch.isfinite(loss)
    assert set(logs) >= {"loss", "cd", "m2s", "s2m", "nml", "reg", "latent", "collision", "expansion", "balance",
                         "spacing", "far"}
    # the far hinge on the chamfer terms' own matches equals the hinge finding its matches itself
    assert logs["far"] > 0 and logs["far"] == pytest.approx(float(far_loss(out["gen_points"], batch["scan_pc"], cfg.far_margin)), rel=1e-6)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)


def test_flip_swaps_left_and_right(data):
    ds = FrameDataset(data, "train")
    tpl = ds.tpl
    s, _ = normalise(read_frame(ds.items[0][1]), tpl)
    f = flip_sample(s, tpl)
    # twice is the identity (the toy template is exactly symmetric)
    ff = flip_sample(f, tpl)
    for k in ("posed_verts", "cano_verts", "vtransf", "scan_pc", "scan_n"):
        np.testing.assert_allclose(ff[k], s[k], atol=1e-6)
    # the flipped left leg is the mirrored right leg
    lv = np.flatnonzero(tpl.vert_parts == PART["left_upper_leg"])
    np.testing.assert_allclose(f["posed_verts"][lv], s["posed_verts"][tpl.mirror_vertex[lv]] * [-1, 1, 1], atol=1e-6)
    assert (tpl.vert_parts[tpl.mirror_vertex[lv]] == PART["right_upper_leg"]).all()
    assert (mirror_part_ids()[tpl.vert_parts] == tpl.vert_parts[tpl.mirror_vertex]).all()
    # frames stay consistent with the mesh: posed edge ~ vtransf @ canonical edge
    e = tpl.faces[:, :2]
    for smp in (s, f):
        dp = smp["posed_verts"][e[:, 1]] - smp["posed_verts"][e[:, 0]]
        dc = smp["cano_verts"][e[:, 1]] - smp["cano_verts"][e[:, 0]]
        np.testing.assert_allclose(np.einsum("eij,ej->ei", smp["vtransf"][e[:, 0]], dc), dp, atol=1e-5)
    # rotations stay rotations
    np.testing.assert_allclose(np.linalg.det(f["vtransf"]), 1.0, atol=1e-5)


def test_dataset_items(data):
    ds = FrameDataset(data, "train", variant="hybrid", flip_prob=1.0, gt_points=300, body_points=100, seed=3)
    it = ds[0]
    assert it["flipped"] and it["scan_pc"].shape == (300, 3) and it["point_idx"].shape == (100,)
    labels = ds.garments[it["garment"]].labels
    assert (labels[ds._point_mirror][it["point_idx"]] != 2).all()  # hybrid: no region-2 body points
    again = ds[0]
    np.testing.assert_array_equal(it["point_idx"], again["point_idx"])  # deterministic per (seed, epoch, i)
    ds.set_epoch(1)
    assert not np.array_equal(ds[0]["scan_pc"], it["scan_pc"])
    full = FrameDataset(data, "test", variant="deform-only")[0]
    assert full["point_idx"].shape == (ds.tpl.num_points,)


def test_shape_decoder_exports_to_onnx(tpl, tables, tmp_path):
    """One of the three graphs through torch.onnx (dynamo) and ONNX Runtime (the others: export/)."""
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    model = make_model(tpl, tables).eval()
    cano, posed, vt = inputs(tpl, B=1)
    g, l = (c.detach() for c in model.codes(torch.tensor([0])))
    with torch.no_grad():
        pc = model.pose_encoder(cano, posed)
        ref = model.decoder(pc, cano, posed, vt, g, l)
    args = (pc, cano, posed, vt, g, l)
    torch.onnx.export(model.decoder, args, tmp_path / "dec.onnx", dynamo=True, external_data=False, verbose=False)
    sess = ort.InferenceSession(str(tmp_path / "dec.onnx"))
    outs = sess.run(None, {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args)})
    for o, r in zip(outs, ref):
        np.testing.assert_allclose(o, r.numpy(), atol=1e-5)
    ops_used = {n.op_type for n in __import__("onnx").load(tmp_path / "dec.onnx").graph.node}
    assert "Softplus" not in ops_used and "GatherND" not in ops_used
