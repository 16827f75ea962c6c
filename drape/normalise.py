"""Root-translation and yaw normalisation shared by training and serving (numpy only).

The model sees every body in one frame: root at the origin, facing the template's front.  The
root is the mean of the template's root vertices; the yaw (rotation about the up axis) is the
angle that turns the template's left direction onto the body's right-hip -> left-hip vector
projected on the ground plane.  Both are functions of the posed vertices alone, so moving or
turning the input moves or turns the output by exactly the same transform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .template import BodyTemplate


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle, radians) -> (..., 3, 3) float64 rotations (Rodrigues).

    The one Rodrigues formula of the code base (the service's pose input uses it too).
    """
    rv = np.asarray(rv, np.float64)
    theta = np.linalg.norm(rv, axis=-1, keepdims=True)
    k = np.where(theta > 1e-12, rv / np.maximum(theta, 1e-300), 0.0)
    x, y, z = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rv.shape[:-1] + (3, 3))
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) float64 rotation by ``angle`` radians about ``axis`` (normalised here)."""
    a = np.asarray(axis, np.float64)
    return rotvec_to_matrix(a / np.linalg.norm(a) * float(angle))


def add_rows(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``x += v`` for (..., 3) ``x`` and a (3,) vector, in place (returns ``x``).

    numpy's broadcast over a last axis of 3 runs its inner loop 3 elements at a time; three strided
    column adds ran a (48000, 3) float32 array in 0.064 ms against 0.35 ms (and 0.17 ms for adding
    ``v`` tiled to a flat copy, the form before), so a C-contiguous ``x`` gets those; anything else
    the plain broadcast."""
    if x.flags.c_contiguous and x.ndim >= 1 and x.shape[-1] == 3 and x.size:
        rows = x.reshape(-1, 3)  # a view: x is contiguous
        v = np.asarray(v, x.dtype)
        for j in range(3):
            rows[:, j] += v[j]
    else:
        x += v
    return x


