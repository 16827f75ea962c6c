"""The packed dataset (ReSynth format + the synthetic Anny data) as training samples.

Layout::

    <root>/template.npz                     a BodyTemplate
    <root>/<garment>/garment.json           {"name", "description", "length", "flare", "tightness",
                                             "num_generated", ...}
    <root>/<garment>/cut_map.npz            labels (P,) uint8: 0 unclothed, 1 deformed, 2 generated
    <root>/<garment>/{train,test}/*.npz     one frame each: scan_pc (N,3), scan_n (N,3),
                                            body_verts (V,3), vtransf (V,3,3), cano_verts (V,3),
                                            scan_name, garment, pose, shape

Every frame is normalised exactly like the service does (:func:`drape.normalise.body_frame` on the
posed vertices): posed vertices, scan points and normals and ``vtransf`` go to the local frame.
``cano_verts`` stay in the template frame.  The x-flip augmentation mirrors the whole sample:
x-negate points / normals / vertices, permute vertices with ``tpl.mirror_vertex`` (so left and
right parts swap, which the reference forgets), ``vtransf -> M R M`` with M = diag(-1, 1, 1), and
mirror the cut map through the nearest mirrored body point.

Motion (``motion=True``, the model's ``model.motion``): each item also carries ``velocity`` (V, 3),
the body's vertex velocity in m/s, ``(posed_t - posed_prev) / dt`` with both frames in frame t's
normalised frame, from the previous kept frame of the same sequence (files
``<garment>.<seq>.<frame>.npz``, frame numbers at :data:`models.motion.FPS`), or with ``motion_lag``
from the frame that many seconds back (the average velocity over that time); zero where there is
none (a sequence's first kept frame, or a gap left by a rejected frame) and, with probability
``zero_velocity_prob``, zero anyway so that the model also serves a single pose without its past.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from drape.normalise import Frame, body_frame, body_velocity  # noqa: F401 - body_velocity re-exported
from drape.template import BodyTemplate, vertex_normals

FLIP = np.array([-1.0, 1.0, 1.0], np.float32)
DEFAULT_GT_POINTS = 40000


@dataclass
class Garment:
    """One garment of a dataset."""

    name: str
    num_generated: int
    labels: np.ndarray
    """(P,) uint8 cut map over the template's body points"""
    meta: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"name": self.name, "num_generated": self.num_generated, "meta": self.meta}


def load_template(root: str | Path) -> BodyTemplate:
    path = Path(root) / "template.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path}: a dataset needs its template.npz")
    return BodyTemplate.load(path)


def list_garments(root: str | Path) -> list[str]:
    """Garment folder names of a dataset (those with a garment.json), sorted."""
    root = Path(root)
    names = sorted(p.parent.name for p in root.glob("*/garment.json"))
    if not names:
        raise FileNotFoundError(f"{root}: no <garment>/garment.json found")
    return names


def load_garment(root: str | Path, name: str, tpl: BodyTemplate) -> Garment:
    folder = Path(root) / name
    meta = json.loads((folder / "garment.json").read_text())
    with np.load(folder / "cut_map.npz", allow_pickle=False) as z:
        labels = np.asarray(z["labels"], np.uint8)
    if labels.shape != (tpl.num_points,):
        raise ValueError(f"{folder}/cut_map.npz: labels must be ({tpl.num_points},), got {labels.shape}")
    if labels.max(initial=0) > 2:
        raise ValueError(f"{folder}/cut_map.npz: labels must be 0, 1 or 2")
    return Garment(name=meta.get("name", name), num_generated=int(meta["num_generated"]), labels=labels, meta=meta)


