"""Body templates: the numpy format, sampling, and the real Anny template."""

from __future__ import annotations

import numpy as np
import pytest

from drape.template import (PART, PART_NAMES, BodyTemplate, barycentric_interpolate, mirror_part_ids,
                            sample_surface_points)
from models.toy import make_toy_template


def test_save_load_round_trip(tmp_path):
    tpl = make_toy_template(num_points=500)
    path = tpl.save(tmp_path / "t.npz")
    back = BodyTemplate.load(path)
    for name in ("verts", "faces", "face_parts", "vert_parts", "point_face", "point_bary"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tpl, name))
    assert back.template_id == tpl.template_id and back.up_axis == tpl.up_axis


def test_load_rejects_wrong_version_and_shapes(tmp_path):
    tpl = make_toy_template(num_points=100)
    path = tpl.save(tmp_path / "t.npz")
    z = dict(np.load(path))
    np.savez(tmp_path / "old.npz", **{**z, "format_version": np.int32(99)})
    with pytest.raises(ValueError, match="format_version must be 1, got 99"):
        BodyTemplate.load(tmp_path / "old.npz")
    np.savez(tmp_path / "bad.npz", **{**z, "point_bary": z["point_bary"][:, :2]})
    with pytest.raises(ValueError, match=r"point_bary must be \(100, 3\) float32"):
        BodyTemplate.load(tmp_path / "bad.npz")


def test_area_uniform_sampling_is_deterministic_and_uniform():
    # two triangles of areas 1.0 and 0.5
    v = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 4, 3]], np.int32)
    a1, b1 = sample_surface_points(v, f, 20000, seed=3)
    a2, b2 = sample_surface_points(v, f, 20000, seed=3)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(b1, b2)
    assert abs((a1 == 0).mean() - 2 / 3) < 0.02
    assert (b1 >= 0).all() and np.allclose(b1.sum(1), 1, atol=1e-6)


def test_barycentric_interpolation_of_points_and_frames():
    tpl = make_toy_template(num_points=300)
    pts = tpl.points_on(tpl.verts)
    ref = np.array([sum(tpl.point_bary[i, k] * tpl.verts[tpl.faces[tpl.point_face[i], k]] for k in range(3))
                    for i in range(len(pts))])
    np.testing.assert_allclose(pts, ref, atol=1e-6)
    frames = np.tile(np.eye(3, dtype=np.float32), (tpl.num_verts, 1, 1))
    out = barycentric_interpolate(frames, tpl.faces, tpl.point_face, tpl.point_bary, vertex_axis=-3)
    assert out.shape == (tpl.num_points, 3, 3)
    np.testing.assert_allclose(out, np.eye(3)[None].repeat(tpl.num_points, 0), atol=1e-6)


def test_mirror_part_ids_swap_sides():
    m = mirror_part_ids()
    assert PART_NAMES[m[PART["left_upper_leg"]]] == "right_upper_leg"
    assert m[PART["torso"]] == PART["torso"] and (m[m] == np.arange(len(m))).all()


def test_anny_template_shipped(anny_template):
    """The committed Anny template: default topology, all parts present, a symmetric mirror map."""
    tpl = anny_template
    assert (tpl.num_verts, tpl.num_faces, tpl.num_points) == (13718, 27420, 47911)
    assert len(tpl.bone_names) == 104 and tpl.verts.dtype == np.float32
    assert (tpl.up_axis, tpl.front_axis) == ("+z", "-y")
    counts = np.bincount(tpl.point_parts, minlength=len(PART_NAMES))
    assert (counts > 500).all(), dict(zip(PART_NAMES, counts))
    # the left side is +x
    assert tpl.verts[tpl.vert_parts == PART["left_upper_leg"], 0].mean() > 0.05
    mirrored = tpl.verts[tpl.mirror_vertex] * np.array([-1, 1, 1])
    assert np.abs(mirrored - tpl.verts).max() < 1e-3
    np.testing.assert_allclose(tpl.skin_w.sum(1), 1, atol=1e-5)


@pytest.mark.slow  # builds the real Anny body
def test_anny_template_builds_like_the_shipped_one(anny_template):
    """Rebuilding from the anny wheel reproduces the committed file (deterministic build)."""
    pytest.importorskip("anny")
    from models.body import build_anny_template

    built = build_anny_template()
    np.testing.assert_allclose(built.verts, anny_template.verts, atol=1e-5)
    np.testing.assert_array_equal(built.faces, anny_template.faces)
    np.testing.assert_array_equal(built.point_face, anny_template.point_face)
    np.testing.assert_array_equal(built.vert_parts, anny_template.vert_parts)


def test_surface_on_equals_points_on_and_normals_on():
    """The service's one-pass surface (points + face normals at body points) equals the two plain
    helpers, for a batch, any subset, and the normals are the faces' right-hand-rule unit normals."""
    from drape.template import face_normals

    tpl = make_toy_template()
    rng = np.random.default_rng(0)
    verts = (tpl.verts[None] + rng.normal(0, 0.01, (2, tpl.num_verts, 3))).astype(np.float32)
    for ids in (np.arange(tpl.num_points), rng.choice(tpl.num_points, 37, replace=False), np.array([5, 5, 0])):
        p, n = tpl.surface_on(verts, ids)
        assert p.shape == n.shape == (2, len(ids), 3) and p.dtype == n.dtype == np.float32
        np.testing.assert_allclose(p, tpl.points_on(verts, ids=ids), atol=1e-6)
        np.testing.assert_allclose(n, tpl.normals_on(verts, ids=ids), atol=1e-5)
        np.testing.assert_allclose(n[1], face_normals(verts[1].astype(np.float64), tpl.faces)[tpl.point_face[ids]],
                                   atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)


def test_canonical_faces_takes_the_reference_split_of_the_same_quads():
    """Anny splits a quad along its shorter diagonal, so a quad with equal diagonals is split by the
    CPU's last bit: the reference's split of the same 4 vertices is taken; any other difference
    (another quad, another vertex) leaves the faces as they are."""
    import numpy as np

    from models.body import canonical_faces

    ref = np.array([[0, 1, 2], [2, 3, 0], [4, 5, 6], [6, 7, 4]], np.int32)
    flipped = np.array([[0, 1, 3], [3, 1, 2], [4, 5, 6], [6, 7, 4]], np.int64)
    out = canonical_faces(flipped, ref)
    assert np.array_equal(out, ref) and out.dtype == np.int64
    assert canonical_faces(ref.astype(np.int64), ref) is not None
    other = flipped.copy()
    other[1] = [3, 1, 8]  # not the same quad
    assert np.array_equal(canonical_faces(other, ref), other)
    assert np.array_equal(canonical_faces(flipped[:3], ref), flipped[:3])  # another shape
