"""Evaluation: metric functions against hand values, and ``drape eval`` on a tiny trained run."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from drape import metrics as dm
from models import evaluate as ev
from models import train as train_mod
from models.render import render_clouds, splat, view_basis
from models.toy import write_toy_dataset


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaltoy")
    data = write_toy_dataset(root / "data", frames=2, test_frames=2)
    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    out = root / "run"
    assert train_mod.run(p.parse_args(["--preset", "smoke", "--data", str(data), "--out", str(out), "--steps", "2",
                                       "--quiet", "--threads", "1"])) == 0
    return data, out


def test_cd_nml_hand_values():
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    gt_n = np.array([[0.0, 0, 1], [0.0, 0, 1]])
    pred = np.array([[0.0, 0, 0.1], [1.0, 0.2, 0]])
    pred_n = np.array([[0.0, 0, 1], [1.0, 0, 0]])
    cd, nml = dm.cd_nml(pred, pred_n, gt, gt_n)
    m2s = (0.1 ** 2 + 0.0) / 2  # point-to-plane: the second point lies in its nearest GT plane
    s2m = (0.1 ** 2 + 0.2 ** 2) / 2
    assert cd == pytest.approx(m2s + s2m)
    assert nml == pytest.approx((0 + 2 / 3) / 2)
    assert all(math.isnan(v) for v in dm.cd_nml(pred[:0], pred_n[:0], gt, gt_n))


def test_spacing_cv():
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    grid = np.concatenate([g, np.zeros((len(g), 1))], 1)
    assert dm.spacing_cv(grid) == pytest.approx(0.0, abs=1e-9)
    clumpy = np.concatenate([grid, grid[:50] + 0.01])
    assert dm.spacing_cv(clumpy) > 0.5
    assert math.isnan(dm.spacing_cv(grid[:2]))


def test_select_points_fps():
    rng = np.random.default_rng(0)
    pred = {"points": rng.random((1000, 3)).astype(np.float32), "normals": rng.random((1000, 3)),
            "labels": np.zeros(1000, np.uint8)}
    s = ev.select_points(pred, 300)
    assert s["points"].shape == (300, 3) and s["labels"].shape == (300,)
    assert len(np.unique(s["points"], axis=0)) == 300
    assert ev.select_points(pred, 5000) is pred


def test_predict_labels_per_variant(run):
    data, out = run
    model, meta = train_mod.load_run(out)
    from models.data import FrameDataset

    s = FrameDataset(data, "test", meta["template"])[0]
    pred = ev.predict(model, s, s["garment"], 64)
    cut = model.cut_labels[s["garment"]].numpy()
    n_body = int((cut != 2).sum())
    assert len(pred["points"]) == n_body + 64
    assert (pred["labels"][:n_body] == np.where(cut[cut != 2] == 0, 0, 1)).all()
    assert (pred["labels"][n_body:] == 2).all()


def test_drape_eval_json(run, tmp_path):
    data, out = run
    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    path = tmp_path / "res.json"
    assert ev.run(p.parse_args([str(out), "--data", str(data), "--json", str(path), "--quiet",
                                "--render", str(tmp_path / "renders")])) == 0
    res = json.loads(path.read_text())
    assert set(res["garments"]) == {"skirt", "dress"}
    for m in list(res["garments"].values()) + [res["overall"]]:
        for k in ("cd", "nml", "loose_cd", "uniformity"):
            assert m[k] is not None and np.isfinite(m[k]) and m[k] >= 0, (k, m)
    assert res["overall"]["frames"] == 4
    assert res["units"]["cd"] == "1e-4 m^2"
    assert (tmp_path / "renders" / "skirt.png").stat().st_size > 1000


def test_render_views(tmp_path):
    b = view_basis("+z", "-y")
    np.testing.assert_allclose(b, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # body's left on the image's right
    bb = view_basis("+z", "-y", back=True)
    np.testing.assert_allclose(bb[0], [-1, 0, 0])
    pts = np.array([[0.0, 0, 0], [0.0, -1, 0]])  # the second is nearer the front camera
    col = np.array([[1.0, 0, 0], [0.0, 1, 0]])
    img = splat(pts, col, b, size=9, extent=(-1, 1, -1, 1), radius=0)
    np.testing.assert_allclose(img[4, 4], [0, 1, 0])
    img = splat(pts, col, bb, size=9, extent=(-1, 1, -1, 1), radius=0)
    np.testing.assert_allclose(img[4, 4], [1, 0, 0])
    n = np.random.default_rng(0).normal(size=(200, 3))
    path = render_clouds([("a", n, n / np.linalg.norm(n, axis=1, keepdims=True))], tmp_path / "x.png")
    assert path.stat().st_size > 1000


def test_render_runs_side_by_side(run, tmp_path):
    from models.render import main

    data, out = run
    assert main(["--runs", f"a={out}", f"b={out}", "--data", str(data), "--out", str(tmp_path), "--size", "128"]) == 0
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 1000 for p in pngs)  # one frame per garment
