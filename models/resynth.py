"""Real ReSynth data (licence-gated; users download it) and the SMPL-X template it needs.

ReSynth as FreeCloth lays it out::

    <root>/minimal_body_shape/<subject>.obj     canonical minimal SMPL-X body (10475 vertices)
    <root>/<subject>/{train,test}/*.npz          packed frames: scan_pc, scan_n, body_verts, vtransf, scan_name
    <root>/cut_map.pkl                           {subject: (47911,) int in {0,1,2}} (optional)

:func:`read_frame` returns a frame with the same keys as a synthetic one (``cano_verts`` from the
subject's minimal body, ``garment`` = the subject), so the training code cannot tell them apart.
``cut_map.pkl`` is read with a restricted unpickler that only rebuilds numpy arrays, dicts, lists
and scalars; anything else is refused.

The SMPL-X template is built from the user's own files, none of which ship with drape:
``SMPLX_NEUTRAL.npz`` (``v_template``, ``f``, ``weights``, ``kintree_table``, ``J_regressor``) and
POP's UV assets ``uv_mask256_with_faceid_smplx.npy`` (face id per UV pixel, -1 outside) and
``bary_coords_smplx_uv256.npy`` (barycentrics per pixel).  Its body points are the valid UV pixels
(47911 on SMPL-X), exactly as ReSynth-trained models use them.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from drape.template import PART, BodyTemplate, mirror_map

SMPLX_NUM_VERTS = 10475
SMPLX_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle", "right_ankle",
    "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
) + tuple(f"left_hand{i}" for i in range(15)) + tuple(f"right_hand{i}" for i in range(15))


def _smplx_joint_part(name: str) -> str:
    side = "left" if name.startswith("left") else "right" if name.startswith("right") else ""
    if name.endswith("hip"):
        return f"{side}_upper_leg"
    if name.endswith("knee"):
        return f"{side}_lower_leg"
    if name.endswith(("ankle", "foot")):
        return f"{side}_foot"
    if name.endswith(("shoulder", "elbow")):
        return f"{side}_arm"
    if "wrist" in name or "hand" in name:
        return f"{side}_hand"
    if name in ("head", "jaw", "left_eye", "right_eye"):
        return "head"
    return "torso"  # pelvis, spine, neck, collars


class _ArraysOnly(pickle.Unpickler):
    """Unpickler that rebuilds numpy arrays and plain containers only."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"), ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"),
        ("collections", "OrderedDict"),
    }

    def find_class(self, module, name):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"cut_map.pkl may hold numpy arrays only; refusing {module}.{name}")


def load_cut_map_pkl(path: Path) -> dict[str, np.ndarray]:
    """FreeCloth's ``cut_map.pkl``: {subject: (P,) uint8 labels}, read without running code."""
    data = _ArraysOnly(io.BytesIO(Path(path).read_bytes())).load()
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict of arrays, got {type(data).__name__}")
    out = {}
    for k, v in data.items():
        a = np.asarray(v)
        if a.ndim != 1 or a.min(initial=0) < 0 or a.max(initial=0) > 2:
            raise ValueError(f"{path}: cut map of {k!r} must be (P,) with labels 0..2, got {a.shape}")
        out[str(k)] = a.astype(np.uint8)
    return out


def read_obj_vertices(path: Path) -> np.ndarray:
    """(V, 3) float32 vertices of a Wavefront OBJ (faces are the template's)."""
    rows = [line.split()[1:4] for line in Path(path).read_text().splitlines() if line.startswith("v ")]
    return np.asarray(rows, np.float32)


