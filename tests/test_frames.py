"""vtransf estimator and normalisation (numpy core shared by training and serving)."""

from __future__ import annotations

import time

import numpy as np

from drape.frames import (bone_rotations, bone_rotations_reference, estimate_vtransf, kabsch, one_ring_vtransf,
                          polar_rotation, polar_rotation_newton, polar_rotation_newton_reference, rotation_angle_deg,
                          skinning_vtransf)
from drape.normalise import axis_angle_matrix, body_frame


def _random_rotations(n, rng):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(n, 3, 3)


def test_polar_newton_matches_svd_reference():
    rng = np.random.default_rng(0)
    r = _random_rotations(200, rng)
    m = 0.6 * r + 0.4 * (r @ _random_rotations(200, rng) * 0.3 + r * 0.7)  # blends near SO(3)
    np.testing.assert_allclose(polar_rotation_newton(m), polar_rotation(m), atol=1e-7)
    np.testing.assert_allclose(polar_rotation_newton(m), polar_rotation_newton_reference(m), atol=1e-9)
    assert np.allclose(np.linalg.det(polar_rotation(m)), 1)
    r32 = polar_rotation_newton(m, dtype=np.float32)  # the service's vtransf path
    assert r32.dtype == np.float32
    np.testing.assert_allclose(r32, polar_rotation(m), atol=2e-6)


def test_scaled_newton_on_harder_blends_and_any_leading_shape():
    """Blends far from SO(3) (singular values down to ~0.2: opposite rotations mixed) converge to the
    SVD's answer too, and the leading axes are kept."""
    rng = np.random.default_rng(5)
    r1, r2 = _random_rotations(300, rng), _random_rotations(300, rng)
    t = rng.uniform(0, 1, (300, 1, 1))
    m = t * r1 + (1 - t) * r2
    keep = np.linalg.det(m) > 0.05  # the iteration needs det > 0 (blends of skinning weights have it)
    m = m[keep]
    np.testing.assert_allclose(polar_rotation_newton(m), polar_rotation(m), atol=1e-8)
    np.testing.assert_allclose(polar_rotation_newton(m, dtype=np.float32), polar_rotation(m), atol=2e-6)
    m4 = m[:12].reshape(3, 4, 3, 3)
    assert polar_rotation_newton(m4).shape == (3, 4, 3, 3)
    np.testing.assert_allclose(polar_rotation_newton(m4), polar_rotation(m4), atol=1e-8)
    assert polar_rotation_newton(np.zeros((0, 3, 3))).shape == (0, 3, 3)


def test_sparse_blend_equals_the_reference_blend(anny_template):
    from drape.frames import _weight_matrix, blend_rotations

    tpl = anny_template
    rng = np.random.default_rng(6)
    rot = _random_rotations(len(tpl.bone_names), rng)
    rot = polar_rotation(np.eye(3) + 0.3 * (rot - np.eye(3)))  # moderate bone rotations
    bm = _weight_matrix(tpl.skin_idx, tpl.skin_w, len(tpl.bone_names)).T.tocsr()
    fast = blend_rotations(rot, tpl.skin_idx, tpl.skin_w, blend_matrix=bm)
    ref = blend_rotations(rot, tpl.skin_idx, tpl.skin_w, fast=False)  # gather + einsum + SVD
    np.testing.assert_allclose(fast, ref, atol=2e-6)
    np.testing.assert_allclose(blend_rotations(rot, tpl.skin_idx, tpl.skin_w), ref, atol=2e-6)


def test_kabsch_recovers_a_rotation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    r = _random_rotations(1, rng)[0]
    np.testing.assert_allclose(kabsch(src, src @ r.T + 3.0, np.ones(50)), r, atol=1e-9)


def test_fast_bone_fit_matches_reference_loop(anny_template):
    tpl = anny_template
    rng = np.random.default_rng(2)
    rot = _random_rotations(len(tpl.bone_names), rng)
    posed = np.einsum("vk,vkij,vj->vi", tpl.skin_w, rot[tpl.skin_idx], tpl.verts)
    fast = bone_rotations(posed, tpl.verts, tpl.skin_idx, tpl.skin_w, tpl.bone_parents)
    ref = bone_rotations_reference(posed, tpl.verts, tpl.skin_idx, tpl.skin_w, tpl.bone_parents)
    np.testing.assert_allclose(fast, ref, atol=1e-8)


def test_one_ring_exact_for_a_rigid_motion(anny_template):
    tpl = anny_template
    r = axis_angle_matrix([0.3, 1, 0.2], 0.7)
    est = one_ring_vtransf(tpl.verts @ r.T.astype(np.float32), tpl.verts, tpl.faces)
    assert rotation_angle_deg(est, np.broadcast_to(r, est.shape)).max() < 0.05


