"""Cloth simulation of a loose garment on a moving Anny body with Newton's VBD solver (CPU).

Set-up (per sequence):

* the garment's rest tube (:mod:`models.garments`) is a cloth mesh; its waist ring is pinned:
  each waist particle follows the body vertex nearest to it at rest, rotated by that vertex's
  skinning frame;
* the collider is Anny's low-poly ``notoes_collapse10pc`` topology posed with the same parameters,
  inflated along its normals, added as zero-mass (kinematic) particles and triangles that are
  overwritten every substep; VBD's particle self-contact then handles cloth-body contact;
* gravity -z, 60 fps frames of ``substeps`` substeps each, positions of the kinematic parts
  interpolated linearly inside a frame;
* the floor and the seat (:mod:`models.scene`) act by projection after every substep.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from drape.template import vertex_normals

from .garments import ClothMesh
from .scene import Scene


@dataclass
class SimParams:
    substeps: int = 8
    iterations: int = 5
    fps: int = 60
    density: float = 0.15  # kg / m^2
    tri_ke: float = 2.0e3
    tri_ka: float = 2.0e3
    tri_kd: float = 1.0e-1
    edge_ke: float = 1.0e-2
    particle_radius: float = 0.005
    proxy_inflate: float = 0.011  # m, the collider's offset along its normals
    contact_margin: float = 0.01
    contact_gap: float = 0.004
    max_speed: float = 15.0  # m/s, the stability bound checked per frame


class ClothSim:
    """One garment on one moving body.

    Args:
        cloth: the garment's rest mesh (world coordinates of the body's rest pose).
        pin_vertex: (C,) int body vertex each waist particle follows; pin_offset: (C, 3) rest offsets.
        proxy_faces: (Tp, 3) int collider triangles; proxy_rest: (Vp, 3) collider at rest.
    """

    def __init__(self, cloth: ClothMesh, pin_vertex: np.ndarray, pin_offset: np.ndarray,
                 proxy_rest: np.ndarray, proxy_faces: np.ndarray, params: SimParams | None = None,
                 scene: Scene | None = None):
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING  # keep Warp's module-load lines out of the user's terminal
        import newton

        self.p = params or SimParams()
        self.scene = scene or Scene(radius=self.p.particle_radius)
        self.cloth = cloth
        self.pin_vertex, self.pin_offset = pin_vertex, pin_offset.astype(np.float64)
        self.proxy_faces = proxy_faces.astype(np.int32)
        self.n_cloth = len(cloth.verts)
        self.n_proxy = len(proxy_rest)
        b = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=(0.0, 0.0, -9.81))
        common = dict(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                      density=self.p.density, tri_ke=self.p.tri_ke, tri_ka=self.p.tri_ka, tri_kd=self.p.tri_kd,
                      edge_ke=self.p.edge_ke, particle_radius=self.p.particle_radius)
        b.add_cloth_mesh(vertices=[wp.vec3(*v) for v in cloth.verts.astype(float)],
                         indices=cloth.faces.reshape(-1).tolist(), **common)
        proxy0 = self._inflate(proxy_rest)
        b.add_cloth_mesh(vertices=[wp.vec3(*v) for v in proxy0.astype(float)],
                         indices=self.proxy_faces.reshape(-1).tolist(), **common)
        b.color(include_bending=True)
        model = b.finalize(device="cpu")
        self.kinematic = np.concatenate([cloth.waist_ring, np.arange(self.n_cloth, self.n_cloth + self.n_proxy)])
        flags = model.particle_flags.numpy()
        active = int(newton.ParticleFlags.ACTIVE)
        flags[self.kinematic] = flags[self.kinematic] & ~active
        model.particle_flags = wp.array(flags, dtype=model.particle_flags.dtype, device="cpu")
        mass = model.particle_mass.numpy()
        mass[self.kinematic] = 0.0
        model.particle_mass = wp.array(mass, dtype=model.particle_mass.dtype, device="cpu")
        inv = model.particle_inv_mass.numpy()
        inv[self.kinematic] = 0.0
        model.particle_inv_mass = wp.array(inv, dtype=model.particle_inv_mass.dtype, device="cpu")
        self.model = model
        self.solver = newton.solvers.SolverVBD(
            model, iterations=self.p.iterations, particle_enable_self_contact=True,
            particle_self_contact_margin=self.p.contact_margin, particle_self_contact_gap=self.p.contact_gap)
        self.s0, self.s1 = model.state(), model.state()
        self.control = model.control()
        self.contacts = None
        self.dt = 1.0 / (self.p.fps * self.p.substeps)
        self._prev_kin: np.ndarray | None = None
        self.seconds = 0.0
        self.frames = 0

    def _inflate(self, proxy: np.ndarray) -> np.ndarray:
        return proxy + self.p.proxy_inflate * vertex_normals(proxy.astype(np.float32), self.proxy_faces)

    def kinematic_targets(self, body_verts: np.ndarray, body_vtransf: np.ndarray, proxy_verts: np.ndarray):
        """(n_kinematic, 3) positions of the pinned waist particles and the inflated collider."""
        pins = body_verts[self.pin_vertex] + np.einsum("cij,cj->ci", body_vtransf[self.pin_vertex], self.pin_offset)
        return np.concatenate([pins, self._inflate(proxy_verts)]).astype(np.float64)

    def reset_kinematic(self, kin: np.ndarray) -> None:
        self._prev_kin = kin

    def step_frame(self, kin_next: np.ndarray, frame: int = 0) -> np.ndarray:
        """Advance one frame towards the kinematic targets ``kin_next``; return cloth positions (Nc, 3).

        ``frame`` is the index of the frame reached (it selects the scene's colliders)."""
        t0 = time.perf_counter()
        prev = self._prev_kin if self._prev_kin is not None else kin_next
        vel = (kin_next - prev) * self.p.fps
        for s in range(self.p.substeps):
            a = (s + 1) / self.p.substeps
            q = self.s0.particle_q.numpy()
            qd = self.s0.particle_qd.numpy()
            q[self.kinematic] = prev * (1 - a) + kin_next * a
            qd[self.kinematic] = vel
            self.s0.particle_q.assign(q)
            self.s0.particle_qd.assign(qd)
            if s == 0:
                self.solver.rebuild_bvh(self.s0)
            self.s0.clear_forces()
            self.solver.step(self.s0, self.s1, self.control, self.contacts, self.dt)
            self.s0, self.s1 = self.s1, self.s0
            q = self.s0.particle_q.numpy()
            qd = self.s0.particle_qd.numpy()
            cq, cqd = q[: self.n_cloth], qd[: self.n_cloth]
            self.scene.project(cq, cqd, frame)
            q[: self.n_cloth], qd[: self.n_cloth] = cq, cqd
            self.s0.particle_q.assign(q)
            self.s0.particle_qd.assign(qd)
        self._prev_kin = kin_next
        self.seconds += time.perf_counter() - t0
        self.frames += 1
        return self.s0.particle_q.numpy()[: self.n_cloth].astype(np.float32)

    def cloth_speed(self) -> float:
        """Max particle speed of the cloth, m/s."""
        return float(np.linalg.norm(self.s0.particle_qd.numpy()[: self.n_cloth], axis=1).max())