def read_frame(path: str | Path) -> dict[str, np.ndarray]:
    """The raw arrays of one packed frame (world frame)."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in ("scan_pc", "scan_n", "body_verts", "vtransf") if k in z}
        missing = {"scan_pc", "scan_n", "body_verts", "vtransf"} - set(out)
        if missing:
            raise KeyError(f"{path}: missing keys {sorted(missing)}")
        out["cano_verts"] = z["cano_verts"] if "cano_verts" in z else None
        out["scan_name"] = str(z["scan_name"]) if "scan_name" in z else Path(path).stem
    vt = out["vtransf"]
    if vt.shape[-2:] == (4, 4):  # POP notes: vtransf may be 4x4; its rotation is the 3x3 block
        out["vtransf"] = vt[..., :3, :3]
    return out


def normalise(raw: dict, tpl: BodyTemplate) -> tuple[dict[str, np.ndarray], Frame]:
    """Local-frame arrays of a raw frame and the :class:`Frame` that undoes it.

    Returns:
        dict of posed_verts (V,3), cano_verts (V,3), vtransf (V,3,3), scan_pc (N,3), scan_n (N,3),
        all float32, and the frame.
    """
    posed = np.asarray(raw["body_verts"], np.float32)
    if posed.shape != (tpl.num_verts, 3):
        raise ValueError(f"body_verts must be ({tpl.num_verts}, 3) for template {tpl.template_id!r}, got {posed.shape}")
    fr = body_frame(posed, tpl)
    cano = raw.get("cano_verts")
    cano = tpl.verts if cano is None else np.asarray(cano, np.float32)
    out = {
        "posed_verts": fr.to_local(posed),
        "cano_verts": cano.astype(np.float32),
        "vtransf": fr.frames_to_local(np.asarray(raw["vtransf"], np.float32)),
        "scan_pc": fr.to_local(np.asarray(raw["scan_pc"], np.float32)),
        "scan_n": fr.dirs_to_local(np.asarray(raw["scan_n"], np.float32)),
    }
    return out, fr


def previous_frames(files: list[Path], fps: float, lag: float = 0.0) -> dict[Path, tuple[Path, float]]:
    """For each frame file, the kept frame before it in its sequence and the seconds between them.

    Files are ``<garment>.<seq>.<frame>.npz``.  ``lag`` 0: a frame has a predecessor when the
    sequence's previous file is one stride back (the sequence's smallest frame gap).  ``lag`` > 0
    (``model.motion_lag``, seconds): the kept frame ``round(lag * fps)`` frames back, where there
    is one.  Frames without a predecessor are not in the dict."""
    if not 0 <= lag <= 1:  # what a bundle may record (service.bundle)
        raise ValueError(f"previous_frames: lag (model.motion_lag) must be seconds in [0, 1], got {lag}")
    back = int(round(lag * fps))
    if lag > 0 and back < 1:
        raise ValueError(f"previous_frames: lag {lag} s is under one frame at {fps} frames a second")
    seqs: dict[str, list[tuple[int, Path]]] = {}
    for f in files:
        head, _, num = f.stem.rpartition(".")
        if head and num.isdigit():
            seqs.setdefault(head, []).append((int(num), f))
    out: dict[Path, tuple[Path, float]] = {}
    for frames in seqs.values():
        frames.sort()
        if back:
            by_num = dict(frames)
            for n, f in frames:
                if n - back in by_num:
                    out[f] = (by_num[n - back], back / fps)
            continue
        gaps = [b[0] - a[0] for a, b in zip(frames, frames[1:])]
        if not gaps:
            continue
        stride = min(gaps)
        for (n0, f0), (n1, f1) in zip(frames, frames[1:]):
            if n1 - n0 == stride:
                out[f1] = (f0, stride / fps)
    return out


def point_mirror_map(tpl: BodyTemplate) -> np.ndarray:
    """(P,) int64: the body point nearest to each body point mirrored across x = 0 (canonical)."""
    from scipy.spatial import cKDTree

    pts = tpl.points_on(tpl.verts).astype(np.float64)
    return cKDTree(pts).query(pts * FLIP)[1].astype(np.int64)


def flip_sample(s: dict[str, np.ndarray], tpl: BodyTemplate) -> dict[str, np.ndarray]:
    """Mirror a normalised sample across x = 0, swapping left and right (see module docstring)."""
    if tpl.mirror_vertex.size == 0:
        raise ValueError(f"template {tpl.template_id!r} has no mirror_vertex; cannot flip")
    m = tpl.mirror_vertex
    M = np.diag(FLIP)
    out = dict(s)
    out["posed_verts"] = s["posed_verts"][m] * FLIP
    out["cano_verts"] = s["cano_verts"][m] * FLIP
    out["vtransf"] = (M @ s["vtransf"][m] @ M).astype(np.float32)
    out["scan_pc"] = s["scan_pc"] * FLIP
    out["scan_n"] = s["scan_n"] * FLIP
    if "velocity" in s:
        out["velocity"] = s["velocity"][m] * FLIP
    return out


def _choose(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """k indices out of n: without replacement when possible, else all then repeats."""
    if k <= n:
        return np.sort(rng.choice(n, k, replace=False))
    return np.concatenate([np.arange(n), rng.choice(n, k - n, replace=True)])


class FrameDataset(torch.utils.data.Dataset):
    """Normalised frames of some garments of a dataset.

    Each item is a dict of float32 arrays: cano_verts, posed_verts, body_normals (V,3), vtransf
    (V,3,3), scan_pc, scan_n (N,3); int garment (index into ``garments``); point_idx (Q,) int64
    body points to decode (for the variant's allowed set, see below); flipped bool; scan_name str.

    Args:
        root: dataset folder.
        split: "train" or "test".
        tpl: the template (the dataset's own by default).
        garments: names, in model order (default: all of the dataset).
        variant: "hybrid" decodes only body points outside region 2; the others all points.
        flip_prob: probability of the x-flip augmentation.
        gt_points: GT points per item (random subset, padded by repetition); 0 = all (eval) --
            training batches need a fixed number.
        body_points: body points per item (random subset of the allowed ones); 0 = all allowed,
            padded to P by repetition so a batch stacks.
        coverage_points: hybrid only: region-2 candidates per item (``cand_idx`` (C,) int64) for
            the per-frame coverage rule in the loss (:func:`models.losses.apply_coverage`).
        seed: items are a deterministic function of (seed, epoch, index).
        motion: also ``velocity`` (V, 3) float32 m/s (module docstring).
        zero_velocity_prob: with motion, the probability that an item's velocity is zeroed.
        motion_lag: with motion, seconds back to the frame the velocity is taken from (0: the
            previous kept frame; ``model.motion_lag``, :func:`previous_frames`).
    """

    def __init__(self, root: str | Path, split: str, tpl: BodyTemplate | None = None,
                 garments: list[str] | None = None, variant: str = "hybrid", flip_prob: float = 0.0,
                 gt_points: int = 0, body_points: int = 0, seed: int = 0, coverage_points: int = 0,
                 motion: bool = False, zero_velocity_prob: float = 0.0, motion_lag: float = 0.0):
        self.root = Path(root)
        self.tpl = tpl if tpl is not None else load_template(root)
        self.garment_names = list(garments) if garments else list_garments(root)
        self.garments = [load_garment(root, g, self.tpl) for g in self.garment_names]
        self.variant = variant
        self.flip_prob = flip_prob
        self.gt_points = gt_points
        self.body_points = body_points
        self.coverage_points = coverage_points if variant == "hybrid" else 0
        self.seed = seed
        self.epoch = 0
        self.items: list[tuple[int, Path]] = []
        for gi, name in enumerate(self.garment_names):
            files = sorted((self.root / name / split).glob("*.npz"))
            self.items += [(gi, f) for f in files]
        if not self.items:
            raise FileNotFoundError(f"{self.root}: no {split} frames for garments {self.garment_names}")
        self._point_mirror = point_mirror_map(self.tpl) if flip_prob > 0 else None
        self.motion = motion
        self.zero_velocity_prob = zero_velocity_prob
        if motion:
            from .motion import FPS

            self._previous = previous_frames([f for _, f in self.items], FPS, motion_lag)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        gi, path = self.items[i]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        s, fr = normalise(read_frame(path), self.tpl)
        if self.motion:
            prev = self._previous.get(path)
            zero = self.zero_velocity_prob > 0 and rng.random() < self.zero_velocity_prob
            if prev is None or zero:
                s["velocity"] = np.zeros_like(s["posed_verts"])
            else:
                with np.load(prev[0], allow_pickle=False) as z:
                    s["velocity"] = body_velocity(s["posed_verts"], z["body_verts"], fr, prev[1])
        labels = self.garments[gi].labels
        flipped = bool(self.flip_prob > 0 and rng.random() < self.flip_prob)
        if flipped:
            s = flip_sample(s, self.tpl)
            labels = labels[self._point_mirror]
        s["body_normals"] = vertex_normals(s["posed_verts"], self.tpl.faces)
        if self.gt_points:
            sel = _choose(rng, len(s["scan_pc"]), self.gt_points)
            s["scan_pc"], s["scan_n"] = s["scan_pc"][sel], s["scan_n"][sel]
        allowed = np.flatnonzero(labels != 2) if self.variant == "hybrid" else np.arange(len(labels))
        k = self.body_points or self.tpl.num_points
        s["point_idx"] = allowed[_choose(rng, len(allowed), k)] if k != len(allowed) else allowed
        if self.coverage_points:
            loose = np.flatnonzero(labels == 2)
            if not len(loose):  # nothing loose: candidates repeat decoded points, always covered by them
                loose = s["point_idx"]
            s["cand_idx"] = loose[_choose(rng, len(loose), self.coverage_points)]
        s["garment"] = gi
        s["flipped"] = flipped
        s["scan_name"] = path.stem
        return s


def collate(items: list[dict]) -> dict:
    """Stack items into tensors (scan arrays must have equal sizes: set ``gt_points`` or batch 1)."""
    out: dict = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if k == "scan_name":
            out[k] = vals
        elif isinstance(vals[0], np.ndarray):
            out[k] = torch.from_numpy(np.stack(vals))
        else:
            out[k] = torch.as_tensor(vals)
    return out
