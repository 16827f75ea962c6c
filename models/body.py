"""The Anny body (PyPI ``anny``, Apache-2.0 code, CC0 MakeHuman assets) as a drape template.

Anny's native frame is kept: metres, +z up, -y front, +x the body's left.  Canonical means Anny's
REST vertices (an A-pose), not the identity-pose output (they differ by up to 5.5 cm).

The first ``anny.Anny()`` build takes about a minute and writes an 830 MB cache; its location is
``ANNY_CACHE_DIR`` (the Makefile points it at ``.cache/anny``).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
import torch

from drape.template import PART, BodyTemplate, mirror_map, sample_surface_points
from models import DEFAULT_TEMPLATE

DEFAULT_NUM_POINTS = 47911
TEMPLATE_ID = "anny-default"
PROXY_TOPOLOGY = "notoes_collapse10pc"  # 1229 vertices, the cloth simulator's collision proxy


def _bone_part(name: str) -> str:
    """Part of the body a bone moves (by Anny bone label)."""
    side = "left" if name.endswith(".L") else "right" if name.endswith(".R") else ""
    base = name.split(".")[0]
    if base.startswith(("upperleg",)):
        return f"{side}_upper_leg"
    if base.startswith(("lowerleg",)):
        return f"{side}_lower_leg"
    if base.startswith(("foot", "toe")):
        return f"{side}_foot"
    if base.startswith(("shoulder", "upperarm", "lowerarm")):
        return f"{side}_arm"
    if base.startswith(("wrist", "finger", "metacarpal")):
        return f"{side}_hand"
    if base.startswith(("head", "eye", "jaw", "tongue")):
        return "head"
    return "torso"  # root, pelvis, spine, clavicle, neck


def quiet_warp() -> None:
    """Keep Warp's start-up banner and module-load lines out of the terminal (Anny and Newton use Warp)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.config.quiet = True  # older Warp releases


