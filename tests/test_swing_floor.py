"""scripts/swing_floor.py: the pairing of frames by pose (and velocity, and history), and the scoring
of one frame's scan as another's answer in its body frame."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def swing():
    spec = importlib.util.spec_from_file_location("swing_floor", ROOT / "scripts" / "swing_floor.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def pendulum(n: int = 80, period: int = 20, legs: int = 30) -> list[dict]:
    """Leg vertices swinging along x with ``period`` frames: frame t has the pose of t + period (same
    velocity) and of period / 2 - t (the same place, moving the other way)."""
    base = np.random.default_rng(0).normal(size=(legs, 3)).astype(np.float32)
    out = []
    for t in range(n):
        ph = 2 * np.pi * t / period
        x = base + np.array([0.1 * np.sin(ph), 0, 0], np.float32)
        v = np.tile(np.array([0.1 * np.cos(ph), 0, 0], np.float32), (legs, 1))
        out.append({"legs": x, "vel": v})
    return out


def test_pose_pairs_keep_the_gap_and_velocity_pairs_the_phase(swing):
    feats = pendulum()
    pose = swing.best_partners(feats, gap=5, pose_m=1e-3, vel_ms=None)
    assert len(pose) == len(feats)  # every frame has a partner in the same place
    for i, j, d, _ in pose:
        assert abs(i - j) >= 5 and d < 1e-3
    # the pose alone pairs some frames with the swing going the other way ...
    assert any((i - j) % 20 != 0 for i, j, _, _ in pose)
    # ... the velocity never
    vel = swing.best_partners(feats, gap=5, pose_m=1e-3, vel_ms=1e-3)
    assert vel and all((i - j) % 20 == 0 for i, j, _, _ in vel)
    # history: the legs 3 frames back must match too (the same phase again); the first 3 have none
    hist = swing.best_partners(feats, gap=5, pose_m=1e-3, vel_ms=1e-3, past=3, past_m=1e-3)
    assert {i for i, *_ in hist} == set(range(3, len(feats)))
    assert all((i - j) % 20 == 0 for i, j, _, _ in hist)
    # history without the velocity (what a model.motion_lag model reads): the legs 3 frames back tell
    # the phase as well
    lag = swing.best_partners(feats, gap=5, pose_m=1e-3, vel_ms=None, past=3, past_m=1e-3)
    assert {i for i, *_ in lag} == set(range(3, len(feats))) and all((i - j) % 20 == 0 for i, j, _, _ in lag)
    assert swing.KINDS[-1] == "pose+history"
    # nothing within the gap: a frame never pairs with its neighbours
    assert not swing.best_partners(feats[:9], gap=10, pose_m=1.0, vel_ms=None)


def test_a_frame_scored_against_itself_moved_and_turned_is_exact(swing, tmp_path):
    """The partner's scan is moved into the frame's body frame: the same body elsewhere and facing
    another way, with its scan moved alike, scores 0."""
    from service.bundle import Bundle

    tpl = Bundle.load(ROOT / "models" / "bundles" / "default").template
    v = np.asarray(tpl.verts, np.float32)
    pts = tpl.points_on(v).astype(np.float32)
    nrm = np.tile(np.array([0, 0, 1], np.float32), (len(pts), 1))
    from drape.normalise import axis_angle_matrix

    R = axis_angle_matrix(tpl.up, np.radians(70.0)).astype(np.float32)  # a turn the body frame undoes
    t = np.array([1.0, -2.0, 0.0], np.float32)
    fa, fb = tmp_path / "a.npz", tmp_path / "b.npz"
    np.savez(fa, body_verts=v, scan_pc=pts, scan_n=nrm)
    np.savez(fb, body_verts=v @ R.T + t, scan_pc=pts @ R.T + t, scan_n=nrm @ R.T)
    cut = np.zeros(len(pts), np.int64)
    cut[: len(pts) // 3] = 2  # some loose region, so the loose CD is defined
    m = swing.score_pair(fa, fb, tpl, cut)
    assert m["cd"] < 1e-10 and m["loose_cd"] < 1e-10
    # and a partner whose scan is 1 cm off is not
    np.savez(fb, body_verts=v, scan_pc=pts + np.array([0.01, 0, 0], np.float32), scan_n=nrm)
    assert swing.score_pair(fa, fb, tpl, cut)["cd"] > 1e-5