@dataclass(frozen=True)
class Frame:
    """A rigid normalising transform: world = rotation @ local + root.

    Attributes:
        root: (3,) float64 world position of the body root.
        rotation: (3, 3) float64 yaw rotation about the template's up axis (identity if not undone).
    """

    root: np.ndarray
    rotation: np.ndarray

    def to_local(self, x: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) float32 normalised points, in float32 arithmetic (the
        root subtracted first, so a body far from the origin loses nothing its float32 vertices
        had): within 1e-6 m of :meth:`to_local_reference`'s float64 (tested) in a quarter of its
        time (0.18 against 0.73 ms for 13,718 vertices)."""
        hi = self.root.astype(np.float32)
        lo = (self.root - hi).astype(np.float32)  # the root's float64 remainder: exact far away too
        y = add_rows(add_rows(np.array(x, np.float32), -hi), -lo)
        return np.matmul(y, self.rotation.astype(np.float32))

    def to_local_reference(self, x: np.ndarray) -> np.ndarray:
        """:meth:`to_local` in float64, as training normalised before (the tests' reference)."""
        y = np.array(x, np.float64) - self.root
        return (y @ self.rotation).astype(np.float32)

    def to_world_reference(self, x: np.ndarray) -> np.ndarray:
        """:meth:`to_world` in float64 (the tests' reference)."""
        return (np.asarray(x, np.float64) @ self.rotation.T + self.root).astype(np.float32)

    def to_world(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(..., 3) normalised points -> (..., 3) float32 world points (float32 arithmetic: the answer's
        ~48k points are float32 anyway; ~1e-7 relative, a quarter of the float64 version's time).
        ``out``: a float32 array of ``x``'s shape to write them into (the service's answer buffer)."""
        x = np.matmul(np.asarray(x, np.float32), self.rotation.T.astype(np.float32), out=out)
        add_rows(x, self.root.astype(np.float32))
        return x

    def dirs_to_local(self, n: np.ndarray) -> np.ndarray:
        """(..., 3) world directions (normals) -> normalised frame."""
        return (n.astype(np.float64) @ self.rotation).astype(np.float32)

    def dirs_to_world(self, n: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(..., 3) normalised directions -> world (float32, as :meth:`to_world`; ``out`` as there)."""
        return np.matmul(np.asarray(n, np.float32), self.rotation.T.astype(np.float32), out=out)

    def frames_to_local(self, vtransf: np.ndarray) -> np.ndarray:
        """(V, 3, 3) world local->global rotations -> rotations in the normalised frame."""
        return np.einsum("ji,vjk->vik", self.rotation, vtransf.astype(np.float64)).astype(np.float32)


def body_velocity(posed_local: np.ndarray, previous: np.ndarray, frame: Frame, dt: float) -> np.ndarray:
    """The body's vertex velocity in this frame's normalised frame, m/s.

    Args:
        posed_local: (V, 3) this frame's vertices, normalised by ``frame`` (:meth:`Frame.to_local`).
        previous: (V, 3) the previous frame's vertices, world.
        frame: this frame's :class:`Frame`; dt: seconds between the two frames (> 0).
    Returns:
        (V, 3) float32 ``(posed_local - frame.to_local(previous)) / dt``: the world velocity turned
        into the body's facing, the root's motion included.
    """
    return ((np.asarray(posed_local, np.float32) - frame.to_local(previous)) / np.float32(dt)).astype(np.float32)


def body_frame(posed: np.ndarray, template: BodyTemplate, undo_yaw: bool = True) -> Frame:
    """The normalising frame of a posed body.

    Args:
        posed: (V, 3) float posed vertices in the template's vertex order.
        template: provides root / hip vertex sets and the up and front axes.
        undo_yaw: if False only the translation is removed.
    Returns:
        the :class:`Frame` (world = R @ local + root).
    """
    p = np.asarray(posed)
    if not undo_yaw:
        return Frame(p[template.root_vertices].mean(0, dtype=np.float64), np.eye(3))
    # one gather of the three vertex sets, and 3-vector arithmetic in Python floats: numpy's per-call
    # cost made this 0.17-0.31 ms a frame for ~20 additions, 0.07 ms so (body_frame_reference: the
    # same to 1e-12, tested)
    nr, nl = len(template.root_vertices), len(template.left_hip_vertices)
    rows = np.concatenate([template.root_vertices, template.left_hip_vertices, template.right_hip_vertices])
    g = p[rows].astype(np.float64)
    root = g[:nr].mean(0)
    hx, hy, hz = (g[nr:nr + nl].mean(0) - g[nr + nl:].mean(0)).tolist()
    ux, uy, uz = (float(c) for c in template.up)
    fx, fy, fz = (float(c) for c in template.front)
    lx, ly, lz = uy * fz - uz * fy, uz * fx - ux * fz, ux * fy - uy * fx  # left = up x front
    d = hx * ux + hy * uy + hz * uz
    hx, hy, hz = hx - ux * d, hy - uy * d, hz - uz * d  # the hip line in the ground plane
    if math.sqrt(hx * hx + hy * hy + hz * hz) < 1e-6:  # degenerate (hips stacked vertically): keep the yaw
        return Frame(root, np.eye(3))
    cx, cy, cz = ly * hz - lz * hy, lz * hx - lx * hz, lx * hy - ly * hx  # left x hip
    angle = math.atan2(cx * ux + cy * uy + cz * uz, lx * hx + ly * hy + lz * hz)
    return Frame(root, _axis_rotation(ux, uy, uz, angle))


def _axis_rotation(ux: float, uy: float, uz: float, angle: float) -> np.ndarray:
    """(3, 3) float64 rotation by ``angle`` about the axis (ux, uy, uz) (normalised here): Rodrigues,
    as :func:`axis_angle_matrix`, in Python floats."""
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    x, y, z = ux / n, uy / n, uz / n
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    return np.array([[c + t * x * x, t * x * y - s * z, t * x * z + s * y],
                     [t * x * y + s * z, c + t * y * y, t * y * z - s * x],
                     [t * x * z - s * y, t * y * z + s * x, c + t * z * z]])


def body_frame_reference(posed: np.ndarray, template: BodyTemplate, undo_yaw: bool = True) -> Frame:
    """:func:`body_frame` in numpy vector arithmetic, as it was written first (the tests' reference)."""
    p = np.asarray(posed)
    root = p[template.root_vertices].mean(0, dtype=np.float64)
    if not undo_yaw:
        return Frame(root, np.eye(3))
    up = template.up.astype(np.float64)
    left = np.cross(up, template.front.astype(np.float64))
    hip = (p[template.left_hip_vertices].mean(0, dtype=np.float64)
           - p[template.right_hip_vertices].mean(0, dtype=np.float64))
    hip = hip - up * (hip @ up)
    if np.linalg.norm(hip) < 1e-6:  # degenerate (hips stacked vertically): keep the yaw
        return Frame(root, np.eye(3))
    angle = np.arctan2(np.cross(left, hip) @ up, left @ hip)
    return Frame(root, axis_angle_matrix(up, angle))