def canonical_faces(faces: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``reference`` (F, 3) when ``faces`` (F, 3) differs from it only in how some quads are split,
    else ``faces``.

    Anny splits each quad of its mesh along the shorter diagonal, comparing two float lengths.
    For a quad whose diagonals are equal to the last bit, the CPU decides: on an AMD EPYC 6 quads
    of 13,710 came out split the other way than on the Intel Xeon that built the template. The
    surface is the same, but the triangle list is not, so the rebuilt scans' visibility and every
    face index differ. Triangles come in pairs, one quad each (rows 2k and 2k + 1); a pair that
    covers the same 4 vertices is the same quad."""
    faces, reference = np.asarray(faces), np.asarray(reference)
    if faces.shape != reference.shape or np.array_equal(faces, reference):
        return faces
    rows = np.flatnonzero((faces != reference).any(1))
    for q in np.unique(rows // 2):
        a, b = faces[2 * q:2 * q + 2], reference[2 * q:2 * q + 2]
        if len(a) != 2 or set(a.ravel()) != set(b.ravel()) or len(set(a.ravel())) != 4:
            return faces
    return reference.astype(faces.dtype)


@functools.lru_cache(maxsize=4)
def load_anny(topology: str = "anny"):
    """The Anny model (float32, eval mode).  Cached per process.  The default topology's faces are
    the committed template's where they differ only in quad splits (:func:`canonical_faces`)."""
    if "ANNY_CACHE_DIR" not in os.environ:
        os.environ["ANNY_CACHE_DIR"] = os.path.join(os.getcwd(), ".cache", "anny")
    quiet_warp()
    import anny

    kwargs = {} if topology == "anny" else {"topology": topology}
    m = anny.Anny(**kwargs).to(dtype=torch.float32).eval()
    if topology == "anny" and DEFAULT_TEMPLATE.exists():
        with np.load(DEFAULT_TEMPLATE, allow_pickle=False) as z:
            ref = z["faces"]
        f = m.faces.detach().cpu().numpy()
        fixed = canonical_faces(f, ref)
        if fixed is not f:
            m.faces = torch.as_tensor(fixed, dtype=m.faces.dtype, device=m.faces.device)
    return m


@dataclass
class PosedBodies:
    """Output of :func:`pose_bodies` (numpy, float32).

    Attributes:
        verts: (B, V, 3) posed vertices; rest: (B, V, 3) rest (canonical) vertices.
        bone_poses: (B, J, 4, 4) posed world bone transforms; rest_bone_poses: (B, J, 4, 4).
    """

    verts: np.ndarray
    rest: np.ndarray
    bone_poses: np.ndarray
    rest_bone_poses: np.ndarray


def pose_bodies(pose: np.ndarray, phenotype: dict[str, np.ndarray] | None = None,
                topology: str = "anny") -> PosedBodies:
    """Pose Anny bodies.

    Args:
        pose: (B, J, 4, 4) float local-ref pose parameters (root delta = global transform).
        phenotype: label -> (B,) values in [0, 1] (``gender, age, muscle, weight, height,
            proportions``); missing labels take Anny's defaults.
    """
    m = load_anny(topology)
    p = torch.as_tensor(np.asarray(pose, np.float32))
    kw = {k: torch.as_tensor(np.asarray(v, np.float32)) for k, v in (phenotype or {}).items()}
    with torch.no_grad():
        out = m(pose_parameters=p, phenotype_kwargs=kw)
    return PosedBodies(*(out[k].numpy().astype(np.float32) for k in
                         ("vertices", "rest_vertices", "bone_poses", "rest_bone_poses")))


def identity_pose(batch: int = 1, bones: int | None = None) -> np.ndarray:
    """(B, J, 4, 4) float32 identity pose parameters (the rest A-pose)."""
    J = bones or load_anny().bone_count
    return np.tile(np.eye(4, dtype=np.float32), (batch, J, 1, 1))


def build_anny_template(num_points: int = DEFAULT_NUM_POINTS, seed: int = 0) -> BodyTemplate:
    """Build the default Anny template (default phenotype, rest pose)."""
    from anny.face_segmentation import get_face_segmentation_mask

    m = load_anny()
    posed = pose_bodies(identity_pose(1, m.bone_count))
    verts = posed.rest[0]
    faces = m.faces.numpy().astype(np.int32)
    names = list(m.bone_labels)
    parents = np.asarray(m.bone_parents, np.int32)
    skin_idx = m.vertex_bone_indices.numpy().astype(np.int32)
    skin_w = m.vertex_bone_weights.numpy().astype(np.float32)
    skin_w = skin_w / skin_w.sum(1, keepdims=True)

    bone_part = np.array([PART[_bone_part(n)] for n in names], np.uint8)
    strongest = skin_idx[np.arange(len(verts)), skin_w.argmax(1)]
    vert_parts = bone_part[strongest]
    # faces: the part with the largest summed skinning weight over the three corners ...
    face_bone_w = np.zeros((len(faces), len(names)), np.float32)
    for k in range(3):
        np.add.at(face_bone_w, (np.arange(len(faces))[:, None], skin_idx[faces[:, k]]), skin_w[faces[:, k]])
    part_w = np.zeros((len(faces), len(PART)), np.float32)
    for b in range(len(names)):
        part_w[:, bone_part[b]] += face_bone_w[:, b]
    face_parts = part_w.argmax(1).astype(np.uint8)
    # ... overridden by Anny's own segmentation for the unclothed parts
    seg = {"head": ["head", "eye_back.L", "eye_back.R", "eye_front.L", "eye_front.R", "eye_cavity.L",
                    "eye_cavity.R", "mouth_cavity", "tongue"],
           "left_hand": ["hand.L"], "right_hand": ["hand.R"], "left_foot": ["foot.L"], "right_foot": ["foot.R"]}
    for part, labels in seg.items():
        mask = get_face_segmentation_mask(m, labels).numpy()
        face_parts[mask] = PART[part]
        vert_parts[np.unique(faces[mask])] = PART[part]

    point_face, point_bary = sample_surface_points(verts, faces, num_points, seed=seed)
    mirror, _ = mirror_map(verts, axis=0)

    def verts_of(*bones: str) -> np.ndarray:
        ids = [names.index(b) for b in bones]
        return np.flatnonzero(np.isin(strongest, ids)).astype(np.int32)

    tpl = BodyTemplate(
        template_id=TEMPLATE_ID, verts=verts, faces=faces, face_parts=face_parts, vert_parts=vert_parts,
        point_face=point_face, point_bary=point_bary, up_axis="+z", front_axis="-y", mirror_vertex=mirror,
        skin_idx=skin_idx, skin_w=skin_w, bone_names=np.array(names), bone_parents=parents,
        rest_bone_poses=posed.rest_bone_poses[0], root_vertices=verts_of("root", "pelvis.L", "pelvis.R"),
        left_hip_vertices=verts_of("pelvis.L"), right_hip_vertices=verts_of("pelvis.R"),
    )
    tpl.validate()
    return tpl


def sample_phenotypes(count: int, seed: int, adults_only: bool = True) -> dict[str, np.ndarray]:
    """Random realistic adult body shapes from Anny's calibrated shape distribution.

    Returns:
        label -> (count,) float32 values in [0, 1].
    """
    from anny.shape_distribution import SimpleShapeDistribution

    torch.manual_seed(seed)
    dist = SimpleShapeDistribution(load_anny())
    out: dict[str, list] = {}
    n = 0
    while n < count:
        years, ph = dist.sample(4 * count)
        keep = (np.asarray(years) >= 18) if adults_only else np.ones(4 * count, bool)
        for k, v in ph.items():
            out.setdefault(k, []).append(v.numpy()[keep])
        n += int(keep.sum())
    return {k: np.concatenate(v)[:count].astype(np.float32) for k, v in out.items()}