class ResynthDataset:
    """Frames of one or more ReSynth subjects, with the keys of a synthetic frame."""

    def __init__(self, root: Path, subjects: list[str] | None = None, split: str = "train",
                 num_verts: int = SMPLX_NUM_VERTS):
        self.root = Path(root)
        body_dir = self.root / "minimal_body_shape"
        if not body_dir.is_dir():
            raise FileNotFoundError(f"{self.root} is not a ReSynth root: no minimal_body_shape/ folder")
        self.subjects = subjects or sorted(p.stem for p in body_dir.glob("*.obj"))
        self.cano = {}
        for s in self.subjects:
            v = read_obj_vertices(body_dir / f"{s}.obj")
            if v.shape != (num_verts, 3):
                raise ValueError(f"{body_dir / (s + '.obj')}: minimal body must have {num_verts} vertices, got {len(v)}")
            self.cano[s] = v
        self.files = [(s, f) for s in self.subjects for f in sorted((self.root / s / split).glob("*.npz"))]
        self.num_verts = num_verts

    def __len__(self) -> int:
        return len(self.files)

    def cut_maps(self) -> dict[str, np.ndarray]:
        p = self.root / "cut_map.pkl"
        return load_cut_map_pkl(p) if p.exists() else {}

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        subject, path = self.files[i]
        return read_frame(path, self.cano[subject], subject, self.num_verts)


def read_frame(path: Path, cano_verts: np.ndarray, garment: str, num_verts: int = SMPLX_NUM_VERTS) -> dict:
    """One packed ReSynth frame as a drape frame dict (float32; ``vtransf`` sliced to 3x3)."""
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("scan_pc", "scan_n", "body_verts", "vtransf") if k not in z]
        if missing:
            raise ValueError(f"{path}: ReSynth frame lacks {missing}")
        frame = {k: z[k].astype(np.float32) for k in ("scan_pc", "scan_n", "body_verts", "vtransf")}
        frame["scan_name"] = str(z["scan_name"]) if "scan_name" in z else Path(path).stem
    if frame["body_verts"].shape != (num_verts, 3):
        raise ValueError(f"{path}: body_verts must be ({num_verts}, 3), got {frame['body_verts'].shape}")
    vt = frame["vtransf"]
    if vt.shape[1:] == (4, 4):
        vt = vt[:, :3, :3]
    if vt.shape != (num_verts, 3, 3):
        raise ValueError(f"{path}: vtransf must be ({num_verts}, 3, 3) or (…, 4, 4), got {frame['vtransf'].shape}")
    frame["vtransf"] = np.ascontiguousarray(vt)
    frame["cano_verts"] = cano_verts
    frame["garment"] = garment
    return frame


def build_smplx_template(model_npz: Path, uv_mask: Path, uv_bary: Path, top_k: int = 8) -> BodyTemplate:
    """The SMPL-X template (Y up, +z front, metres) from the user's SMPL-X model and POP's UV assets."""
    with np.load(model_npz, allow_pickle=False) as z:
        verts = z["v_template"].astype(np.float32)
        faces = z["f"].astype(np.int32)
        weights = z["weights"].astype(np.float32)
        kintree = z["kintree_table"].astype(np.int64)
        jreg = z["J_regressor"]
    jreg = np.asarray(jreg.todense() if hasattr(jreg, "todense") else jreg, np.float32)
    mask = np.load(uv_mask, allow_pickle=False).reshape(-1)
    bary = np.load(uv_bary, allow_pickle=False).reshape(-1, 3)
    valid = mask >= 0
    if len(bary) != len(mask):
        raise ValueError(f"{uv_bary}: {len(bary)} barycentrics for {len(mask)} UV pixels")
    point_face = mask[valid].astype(np.int32)
    point_bary = bary[valid].astype(np.float32)
    J = weights.shape[1]
    names = list(SMPLX_JOINTS[:J]) if J <= len(SMPLX_JOINTS) else [f"joint{i}" for i in range(J)]
    bone_part = np.array([PART[_smplx_joint_part(n)] for n in names], np.uint8)
    k = min(top_k, J)
    skin_idx = np.argsort(-weights, axis=1)[:, :k].astype(np.int32)
    skin_w = np.take_along_axis(weights, skin_idx, 1)
    skin_w = (skin_w / np.maximum(skin_w.sum(1, keepdims=True), 1e-12)).astype(np.float32)
    strongest = skin_idx[:, 0]
    vert_parts = bone_part[strongest]
    face_parts = np.array([np.bincount(vert_parts[f], minlength=len(PART)).argmax() for f in faces], np.uint8)
    joints = jreg @ verts
    rest = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    rest[:, :3, 3] = joints
    parents = kintree[0].astype(np.int32)
    parents[0] = -1

    def verts_of(*joint_names):
        ids = [names.index(n) for n in joint_names if n in names]
        return np.flatnonzero(np.isin(strongest, ids)).astype(np.int32)

    mirror, _ = mirror_map(verts, axis=0)
    tpl = BodyTemplate(
        template_id="smplx", verts=verts, faces=faces, face_parts=face_parts, vert_parts=vert_parts,
        point_face=point_face, point_bary=point_bary, up_axis="+y", front_axis="+z", mirror_vertex=mirror,
        skin_idx=skin_idx, skin_w=skin_w, bone_names=np.array(names), bone_parents=parents, rest_bone_poses=rest,
        root_vertices=verts_of("pelvis"), left_hip_vertices=verts_of("left_hip"),
        right_hip_vertices=verts_of("right_hip"))
    tpl.validate()
    return tpl