def test_estimator_accuracy_on_random_anny_poses(anny_template):
    """Issue aim: >= 97% of vertices within 5 degrees of the skinning frames (measured: 99%)."""
    from models.body import load_anny, pose_bodies, sample_phenotypes
    from models.motion import random_poses

    tpl = anny_template
    n = 12
    P = random_poses(n, seed=7, bone_labels=list(load_anny().bone_labels))
    bodies = pose_bodies(P, sample_phenotypes(n, seed=8))
    within, times = [], []
    for b in range(n):
        gt = skinning_vtransf(bodies.bone_poses[b], bodies.rest_bone_poses[b], tpl.skin_idx, tpl.skin_w)
        t = time.perf_counter()
        est = estimate_vtransf(bodies.verts[b], bodies.rest[b], tpl)
        times.append(time.perf_counter() - t)
        within.append((rotation_angle_deg(gt, est) < 5).mean())
    print(f"estimator: {100 * np.mean(within):.1f}% within 5 deg, median {1000 * np.median(times):.1f} ms")
    assert np.mean(within) >= 0.97 and min(within) >= 0.95


def test_normalisation_is_translation_and_yaw_invariant(anny_template):
    tpl = anny_template
    rng = np.random.default_rng(3)
    body = tpl.verts + rng.normal(scale=0.002, size=tpl.verts.shape).astype(np.float32)
    local = body_frame(body, tpl).to_local(body)
    for yaw in (0.4, -2.5, 3.1):
        r = axis_angle_matrix(tpl.up, yaw)
        moved = (body @ r.T + np.array([3.0, -1.0, 0.5])).astype(np.float32)
        fr = body_frame(moved, tpl)
        np.testing.assert_allclose(fr.to_local(moved), local, atol=1e-5)
        np.testing.assert_allclose(fr.to_world(fr.to_local(moved)), moved, atol=1e-5)
    # the rest body is already normalised: root near the origin, no yaw
    fr0 = body_frame(tpl.verts, tpl)
    assert np.abs(rotation_angle_deg(fr0.rotation, np.eye(3))) < 1.0


def test_body_frame_matches_its_reference(anny_template):
    """body_frame's Python-float arithmetic against the numpy form it replaced: turned and moved bodies,
    the yaw kept (undo_yaw False), and the degenerate case of hips stacked on the up axis."""
    from drape.normalise import body_frame_reference

    tpl = anny_template
    rng = np.random.default_rng(5)
    for yaw in (0.0, 0.4, -2.5, 3.1, np.pi):
        body = tpl.verts + rng.normal(scale=0.01, size=tpl.verts.shape).astype(np.float32)
        body = (body @ axis_angle_matrix(tpl.up, yaw).T + rng.normal(size=3) * 10).astype(np.float32)
        for undo in (True, False):
            fast, ref = body_frame(body, tpl, undo), body_frame_reference(body, tpl, undo)
            np.testing.assert_allclose(fast.root, ref.root, rtol=0, atol=1e-12)
            np.testing.assert_allclose(fast.rotation, ref.rotation, rtol=0, atol=1e-12)
    flat = tpl.verts.copy()
    flat[tpl.left_hip_vertices] = flat[tpl.right_hip_vertices].mean(0) + tpl.up * 0.1
    assert np.array_equal(body_frame(flat, tpl).rotation, np.eye(3))
    assert np.array_equal(body_frame_reference(flat, tpl).rotation, np.eye(3))


def test_cached_fit_weights_give_the_uncached_result(anny_template):
    """estimate_vtransf keeps its per-template weight matrix; the result equals a fresh build."""
    from drape.frames import FIT_POWER, blend_rotations

    tpl = anny_template
    rng = np.random.default_rng(4)
    posed = tpl.verts @ axis_angle_matrix([0, 0, 1], 0.5).T.astype(np.float32) + rng.normal(
        scale=0.003, size=tpl.verts.shape).astype(np.float32)
    first, second = estimate_vtransf(posed, tpl.verts, tpl), estimate_vtransf(posed, tpl.verts, tpl)
    rot = bone_rotations(posed, tpl.verts, tpl.skin_idx, tpl.skin_w ** FIT_POWER, tpl.bone_parents, min_weight=0.1)
    np.testing.assert_array_equal(first, second)
    np.testing.assert_allclose(first, blend_rotations(rot, tpl.skin_idx, tpl.skin_w), atol=1e-6)


