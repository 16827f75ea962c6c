"""The simulation archive's anchors: stored in format 2, recovered for format 1, and the rebuild's
check that its cloth is the simulated one (docs/DATA.md, "Anchors")."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from models.archive import (ARCHIVE_VERSION, cloth_anchors, cloth_edges, decode_cloth, encode_cloth, read_archive,
                            recover_anchors, tied_anchors, write_archive)

C_BODY, C_CLOTH, RINGS = 8, 16, 5


def _twist(z: np.ndarray, frame: int) -> np.ndarray:
    """(N, 3, 3) a rotation about z growing with height and frame (a twisting torso)."""
    a = (0.3 + 0.2 * frame) * z
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(z), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _scene():
    """A cylinder "body" of 8 columns (at 22.5 + k 45 degrees) and a 16-column "cloth" tube around
    it: every particle at a multiple of 45 degrees is exactly as near two body vertices (twins)."""
    z = np.linspace(0.0, 0.4, RINGS)
    tb = (np.arange(C_BODY) + 0.5) * 2 * np.pi / C_BODY
    tc = np.arange(C_CLOTH) * 2 * np.pi / C_CLOTH
    rest = np.array([[0.1 * np.cos(t), 0.1 * np.sin(t), h] for h in z for t in tb])
    cv = np.array([[0.12 * np.cos(t), 0.12 * np.sin(t), h] for h in z for t in tc])
    faces = []
    for r in range(RINGS - 1):
        for c in range(C_CLOTH):
            a, b = r * C_CLOTH + c, r * C_CLOTH + (c + 1) % C_CLOTH
            faces += [[a, b, b + C_CLOTH], [a, b + C_CLOTH, a + C_CLOTH]]
    return rest, SimpleNamespace(verts=cv, faces=np.array(faces, np.int32))


def _frames(rest, cloth, n=4):
    """Posed body vertices, their frames and the cloth, all moved by the same twist field."""
    verts, vts, pos = [], [], []
    for f in range(n):
        Rb, Rc = _twist(rest[:, 2], f), _twist(cloth.verts[:, 2], f)
        shift = np.array([0.05 * f, 0.0, 0.01 * f])
        verts.append(np.einsum("nij,nj->ni", Rb, rest) + shift)
        vts.append(Rb)
        pos.append(np.einsum("nij,nj->ni", Rc, cloth.verts) + shift)
    return np.array(verts), np.array(vts), np.array(pos)


def test_mirror_twins_are_found_as_ties():
    rest, cloth = _scene()
    tied, cands, nearest = tied_anchors(cloth.verts, rest)
    # the particles at multiples of 45 degrees on every ring; no other particle is tied
    ang = np.degrees(np.arctan2(cloth.verts[tied, 1], cloth.verts[tied, 0])) % 360
    assert len(tied) == C_BODY * RINGS and set(np.round(ang).astype(int)) == set(range(0, 360, 45))
    assert all(len(c) == 2 for c in cands)
    # the nearest vertex, from the same query: the KD tree's own where clear, one of the twins where tied
    untied = np.setdiff1d(np.arange(len(cloth.verts)), tied)
    np.testing.assert_array_equal(nearest[untied], cloth_anchors(cloth, rest)[untied])
    assert all(nearest[p] in c for p, c in zip(tied, cands))
    assert len(cloth_edges(cloth.faces)) == RINGS * C_CLOTH + 2 * (RINGS - 1) * C_CLOTH  # rings, columns, diagonals


def test_recover_anchors_finds_the_twin_another_machine_chose():
    """Offsets encoded with the other twin than this machine's KD tree returns (what a simulation
    on another CPU did) decode centimetres off with the nearest vertex and exactly with the
    recovered anchors."""
    rest, cloth = _scene()
    verts, vts, pos = _frames(rest, cloth)
    tied, cands, nearest = tied_anchors(cloth.verts, rest)
    theirs = cloth_anchors(cloth, rest)
    for p, c in zip(tied, cands):
        theirs[p] = c[c != theirs[p]][0]
    off = np.stack([encode_cloth(pos[f], verts[f], vts[f], theirs) for f in range(len(pos))])
    got = recover_anchors(cloth, rest, off, verts, vts)
    np.testing.assert_array_equal(got, theirs)
    wrong = decode_cloth(off[2], verts[2], vts[2], cloth_anchors(cloth, rest))
    right = decode_cloth(off[2], verts[2], vts[2], got)
    assert np.linalg.norm(wrong - pos[2], axis=1)[tied].min() > 0.05  # twins 7.7 cm apart
    assert np.abs(right - pos[2]).max() < 5e-4  # float16 offsets
    # and where nothing is tied, recovery is the nearest vertex
    untied = np.setdiff1d(np.arange(len(cloth.verts)), tied)
    np.testing.assert_array_equal(got[untied], cloth_anchors(cloth, rest)[untied])


def _record(anchors):
    K, J = 3, 4
    P = np.tile(np.eye(4, dtype=np.float32), (K, J, 1, 1))
    P[:, 2, 0, 3] = [0.0, 0.1, 0.2]
    return {"meta": {"format": ARCHIVE_VERSION, "name": "t.000"}, "frames": np.arange(K, dtype=np.int32),
            "P": P, "label": np.zeros(K, np.uint8), "offsets": np.zeros((K, 5, 3), np.float16),
            "seat_active": np.zeros(K, bool), "anchors": anchors,
            "quality": {k: np.zeros(K, np.float32) for k in
                        ("penetration", "body_penetration", "floor_penetration", "seat_penetration", "max_speed")}}


def test_format_2_round_trip_and_format_1_without_anchors(tmp_path):
    path = tmp_path / "g" / "t.000.npz"
    write_archive(path, _record(np.array([3, 1, 4, 1, 5])))
    rec = read_archive(path)
    assert rec["meta"]["format"] == 2
    np.testing.assert_array_equal(rec["anchors"], [3, 1, 4, 1, 5])
    # format 1: the same file without the anchors reads with anchors None
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "anchors"}
    arrays["meta"] = np.array(json.dumps(dict(json.loads(str(arrays["meta"])), format=1)))
    np.savez_compressed(path, **arrays)
    assert read_archive(path)["anchors"] is None
    # a format-2 file that lost them is refused by name
    arrays["meta"] = np.array(json.dumps(dict(json.loads(str(arrays["meta"])), format=2)))
    np.savez_compressed(path, **arrays)
    with pytest.raises(ValueError, match="must store 'anchors'"):
        read_archive(path)


def test_rebuild_check_refuses_cloth_that_is_not_the_simulated_one():
    """:func:`models.synth.check_rebuilt_cloth` against the simulator's figure on a closed box."""
    pytest.importorskip("warp")
    import trimesh

    from models.synth import RebuildMismatch, body_samples_inside, check_rebuilt_cloth

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.4, 0.4, (40, 3))
    pts[::2] *= 2.0  # outside: |x| > 0.5 for most of them
    cloth = SimpleNamespace(faces=np.array([[i, i + 1, i + 2] for i in range(0, 36, 3)], np.int32),
                            waist_ring=np.arange(2))
    share = float(body_samples_inside(pts, cloth, box.vertices, box.faces).mean())
    assert 0.2 < share < 0.9
    assert check_rebuilt_cloth("t", pts, cloth, box.vertices, box.faces, share) == share
    with pytest.raises(RebuildMismatch, match="the archive does not rebuild the simulated cloth"):
        check_rebuilt_cloth("t", pts, cloth, box.vertices, box.faces, 0.0)


