"""Garment specifications and the cloth rest meshes built around a canonical body.

Every loose garment is a tube pinned at the waist: its rest shape hugs the body's cross-section
at each height (so it never starts inside the body) and opens up with the garment's flare.  The
upper body wears a tight top, a small wrinkled offset of the body surface (no simulation).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from drape.template import PART, BodyTemplate


@dataclass(frozen=True)
class Garment:
    """A loose garment.

    Attributes:
        name: identifier; description: one line for users.
        length: metres from the waist line down to the hem (at rest).
        flare: extra hem radius per metre of length (0 = straight tube).
        tightness: 0 (loose) .. 1 (hugs the hips and thighs); ease = (1 - tightness) * 3 cm.
        num_generated: Ng, points the free-form generator makes for it (paper: 16384 skirts,
            32768 long dresses).
        rings, cols: cloth resolution (rows from waist to hem, particles around).
    """

    name: str
    description: str
    length: float
    flare: float
    tightness: float
    num_generated: int
    rings: int
    cols: int = 36

    def to_json(self) -> dict:
        return asdict(self)


GARMENTS: dict[str, Garment] = {
    g.name: g
    for g in (
        Garment("short_flared_skirt", "short flared skirt, hem at mid-thigh", 0.30, 0.9, 0.0, 16384, 10),
        Garment("knee_skirt", "knee-length A-line skirt", 0.55, 0.35, 0.2, 16384, 16),
        # hem just above the ankles: a lower hem meets the toes, which the toe-less collider lacks
        Garment("floor_dress", "long dress to the ankles (loose skirt part; the bodice is the tight top)", 0.80, 0.22,
                0.2, 32768, 21),
        Garment("pencil_skirt", "tight pencil skirt to just above the knee", 0.48, 0.0, 1.0, 16384, 14),
    )
}


def get_garment(name: str) -> Garment:
    try:
        return GARMENTS[name]
    except KeyError:
        raise ValueError(f"garment must be one of {sorted(GARMENTS)}, got {name!r}") from None


#: parts a skirt may have to enclose (arms hang beside the hips in the A-pose and are left out)
_LOWER_PARTS = ("torso", "left_upper_leg", "right_upper_leg", "left_lower_leg", "right_lower_leg")


def waist_height(rest: np.ndarray, template: BodyTemplate) -> float:
    """Waist line height (z, metres) of a rest body: 9 cm above the root (pelvis) vertices' mean."""
    return float(rest[template.root_vertices, 2].mean() + 0.09)


@dataclass
class ClothMesh:
    """A garment's rest mesh.

    Attributes:
        verts: (R*C, 3) float32, ring-major (ring 0 = waist).  faces: (T, 3) int32, outward normals.
        rings, cols: grid size.  waist_z, hem_z: heights at rest.
    """

    verts: np.ndarray
    faces: np.ndarray
    rings: int
    cols: int
    waist_z: float
    hem_z: float

    @property
    def waist_ring(self) -> np.ndarray:
        return np.arange(self.cols)

    @property
    def hem_ring(self) -> np.ndarray:
        return np.arange((self.rings - 1) * self.cols, self.rings * self.cols)

    def ring_of(self) -> np.ndarray:
        """(R*C,) ring index of each particle."""
        return np.repeat(np.arange(self.rings), self.cols)


def build_cloth(garment: Garment, rest: np.ndarray, template: BodyTemplate, waist_margin: float = 0.006,
                margin: float = 0.012) -> ClothMesh:
    """Build the rest tube of ``garment`` around a rest body (template vertex order).

    The radius at angle theta of ring z is the running maximum (from the waist down) of the body's
    extent in that direction, plus ease, plus ``flare * (waist - z)``: a skirt never narrows
    between the legs, so it spans the gap, which is the case LBS cannot model.
    """
    R, C = garment.rings, garment.cols
    zw = waist_height(rest, template)
    zs = zw - np.linspace(0, garment.length, R)
    lower = np.isin(template.vert_parts, [PART[p] for p in _LOWER_PARTS])
    pts = rest[lower]
    band = np.abs(pts[:, 2] - zw) < 0.02
    center = pts[band, :2].mean(0)
    theta = np.linspace(0, 2 * np.pi, C, endpoint=False)
    d = pts[:, :2] - center
    ang = np.arctan2(d[:, 1], d[:, 0])
    rad = np.linalg.norm(d, axis=1)
    ease = (1 - garment.tightness) * 0.03
    radius = np.zeros((R, C))
    running = np.zeros(C)
    for r, z in enumerate(zs):
        sel = np.abs(pts[:, 2] - z) < max(0.6 * garment.length / (R - 1), 0.012)
        need = np.zeros(C)
        if sel.any():
            diff = np.angle(np.exp(1j * (ang[sel][None, :] - theta[:, None])))  # (C, n)
            within = np.abs(diff) < 1.5 * np.pi / C * 2
            need = np.where(within, rad[sel][None, :], 0).max(1)
        running = np.maximum(running, need)
        smooth = np.maximum.reduce([np.roll(running, k) for k in (-2, -1, 0, 1, 2)])
        smooth = np.convolve(np.concatenate([smooth[-3:], smooth, smooth[:3]]), np.ones(7) / 7, "valid")
        extra = waist_margin if r == 0 else margin + ease * min(1.0, r / 3) + garment.flare * (zw - z)
        radius[r] = smooth + extra
    verts = np.zeros((R, C, 3))
    verts[..., 0] = center[0] + radius * np.cos(theta)
    verts[..., 1] = center[1] + radius * np.sin(theta)
    verts[..., 2] = zs[:, None]
    idx = np.arange(R * C).reshape(R, C)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d2 = idx[1:], np.roll(idx[1:], -1, axis=1)
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d2], -1).reshape(-1, 3)])
    v = verts.reshape(-1, 3).astype(np.float32)
    # orient outward: the normal of a face should point away from the axis
    f0 = faces[0]
    n = np.cross(v[f0[1]] - v[f0[0]], v[f0[2]] - v[f0[0]])
    if n[:2] @ (v[f0[0], :2] - center) < 0:
        faces = faces[:, ::-1]
    return ClothMesh(v, np.ascontiguousarray(faces, dtype=np.int32), R, C, zw, float(zs[-1]))


def tight_top_offsets(rest: np.ndarray, template: BodyTemplate, waist_z: float, seed: int) -> np.ndarray:
    """Per-vertex outward offsets (V,) float32 metres of the tight top (0 where the body is bare).

    The top covers the torso above the waist and the upper arms: 3 mm of fabric plus wrinkles,
    a fixed smooth noise field of the canonical position (up to 4 mm).
    """
    rng = np.random.default_rng(seed)
    parts = template.vert_parts
    torso = (parts == PART["torso"]) & (rest[:, 2] > waist_z - 0.01)
    arms = np.isin(parts, [PART["left_arm"], PART["right_arm"]])
    upper_arm = arms & (np.abs(rest[:, 0]) < 0.32)
    covered = torso | upper_arm
    k = rng.normal(size=(6, 3)) * np.array([14.0, 14.0, 22.0])
    phase = rng.uniform(0, 2 * np.pi, 6)
    wr = np.sin(rest @ k.T + phase).mean(1)  # smooth in [-1, 1]
    off = 0.003 + 0.002 * (wr + 1)
    return np.where(covered, off, 0.0).astype(np.float32)
