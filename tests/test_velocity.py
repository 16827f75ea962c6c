"""``model.motion``: the body's vertex velocity from the previous frame as an input (data, model,
resuming a pose-only run into a motion one)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch

from models import train as train_mod
from models.config import preset
from models.data import FrameDataset, body_velocity, collate, flip_sample, normalise, previous_frames, read_frame
from models.motion import FPS
from models.networks import unit_grid
from models.toy import write_toy_dataset

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def seq_data(tmp_path_factory):
    """A toy dataset whose train frames are named like the synthetic ones: one sequence at stride 2
    with a gap (frame 16 missing: a rejected frame)."""
    root = write_toy_dataset(tmp_path_factory.mktemp("toy") / "data", garments=("dress",), frames=5, test_frames=1)
    files = sorted((root / "dress" / "train").glob("*.npz"))
    for f, n in zip(files, (10, 12, 14, 18, 20)):
        f.rename(f.with_name(f"dress.007.{n:05d}.npz"))
    return root


def test_previous_frames_follow_the_sequence_and_skip_gaps(tmp_path):
    names = ["g.000.00010", "g.000.00012", "g.000.00016", "g.000.00018", "g.001.00004", "g.001.00006", "odd"]
    got = previous_frames([tmp_path / f"{n}.npz" for n in names], fps=60)
    assert {k.stem: (v[0].stem, v[1]) for k, v in got.items()} == {
        "g.000.00012": ("g.000.00010", 2 / 60), "g.000.00018": ("g.000.00016", 2 / 60),
        "g.001.00006": ("g.001.00004", 2 / 60)}


def test_the_dataset_gives_the_velocity_in_the_frames_own_frame(seq_data):
    ds = FrameDataset(seq_data, "train", motion=True)
    by_name = {ds.items[i][1].stem: i for i in range(len(ds))}
    first = ds[by_name["dress.007.00010"]]
    assert first["velocity"].shape == first["posed_verts"].shape and not first["velocity"].any()
    assert not ds[by_name["dress.007.00018"]]["velocity"].any()  # after the gap: no predecessor
    s = ds[by_name["dress.007.00012"]]
    raw_t = read_frame(ds.items[by_name["dress.007.00012"]][1])
    raw_p = read_frame(ds.items[by_name["dress.007.00010"]][1])
    local, fr = normalise(raw_t, ds.tpl)
    want = (local["posed_verts"].astype(np.float64) - fr.to_local(raw_p["body_verts"])) * (FPS / 2)
    np.testing.assert_allclose(s["velocity"], want, atol=1e-4)
    assert s["velocity"].dtype == np.float32 and np.abs(s["velocity"]).max() > 0.1
    np.testing.assert_allclose(body_velocity(local["posed_verts"], raw_p["body_verts"], fr, 2 / FPS), want, atol=1e-4)
    # the x-flip mirrors it with the vertices
    flipped = flip_sample(s, ds.tpl)
    np.testing.assert_array_equal(flipped["velocity"], s["velocity"][ds.tpl.mirror_vertex] * np.float32([-1, 1, 1]))
    # without motion the item has no velocity; with zero_velocity_prob=1 it is always zero
    assert "velocity" not in FrameDataset(seq_data, "train")[0]
    assert not FrameDataset(seq_data, "train", motion=True, zero_velocity_prob=1.0)[by_name["dress.007.00012"]][
        "velocity"].any()


def _smoke_model(seq_data, motion: bool, seed: int = 0):
    cfg = preset("smoke")
    cfg.model.motion = motion
    ds = FrameDataset(seq_data, "train", motion=True, gt_points=256, body_points=128)
    torch.manual_seed(seed)
    return cfg, ds, train_mod.build_model(cfg, ds.tpl, ds.garments, "hybrid")


def test_a_pose_only_state_loads_into_a_motion_model_unchanged(seq_data):
    _, ds, pose_only = _smoke_model(seq_data, False)
    _, _, moving = _smoke_model(seq_data, True, seed=1)
    padded = train_mod.load_weights(moving, pose_only.state_dict())
    assert len(padded) == 4, padded
    batch = collate([ds[1], ds[2]])
    assert batch["velocity"].abs().max() > 0
    grid = unit_grid(16)
    pose_only.eval(), moving.eval()
    with torch.no_grad():
        a = pose_only(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"], None, grid)
        b = moving(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"], None, grid,
                   batch["velocity"])
        c = moving(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"], None, grid)
    for k in ("body_points", "body_normals", "gen_points", "gen_normals"):
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-6)  # zero columns: velocity changes nothing yet
        torch.testing.assert_close(c[k], a[k], rtol=0, atol=1e-6)  # and None is a still pose
    # once the velocity columns are nonzero the velocity moves both the deformed and the generated points
    with torch.no_grad():
        for key in padded:
            moving.state_dict()[key][:, -3:] = 0.5
        d = moving(batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"], None, grid,
                   batch["velocity"])
    assert (d["body_points"] - a["body_points"]).abs().max() > 1e-4
    assert (d["gen_points"] - a["gen_points"]).abs().max() > 1e-4
    with pytest.raises(RuntimeError, match="cannot become"):
        bad = dict(pose_only.state_dict())
        key = padded[0]
        bad[key] = torch.zeros(bad[key].shape[0], bad[key].shape[1] + 1)
        train_mod.load_weights(moving, bad)


def _train(data, out, *extra):
    p = argparse.ArgumentParser()
    train_mod.add_arguments(p)
    return train_mod.run(p.parse_args(["--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet",
                                       "--threads", "1", *extra]))


def test_a_pose_only_run_resumes_as_a_motion_run(seq_data, tmp_path, capsys):
    run = Path(tmp_path / "run")
    assert _train(seq_data, run, "--steps", "2") == 0
    assert _train(seq_data, run, "--resume", "--steps", "4", "--set", "model.motion=True") == 0
    assert "zero velocity columns" in capsys.readouterr().err
    model, ckpt = train_mod.load_run(run)
    assert ckpt["step"] == 4 and model.cfg.motion
    w = model.state_dict()["generator.part_encoder.global_mlp.0.linear.weight"]
    assert w.shape[1] == 9 and w[:, -3:].abs().max() > 0  # the velocity columns were trained


# ------------------------------------------------------------------ a motion bundle, through the engine


@pytest.fixture(scope="module")
def motion_bundle(tmp_path_factory):
    from export.rewrite import rewrite_bundle
    from export.testing import make_smoke_bundle

    b = make_smoke_bundle(tmp_path_factory.mktemp("motion"), int8=False, sets=("model.motion=True",), name="motion")
    rewrite_bundle(b, log=lambda m: None)  # what the service serves (gathering decoder and encoder)
    return b


def test_a_motion_bundle_takes_the_velocity_and_serves_it_as_torch_does(motion_bundle):
    import json

    from export import parity
    from models.train import load_run
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import DEFAULT_DT, Engine, PreparedFrame

    m = json.loads((motion_bundle / "manifest.json").read_text())
    assert m["parity"]["passed"]
    for g in ("pose_encoder", "generator"):
        assert "velocity" in [t["name"] for t in m["graphs"][g]["inputs"]], g
    b = Bundle.load(motion_bundle)
    assert b.motion
    eng = Engine(b, create_backend("cpu", 1))
    assert eng.describe()["motion"] is True
    model, _ = load_run(Path(m["training"]["checkpoint"]).parent)
    model.eval()
    with torch.no_grad():  # velocity weights as large as the others: the velocity must show
        for key in train_mod.motion_input_keys(model):
            model.state_dict()[key][:, -3:] = model.state_dict()[key][:, :3]
    v = b.examples["vertices"][0].astype(np.float32)
    rng = np.random.default_rng(0)
    prev = v - rng.normal(0, 0.01, v.shape).astype(np.float32) - np.float32([0.02, 0.0, 0.0])
    f = parity.Frame("moving", 0, b.template.verts, None, None,
                     body={"vertices": v, "canonical": b.template.verts.astype(np.float32), "vtransf": None,
                           "previous": prev, "dt": DEFAULT_DT})
    n = parity.normalised(eng, f)
    assert n.velocity is not None and np.abs(n.velocity).max() > 0.5  # cm per 1/30 s: tens of cm/s
    x = parity.batch_inputs([n], b.code_global, b.code_local, motion=True)
    ref = parity.run_torch(model, x, unit_grid_for(eng, 0))
    onnx = parity.graphs_alone(eng, x, unit_grid_for(eng, 0), ref)  # the graphs themselves: max |torch - onnx|
    # (the bundle's weights are the run's; our edited torch weights differ, so compare the run's own)
    model2, _ = load_run(Path(m["training"]["checkpoint"]).parent)
    model2.eval()
    ref2 = parity.run_torch(model2, x, unit_grid_for(eng, 0))
    alone = parity.graphs_alone(eng, x, unit_grid_for(eng, 0), ref2)
    assert max(alone.values()) < 1e-4, alone
    assert max(onnx.values()) > max(alone.values())  # the edited velocity weights change the answer
    # through the engine: the previous frame changes the answer, a still pose is zero velocity
    g = eng.garment(0)
    moving = eng.run([eng.validate_frame(PreparedFrame(v, g, num_points=None, previous=prev))])[0]
    still = eng.run([eng.validate_frame(PreparedFrame(v, g, num_points=None))])[0]
    same = eng.run([eng.validate_frame(PreparedFrame(v, g, num_points=None, previous=v))])[0]
    np.testing.assert_array_equal(still.points, same.points)
    assert len(moving.points) == len(still.points)
    assert np.abs(moving.points - still.points).max() > 0
    from service.errors import ApiError

    with pytest.raises(ApiError, match=r"previous_vertices must be \(\d+, 3\)"):
        eng.validate_frame(PreparedFrame(v, g, previous=v[:10]))
    with pytest.raises(ApiError, match="dt must be the seconds since the previous frame"):
        eng.validate_frame(PreparedFrame(v, g, previous=prev, dt=0.0))


def unit_grid_for(eng, garment: int):
    from service.bundle import unit_grid

    return unit_grid(eng.garment(garment).num_generated // eng.K)


def test_the_service_takes_the_previous_frame_on_every_transport(motion_bundle):
    """A real uvicorn on loopback: JSON previous_vertices, binary ?previous=true, the stream's own
    previous frame (frame ids / fps) give the same answer; a still pose differs; bad input is a 422
    naming what was expected."""
    import httpx

    from service.client import DrapeClient, DrapeError
    from tests.live import LiveServer

    with LiveServer(motion_bundle, timeout=90, warmup="blocking", precision="fp32") as srv, \
            DrapeClient(srv.url) as c:
        assert c.model()["engine"]["motion"] is True
        v = c.example(c.examples()[0])
        prev = v - np.float32([0.03, 0.0, 0.0])  # the body moved 3 cm in x since the frame before
        still = c.clothe(v, num_points=200)
        js = c.clothe(v, num_points=200, binary=False, previous_vertices=prev)
        bn = c.clothe(v, num_points=200, previous_vertices=prev)
        bn2 = c.clothe(v, num_points=200, previous_vertices=prev, dt=1 / 15)
        np.testing.assert_allclose(js.points, bn.points, atol=1e-6)
        assert np.abs(bn.points - still.points).max() > 0
        assert np.abs(bn2.points - bn.points).max() > 0  # half the speed over twice the time
        with c.stream(num_points=200, fps=30) as s:
            assert s.config["motion"] is True and s.config["fps"] == 30
            s.send(prev, frame_id=10)
            st = s.send(v, frame_id=11)  # 1/30 s after the answered frame 10
            np.testing.assert_allclose(st.points, bn.points, atol=1e-6)
            st2 = s.send(v, frame_id=13)  # 2/30 s after frame 11, which was at v: still
            np.testing.assert_allclose(st2.points, still.points, atol=1e-6)
        with c.stream(num_points=200, fps=0) as s:  # fps 0: every frame a still pose
            s.send(prev, frame_id=1)
            np.testing.assert_allclose(s.send(v, frame_id=2).points, still.points, atol=1e-6)
        V = len(v)
        for params, body, want in (
                ({"previous": "true"}, v.tobytes(), "with previous=true the body must be 2 bodies"),
                ({"previous": "maybe"}, v.tobytes(), "previous must be true or false"),
                ({"previous": "true", "dt": "0"}, v.tobytes() + prev.tobytes(), "dt must be the seconds"),
                ({"dt": "0.1"}, v.tobytes(), "dt goes with previous=true")):
            r = httpx.post(srv.url + "/v1/clothe", params=params, content=body,
                           headers={"Content-Type": "application/octet-stream"})
            assert r.status_code == 422 and want in r.json()["detail"], (params, r.text)
        with pytest.raises(DrapeError, match=rf"previous_vertices must be \({V}, 3\)"):
            c.clothe(v, binary=False, previous_vertices=prev[:5])
        r = httpx.post(srv.url + "/v1/clothe", json={"vertices": v.tolist(), "dt": 0.1})
        assert r.status_code == 422 and "dt goes with previous_vertices" in r.json()["detail"], r.text


def test_eval_bundle_gives_a_motion_bundle_the_previous_frame_unless_still(motion_bundle, tmp_path):
    """``drape eval --bundle`` on a motion bundle: each frame gets its predecessor in the sequence (as
    a stream sends it), so the second of two consecutive frames is scored moving; ``--still`` scores
    every frame as a still pose.  The first frame has no predecessor: the same either way."""
    from export.evaluate_bundle import evaluate_bundle
    from tests.test_eval_bundle import _dataset

    # frames 00000 and 00001 of one sequence, two example bodies, each scan the still answer
    g = _dataset(tmp_path / "data", motion_bundle, served_as_scan=True)
    moving = evaluate_bundle(motion_bundle, tmp_path / "data", progress=False)
    still = evaluate_bundle(motion_bundle, tmp_path / "data", progress=False, still=True)
    assert moving["motion"] == "previous frame" and still["motion"] == "still"
    (m0, m1), (s0, s1) = moving["frames"][g], still["frames"][g]
    assert m0["cd"] == s0["cd"]  # no predecessor: a still pose both times
    assert m1["cd"] != s1["cd"]  # the scan is the still answer, so moving is scored further from it
    assert s0["cd"] < 1e-9 and s1["cd"] < 1e-9


def test_motion_scale_multiplies_the_velocity_inside_the_model(seq_data):
    """``model.motion_scale`` s: the model fed v with scale s equals the model fed s * v with scale 1."""
    cfg, ds, m1 = _smoke_model(seq_data, True)
    cfg10 = preset("smoke")
    cfg10.model.motion, cfg10.model.motion_scale = True, 10.0
    torch.manual_seed(0)
    m10 = train_mod.build_model(cfg10, ds.tpl, ds.garments, "hybrid")
    m10.load_state_dict(m1.state_dict())
    batch = collate([ds[1], ds[2]])
    m1.eval(), m10.eval()
    args = (batch["cano_verts"], batch["posed_verts"], batch["vtransf"], batch["garment"], None, unit_grid(16))
    with torch.no_grad():
        a = m10(*args, batch["velocity"])
        b = m1(*args, batch["velocity"] * 10.0)
    for k in ("body_points", "gen_points"):
        torch.testing.assert_close(a[k], b[k])


def test_motion_only_trains_the_velocity_columns_alone(seq_data, tmp_path):
    """train.motion_only: after resuming a pose-only run into a motion one, only the velocity
    columns of the 4 input layers change; every other weight and every BatchNorm statistic stays."""
    run = Path(tmp_path / "run")
    assert _train(seq_data, run, "--steps", "2") == 0
    before, _ = train_mod.load_run(run)
    assert _train(seq_data, run, "--resume", "--steps", "5", "--set", "model.motion=True",
                  "--set", "train.motion_only=True", "--set", "train.lr_deformer=0.01") == 0
    after, _ = train_mod.load_run(run)
    b, a = before.state_dict(), after.state_dict()
    padded = set(train_mod.motion_input_keys(after))
    for k, v in a.items():
        if k in padded:
            torch.testing.assert_close(v[:, :-3], b[k], rtol=0, atol=0)
            assert v[:, -3:].abs().max() > 0, k
        else:
            torch.testing.assert_close(v, b[k], rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match="needs model.motion"):
        cfg = preset("smoke")
        cfg.train.motion_only = True
        train_mod.make_optimizer(before, cfg)


# ------------------------------------------------------------------ model.motion_lag: the body that long before


def test_previous_frames_with_a_lag_take_the_frame_that_many_seconds_back(tmp_path):
    names = ["g.000.00010", "g.000.00012", "g.000.00014", "g.000.00016", "g.000.00020", "g.001.00002", "g.001.00006"]
    got = previous_frames([tmp_path / f"{n}.npz" for n in names], fps=60, lag=4 / 60)
    assert {k.stem: (v[0].stem, v[1]) for k, v in got.items()} == {
        "g.000.00014": ("g.000.00010", 4 / 60), "g.000.00016": ("g.000.00012", 4 / 60),
        "g.000.00020": ("g.000.00016", 4 / 60), "g.001.00006": ("g.001.00002", 4 / 60)}
    with pytest.raises(ValueError, match="under one frame"):
        previous_frames([], fps=60, lag=0.001)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match=r"must be seconds in \[0, 1\]"):
            previous_frames([], fps=60, lag=bad)


def test_the_dataset_takes_the_velocity_over_the_lag(seq_data):
    ds = FrameDataset(seq_data, "train", motion=True, motion_lag=4 / FPS)
    by_name = {ds.items[i][1].stem: i for i in range(len(ds))}
    assert not ds[by_name["dress.007.00012"]]["velocity"].any()  # frame 8 is not there
    s = ds[by_name["dress.007.00014"]]
    raw_t, raw_p = (read_frame(ds.items[by_name[n]][1]) for n in ("dress.007.00014", "dress.007.00010"))
    local, fr = normalise(raw_t, ds.tpl)
    want = (local["posed_verts"].astype(np.float64) - fr.to_local(raw_p["body_verts"])) * (FPS / 4)
    np.testing.assert_allclose(s["velocity"], want, atol=1e-4)


def _with_lag(src: Path, dst: Path, lag) -> Path:
    """A copy of bundle ``src`` at ``dst`` whose manifest records ``model.motion_lag`` = ``lag``."""
    import json
    import shutil

    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m["training"]["model"]["motion_lag"] = lag
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


@pytest.fixture(scope="module")
def lag_bundle(motion_bundle, tmp_path_factory):
    """The motion bundle as if trained with ``model.motion_lag`` = 0.1 s (3 frames at 30 a second)."""
    return _with_lag(motion_bundle, tmp_path_factory.mktemp("lag") / "lag", 0.1)


def test_a_lag_bundle_takes_its_lag_as_the_default_dt_and_rejects_a_bad_one(lag_bundle, tmp_path):
    from service.backends import create_backend
    from service.bundle import Bundle, BundleError
    from service.inference import Engine, PreparedFrame

    b = Bundle.load(lag_bundle)
    assert b.motion and b.motion_lag == 0.1
    eng = Engine(b, create_backend("cpu", 1))
    assert eng.motion_lag == 0.1 and eng.default_dt == 0.1 and eng.describe()["motion_lag_s"] == 0.1
    v = b.examples["vertices"][0].astype(np.float32)
    prev = v - np.float32([0.03, 0.0, 0.0])
    g = eng.garment(0)
    f = eng.validate_frame(PreparedFrame(v, g, num_points=None, previous=prev))
    assert f.dt == 0.1
    a = eng.run([f])[0]
    same = eng.run([eng.validate_frame(PreparedFrame(v, g, num_points=None, previous=prev, dt=0.1))])[0]
    other = eng.run([eng.validate_frame(PreparedFrame(v, g, num_points=None, previous=prev, dt=1 / 30))])[0]
    np.testing.assert_array_equal(a.points, same.points)
    assert np.abs(other.points - a.points).max() > 0
    bad = _with_lag(lag_bundle, tmp_path / "bad", 1.5)
    with pytest.raises(BundleError, match=r"motion_lag must be seconds in \[0, 1\], got 1.5"):
        Bundle.load(bad)


def test_previous_body_picks_the_kept_body_nearest_the_lag():
    from service.routers.stream import MAX_HISTORY, history_length, previous_body

    v = np.zeros((4, 3), np.float32)
    bodies = tuple((i, v + i) for i in range(11))  # frames 0 .. 10 at 30 a second
    snap = {"bodies": bodies, "fps": 30.0}
    prev, dt = previous_body(snap, 11, v, lag=0.1)  # 3 frames back
    assert prev[0, 0] == 8 and dt == pytest.approx(0.1)
    prev, dt = previous_body(snap, 11, v)  # the frame before
    assert prev[0, 0] == 10 and dt == pytest.approx(1 / 30)
    prev, dt = previous_body({"bodies": bodies[-1:], "fps": 30.0}, 11, v, lag=0.2)  # 1/30 s: under half the lag
    assert prev is None and dt == 0.0
    prev, dt = previous_body({"bodies": bodies[:2], "fps": 30.0}, 5, v, lag=0.2)  # frames 0, 1: 5/30 and 4/30 back
    assert prev[0, 0] == 0 and dt == pytest.approx(5 / 30)
    assert previous_body({"bodies": bodies, "fps": 0.0}, 11, v, lag=0.1) == (None, 0.0)
    assert previous_body(snap, 11, np.zeros((5, 3), np.float32), lag=0.1) == (None, 0.0)  # another body
    assert history_length(0.0, 30) == 1 and history_length(0.1, 30) == 7 and history_length(0.1, 0) == 1
    assert history_length(1.0, 120) == MAX_HISTORY


def test_a_stream_on_a_lag_bundle_sends_the_body_that_long_before(lag_bundle):
    """A real uvicorn on loopback, the WebSocket and the TCP stream: frame 6's previous body is frame 3
    (0.1 s back at 30 frames a second), as ``clothe(previous_vertices=frame 3, dt=0.1)``; a client that
    counts its frames again starts a new history."""
    from service.client import DrapeClient
    from tests.live import LiveServer, free_port

    port = free_port()
    with LiveServer(lag_bundle, timeout=90, warmup="blocking", precision="fp32", tcp_port=port) as srv, \
            DrapeClient(srv.url) as c:
        srv.tcp_port = port
        assert c.model()["engine"]["motion_lag_s"] == 0.1
        v = c.example(c.examples()[0])
        bodies = [v + np.float32([0.01 * i, 0.0, 0.0]) for i in range(7)]
        want = c.clothe(bodies[6], num_points=200, previous_vertices=bodies[3], dt=0.1)
        wrong = c.clothe(bodies[6], num_points=200, previous_vertices=bodies[5], dt=1 / 30)
        still = c.clothe(bodies[6], num_points=200)
        assert np.abs(want.points - wrong.points).max() > 0
        for stream in (c.stream(num_points=200, fps=30), c.tcp_stream(srv.tcp_port, num_points=200, fps=30)):
            with stream as s:
                for i in range(6):
                    s.send(bodies[i], frame_id=i)
                np.testing.assert_allclose(s.send(bodies[6], frame_id=6).points, want.points, atol=1e-6)
                # counted again from 0: the kept frames 0 .. 6 are dropped, frame 0 is a still pose
                np.testing.assert_allclose(s.send(bodies[6], frame_id=0).points, still.points, atol=1e-6)


def test_eval_bundle_gives_a_lag_bundle_the_frame_that_long_before(lag_bundle, tmp_path):
    """Frames 00000 and 00001 are 1/60 s apart: under a 0.1 s lag neither has its body that long
    before, so both are scored still; renumbered 6 frames apart (0.1 s), the second is scored moving."""
    from export.evaluate_bundle import evaluate_bundle
    from tests.test_eval_bundle import _dataset

    g = _dataset(tmp_path / "data", lag_bundle, served_as_scan=True)
    r = evaluate_bundle(lag_bundle, tmp_path / "data", progress=False)
    assert r["motion"] == "0.100 s back"
    assert all(f["cd"] < 1e-9 for f in r["frames"][g])
    second = sorted((tmp_path / "data" / g / "test").glob("*.npz"))[1]
    second.rename(second.with_name(second.name.replace("00001", "00006")))
    r = evaluate_bundle(lag_bundle, tmp_path / "data", progress=False)
    assert r["frames"][g][0]["cd"] < 1e-9 and r["frames"][g][1]["cd"] > 1e-9
