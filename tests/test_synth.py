"""A few low-resolution simulated frames with the quality checks, the scan, and the cut-map rule."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drape.template import UNCLOTHED_PARTS
from models.garments import GARMENTS, Garment, build_cloth
from models.sim import SimParams


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, anny_template):
    """One short, coarse sequence of a flared skirt (about 1 minute on 2 cores incl. kernel builds)."""
    pytest.importorskip("newton")
    from models.synth import simulate_sequence

    out = tmp_path_factory.mktemp("synth")
    g = Garment("test_skirt", "coarse test skirt", length=0.4, flare=0.5, tightness=0.0, num_generated=1024,
                rings=7, cols=20)
    rec = simulate_sequence(g, 0, "train", "walk", out, seed=1, template=anny_template, duration=0.55, settle=0.4,
                            scan_points=12000, sim_params=SimParams(substeps=6, iterations=4))
    return out, rec


def test_sequence_quality(simulated):
    out, rec = simulated
    files = sorted((out / "test_skirt" / "train").glob("*.npz"))
    assert rec["frames_kept"] == len(files) >= 8
    assert rec["frames_rejected"] == 0
    assert rec["penetration_max"] <= 0.005, "cloth particles inside the full-resolution body"
    assert rec["max_speed"] < SimParams().max_speed
    print(f"sim: {rec['seconds_per_frame']:.2f} s per frame, penetration {100 * rec['penetration_max']:.2f}%")
    marker = json.loads((out / "test_skirt" / "sequences" / "test_skirt.000.json").read_text())
    assert marker["frames_kept"] == rec["frames_kept"]


def test_frame_format(simulated, anny_template):
    out, _ = simulated
    f = sorted((out / "test_skirt" / "train").glob("*.npz"))[0]
    with np.load(f, allow_pickle=False) as z:
        V = anny_template.num_verts
        assert z["scan_pc"].dtype == np.float32 and z["scan_pc"].shape[1] == 3
        assert z["scan_n"].shape == z["scan_pc"].shape
        np.testing.assert_allclose(np.linalg.norm(z["scan_n"], axis=1), 1, atol=1e-4)
        assert z["body_verts"].shape == (V, 3) and z["vtransf"].shape == (V, 3, 3)
        assert z["cano_verts"].shape == (V, 3) and z["pose"].shape == (104, 4, 4) and z["shape"].shape == (6,)
        assert str(z["garment"]) == "test_skirt" and str(z["scan_name"]) == f.stem
        assert np.isfinite(z["scan_pc"]).all() and 8000 < len(z["scan_pc"]) <= 12000
        R = z["vtransf"]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.eye(3)[None].repeat(V, 0), atol=1e-4)
        covered = z["covered"]
        # the skirt hides the thighs, never the head or hands
        assert covered[anny_template.part_mask(UNCLOTHED_PARTS, points=True)].mean() < 0.01
        assert covered[anny_template.part_mask(["left_upper_leg", "right_upper_leg"], points=True)].mean() > 0.5


def test_resume_skips_finished_sequences(simulated, anny_template):
    from models.synth import simulate_sequence

    out, rec = simulated
    # the finished test_skirt sequence is reused, not simulated again (its marker is returned)
    g = Garment("test_skirt", "", 0.4, 0.5, 0.0, 1024, 7, 20)
    assert simulate_sequence(g, 0, "train", "walk", out, seed=1, template=anny_template) == rec


def test_cut_map_rule_matches_simulator_coverage(simulated, anny_template, tmp_path):
    from models.cutmap import GENERATED, UNCLOTHED, compute_dataset_cut_map, load_cut_map

    out, _ = simulated
    meta = compute_dataset_cut_map(out, "test_skirt", anny_template)
    labels = load_cut_map(out / "test_skirt" / "cut_map.npz", anny_template.num_points)
    # a 0.5 s coarse sequence whose cloth is still falling: the dataset itself measures >= 0.9 (docs/DATA.md)
    assert meta["iou_vs_simulator"] >= 0.85, meta
    assert (labels[anny_template.part_mask(UNCLOTHED_PARTS, points=True)] == UNCLOTHED).all()
    assert (labels == GENERATED).sum() > 3000
    assert (out / "test_skirt" / "cut_map.png").stat().st_size > 10000


def test_cloth_rest_shape_encloses_the_body(anny_template):
    from scipy.spatial import cKDTree

    from drape.template import vertex_normals
    from models.synth import inside_body

    tpl = anny_template
    vn = vertex_normals(tpl.verts, tpl.faces)
    for g in GARMENTS.values():
        cloth = build_cloth(g, tpl.verts, tpl)
        assert cloth.verts.shape == (g.rings * g.cols, 3)
        assert not inside_body(cloth.verts, tpl.verts, vn, cKDTree(tpl.verts)).any(), g.name
        assert abs((cloth.waist_z - cloth.hem_z) - g.length) < 1e-6
