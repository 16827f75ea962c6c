"""A short simulated sequence (floor, seat, quality gate), its archive, the rebuild, and the cut-map check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drape.template import UNCLOTHED_PARTS
from models.garments import GARMENTS, Garment, build_cloth
from models.sim import SimParams

pytestmark = pytest.mark.slow

# few rings, the real number of columns (with fewer, the two waist samples that the pinned band
# presses into the thighs at a 90 degree hip flex already exceed the 0.5% gate)
GARMENT = Garment("test_skirt", "coarse test skirt", length=0.4, flare=0.5, tightness=0.0, num_generated=1024,
                  rings=7, cols=36)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, anny_template):
    """One short, coarse seated sequence of a flared skirt (about a minute on 2 cores incl. kernel builds)."""
    pytest.importorskip("newton")
    from models.motion import Segment
    from models.synth import SequenceSpec, rebuild_sequence, simulate_sequence

    root = tmp_path_factory.mktemp("synth")
    spec = SequenceSpec(GARMENT, 0, "train", [Segment("sit", 1.5, seed=3)], seed=11)
    path = simulate_sequence(spec, root / "archive", anny_template, settle=0.3, stride=3,
                             sim_params=SimParams(substeps=6, iterations=4), log=print)
    rec = rebuild_sequence(path, root / "data", anny_template, scan_points=12000)
    return root, path, rec, spec


def test_sequence_quality(simulated):
    root, path, rec, _ = simulated
    files = sorted((root / "data" / "test_skirt" / "train").glob("*.npz"))
    assert rec["frames_kept"] == len(files) >= 10
    gated = rec["frames_kept"] + rec["frames_rejected"]
    assert rec["frames_rejected"] <= 0.2 * gated, rec["attempts"]
    assert rec["penetration_max"] <= 0.005, "cloth inside the full-resolution body, the floor or the seat"
    assert rec["floor_penetration_max"] == 0.0 and rec["seat_penetration_max"] == 0.0
    assert rec["max_speed_max"] < SimParams().max_speed
    assert rec["seat"] is not None, "a seated motion gets a seat"
    print(f"sim: {rec['seconds_per_frame']:.2f} s per frame, penetration {100 * rec['penetration_max']:.2f}%, "
          f"archive {path.stat().st_size} bytes for {rec['frames_kept']} frames")
    marker = json.loads((root / "data" / "test_skirt" / "sequences" / "test_skirt.000.json").read_text())
    assert marker["frames_kept"] == rec["frames_kept"] and marker["motions"] == ["sit"]


def test_frame_format_and_scene(simulated, anny_template):
    root, *_ = simulated
    files = sorted((root / "data" / "test_skirt" / "train").glob("*.npz"))
    active = []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            V = anny_template.num_verts
            assert z["scan_pc"].dtype == np.float32 and z["scan_pc"].shape[1] == 3
            assert z["scan_n"].shape == z["scan_pc"].shape
            np.testing.assert_allclose(np.linalg.norm(z["scan_n"], axis=1), 1, atol=1e-4)
            assert z["body_verts"].shape == (V, 3) and z["vtransf"].shape == (V, 3, 3)
            assert z["cano_verts"].shape == (V, 3) and z["pose"].shape == (104, 4, 4) and z["shape"].shape == (6,)
            assert str(z["garment"]) == "test_skirt" and str(z["scan_name"]) == f.stem and str(z["motion"]) == "sit"
            assert np.isfinite(z["scan_pc"]).all() and 8000 < len(z["scan_pc"]) <= 12000
            # standing on the floor: the lowest body vertex at z = 0, nothing of the cloth below it
            assert abs(z["body_verts"][:, 2].min() - float(z["floor_z"])) < 1e-4
            assert z["garment_verts"][:, 2].min() >= float(z["floor_z"]) - 1e-3
            assert z["garment_faces"].max() < len(z["garment_verts"]) and z["seat"].shape == (7,)
            active.append(bool(z["seat_active"]))
            R = z["vtransf"]
            np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.eye(3)[None].repeat(V, 0), atol=1e-4)
            covered = z["covered"]
    assert any(active) and not all(active), "the seat appears only while the hips are low"
    # (last frame, standing again) the skirt hides the thighs, never the head or hands
    assert covered[anny_template.part_mask(UNCLOTHED_PARTS, points=True)].mean() < 0.01
    assert covered[anny_template.part_mask(["left_upper_leg", "right_upper_leg"], points=True)].mean() > 0.5


def test_rebuild_reproduces_the_frames(simulated, anny_template, tmp_path):
    """The archive is enough: a rebuild elsewhere writes the same frames, array for array."""
    from models.synth import rebuild_sequence

    root, path, rec, _ = simulated
    again = rebuild_sequence(path, tmp_path, anny_template, scan_points=12000)
    assert again["frames_kept"] == rec["frames_kept"]
    a = sorted((root / "data" / "test_skirt" / "train").glob("*.npz"))
    b = sorted((tmp_path / "test_skirt" / "train").glob("*.npz"))
    assert [f.name for f in a] == [f.name for f in b]
    for fa, fb in zip(a[::3], b[::3]):
        with np.load(fa, allow_pickle=False) as za, np.load(fb, allow_pickle=False) as zb:
            assert set(za.files) == set(zb.files)
            for k in za.files:
                np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{fa.name}:{k}")


def test_archive_stores_the_anchors_and_format_1_rebuilds_the_same(simulated, anny_template, tmp_path):
    """Format 2 stores the anchors the simulation encoded with; the same sequence written as format 1
    (no anchors: recovered from its offsets) rebuilds to the same frames, and a rebuild whose cloth
    is not the simulated one (anchors moved to other vertices) is refused."""
    from models.archive import read_archive
    from models.synth import RebuildMismatch, rebuild_sequence

    root, path, rec, _ = simulated
    arc = read_archive(path)
    assert arc["meta"]["format"] == 2 and arc["anchors"] is not None and len(arc["anchors"]) == rec["cloth_particles"]
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "anchors"}
    arrays["meta"] = np.array(json.dumps(dict(json.loads(str(arrays["meta"])), format=1)))
    old = tmp_path / "v1" / path.parent.name / path.name
    old.parent.mkdir(parents=True)
    np.savez_compressed(old, **arrays)
    rebuild_sequence(old, tmp_path / "data", anny_template, scan_points=12000)
    a = sorted((root / "data" / "test_skirt" / "train").glob("*.npz"))
    b = sorted((tmp_path / "data" / "test_skirt" / "train").glob("*.npz"))
    assert [f.name for f in a] == [f.name for f in b]
    for fa, fb in zip(a[::4], b[::4]):
        with np.load(fa) as za, np.load(fb) as zb:
            np.testing.assert_array_equal(za["garment_verts"], zb["garment_verts"], err_msg=fa.name)
            np.testing.assert_array_equal(za["scan_pc"], zb["scan_pc"], err_msg=fa.name)
    # anchors on the far side of the body: the rebuilt cloth is not what the simulator measured
    arrays["meta"] = np.array(json.dumps(dict(json.loads(str(arrays["meta"])), format=2)))
    arrays["anchors"] = np.asarray(arc["anchors"][::-1], np.int32)
    bad = tmp_path / "bad" / path.parent.name / path.name
    bad.parent.mkdir(parents=True)
    np.savez_compressed(bad, **arrays)
    with pytest.raises(RebuildMismatch, match="test_skirt.000 frame"):
        rebuild_sequence(bad, tmp_path / "data-bad", anny_template, scan_points=12000)


def test_resume_skips_finished_sequences(simulated, anny_template):
    from models.synth import simulate_sequence

    root, path, _, spec = simulated
    mtime = path.stat().st_mtime_ns
    assert simulate_sequence(spec, root / "archive", anny_template) == path
    assert path.stat().st_mtime_ns == mtime


def test_cut_map_rule_matches_ray_coverage(simulated, anny_template):
    from models.cutmap import GENERATED, UNCLOTHED, compute_dataset_cut_map, load_cut_map

    root, *_ = simulated
    data = root / "data"
    meta = compute_dataset_cut_map(data, "test_skirt", anny_template)
    labels = load_cut_map(data / "test_skirt" / "cut_map.npz", anny_template.num_points)
    # a 1.5 s coarse sequence spent mostly seated, where the skirt leaves the tops of the thighs
    # bare in most frames while the band rule marks whole thigh bands loose (measured 0.60 here);
    # the default dataset's figures are in docs/results/dataset.json
    assert meta["iou_vs_rays"] >= 0.5, meta
    assert meta["iou_vs_scan_rule"] >= 0.6, meta
    assert (labels[anny_template.part_mask(UNCLOTHED_PARTS, points=True)] == UNCLOTHED).all()
    assert (labels == GENERATED).sum() > 3000
    assert (data / "test_skirt" / "cut_map.png").stat().st_size > 10000


def test_dataset_report(simulated):
    from models.synth import dataset_report

    root, *_ = simulated
    rep = dataset_report(root / "data")["test_skirt"]
    assert rep["train_bodies"] == 1 and rep["motions"] == ["sit"] and rep["test_sequences"] == 0
    assert 0.9 < rep["train_seconds"] < 1.3
    for k in ("frames", "rejected_share", "penetration_max", "floor_penetration_max", "cut_map_iou"):
        assert k in rep


def test_cloth_rest_shape_encloses_the_body(anny_template):
    from models.meshquery import inside_mesh
    from models.synth import build_sim_cloth

    tpl = anny_template
    for g in GARMENTS.values():
        cloth = build_sim_cloth(g, tpl.verts, tpl, SimParams())
        assert cloth.verts.shape == (g.rings * g.cols, 3)
        assert not inside_mesh(cloth.verts, tpl.verts, tpl.faces).any(), g.name
        assert abs((cloth.waist_z - cloth.hem_z) - g.length) < 1e-6
        assert build_cloth(g, tpl.verts, tpl).verts.shape == cloth.verts.shape


def test_contact_sheet_shows_the_seated_frame(simulated, anny_template, tmp_path):
    from PIL import Image

    from models.synth import contact_sheet

    root, *_ = simulated
    data = root / "data"
    anny_template.save(data / "template.npz")
    png = contact_sheet(data, "test_skirt", tmp_path / "sheet.png", size=160)
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape[1] == 160 and img.shape[0] > 2 * 160  # one column (one class), front and side rows
    drawn = (np.abs(img - 255).sum(-1) > 30).mean()
    assert drawn > 0.1, "body, floor and seat fill a good part of the panels"
