"""The simulated scene around the body: a floor under the feet and, while seated, a seat.

World frame (Anny's): metres, +z up.  The floor is the plane z = 0; every frame of a sequence is
lifted so that the body's lowest vertex stands on it (:func:`ground_offsets`), so a squatting or
kneeling body rests on the floor and never sinks into it.  A seat is an oriented box (yaw about
+z) placed under the pelvis at the sitting height of the deepest seated frame; it exists only in
the frames where ``seat_active`` is set (the pelvis is low), so it never meets a walking body.

Cloth collides with both by projection after every solver substep (:meth:`Scene.project`): a
particle below the floor or inside the seat is moved to the nearest free surface (never through
the bottom of the box), its velocity into the surface removed and its sliding damped by friction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLOOR_Z = 0.0


def ground_offsets(verts: np.ndarray, lift: np.ndarray | None = None) -> np.ndarray:
    """(T,) vertical shifts that put each frame's lowest vertex on the floor (plus ``lift`` (T,) >= 0).

    Args:
        verts: (T, V, 3) posed body vertices.
    """
    off = FLOOR_Z - verts[..., 2].min(axis=1)
    return off + (np.maximum(lift, 0.0) if lift is not None else 0.0)


@dataclass
class Seat:
    """A box seat: centre (3,), half extents (3,) along its own axes, yaw (deg) about +z."""

    center: np.ndarray
    half: np.ndarray
    yaw: float

    def to_array(self) -> np.ndarray:
        """(7,) float32: centre, half extents, yaw."""
        return np.concatenate([self.center, self.half, [self.yaw]]).astype(np.float32)

    @classmethod
    def from_array(cls, a: np.ndarray) -> "Seat":
        a = np.asarray(a, np.float64)
        if a.shape != (7,):
            raise ValueError(f"seat must be (7,) (centre, half extents, yaw), got {a.shape}")
        return cls(a[:3], a[3:6], float(a[6]))

    def _axes(self) -> np.ndarray:
        c, s = np.cos(np.radians(self.yaw)), np.sin(np.radians(self.yaw))
        return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # rows: box x, y, z in world

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center) @ self._axes().T

    def to_world_dirs(self, d: np.ndarray) -> np.ndarray:
        return d @ self._axes()

    def inside(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points inside the box shrunk by ``margin``."""
        q = np.abs(self.to_local(p))
        return (q < self.half - margin).all(axis=1)

    def top_z(self) -> float:
        return float(self.center[2] + self.half[2])


def seat_under(verts: np.ndarray, template, yaw_deg: float, gap: float = 0.02, depth: float = 0.42,
               width: float = 0.5) -> Seat:
    """The seat for a seated body: its top ``gap`` below the lowest point of the hips and thighs.

    Args:
        verts: (V, 3) the body at its deepest seated frame; yaw_deg: the body's yaw (deg).
    """
    from drape.template import PART

    upper = np.isin(template.vert_parts, [PART["torso"], PART["left_upper_leg"], PART["right_upper_leg"]])
    pts = verts[upper]
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    fwd = np.array([s, -c, 0.0])  # the body faces -y at yaw 0
    hips = verts[template.root_vertices].mean(0)
    back = float(((pts - hips) @ fwd).min())  # behind the buttocks
    top = float(pts[:, 2].min() - gap)
    centre_fwd = back - 0.03 + depth / 2
    centre = hips + fwd * centre_fwd
    centre[2] = (FLOOR_Z + top) / 2
    return Seat(centre, np.array([width / 2, depth / 2, (top - FLOOR_Z) / 2]), yaw_deg)


@dataclass
class Scene:
    """Floor (always) and an optional seat for the frames of a sequence."""

    seat: Seat | None = None
    seat_active: np.ndarray | None = None  # (T,) bool per frame
    radius: float = 0.005  # cloth particle radius: surfaces keep particles this far away
    friction: float = 0.5

    def project(self, q: np.ndarray, qd: np.ndarray, frame: int) -> None:
        """Move cloth particles (N,3) out of the floor and the active seat, in place, with velocities."""
        low = q[:, 2] < FLOOR_Z + self.radius
        if low.any():
            q[low, 2] = FLOOR_Z + self.radius
            qd[low, 2] = np.maximum(qd[low, 2], 0.0)
            qd[low, :2] *= 1.0 - self.friction
        if self.seat is None or self.seat_active is None or not self.seat_active[frame]:
            return
        seat = self.seat
        ins = seat.inside(q, margin=-self.radius)
        if not ins.any():
            return
        loc = seat.to_local(q[ins])
        half = seat.half + self.radius
        # distance to each free face (+-x, +-y, top); the bottom lies on the floor
        dist = np.stack([half[0] - loc[:, 0], half[0] + loc[:, 0], half[1] - loc[:, 1], half[1] + loc[:, 1],
                         half[2] - loc[:, 2]], 1)
        face = dist.argmin(1)
        axis = np.array([0, 0, 1, 1, 2])[face]
        sign = np.array([1.0, -1.0, 1.0, -1.0, 1.0])[face]
        rows = np.arange(len(loc))
        loc[rows, axis] = sign * half[axis]
        normal = np.zeros_like(loc)
        normal[rows, axis] = sign
        nw = seat.to_world_dirs(normal)
        q[ins] = seat.to_world_dirs(loc) + seat.center
        v = qd[ins]
        vn = np.einsum("ij,ij->i", v, nw)
        v -= np.minimum(vn, 0.0)[:, None] * nw
        tang = v - np.einsum("ij,ij->i", v, nw)[:, None] * nw
        qd[ins] = v - self.friction * tang

    def floor_penetration(self, points: np.ndarray, tol: float = 0.001) -> float:
        """Share of points more than ``tol`` below the floor."""
        return float((points[:, 2] < FLOOR_Z - tol).mean()) if len(points) else 0.0

    def seat_penetration(self, points: np.ndarray, frame: int, tol: float = 0.001) -> float:
        """Share of points more than ``tol`` inside the active seat (0 when there is none)."""
        if self.seat is None or self.seat_active is None or not self.seat_active[frame] or not len(points):
            return 0.0
        return float(self.seat.inside(points, margin=tol).mean())