def import_resynth(root: Path, out: Path, template: BodyTemplate, subjects: list[str] | None = None,
                   num_generated: dict[str, int] | None = None) -> list[str]:
    """Write real ReSynth data in drape's dataset layout (see :mod:`models.synth`).

    Every frame is re-packed with the subject's canonical body as ``cano_verts`` and the subject as
    ``garment`` (a copy: ReSynth frames lack those keys).  The cut map comes from ``cut_map.pkl``
    when it has the subject, otherwise from drape's geometric rule (:mod:`models.cutmap`).

    Args:
        num_generated: Ng per subject (default 16384; FreeCloth uses 32768 for long dresses).
    Returns:
        the imported subjects.
    """
    import json

    from .cutmap import compute_dataset_cut_map, save_cut_map

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    template.save(out / "template.npz")
    done = []
    for split in ("train", "test"):
        ds = ResynthDataset(root, subjects, split=split, num_verts=template.num_verts)
        for i in range(len(ds)):
            fr = ds[i]
            d = out / fr["garment"] / split
            d.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(d / f"{Path(ds.files[i][1]).stem}.npz", **{k: np.asarray(v) for k, v in fr.items()})
        done = ds.subjects
    maps = ResynthDataset(root, subjects, split="train", num_verts=template.num_verts).cut_maps()
    for s in done:
        ng = (num_generated or {}).get(s, 16384)
        (out / s / "garment.json").write_text(json.dumps(
            {"name": s, "description": f"ReSynth subject {s}", "length": None, "flare": None, "tightness": None,
             "num_generated": ng, "source": "resynth"}, indent=2))
        if s in maps:
            if len(maps[s]) != template.num_points:
                raise ValueError(f"cut_map.pkl[{s!r}] has {len(maps[s])} points, the template {template.num_points}")
            save_cut_map(out / s / "cut_map.npz", maps[s], {"rule": "cut_map.pkl (FreeCloth)"})
        else:
            compute_dataset_cut_map(out, s, template)
    return done


def add_arguments(p) -> None:
    p.add_argument("--resynth", required=True, type=Path, help="ReSynth root (FreeCloth layout)")
    p.add_argument("--smplx-model", required=True, type=Path, help="your SMPLX_NEUTRAL.npz")
    p.add_argument("--uv-mask", required=True, type=Path, help="POP's uv_mask256_with_faceid_smplx.npy")
    p.add_argument("--uv-bary", required=True, type=Path, help="POP's bary_coords_smplx_uv256.npy")
    p.add_argument("--subject", action="append", help="subject(s); default: all in minimal_body_shape/")
    p.add_argument("--long-dress", action="append", default=[], help="subjects that get Ng = 32768")
    p.add_argument("--out", required=True, type=Path)


def run(args) -> int:
    tpl = build_smplx_template(args.smplx_model, args.uv_mask, args.uv_bary)
    subjects = import_resynth(args.resynth, args.out, tpl, args.subject, {s: 32768 for s in args.long_dress})
    print(f"imported {len(subjects)} subjects into {args.out}: {', '.join(subjects)}")
    return 0
