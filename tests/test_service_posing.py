"""service.posing (numpy FK + LBS of the Anny rig) against Anny itself (models.body.pose_bodies)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.posing import RIG_ASSET, PoseError, Rig, reference_orientations, rotvec_to_matrix


def write_rig_asset(path: Path = RIG_ASSET) -> Path:
    """(Re)write service/assets/anny_rig.npz from the installed anny wheel (needs torch)."""
    from models.body import load_anny

    m = load_anny()
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, bone_names=np.array(list(m.bone_labels)),
                        reference_bone_orientations=m.reference_bone_orientations.numpy().astype(np.float32))
    return path


def _random_pose(rng, J, scale=0.6):
    rv = rng.normal(0, scale / np.sqrt(3), (J, 3))
    return rv


@pytest.fixture(scope="module")
def anny():
    pytest.importorskip("anny")
    from models.body import load_anny

    return load_anny()


@pytest.mark.slow  # builds the real Anny body
def test_rig_asset_matches_anny(anny):
    with np.load(RIG_ASSET) as z:
        assert list(z["bone_names"]) == list(anny.bone_labels)
        np.testing.assert_allclose(z["reference_bone_orientations"], anny.reference_bone_orientations.numpy(), atol=1e-6)


@pytest.mark.slow  # builds the real Anny body
def test_pose_matches_anny(anny, anny_template):
    from models.body import pose_bodies

    rig = Rig(anny_template)
    rng = np.random.default_rng(0)
    J = rig.J
    for trial in range(3):
        rv = _random_pose(rng, J, scale=0.5 if trial else 0.0)
        t = rng.normal(0, 1, 3) if trial else np.zeros(3)
        R = rotvec_to_matrix(rv)
        P = np.tile(np.eye(4, dtype=np.float32), (1, J, 1, 1))
        P[0, :, :3, :3] = R
        P[0, 0, :3, 3] = t
        ref = pose_bodies(P)
        W = rig.bone_poses(R, t)
        np.testing.assert_allclose(W, ref.bone_poses[0], atol=2e-5)
        posed, vt = rig.skin(W)
        err = np.abs(posed - ref.verts[0]).max()
        assert err < 1e-4, err
        # the rest vertices of the default phenotype are the template's
        np.testing.assert_allclose(ref.rest[0], anny_template.verts, atol=1e-5)
        # exact frames: the skinning transforms' blend
        from drape.frames import skinning_vtransf

        gt = skinning_vtransf(ref.bone_poses[0], ref.rest_bone_poses[0], anny_template.skin_idx, anny_template.skin_w)
        assert np.abs(vt - gt).max() < 1e-4


def test_pose_request_forms(anny_template):
    rig = Rig(anny_template)
    rv = np.zeros((rig.J, 3))
    i = rig.index["upperleg01.L"]
    rv[i] = [-0.8, 0.0, 0.0]
    a, _ = rig.pose({"rotations": {"upperleg01.L": [-0.8, 0, 0]}, "translation": [0, 0, 1]})
    b, _ = rig.pose({"rotations": rv.tolist(), "translation": [0, 0, 1]})
    c, _ = rig.pose({"rotations": rotvec_to_matrix(rv).tolist(), "translation": [0, 0, 1]})
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a, c, atol=1e-6)
    rest, _ = rig.pose({})
    moved = np.abs(a - rest - [0, 0, 1]).max(1)
    leg = anny_template.part_mask(("left_upper_leg", "left_lower_leg", "left_foot"))
    assert moved[leg].mean() > 0.05 and moved[~leg].mean() < 0.02
    for bad, msg in [({"rotations": {"nobone": [0, 0, 0]}}, "unknown bone"),
                     ({"rotations": {"upperleg01.L": [0, 0]}}, "rotation vector"),
                     ({"rotations": [[0, 0, 0]]}, "rotation vectors"),
                     ({"translation": [0, 0]}, "translation"),
                     ({"rotations": {"upperleg01.L": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}}, "rotation matrices"),
                     ({"rotation": {}}, "extra keys"),
                     ({"translation": [0, float("nan"), 0]}, "finite")]:
        with pytest.raises(PoseError, match=msg):
            rig.pose(bad)


def test_no_skinning_refused():
    from models.toy import make_toy_template

    tpl = make_toy_template(num_points=200)
    assert reference_orientations(tpl) is None
    with pytest.raises(PoseError, match="no skinning"):
        Rig(tpl)
