"""A tiny synthetic body and dataset, made in code: the fixtures of the tests and of
:mod:`export.testing` (shipped, so that shipped code never imports ``tests/``).

* :func:`make_toy_template` -- a left/right symmetric "body" of capsule-like primitives with all
  12 parts of :data:`drape.template.PART_NAMES` (Anny's conventions: metres, +z up, -y front,
  +x the body's left, root near the origin), about 1500 vertices.
* :func:`write_toy_dataset` -- a dataset in the packed format (``template.npz``, per garment
  ``garment.json``, ``cut_map.npz``, ``train/`` and ``test/`` frames) with skirt- or dress-like
  scans: a vertical cone hanging from the waist (or chest) while the legs swing, i.e. the case
  plain skinning cannot model.

Usage::

    from models.toy import make_toy_template, write_toy_dataset
    root = write_toy_dataset(tmp_path / "data", garments=("skirt", "dress"), frames=4)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from drape.normalise import axis_angle_matrix
from drape.template import PART, UNCLOTHED_PARTS, BodyTemplate, mirror_map, sample_surface_points

HIP = np.array([0.09, 0.0, -0.05])
#: parts a garment can cover (within its height range)
COVERED_PARTS = ("torso", "left_upper_leg", "right_upper_leg", "left_lower_leg", "right_lower_leg")
#: garment name -> (top z, top radius, bottom z, bottom radius, points generated)
GARMENTS = {
    "skirt": (-0.03, 0.175, -0.45, 0.30, 256),
    "dress": (0.40, 0.165, -0.60, 0.34, 384),
    "short-skirt": (-0.03, 0.175, -0.30, 0.26, 192),
    "long-dress": (0.40, 0.165, -0.78, 0.38, 512),
}


def _cylinder(r: float, z0: float, z1: float, x: float, sections: int = 16, subdiv: int = 1) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=r, height=z1 - z0, sections=sections)
    for _ in range(subdiv):
        m = m.subdivide()
    m.apply_translation([x, 0.0, 0.5 * (z0 + z1)])
    return m


def _sphere(r: float, centre, subdiv: int = 2) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=r)
    m.apply_translation(centre)
    return m


def _box(extents, centre) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m = m.subdivide().subdivide()
    m.apply_translation(centre)
    return m


def _left_parts() -> dict[str, trimesh.Trimesh]:
    return {
        "left_hand": _sphere(0.045, (0.22, 0.0, 0.05), 1),
        "left_foot": _box((0.08, 0.2, 0.04), (0.09, -0.05, -0.83)),
        "left_arm": _cylinder(0.04, 0.1, 0.45, 0.22, 12),
        "left_upper_leg": _cylinder(0.07, -0.45, -0.05, HIP[0], 16),
        "left_lower_leg": _cylinder(0.055, -0.8, -0.46, HIP[0], 16),
    }


def make_toy_template(num_points: int = 2000, seed: int = 0) -> BodyTemplate:
    """A small symmetric body template with every part, body points and mirror map.

    Args:
        num_points: body points (uniform by area).
        seed: sampling seed.
    """
    meshes: list[tuple[str, np.ndarray, np.ndarray]] = []
    meshes.append(("head", *_arrays(_sphere(0.1, (0.0, 0.0, 0.68), 2))))
    meshes.append(("torso", *_arrays(_cylinder(0.15, -0.055, 0.5, 0.0, 16, 2))))
    for name, m in _left_parts().items():
        v, f = _arrays(m)
        meshes.append((name, v, f))
        vm = v * np.array([-1.0, 1.0, 1.0])
        meshes.append(("right_" + name[5:], vm, f[:, ::-1].copy()))  # reflection flips winding
    verts, faces, vparts, fparts = [], [], [], []
    off = 0
    for name, v, f in meshes:
        verts.append(v)
        faces.append(f + off)
        vparts.append(np.full(len(v), PART[name], np.uint8))
        fparts.append(np.full(len(f), PART[name], np.uint8))
        off += len(v)
    verts = np.concatenate(verts).astype(np.float32)
    faces = np.concatenate(faces).astype(np.int32)
    vert_parts = np.concatenate(vparts)
    face_parts = np.concatenate(fparts)
    point_face, point_bary = sample_surface_points(verts, faces, num_points, seed=seed)
    mirror, _ = mirror_map(verts)
    torso = np.flatnonzero(vert_parts == PART["torso"])
    root = torso[verts[torso, 2] < -0.04]
    hips = {}
    for side in ("left", "right"):
        leg = np.flatnonzero(vert_parts == PART[f"{side}_upper_leg"])
        hips[side] = leg[verts[leg, 2] > -0.06]
    tpl = BodyTemplate(
        template_id="toy", verts=verts, faces=faces, face_parts=face_parts, vert_parts=vert_parts,
        point_face=point_face, point_bary=point_bary, up_axis="+z", front_axis="-y",
        mirror_vertex=mirror.astype(np.int32), root_vertices=root.astype(np.int32),
        left_hip_vertices=hips["left"].astype(np.int32), right_hip_vertices=hips["right"].astype(np.int32))
    tpl.validate()
    return tpl


def _arrays(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def cut_map(tpl: BodyTemplate, garment: str) -> np.ndarray:
    """(P,) uint8: 0 on unclothed parts, 2 on leg points the garment covers, else 1."""
    top, _, bottom, _, _ = GARMENTS[garment]
    z = tpl.points_on(tpl.verts)[:, 2]
    labels = np.ones(tpl.num_points, np.uint8)
    legs = tpl.part_mask(("left_upper_leg", "right_upper_leg", "left_lower_leg", "right_lower_leg"), points=True)
    labels[legs & (z >= bottom) & (z <= top)] = 2
    labels[tpl.part_mask(UNCLOTHED_PARTS, points=True)] = 0
    return labels


def pose_body(tpl: BodyTemplate, cano: np.ndarray, yaw: float, swing: float, transl) -> tuple[np.ndarray, np.ndarray]:
    """Pose a toy body: legs swing about the hips (+/- ``swing`` about x), then yaw and translate.

    Returns:
        posed (V, 3) and vtransf (V, 3, 3), float32.
    """
    Rg = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), yaw)
    R = np.tile(Rg, (tpl.num_verts, 1, 1))
    local = cano.astype(np.float64).copy()
    for side, sign in (("left", 1.0), ("right", -1.0)):
        mask = tpl.part_mask((f"{side}_upper_leg", f"{side}_lower_leg", f"{side}_foot"))
        Rl = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), sign * swing)
        hip = HIP * np.array([sign, 1.0, 1.0])
        local[mask] = (local[mask] - hip) @ Rl.T + hip
        R[mask] = Rg @ Rl
    posed = local @ Rg.T + np.asarray(transl)
    return posed.astype(np.float32), R.astype(np.float32)


def _cone_samples(rng, n: int, top, r_top, bottom, r_bottom):
    """Area-uniform samples on a vertical truncated cone (z from bottom to top) with outward normals."""
    # area density ~ radius(z): sample t in [0, 1] with pdf ~ r(t)
    t = rng.random(4 * n)
    r = r_bottom + (r_top - r_bottom) * t
    keep = rng.random(4 * n) < r / max(r_top, r_bottom)
    t, r = t[keep][:n], r[keep][:n]
    z = bottom + (top - bottom) * t
    phi = rng.random(len(t)) * 2 * np.pi
    p = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    slope = (r_bottom - r_top) / (top - bottom)  # dr / d(-z)
    nrm = np.stack([np.cos(phi), np.sin(phi), np.full_like(phi, slope)], 1)
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def make_frame(tpl: BodyTemplate, garment: str, rng: np.random.Generator, scan_points: int = 3000) -> dict:
    """One packed frame (world frame) of a toy garment on a randomly posed toy body."""
    top, r_top, bottom, r_bottom, _ = GARMENTS[garment]
    scale = 1.0 + 0.03 * rng.standard_normal()
    cano = (tpl.verts * scale).astype(np.float32)
    yaw, swing = rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.5)
    transl = rng.uniform(-0.5, 0.5, 3)
    posed, vtransf = pose_body(tpl, cano, yaw, swing, transl)
    # body skin: surface samples whose canonical position is outside the garment's height range
    # (or on unclothed parts), evaluated on the posed mesh
    n_body = scan_points // 2
    fid, bary = sample_surface_points(cano, tpl.faces, 3 * n_body, seed=int(rng.integers(1 << 31)))
    zc = (cano[tpl.faces[fid]] * bary[..., None]).sum(1)[:, 2]
    under = np.isin(tpl.face_parts[fid], [PART[p] for p in COVERED_PARTS])
    keep = rng.permutation(np.flatnonzero(~under | (zc < bottom * scale) | (zc > top * scale)))[:n_body]
    tri = posed[tpl.faces[fid[keep]]]
    body_pc = (tri * bary[keep, :, None]).sum(1)
    body_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    body_n /= np.linalg.norm(body_n, axis=1, keepdims=True)
    # the garment hangs vertically from the (yawed, translated) body axis, whatever the legs do
    cp, cn = _cone_samples(rng, scan_points - len(keep), top * scale, r_top * scale, bottom * scale, r_bottom * scale)
    Rg = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), yaw)
    cp, cn = cp @ Rg.T + transl, cn @ Rg.T
    return {
        "scan_pc": np.concatenate([body_pc, cp]).astype(np.float32),
        "scan_n": np.concatenate([body_n, cn]).astype(np.float32),
        "body_verts": posed,
        "vtransf": vtransf,
        "cano_verts": cano,
        "garment": np.str_(garment),
        "pose": np.eye(4, dtype=np.float32)[None],
        "shape": np.array([scale - 1.0, 0, 0, 0, 0, 0], np.float32),
    }


def write_toy_dataset(root, garments=("skirt", "dress"), frames: int = 4, test_frames: int = 2,
                      num_points: int = 2000, scan_points: int = 3000, seed: int = 0,
                      template: BodyTemplate | None = None) -> Path:
    """Write a toy dataset in the packed format and return its root.

    Args:
        root: output folder (created).
        garments: names from :data:`GARMENTS`.
        frames, test_frames: frames per garment in train/ and test/.
        num_points: body points of the toy template.
        scan_points: GT points per frame (varies by a few per frame).
        template: use this template instead of the toy body (e.g. the Anny one, for sizing runs;
            its legs swing about the toy's hip points, which is only roughly right).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    tpl = template if template is not None else make_toy_template(num_points=num_points, seed=seed)
    tpl.save(root / "template.npz")
    rng = np.random.default_rng(seed)
    for g in garments:
        top, r_top, bottom, r_bottom, ng = GARMENTS[g]
        d = root / g
        d.mkdir(exist_ok=True)
        (d / "garment.json").write_text(json.dumps({
            "name": g, "description": f"toy {g}", "length": float(top - bottom), "flare": float(r_bottom - r_top),
            "tightness": 0.0, "num_generated": ng}, indent=1))
        np.savez(d / "cut_map.npz", labels=cut_map(tpl, g))
        for split, n in (("train", frames), ("test", test_frames)):
            (d / split).mkdir(exist_ok=True)
            for i in range(n):
                fr = make_frame(tpl, g, rng, scan_points + int(rng.integers(-50, 50)))
                name = f"{g}.seq0.{split}{i:03d}"
                np.savez(d / split / f"{name}.npz", scan_name=np.str_(name), **fr)
    return root
