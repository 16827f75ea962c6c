"""``drape eval --bundle``: the bundle scored through the service's engine, on every returned point."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from tests.service_fixtures import fake_bundle_dir  # noqa: F401


def _dataset(root, bundle_dir, served_as_scan: bool):
    """Two test frames of the bundle's last garment, the scan being the service's own answer (or a shifted copy)."""
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(bundle_dir)
    e = Engine(b, create_backend("cpu", 1), coverage=True)
    g = e.names[-1]
    d = root / g / "test"
    d.mkdir(parents=True)
    for k, v in enumerate(b.examples["vertices"][:2]):
        v = v.astype(np.float32)
        out = e.run([e.validate_frame(PreparedFrame(v.copy(), e.garment(e._index[g]), num_points=-1,
                                                    canonical=b.template.verts.astype(np.float32)))])[0]
        scan = out.points if served_as_scan else out.points + np.float32([0.0, 0.0, 0.01])
        np.savez(d / f"{g}.100.{k:05d}.npz", scan_pc=scan, scan_n=out.normals, body_verts=v,
                 cano_verts=b.template.verts.astype(np.float32), scan_name=np.array(f"{g}.100.{k:05d}"),
                 floor_z=np.float32(v[:, 2].min() - 0.5), seat=np.zeros(7, np.float32), seat_active=np.bool_(False),
                 motion=np.array(["walk", "squat"][k]))
    return g


def test_eval_bundle_scores_what_the_service_serves(fake_bundle_dir, tmp_path):  # noqa: F811
    from models import evaluate as ev

    g = _dataset(tmp_path / "data", fake_bundle_dir, served_as_scan=True)
    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    out = tmp_path / "eval.json"
    assert ev.run(p.parse_args(["--bundle", str(fake_bundle_dir), "--data", str(tmp_path / "data"), "--json",
                                str(out), "--quiet", "--render", str(tmp_path / "img")])) == 0
    res = json.loads(out.read_text())
    m = res["garments"][g]
    # the scan IS the served answer: every point has its twin at distance 0
    assert m["cd"] < 1e-9 and m["nml"] < 1e-6
    assert set(res["motions"]) == {"walk", "squat"}
    assert m["below_floor"] == 0.0 and m["in_seat"] == 0.0
    assert m["leg_holes"] is not None and 0.0 <= m["leg_holes"] <= 1.0
    first = sorted((tmp_path / "data" / g / "test").glob("*.npz"))[0]
    assert res["coverage"] == "on" and res["frames"][g][0]["points"] == len(np.load(first)["scan_pc"])
    # one render per hard motion class present (squat; walk is not hard), the answer beside the GT
    assert [Path(r).name for r in res["renders"]] == [f"{g}.squat.png"]
    from PIL import Image

    assert Image.open(res["renders"][0]).size[0] == 2 * 384


def test_eval_bundle_sees_a_shift(fake_bundle_dir, tmp_path):  # noqa: F811
    from export.evaluate_bundle import evaluate_bundle

    g = _dataset(tmp_path / "data", fake_bundle_dir, served_as_scan=False)
    res = evaluate_bundle(fake_bundle_dir, tmp_path / "data", progress=False)
    # a 1 cm shift: both chamfer terms near 1e-4 m^2 (1.0 in reported units), point-to-plane smaller
    assert 0.3 < res["garments"][g]["cd"] < 2.5


def test_eval_bundle_reports_the_generator_patches(fake_bundle_dir, tmp_path):  # noqa: F811
    """--patches: per generator patch its lattice area, spacing, error and share of the scan, from
    the generator run once more in the frame's normalisation (its points in the scan's world frame:
    the scan here is the served answer at the default count, so the error of the generated points
    is ~0 where the selection kept them all, and millimetres elsewhere)."""
    from export.evaluate_bundle import evaluate_bundle
    from service.bundle import Bundle

    g = _dataset(tmp_path / "data", fake_bundle_dir, served_as_scan=True)
    res = evaluate_bundle(fake_bundle_dir, tmp_path / "data", coverage="off", num_points=None, progress=False,
                          patches=True, render_dir=tmp_path / "img")
    p = res["patches"][g]
    K = Bundle.load(fake_bundle_dir).num_patches
    assert p["frames"] == 2 and all(len(p[k]) == K for k in ("area_m2", "spacing_mm", "m2s", "gt_share"))
    assert all(a > 0 for a in p["area_m2"]) and all(s > 0 for s in p["spacing_mm"])
    assert min(p["m2s"]) < 1e-6 and max(p["m2s"]) < 1.0  # reported x1e-4 m^2: under 1 cm rms
    assert abs(sum(p["gt_share"]) - 1.0) < 1e-3  # every scan point has its nearest patch (4 decimals each)
    # with --render, the hard class's frame also as the generated points coloured by patch
    assert sorted(Path(r).name for r in res["renders"]) == [f"{g}.squat.patches.png", f"{g}.squat.png"]


def test_lattice_areas_of_a_known_lattice():
    from drape.metrics import lattice_areas

    r, c = np.meshgrid(np.arange(4.0), np.arange(5.0), indexing="ij")
    flat = np.stack([r, c, np.zeros_like(r)], -1).reshape(20, 3) * 0.01  # 1 cm cells: 12 cm^2
    two = np.concatenate([flat, 2 * flat])
    np.testing.assert_allclose(lattice_areas(two, 2, 4, 5), [12e-4, 48e-4])
