"""Floor and seat colliders, mesh queries against their brute-force twins, the archive's cloth codec,
chained motions and the default dataset plan (all fast, no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from models.archive import decode_cloth, encode_cloth
from models.motion import FPS, HARD_MOTIONS, MAX_JOINT_SPEED, MOTIONS, Segment, chain_motion
from models.scene import Scene, Seat, ground_offsets


def test_floor_projection_lifts_and_stops_particles():
    sc = Scene(radius=0.005)
    q = np.array([[0.0, 0.0, -0.02], [0.0, 0.0, 0.3]])
    qd = np.array([[1.0, 0.0, -2.0], [0.0, 0.0, -2.0]])
    sc.project(q, qd, 0)
    assert q[0, 2] == pytest.approx(0.005) and qd[0, 2] == 0.0 and qd[0, 0] == pytest.approx(0.5)
    np.testing.assert_array_equal(q[1], [0.0, 0.0, 0.3])
    assert qd[1, 2] == -2.0


def test_seat_pushes_to_the_nearest_free_face_and_only_when_active():
    seat = Seat(np.array([0.0, 0.0, 0.2]), np.array([0.25, 0.2, 0.2]), yaw=30.0)
    sc = Scene(seat=seat, seat_active=np.array([False, True]), radius=0.0)
    p = np.array([[0.0, 0.0, 0.39], [0.0, 0.0, 0.1]])
    q, qd = p.copy(), np.zeros_like(p)
    sc.project(q, qd, 0)
    np.testing.assert_array_equal(q, p)  # no seat in frame 0
    sc.project(q, qd, 1)
    assert q[0, 2] == pytest.approx(0.4)  # just under the top: out through the top
    assert not seat.inside(q, margin=1e-9).any()
    assert q[1, 2] == pytest.approx(0.1)  # deep inside: out through a side, never the bottom
    assert sc.seat_penetration(p, 1) == 1.0 and sc.seat_penetration(p, 0) == 0.0
    assert Seat.from_array(seat.to_array()).yaw == pytest.approx(30.0)


def test_ground_offsets_put_the_lowest_vertex_on_the_floor():
    v = np.random.default_rng(0).normal(size=(4, 50, 3))
    off = ground_offsets(v)
    np.testing.assert_allclose((v[..., 2] + off[:, None]).min(1), 0.0, atol=1e-12)


def test_mesh_queries_match_their_references():
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("warp")
    from models.meshquery import inside_mesh, inside_mesh_reference, ray_hit_distance, ray_hit_distance_reference

    m = trimesh.creation.icosphere(2)
    rng = np.random.default_rng(1)
    p = rng.uniform(-1.2, 1.2, (400, 3))
    np.testing.assert_array_equal(inside_mesh(p, m.vertices, m.faces), inside_mesh_reference(p, m.vertices, m.faces))
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(ray_hit_distance(p * 0.3, d, m.vertices, m.faces, 2.0),
                               ray_hit_distance_reference(p * 0.3, d, m.vertices, m.faces, 2.0), atol=1e-5)


def test_cloth_codec_keeps_a_quarter_millimetre():
    rng = np.random.default_rng(2)
    verts = rng.normal(size=(30, 3))
    from drape.normalise import rotvec_to_matrix

    R = rotvec_to_matrix(rng.normal(size=(30, 3)))
    anchors = rng.integers(0, 30, 200)
    pos = verts[anchors] + rng.uniform(-0.45, 0.45, (200, 3))
    off = encode_cloth(pos, verts, R, anchors)
    assert off.dtype == np.float16
    assert np.abs(decode_cloth(off, verts, R, anchors) - pos).max() < 2.5e-4


def test_chained_motion_is_smooth_and_starts_at_rest():
    segs = [Segment("walk", 1.4, 1), Segment("kick_front", 1.8, 2, mirrored=True), Segment("squat", 2.0, 3)]
    m, label = chain_motion(segs, blend=0.4)
    assert m.num_frames == int(round((1.4 + 1.8 + 2.0 - 0.8) * FPS)) == len(label)
    assert list(np.unique(label)) == [0, 1, 2]
    assert m.max_angular_speed() < MAX_JOINT_SPEED
    for a in m.angles.values():
        assert np.abs(a[0]).max() < 1e-9
        assert np.abs(np.diff(a, 2, axis=0)).max() * FPS * FPS < 3.0e4
    step = np.linalg.norm(np.diff(m.root_trans, axis=0), axis=1) * FPS
    assert step.max() < 2.0, "the root moves on smoothly through the joins (m/s)"
    # the mirrored kick raises the RIGHT leg
    mid = label == 1
    assert m.angles["upperleg01.R"][mid, 0].min() < -40 and m.angles["upperleg01.L"][mid, 0].min() > -20


def test_default_plan_covers_every_motion_and_body():
    from models.synth import DEFAULT_TEST_SEQUENCES, DEFAULT_TRAIN_SEQUENCES, SETTLE, garment_motions, plan

    specs = plan(["knee_skirt", "floor_dress"], DEFAULT_TRAIN_SEQUENCES, DEFAULT_TEST_SEQUENCES)
    for g in ("knee_skirt", "floor_dress"):
        train = [s for s in specs if s.garment.name == g and s.split == "train"]
        test = [s for s in specs if s.garment.name == g and s.split == "test"]
        assert {seg.name for s in train for seg in s.segments} == set(garment_motions(g))
        assert set(garment_motions("knee_skirt")) == set(MOTIONS) and len(garment_motions(g)) >= 11
        assert len({s.seed for s in train + test}) == len(train) + len(test), "a new body for every sequence"
        # kept motion: the chain (segments overlap by their 0.4 s blends) after the settle
        seconds = sum(sum(x.duration for x in s.segments) - 0.4 * (len(s.segments) - 1) - SETTLE for s in train)
        assert seconds >= 40, seconds
        assert len(test) >= 4 and any(seg.name in HARD_MOTIONS for s in test for seg in s.segments)
        seg_seeds = {seg.seed for s in train for seg in s.segments}
        assert not seg_seeds & {seg.seed for s in test for seg in s.segments}
    assert any(seg.mirrored for s in specs for seg in s.segments)
    # a garment whose class count is a multiple of the chain length gets varied chains, not 3 repeated
    pencil = [tuple(seg.name for seg in s.segments) for s in plan(["pencil_skirt"], DEFAULT_TRAIN_SEQUENCES, 0)]
    assert len(garment_motions("pencil_skirt")) % 3 == 0 and len(set(pencil)) >= 9, pencil
