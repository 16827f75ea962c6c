"""Posing the bundle's body from Anny rig parameters: numpy forward kinematics + linear blend skinning.

For bundles on the Anny template a client may send ``pose`` (per-bone rotations of Anny's rig plus
the root translation) instead of vertices.  This module reproduces Anny's ``local-ref`` pose
parameterisation exactly (checked against ``models.body.pose_bodies`` in
tests/test_service_posing.py) without torch:

* every bone's delta is a rotation relative to its parent, expressed in WORLD-ALIGNED axes at the
  joint; the root's delta is the global transform (rotation + translation);
* with P_c = [R_c | h_c] the rest pose of bone c (the template's ``rest_bone_poses``), U_c its
  reference orientation and A_c = U_c R_c^T (A_0 = I), the chain is
  W_0 = [U_0^T D_0 U_0 | U_0^T d_0], W_c = W_p [U_p^T D_c U_c | U_p^T (d_c + A_p (h_c - h_p))];
* skinning transforms T_c = W_c P_c^-1; vertices v' = sum_k w_vk T_{b_vk} v (the template's
  skinning weights); the per-vertex frames (``vtransf``) are the polar part of
  sum_k w_vk rot(T_{b_vk}) (:func:`drape.frames.blend_rotations`), so no estimate is needed.

The reference orientations U are part of Anny's rig, not of the template file: they come from the
template when it carries ``reference_bone_orientations``, else from ``service/assets/anny_rig.npz``
(the ``anny`` 0.6.2 default rig, matched by bone name).  The pose drives the bundle's default body
(its rest bone poses); other body shapes should send vertices.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from drape.frames import blend_rotations
from drape.normalise import rotvec_to_matrix
from drape.template import BodyTemplate

RIG_ASSET = Path(__file__).resolve().parent / "assets" / "anny_rig.npz"


class PoseError(ValueError):
    """A pose that cannot be applied (the message says what was expected)."""


@lru_cache(maxsize=4)
def _rig_asset(path: str) -> tuple[tuple[str, ...], np.ndarray] | None:
    p = Path(path)
    if not p.is_file():
        return None
    with np.load(p, allow_pickle=False) as z:
        return tuple(str(n) for n in z["bone_names"]), z["reference_bone_orientations"].astype(np.float64)


def reference_orientations(template: BodyTemplate) -> np.ndarray | None:
    """(J, 3, 3) reference bone orientations for a template's rig, or None if unknown."""
    if not template.has_skinning:
        return None
    own = getattr(template, "reference_bone_orientations", None)
    J = len(template.bone_names)
    if isinstance(own, np.ndarray) and own.shape == (J, 3, 3):
        return own.astype(np.float64)
    asset = _rig_asset(str(RIG_ASSET))
    if asset is None:
        return None
    names, U = asset
    index = {n: i for i, n in enumerate(names)}
    try:
        return U[[index[str(n)] for n in template.bone_names]]
    except KeyError:
        return None