def test_the_committed_archive_stores_valid_anchors():
    """Every sequence of models/archive/default is format 2 with one anchor per cloth particle."""
    from pathlib import Path

    from models.archive import sequences

    paths = sequences(Path(__file__).resolve().parents[1] / "models" / "archive" / "default")
    assert len(paths) == 64
    for path in paths:
        rec = read_archive(path)
        m = rec["meta"]
        assert m["format"] == 2 and rec["anchors"] is not None, path.name
        if m["frames_kept"]:
            assert rec["anchors"].shape == (m["cloth_particles"],) == rec["cloth"].shape[1:2], path.name
            assert 0 <= rec["anchors"].min() and rec["anchors"].max() < 13718, path.name


@pytest.mark.slow
def test_a_repaired_sequence_rebuilds_the_simulated_cloth(anny_template, tmp_path):
    """pencil_skirt.101, 20 of whose midline anchors an AMD EPYC resolved the other way than the
    Xeon that simulated it: its stored anchors rebuild, on whatever CPU runs this, cloth whose
    penetration is the simulator's (the rebuild's own check raises otherwise)."""
    pytest.importorskip("warp")
    from pathlib import Path

    from models.synth import rebuild_sequence

    path = Path(__file__).resolve().parents[1] / "models/archive/default/pencil_skirt/pencil_skirt.101.npz"
    rec = rebuild_sequence(path, tmp_path, anny_template, scan_points=2000)  # raises RebuildMismatch if not
    assert rec["frames_kept"] == len(list((tmp_path / "pencil_skirt" / "test").glob("*.npz"))) == 36
