"""Procedural motions: smooth, bounded, start at rest, mirror correctly."""

from __future__ import annotations

import numpy as np
import pytest

from models.motion import FPS, MAX_JOINT_SPEED, MOTIONS, make_motion, mirror, rot_xyz

BONES = ["root", "spine04", "spine02", "neck01"] + [f"{b}.{s}" for s in "LR" for b in
                                                    ("upperleg01", "lowerleg01", "foot", "upperarm01", "lowerarm01")]


@pytest.mark.parametrize("name", MOTIONS)
def test_motion_smooth_and_bounded(name):
    m = make_motion(name, 2.0, seed=4)
    assert m.num_frames == 2 * FPS
    assert m.max_angular_speed() < MAX_JOINT_SPEED, "joint speed must stay simulator-friendly (deg/s)"
    for a in m.angles.values():  # starts in the rest pose, no jumps in acceleration
        assert np.abs(a[0]).max() < 1e-9
        acc = np.diff(a, 2, axis=0) * FPS * FPS
        assert np.abs(acc).max() < 3.0e4
    P = m.pose_parameters(BONES)
    assert P.shape == (m.num_frames, len(BONES), 4, 4)
    np.testing.assert_allclose(P[:, :, :3, :3] @ np.swapaxes(P[:, :, :3, :3], -1, -2), np.eye(3)[None, None].repeat(
        m.num_frames, 0).repeat(len(BONES), 1), atol=1e-6)


def test_deterministic_for_a_seed():
    a, b = make_motion("random", 1.0, 5), make_motion("random", 1.0, 5)
    for j in a.angles:
        np.testing.assert_array_equal(a.angles[j], b.angles[j])


def test_mirror_swaps_sides_and_is_an_involution():
    m = make_motion("lunge", 1.5, 6)
    mm = mirror(m)
    np.testing.assert_allclose(mm.angles["upperleg01.R"][:, 0], m.angles["upperleg01.L"][:, 0])
    back = mirror(mm)
    for j in m.angles:
        np.testing.assert_allclose(back.angles[j], m.angles[j])


def test_rot_xyz_matches_axis_rotations():
    r = rot_xyz(np.array([90.0, 0, 0]))
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