def test_vtransf_of_a_vertex_subset_equals_the_full_estimate_there(anny_template):
    """estimate_vtransf(rows=vtransf_rows(...)) (the service's rows under the points its decoder moves): the
    same rotations at those rows as the full estimate, the identity elsewhere, for the body-point
    subset the service uses and a random one."""
    from drape.frames import vtransf_rows
    from drape.template import UNCLOTHED_PARTS

    tpl = anny_template
    rng = np.random.default_rng(5)
    posed = tpl.verts @ axis_angle_matrix([0.3, 0.2, 1], 0.7).T.astype(np.float32) + rng.normal(
        scale=0.004, size=tpl.verts.shape).astype(np.float32)
    full = estimate_vtransf(posed, tpl.verts, tpl)
    moved = ~tpl.part_mask(UNCLOTHED_PARTS, points=True)
    for rows in (np.unique(tpl.faces[tpl.point_face[moved]]).astype(np.int64),
                 np.sort(rng.choice(tpl.num_verts, 50, replace=False))):
        sub = estimate_vtransf(posed, tpl.verts, tpl, rows=vtransf_rows(tpl, rows))
        assert sub.shape == full.shape and sub.dtype == np.float32
        np.testing.assert_allclose(sub[rows], full[rows], atol=2e-6)
        other = np.setdiff1d(np.arange(tpl.num_verts), rows)
        np.testing.assert_array_equal(sub[other], np.broadcast_to(np.eye(3, dtype=np.float32), (len(other), 3, 3)))


def test_rest_moments_give_the_same_bone_rotations_and_vtransf(anny_template):
    """bone_rotations_rest (the rest body's moments precomputed once, one sparse product a frame) equals
    the per-bone reference and bone_rotations; estimate_vtransf with no canonical body uses them and
    equals the estimate given the template's rest body."""
    from drape.frames import bone_rotations_rest, rest_moments, vtransf_rows
    from drape.template import UNCLOTHED_PARTS

    tpl = anny_template
    rng = np.random.default_rng(11)
    posed = tpl.verts @ axis_angle_matrix([0.1, -0.4, 1], 1.1).T.astype(np.float32) + rng.normal(
        scale=0.01, size=tpl.verts.shape).astype(np.float32)
    w = tpl.skin_w ** 1.0
    from drape.frames import _weight_matrix

    wm = _weight_matrix(tpl.skin_idx, w, len(tpl.bone_names))
    rest = rest_moments(tpl.verts, wm)
    for mw in (0.1, 1.0):
        fast = bone_rotations_rest(posed, rest, tpl.bone_parents, min_weight=mw)
        ref = bone_rotations_reference(posed, tpl.verts, tpl.skin_idx, w, tpl.bone_parents, min_weight=mw)
        vec = bone_rotations(posed, tpl.verts, tpl.skin_idx, w, tpl.bone_parents, min_weight=mw, weight_matrix=wm)
        np.testing.assert_allclose(fast, ref, atol=1e-8)
        np.testing.assert_allclose(fast, vec, atol=1e-10)
    moved = ~tpl.part_mask(UNCLOTHED_PARTS, points=True)
    rows = vtransf_rows(tpl, np.unique(tpl.faces[tpl.point_face[moved]]).astype(np.int64))
    np.testing.assert_allclose(estimate_vtransf(posed, None, tpl, rows=rows),
                               estimate_vtransf(posed, tpl.verts.astype(np.float32), tpl, rows=rows), atol=1e-6)
    np.testing.assert_array_equal(estimate_vtransf(posed, None, tpl), estimate_vtransf(posed, tpl.verts, tpl))


def test_float32_normalisation_matches_its_float64_twin(anny_template):
    """Frame.to_local / to_world / add_rows (float32, column adds) against their float64 references,
    on a body near the origin and one 500 m away, and on non-contiguous arrays."""
    from drape.normalise import add_rows

    tpl = anny_template
    rng = np.random.default_rng(5)
    for offset in ((0.3, -0.2, 0.0), (500.0, -250.0, 3.0)):
        r = axis_angle_matrix(tpl.up, 1.3)
        body = (tpl.verts @ r.T + np.array(offset)).astype(np.float32)
        fr = body_frame(body, tpl)
        np.testing.assert_allclose(fr.to_local(body), fr.to_local_reference(body), atol=1e-6)
        pts = rng.normal(size=(48000, 3)).astype(np.float32)
        tol = 1e-6 + 2e-7 * max(abs(o) for o in offset)
        np.testing.assert_allclose(fr.to_world(pts), fr.to_world_reference(pts), atol=tol)
        out = np.empty_like(pts)
        assert fr.to_world(pts, out=out) is out
    x = rng.normal(size=(7, 3)).astype(np.float32)
    v = np.array([1.0, -2.0, 0.5])
    want = x + v.astype(np.float32)
    assert add_rows(x.copy(), v) is not None
    np.testing.assert_allclose(add_rows(x.copy(), v), want, atol=1e-6)
    strided = np.zeros((7, 6), np.float32)[:, ::2]  # not contiguous: the plain broadcast
    strided[...] = x
    np.testing.assert_allclose(add_rows(strided, v), want, atol=1e-6)
    assert add_rows(np.zeros((0, 3), np.float32), v).shape == (0, 3)
