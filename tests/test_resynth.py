"""ReSynth reader on a tiny fixture written in exactly ReSynth's packed format, the restricted
cut-map unpickler, and the SMPL-X template builder on a small mesh made here."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import trimesh

from models.resynth import SMPLX_JOINTS, ResynthDataset, build_smplx_template, load_cut_map_pkl

V = 40  # a tiny "SMPL-X": the reader takes the vertex count as a parameter


def _write_fixture(root, subject="rp_test_posed_001", frames=3, num_verts=V, num_points=47911, with_cut_map=True):
    rng = np.random.default_rng(0)
    (root / "minimal_body_shape").mkdir(parents=True)
    cano = rng.normal(size=(num_verts, 3)).astype(np.float32)
    with open(root / "minimal_body_shape" / f"{subject}.obj", "w") as f:
        f.writelines(f"v {x} {y} {z}\n" for x, y, z in cano)
        f.write("f 1 2 3\n")
    for split in ("train", "test"):
        d = root / subject / split
        d.mkdir(parents=True)
        for i in range(frames):
            vt = np.tile(np.eye(4, dtype=np.float32), (num_verts, 1, 1))  # 4x4, as some ReSynth packs are
            np.savez(d / f"{subject}.96_jerseyshort_hips.{i:05d}.npz", scan_pc=rng.normal(size=(500, 3)),
                     scan_n=rng.normal(size=(500, 3)), body_verts=cano + i * 0.01, vtransf=vt,
                     scan_name=f"{subject}.96_jerseyshort_hips.{i:05d}")
    with open(root / "cut_map.pkl", "wb") as f:
        pickle.dump({subject: rng.integers(0, 3, num_points)}, f)
    return subject, cano


def test_reader_gives_synthetic_frame_keys(tmp_path):
    subject, cano = _write_fixture(tmp_path)
    ds = ResynthDataset(tmp_path, split="train", num_verts=V)
    assert len(ds) == 3 and ds.subjects == [subject]
    fr = ds[1]
    assert set(fr) >= {"scan_pc", "scan_n", "body_verts", "vtransf", "cano_verts", "garment", "scan_name"}
    assert fr["vtransf"].shape == (V, 3, 3) and fr["scan_pc"].dtype == np.float32
    np.testing.assert_allclose(fr["cano_verts"], cano, atol=1e-6)
    assert fr["garment"] == subject and fr["scan_name"].endswith("00001")
    cm = ds.cut_maps()[subject]
    assert cm.shape == (47911,) and cm.dtype == np.uint8


def test_reader_names_wrong_vertex_count(tmp_path):
    _write_fixture(tmp_path)
    with pytest.raises(ValueError, match="minimal body must have 10475 vertices, got 40"):
        ResynthDataset(tmp_path)


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_cut_map_unpickler_refuses_code(tmp_path):
    p = tmp_path / "cut_map.pkl"
    p.write_bytes(pickle.dumps({"a": _Evil()}))
    with pytest.raises(pickle.UnpicklingError, match="numpy arrays only; refusing builtins.print"):
        load_cut_map_pkl(p)


def _fake_smplx(tmp_path):
    """A small body-like mesh standing in for SMPL-X: Y up, +x left, skinned to the 55 joints."""
    m = trimesh.creation.cylinder(radius=0.18, height=1.6, sections=16).subdivide_to_size(0.08)
    m = trimesh.Trimesh(m.vertices[:, [0, 2, 1]], m.faces[:, [0, 2, 1]])  # along y (SMPL-X is Y up)
    v = m.vertices.astype(np.float32)
    n = len(v)
    J = 55
    # skin by height and side: pelvis / hips / knees / ankles / spine / head / shoulders
    w = np.zeros((n, J), np.float32)
    y, x = v[:, 1], v[:, 0]
    idx = np.where(y > 0.5, SMPLX_JOINTS.index("head"),
          np.where(y > 0.05, np.where(np.abs(x) > 0.12, np.where(x > 0, 16, 17), 9),
          np.where(y > -0.2, 0,
          np.where(y > -0.35, np.where(x > 0, 1, 2), np.where(y > -0.65, np.where(x > 0, 4, 5),
                                                              np.where(x > 0, 7, 8))))))
    w[np.arange(n), idx] = 1.0
    kintree = np.stack([np.r_[-1, np.zeros(J - 1)], np.arange(J)]).astype(np.int64)
    jreg = np.zeros((J, n), np.float32)
    jreg[:, 0] = 1.0
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", v_template=v, f=m.faces.astype(np.int64), weights=w,
             kintree_table=kintree, J_regressor=jreg)
    mask = -np.ones((16, 16), np.int32)
    mask[2:10, 3:12] = np.arange(72).reshape(8, 9) % len(m.faces)
    bary = np.tile(np.array([[0.2, 0.3, 0.5]], np.float32), (256, 1))
    np.save(tmp_path / "uv_mask.npy", mask)
    np.save(tmp_path / "bary.npy", bary)
    return build_smplx_template(tmp_path / "SMPLX_NEUTRAL.npz", tmp_path / "uv_mask.npy", tmp_path / "bary.npy")


def test_smplx_template_from_user_files(tmp_path):
    tpl = _fake_smplx(tmp_path)
    n = tpl.num_verts
    assert tpl.template_id == "smplx" and (tpl.up_axis, tpl.front_axis) == ("+y", "+z")
    assert tpl.num_points == 72
    assert tpl.skin_idx.shape == (n, 8) and np.allclose(tpl.skin_w.sum(1), 1)
    assert len(tpl.root_vertices) and len(tpl.left_hip_vertices) and len(tpl.right_hip_vertices)
    back = tpl.save(tmp_path / "smplx.npz")
    from drape.template import BodyTemplate

    assert BodyTemplate.load(back).num_points == 72


def test_import_then_train_reader(tmp_path):
    """ReSynth -> drape layout -> the training dataset reads it like synthetic data."""
    from models.data import FrameDataset
    from models.resynth import import_resynth

    tpl = _fake_smplx(tmp_path)
    src = tmp_path / "resynth"
    subject, cano = _write_fixture(src, num_verts=tpl.num_verts, num_points=tpl.num_points, with_cut_map=True)
    out = tmp_path / "drape_data"
    assert import_resynth(src, out, tpl) == [subject]
    ds = FrameDataset(out, "train")
    item = ds[0]
    assert item["posed_verts"].shape == (tpl.num_verts, 3)
    np.testing.assert_allclose(item["cano_verts"], cano, atol=1e-6)
    assert len(FrameDataset(out, "test")) == 3