class Rig:
    """Forward kinematics + LBS of a skinned template (numpy, float64 internally).

    Args:
        template: with skinning data (``skin_idx``, ``skin_w``, ``bone_parents``, ``rest_bone_poses``).
        reference: (J, 3, 3) reference orientations (default: :func:`reference_orientations`).
    Raises:
        PoseError: the template has no skinning data or no known reference orientations.
    """

    def __init__(self, template: BodyTemplate, reference: np.ndarray | None = None):
        if not template.has_skinning:
            raise PoseError(f"template {template.template_id!r} has no skinning data; send vertices instead of pose")
        U = reference if reference is not None else reference_orientations(template)
        if U is None:
            raise PoseError(f"no reference bone orientations are known for template {template.template_id!r}'s rig; "
                            f"send vertices instead of pose")
        self.tpl = template
        self.names = [str(n) for n in template.bone_names]
        self.index = {n: i for i, n in enumerate(self.names)}
        self.J = len(self.names)
        parents = template.bone_parents.astype(np.int64)
        if parents[0] >= 0 or (parents[1:] < 0).any():
            raise PoseError("the rig must have a single root bone at index 0")
        self.parent = np.concatenate([[0], parents[1:]])
        self.order = self._depth_order(parents)
        P = template.rest_bone_poses.astype(np.float64)
        self.R, self.h = P[:, :3, :3], P[:, :3, 3]
        self.U = np.asarray(U, np.float64)
        A = self.U @ np.swapaxes(self.R, 1, 2)
        A[0] = np.eye(3)
        self.q_off = np.einsum("jab,jb->ja", A[self.parent], self.h - self.h[self.parent])
        self.q_off[0] = 0.0

    @staticmethod
    def _depth_order(parents: np.ndarray) -> list[int]:
        children: list[list[int]] = [[] for _ in parents]
        for b in range(1, len(parents)):
            children[int(parents[b])].append(b)
        order, i = [0], 0
        while i < len(order):
            order.extend(children[order[i]])
            i += 1
        if len(order) != len(parents):
            raise PoseError("every bone must descend from the root")
        return order

    def bone_poses(self, rotations: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """(J, 4, 4) posed world bone poses W for local-ref deltas (J, 3, 3) + root translation (3,)."""
        D = np.asarray(rotations, np.float64)
        U, parent = self.U, self.parent
        M = D @ U
        W = np.zeros((self.J, 4, 4))
        W[:, 3, 3] = 1.0
        U0t = U[0].T
        W[0, :3, :3] = U0t @ M[0]
        W[0, :3, 3] = U0t @ np.asarray(translation, np.float64)
        Upt = np.swapaxes(U[parent], 1, 2)
        K_rot = Upt @ M
        K_t = np.einsum("jab,jb->ja", Upt, self.q_off)  # the bones' own translations d_c are 0 here
        for c in self.order[1:]:
            p = parent[c]
            W[c, :3, :3] = W[p, :3, :3] @ K_rot[c]
            W[c, :3, 3] = W[p, :3, :3] @ K_t[c] + W[p, :3, 3]
        return W

    def skin(self, W: np.ndarray, rest_verts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Posed vertices (V, 3) float32 and exact per-vertex frames vtransf (V, 3, 3) float32."""
        v = (self.tpl.verts if rest_verts is None else rest_verts).astype(np.float64)
        Trot = W[:, :3, :3] @ np.swapaxes(self.R, 1, 2)
        Tt = W[:, :3, 3] - np.einsum("jab,jb->ja", Trot, self.h)
        idx, w = self.tpl.skin_idx, self.tpl.skin_w.astype(np.float64)
        M = np.einsum("vk,vkab->vab", w, Trot[idx])
        t = np.einsum("vk,vka->va", w, Tt[idx])
        posed = np.einsum("vab,vb->va", M, v) + t
        return posed.astype(np.float32), blend_rotations(Trot, idx, self.tpl.skin_w)

    def parse(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """A request's ``pose`` -> (J, 3, 3) rotations, (3,) translation.  Raises PoseError.

        ``pose`` = ``{"rotations": R, "translation": [x, y, z]}`` where R is
        ``{bone name: rotation}`` (bones not named keep the identity) or a list of J rotations, and
        a rotation is a rotation vector ``[rx, ry, rz]`` (axis * angle, radians, world-aligned axes
        at the joint) or a 3x3 matrix.  ``translation`` (default 0) is the root's global position.
        """
        if not isinstance(pose, dict):
            raise PoseError("pose must be an object {\"rotations\": ..., \"translation\": [x, y, z]}")
        extra = set(pose) - {"rotations", "translation"}
        if extra:
            raise PoseError(f"pose takes 'rotations' and 'translation', got extra keys {sorted(extra)}")
        rots = np.tile(np.eye(3), (self.J, 1, 1))
        r = pose.get("rotations", {})
        if isinstance(r, dict):
            for name, val in r.items():
                if name not in self.index:
                    close = [n for n in self.names if n.split(".")[0] == str(name).split(".")[0]][:6]
                    raise PoseError(f"unknown bone {name!r}" + (f"; did you mean {', '.join(close)}?" if close else
                                    f"; GET /v1/template lists the {self.J} bone names"))
                rots[self.index[name]] = self._one(val, name)
        else:
            try:
                a = np.asarray(r, np.float64)
            except (ValueError, TypeError):
                raise PoseError("pose rotations must be numbers") from None
            if a.shape == (self.J, 3):
                rots = rotvec_to_matrix(a)
            elif a.shape == (self.J, 3, 3):
                rots = a
            else:
                raise PoseError(f"pose rotations must be ({self.J}, 3) rotation vectors, ({self.J}, 3, 3) matrices "
                                f"or {{bone: rotation}}, got {a.shape}")
            if not np.isfinite(rots).all():
                raise PoseError("pose rotations must be finite")
            self._check_rot(rots, "pose rotations")
        try:
            t = np.asarray(pose.get("translation", [0.0, 0.0, 0.0]), np.float64)
        except (ValueError, TypeError):
            raise PoseError("pose translation must be [x, y, z] metres") from None
        if t.shape != (3,) or not np.isfinite(t).all():
            raise PoseError(f"pose translation must be [x, y, z] finite metres, got shape {t.shape}")
        return rots, t

    def _one(self, val, name: str) -> np.ndarray:
        try:
            a = np.asarray(val, np.float64)
        except (ValueError, TypeError):
            raise PoseError(f"rotation of bone {name!r} must be numbers") from None
        if not np.isfinite(a).all():
            raise PoseError(f"rotation of bone {name!r} must be finite")
        if a.shape == (3,):
            return rotvec_to_matrix(a)
        if a.shape == (3, 3):
            self._check_rot(a[None], f"rotation of bone {name!r}")
            return a
        raise PoseError(f"rotation of bone {name!r} must be a rotation vector [rx, ry, rz] or a 3x3 matrix, got {a.shape}")

    @staticmethod
    def _check_rot(m: np.ndarray, what: str, tol: float = 1e-3) -> None:
        err = np.abs(np.swapaxes(m, -1, -2) @ m - np.eye(3)).max(axis=(-1, -2))
        if (err > tol).any() or (np.linalg.det(m) < 0).any():
            raise PoseError(f"{what} must be rotation matrices (orthonormal, det +1)")

    def pose(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """A request's ``pose`` -> posed vertices (V, 3) and vtransf (V, 3, 3), float32."""
        rots, t = self.parse(pose)
        return self.skin(self.bone_poses(rots, t))
