"""``drape adapt``: register a body template of another topology onto the Anny template.

Steps (docs/ADAPTERS.md):

1. read the source's rest mesh (.obj / .ply / .npz with vertices+faces, or a SMPL / SMPL-X model
   ``.npz`` the user owns: ``v_template`` + ``f`` [+ ``shapedirs`` x ``--betas``], read without pickle);
   put it into Anny's axes and metres (``--up``, ``--units``);
2. fit Anny's phenotype (gender, age, muscle, weight, height, proportions), pose (root
   translation, every bone's rotation; arm abduction multi-started so a T-pose source is found) and
   a global scale to it by gradient descent on a two-sided surface distance through the
   differentiable Anny model, then polish by ICP rounds of L-BFGS on fixed exact correspondences;
   Anny's own ``AnnyInverter`` needs targets in Anny's vertex order, so it cannot serve here;
3. refine non-rigidly: Laplacian-regularised steps move the fitted Anny vertices along the
   source's normals onto its surface (the displacement field stays smooth, so vertices do not slide);
4. project both ways (closest point on triangles): each Anny vertex -> a source triangle
   (barycentric coordinates + normal offset), each source vertex -> an Anny triangle; store the
   axes, units, the fitted scale and the fitted Anny rest body (:class:`drape.adapter.Adapter`);
5. the skinning correction (default on, ``--no-skin`` leaves it out): the arrays with which the
   service re-poses the crease between the legs by Anny's own skinning, fitted per frame to the
   mapped body (:func:`skin_correction`, :func:`drape.adapter.skin_fit`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from drape.adapter import UNITS, UP_ROTATIONS, Adapter, faces_sha256, write_index_entry
from drape.template import BodyTemplate
from models import DEFAULT_TEMPLATE

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")


# ------------------------------------------------------------------------------------ reading
def read_smpl_npz(path: str | Path, betas=None) -> tuple[np.ndarray, np.ndarray]:
    """A SMPL / SMPL-X / SMPL-H model ``.npz`` (the file you download yourself) -> rest (V, 3), faces (F, 3).

    Reads ``v_template`` and ``f`` (and ``shapedirs`` when ``betas`` are given) with
    ``allow_pickle=False``: the official files keep a few object arrays, which are never touched.
    """
    with np.load(path, allow_pickle=False) as z:
        if "v_template" not in z.files or "f" not in z.files:
            raise ValueError(f"{path}: a SMPL-family model .npz needs 'v_template' and 'f'; it has "
                             f"{', '.join(sorted(z.files)[:12])}")
        v = z["v_template"].astype(np.float64)
        f = z["f"].astype(np.int64)
        if betas is not None and len(betas):
            b = np.asarray(betas, np.float64)
            sd = z["shapedirs"].astype(np.float64)  # (V, 3, n_betas [+ expression])
            if len(b) > sd.shape[2]:
                raise ValueError(f"{path}: {len(b)} betas given, the model has {sd.shape[2]} shape directions")
            v = v + sd[:, :, : len(b)] @ b
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{path}: v_template must be (V, 3) and f (F, 3), got {v.shape} and {f.shape}")
    return v.astype(np.float32), f.astype(np.int32)


def read_mesh(path: str | Path, betas=None) -> tuple[np.ndarray, np.ndarray]:
    """A rest mesh -> vertices (V, 3) float32, triangles (F, 3) int32 (quads are split)."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
        if {"v_template", "f"} <= keys:
            return read_smpl_npz(path, betas)
        for vk, fk in (("vertices", "faces"), ("verts", "faces"), ("v", "f")):
            if {vk, fk} <= keys:
                with np.load(path, allow_pickle=False) as z:
                    return z[vk].astype(np.float32), z[fk].astype(np.int32)
        raise ValueError(f"{path}: .npz needs vertices+faces (or verts/faces, v/f) or a SMPL model's v_template+f")
    if path.suffix in (".obj", ".ply", ".off", ".stl", ".glb"):
        import trimesh

        m = trimesh.load(path, process=False, force="mesh")
        return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)
    raise ValueError(f"{path}: rest mesh must be .obj, .ply, .off, .stl, .glb or .npz")


# ------------------------------------------------------------------------------------ geometry
def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to p, all (N, 3) -> (points, barycentric (N, 3)); Ericson 5.1.5."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    n = len(p)
    bary = np.zeros((n, 3))
    done = np.zeros(n, bool)

    def put(mask, w):
        m = mask & ~done
        bary[m] = w[m] if w.ndim == 2 else w
        done[m] = True

    eps = 1e-30
    put((d1 <= 0) & (d2 <= 0), np.array([1.0, 0, 0]))
    put((d3 >= 0) & (d4 <= d3), np.array([0, 1.0, 0]))
    put((d6 >= 0) & (d5 <= d6), np.array([0, 0, 1.0]))
    v = d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, eps)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - v, v, 0 * v], 1))
    w = d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, eps)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - w, 0 * w, w], 1))
    den = (d4 - d3) + (d5 - d6)
    w = (d4 - d3) / np.where(np.abs(den) > eps, den, eps)
    put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), np.stack([0 * w, 1 - w, w], 1))
    s = va + vb + vc
    s = np.where(np.abs(s) > eps, s, eps)
    put(np.ones(n, bool), np.stack([va / s, vb / s, vc / s], 1))
    pts = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return pts, bary


class SurfaceQuery:
    """Closest points on a triangle mesh: candidate faces by their centroids (k nearest), then exact
    point-triangle distances."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, k: int = 16):
        self.v, self.f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
        tri = self.v[self.f]
        self.tree = cKDTree(tri.mean(1))
        self.k = min(k, len(self.f))
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def closest(self, p: np.ndarray):
        """-> (face (N,), barycentric (N, 3), closest point (N, 3), distance (N,))."""
        p = np.asarray(p, np.float64)
        _, cand = self.tree.query(p, k=self.k)
        cand = cand.reshape(len(p), -1)
        best_d = np.full(len(p), np.inf)
        best_f = np.zeros(len(p), np.int64)
        best_b = np.zeros((len(p), 3))
        best_x = np.zeros((len(p), 3))
        for j in range(cand.shape[1]):
            fi = cand[:, j]
            t = self.v[self.f[fi]]
            x, b = _closest_on_triangles(p, t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(p - x, axis=1)
            m = d < best_d
            best_d[m], best_f[m], best_b[m], best_x[m] = d[m], fi[m], b[m], x[m]
        return best_f, best_b, best_x, best_d

    def project(self, p: np.ndarray):
        """-> (face, barycentric, signed offset along the face's unit normal) so that p = embed(...)."""
        f, b, x, _ = self.closest(p)
        off = ((np.asarray(p, np.float64) - x) * self.face_normals[f]).sum(1)
        return f.astype(np.int32), b.astype(np.float32), off.astype(np.float32)


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v, dtype=np.float64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def surface_samples(v: np.ndarray, f: np.ndarray, count: int, seed: int = 0):
    """Area-uniform points and their face normals on a mesh."""
    rng = np.random.default_rng(seed)
    t = v[f].astype(np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    area = np.linalg.norm(n, axis=1)
    fi = rng.choice(len(f), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    pts = np.einsum("nk,nkd->nd", bary, t[fi])
    return pts, n[fi] / np.maximum(area[fi, None], 1e-12)


def uniform_laplacian(num: int, faces: np.ndarray) -> sparse.csr_matrix:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    A = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num, num)).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    deg[deg == 0] = 1.0
    return (sparse.eye(num) - sparse.diags(1.0 / deg) @ A).tocsr()


# ------------------------------------------------------------------------------------ fitting
#: bones the fit may turn (the rest stay at Anny's rest pose: fingers, toes, face)
FIT_BONES = ("root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "neck02", "neck03", "head",
             "clavicle.L", "clavicle.R", "shoulder01.L", "shoulder01.R", "upperarm01.L", "upperarm01.R",
             "lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R", "pelvis.L", "pelvis.R", "upperleg01.L",
             "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R")


def fit_anny(src_v: np.ndarray, src_f: np.ndarray, steps: int = 150, samples: int = 20000, seed: int = 0,
             polish: int = 4, fit_scale: bool = True, log=print) -> dict:
    """Fit Anny's phenotype + pose (+ a global scale and translation) to a rest mesh already in Anny
    axes and metres: ``source ~ scale * Anny(phenotype, pose) + translation``.

    1. multi-start (arm abduction), scale from the surface areas, translation by ICP;
    2. ``steps`` Adam steps on a two-sided point-to-plane distance (plus a hundredth of
       point-to-point), correspondences re-found every step, so neither side pulls Anny's vertices
       along the surface towards where the other mesh is denser;
    3. ``polish`` rounds of ICP: exact closest points on the source's triangles (and the source's
       samples -> Anny's nearest vertex) held fixed while L-BFGS minimises the same distance with a
       tightening inlier radius (2 cm -> 5 mm), which settles where Adam's noisy steps wander.

    The scale is what no phenotype gives: a source scaled by 1.08 is no Anny body, and without it the
    fit bends the phenotype and the vertices land shifted along the surface.

    Returns:
        {"verts": (Va, 3) fitted posed Anny (scaled, translated), "rest": (Va, 3) fitted phenotype at
         Anny's rest pose times the scale, "scale": float, "phenotype": {label: value},
         "rms_mm": two-sided RMS surface distance (inliers)}.
    """
    import roma
    import torch

    from models.body import load_anny

    m = load_anny()
    J = m.bone_count
    labels = list(m.bone_labels)
    faces = m.faces.numpy().astype(np.int64)
    faces_t = m.faces.long()
    pts, nrm = surface_samples(src_v, src_f, samples, seed)
    tree = cKDTree(pts)
    src_q = SurfaceQuery(src_v, src_f)
    pts_t, nrm_t = torch.as_tensor(pts, dtype=torch.float32), torch.as_tensor(nrm, dtype=torch.float32)
    free = torch.as_tensor([labels.index(b) for b in FIT_BONES if b in labels])
    arm = [int((free == labels.index(b)).nonzero()[0, 0]) for b in ("upperarm01.L", "upperarm01.R")]

    # the pose parameters that give Anny's rest pose (an A-pose; the identity pose is not the rest)
    with torch.no_grad():
        rb = m(pose_parameters=torch.eye(4).repeat(1, J, 1, 1))["rest_bone_poses"]
        P_rest = m.get_pose_parameterization({"rest_bone_poses": rb, "bone_poses": rb}, "local-ref").float()

    def forward(ph, rv, tr, ls):
        P = P_rest.clone()
        P[0, free, :3, :3] = roma.rotvec_to_rotmat(rv) @ P_rest[0, free, :3, :3]
        out = m(pose_parameters=P, phenotype_kwargs={k: torch.sigmoid(ph[i])[None] for i, k in enumerate(PHENOTYPES)})
        return torch.exp(ls) * out["vertices"][0] + tr, out

    def normals(v):
        t = v[faces_t]
        fn = torch.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0], dim=1)
        n = torch.zeros_like(v).index_add_(0, faces_t.reshape(-1), fn.repeat_interleave(3, 0))
        return n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def pairs(vn, exact: bool, radius: float):
        """Correspondences: Anny vertex -> source (point, normal), source sample -> Anny vertex."""
        if exact:
            f1, _, q1, d1 = src_q.closest(vn)
            q1, n1 = torch.as_tensor(q1, dtype=torch.float32), torch.as_tensor(src_q.face_normals[f1], dtype=torch.float32)
        else:
            d1, i1 = tree.query(vn)
            q1, n1 = pts_t[i1], nrm_t[i1]
        d2, i2 = cKDTree(vn).query(pts)
        return q1, n1, torch.as_tensor(d1 < radius), torch.as_tensor(i2), torch.as_tensor(d2 < radius)

    def distance(v, c, n2=None):
        q1, n1, inl1, i2, inl2 = c
        pl1 = ((v - q1) * n1).sum(1) ** 2 + 0.01 * ((v - q1) ** 2).sum(1)
        n2 = normals(v)[i2].detach() if n2 is None else n2
        pl2 = ((v[i2] - pts_t) * n2).sum(1) ** 2 + 0.01 * ((v[i2] - pts_t) ** 2).sum(1)
        return pl1[inl1].mean() + pl2[inl2].mean()

    def prior(ph, rv, ls):
        return 1e-5 * (rv[1:] ** 2).sum() + 1e-5 * (ph ** 2).sum() + 1e-4 * ls ** 2

    h_src = float(np.ptp(np.asarray(src_v)[:, 2]))

    def init(abduct_deg):
        ph = torch.zeros(len(PHENOTYPES))
        rv = torch.zeros(len(free), 3)
        a = np.radians(abduct_deg)
        rv[arm[0], 1], rv[arm[1], 1] = -a, a
        tr, ls = torch.zeros(3), torch.zeros(())
        with torch.no_grad():
            v, _ = forward(ph, rv, tr, ls)
            if fit_scale:  # the ratio of heights (Anny's eyes and mouth would bias an area ratio)
                ls = torch.tensor(float(np.log(h_src / np.ptp(v.numpy()[:, 2]))))
                v, _ = forward(ph, rv, tr, ls)
            tr = torch.as_tensor(rigid_translation(v.numpy(), tree, pts, surface_mean(src_v, src_f)
                                                   - surface_mean(v.numpy(), faces)), dtype=torch.float32)
            v = v + tr
            _, i2 = cKDTree(v.numpy()).query(pts)
            d1, _ = tree.query(v.numpy())
            score = float(np.mean(np.minimum(d1, 0.1) ** 2) + np.mean(((v.numpy()[i2] - pts) ** 2).sum(1)))
        return [ph, rv, tr, ls], score

    t0 = time.perf_counter()
    # arm abduction from Anny's A-pose: a T-pose source (SMPL-X) is about 45 degrees up
    starts = {a: init(a) for a in (-20.0, 0.0, 20.0, 40.0, 60.0)}
    best = min(starts, key=lambda a: starts[a][1])
    params = starts[best][0]
    log(f"fit: arm start {best:+.0f} deg (scores " + ", ".join(f"{a:+.0f}: {s[1] * 1e4:.2f}" for a, s in starts.items())
        + f"), scale {float(torch.exp(params[3])):.4f}, translation {np.round(params[2].numpy() * 1e3, 1).tolist()} mm")
    for p in params:
        p.requires_grad_(True)
    ph, rv, tr, ls = params
    groups = [{"params": [ph], "lr": 0.01}, {"params": [rv], "lr": 0.003}, {"params": [tr], "lr": 0.0005}]
    if fit_scale:
        groups.append({"params": [ls], "lr": 0.001})
    opt = torch.optim.Adam(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    for _ in range(steps):
        v, _ = forward(ph, rv, tr, ls)
        loss = distance(v, pairs(v.detach().numpy(), False, 0.03)) + prior(ph, rv, ls)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    free_params = [ph, rv, tr] + ([ls] if fit_scale else [])
    for k in range(polish):
        radius = max(0.005, 0.02 / 2 ** k)
        with torch.no_grad():
            v, _ = forward(ph, rv, tr, ls)
            c = pairs(v.numpy(), True, radius)
            n2 = normals(v)[c[3]]
        lb = torch.optim.LBFGS(free_params, lr=1.0, max_iter=12, history_size=10, line_search_fn="strong_wolfe")

        def closure():
            lb.zero_grad()
            vv, _ = forward(ph, rv, tr, ls)
            loss = distance(vv, c, n2) + prior(ph, rv, ls)
            loss.backward()
            return loss

        lb.step(closure)
    with torch.no_grad():
        v, out = forward(ph, rv, tr, ls)
        s = float(torch.exp(ls))
        verts = v.numpy().astype(np.float64)
        rest = (s * out["rest_vertices"][0].numpy()).astype(np.float32)
        phen = {k: round(float(torch.sigmoid(ph[i])), 4) for i, k in enumerate(PHENOTYPES)}
    _, _, _, d1 = src_q.closest(verts)
    d2, _ = cKDTree(verts).query(pts)
    rms = float(np.sqrt(0.5 * (np.mean(d1[d1 < 0.03] ** 2) + np.mean(d2[d2 < 0.03] ** 2))) * 1e3)
    log(f"fit: {steps} steps + {polish} polish rounds in {time.perf_counter() - t0:.1f} s, scale {s:.4f}, "
        f"two-sided RMS {rms:.2f} mm (inliers)")
    return {"verts": verts, "rest": rest, "faces": faces, "rms_mm": rms, "phenotype": phen, "scale": s,
            "translation": tr.detach().numpy().astype(np.float64)}


def rigid_translation(v: np.ndarray, tree: cKDTree, pts: np.ndarray, t0: np.ndarray, iters: int = 15) -> np.ndarray:
    """Translation-only ICP of vertices onto points (inliers within 3 cm, both directions)."""
    t = np.asarray(t0, np.float64)
    vt_tree = None
    for _ in range(iters):
        x = v + t
        d1, i1 = tree.query(x)
        vt_tree = cKDTree(x)
        d2, i2 = vt_tree.query(pts)
        r = np.concatenate([(pts[i1] - x)[d1 < 0.03], (pts - x[i2])[d2 < 0.03]])
        if not len(r):
            break
        t = t + r.mean(0)
    return t


def surface_mean(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted centroid of a mesh surface (independent of how densely it is meshed)."""
    t = v[f]
    a = np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    return (t.mean(1) * a[:, None]).sum(0) / a.sum()


def refine_nonrigid(verts: np.ndarray, faces: np.ndarray, target: SurfaceQuery, iters: int = 3,
                    lambdas=(300.0, 100.0, 100.0), max_dist: float = 0.01) -> tuple[np.ndarray, dict]:
    """Move ``verts`` onto the target surface: per step, closest points (kept when nearer than
    ``max_dist`` and facing the same way), each taken to the foot of the vertex on that point's
    tangent plane (so the pull is along the normal and no vertex is dragged along the surface
    towards the nearest triangle edge), and a solve of (W + lam L^T L) d = W (c - v)."""
    V = len(verts)
    L = uniform_laplacian(V, faces)
    LtL = (L.T @ L).tocsc()
    x = np.asarray(verts, np.float64).copy()
    x0 = x.copy()
    kept = 0
    for k in range(iters):
        lam = lambdas[min(k, len(lambdas) - 1)]
        f, _, c, d = target.closest(x)
        nv = vertex_normals(x, faces)
        nf = target.face_normals[f]
        ok = (d < max_dist) & ((nv * nf).sum(1) > 0.3)
        foot = x + nf * ((c - x) * nf).sum(1, keepdims=True)
        w = ok.astype(np.float64) + 1e-4
        A = (sparse.diags(w) + lam * LtL).tocsc()
        solve = splu(A)
        # displacement relative to the fitted body, so the field stays smooth around it
        rhs = w[:, None] * (np.where(ok[:, None], foot, x) - x0)
        x = x0 + np.stack([solve.solve(rhs[:, j]) for j in range(3)], 1)
        kept = int(ok.sum())
    _, _, _, d = target.closest(x)
    return x, {"kept": kept, "mean_mm": float(d.mean() * 1e3), "p99_mm": float(np.percentile(d, 99) * 1e3)}


# ------------------------------------------------------------------------------------ skinning correction
def _rings(adj: sparse.csr_matrix, seed: np.ndarray, k: int) -> list[np.ndarray]:
    """Vertices 1..k edges away from ``seed`` (list of k arrays, nearest first)."""
    m = np.zeros(adj.shape[0], bool)
    m[seed] = True
    out = []
    for _ in range(k):
        nxt = (adj @ m.astype(np.float64)) > 0
        out.append(np.flatnonzero(nxt & ~m))
        m |= nxt
    return out


def skin_correction(canonical: np.ndarray, tpl: BodyTemplate, body_scale: float = 1.0, samples: int = 300,
                    support_rings: int = 8, taper_rings: int = 2, components: int = 8, iters: int = 8,
                    support_points: int = 192, ridge: float = 1e-6, seed: int = 101) -> dict:
    """The arrays of the per-frame skinning correction (:func:`drape.adapter.skin_fit`), from Anny alone.

    Corrected: the crease between the legs, where Anny's skinning blends the pelvis (spine05,
    pelvis.L/R) with a thigh (upperleg01/02), both at >= 0.1, within 3 cm of the midline -- where a
    surface correspondence slides under strong hip angles because another topology's weights move that
    skin differently -- plus ``taper_rings`` rings around it blended down to the surface map.  Read:
    ``support_rings`` rings around it, thinned to ``support_points`` by farthest point sampling at rest
    (the per-frame cost scales with it: on 32 SOMA bodies 760 -> 192 support vertices kept the worst
    recovery error at 11-12 mm and cut the fit from ~4.6 to ~1.5 ms).  The rest shape there is a PCA
    (``components``) of ``samples`` random adult phenotypes' rest bodies (x ``body_scale``, minus
    ``canonical``)."""
    from models.body import identity_pose, load_anny, pose_bodies, sample_phenotypes

    canon = np.asarray(canonical, np.float64)
    V = len(canon)
    names = [str(n) for n in tpl.bone_names]
    W = np.zeros((V, len(names)))
    np.add.at(W, (np.arange(V)[:, None], tpl.skin_idx), tpl.skin_w)
    W /= W.sum(1, keepdims=True)
    col = lambda *bs: W[:, [names.index(b) for b in bs]].sum(1)  # noqa: E731
    thigh = col("upperleg01.L", "upperleg01.R", "upperleg02.L", "upperleg02.R")
    pelvis = col("spine05", "pelvis.L", "pelvis.R")
    x_mid = canon[:, 0] - np.median(canon[:, 0])
    core = np.flatnonzero((thigh >= 0.1) & (pelvis >= 0.1) & (np.abs(x_mid) < 0.03 * body_scale))
    L = uniform_laplacian(V, np.asarray(tpl.faces, np.int64))
    adj = (abs(L) > 0).astype(np.float64).tocsr()
    rings = _rings(adj, core, support_rings)
    out = np.concatenate([core, *rings[:taper_rings]])
    alpha = np.concatenate([np.ones(len(core))] + [np.full(len(r), 1 - (k + 1) / (taper_rings + 1))
                                                   for k, r in enumerate(rings[:taper_rings])])
    bones = np.flatnonzero(W[np.concatenate([out, *rings[:4]])].max(0) > 0)
    support = np.concatenate(rings)
    support = support[W[support][:, bones].sum(1) > 0.5]
    if 0 < support_points < len(support):
        from drape.merge import farthest_point_sample

        support = support[np.sort(farthest_point_sample(canon[support].astype(np.float32), support_points))]
    rows = np.concatenate([support, out])
    w = W[rows][:, bones]
    w /= w.sum(1, keepdims=True)
    m = load_anny()
    ph = sample_phenotypes(samples, seed=seed)
    rests = np.concatenate([pose_bodies(identity_pose(len(range(i, min(i + 50, samples))), m.bone_count),
                                        {k: v[i:i + 50] for k, v in ph.items()}).rest[:, rows]
                            for i in range(0, samples, 50)]).astype(np.float64) * body_scale
    d = (rests - canon[rows]).reshape(samples, -1)
    mu = d.mean(0)
    _, sv, vt = np.linalg.svd(d - mu, full_matrices=False)
    sig = sv[:components] / np.sqrt(samples)
    return {"skin_support": support.astype(np.int32), "skin_out": out.astype(np.int32),
            "skin_alpha": alpha.astype(np.float32), "skin_weights": w.astype(np.float32),
            "skin_rest": (canon[rows] + mu.reshape(-1, 3)).astype(np.float32),
            "skin_basis": vt[:components].reshape(components, -1, 3).astype(np.float32),
            "skin_prior": (ridge / sig ** 2).astype(np.float32), "skin_iters": int(iters),
            "bones": [names[b] for b in bones]}


# ------------------------------------------------------------------------------------ the adapter
def build_adapter(name: str, src_v: np.ndarray, src_f: np.ndarray, up: str = "z", units: str = "m",
                  template: BodyTemplate | None = None, steps: int = 150, samples: int = 20000,
                  polish: int = 4, fit_scale: bool = True, skin: bool = True, log=print) -> Adapter:
    """Register a rest mesh (source axes and units) onto the Anny template -> :class:`Adapter`."""
    if up not in UP_ROTATIONS:
        raise ValueError(f"up must be one of {', '.join(UP_ROTATIONS)}, got {up!r}")
    if units not in UNITS:
        raise ValueError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    tpl = template or BodyTemplate.load(DEFAULT_TEMPLATE)
    R, s = UP_ROTATIONS[up], UNITS[units]
    src_f = np.asarray(src_f, np.int64)
    x = (np.asarray(src_v, np.float64) @ R.T) * s
    t0 = time.perf_counter()
    fit = fit_anny(x, src_f, steps=steps, samples=samples, polish=polish, fit_scale=fit_scale, log=log)
    if not np.array_equal(fit["faces"], tpl.faces):
        raise ValueError("the Anny model's faces differ from the template's; rebuild the template (drape template)")
    src_q = SurfaceQuery(x, src_f)
    refined, rep = refine_nonrigid(fit["verts"], tpl.faces.astype(np.int64), src_q)
    log(f"refine: mean {rep['mean_mm']:.2f} mm, p99 {rep['p99_mm']:.2f} mm from the source surface "
        f"({rep['kept']} of {len(refined)} vertices pulled)")
    fwd_face, fwd_bary, fwd_off = src_q.project(refined)
    anny_q = SurfaceQuery(refined, tpl.faces)
    rev_face, rev_bary, rev_off = anny_q.project(x)
    meta = {"phenotype": fit["phenotype"], "fit_rms_mm": round(fit["rms_mm"], 3),
            "refine_mean_mm": round(rep["mean_mm"], 3), "refine_p99_mm": round(rep["p99_mm"], 3),
            "seconds": round(time.perf_counter() - t0, 1), "fit_steps": steps, "polish_rounds": polish,
            "body_scale": round(fit["scale"], 5),
            "translation_mm": [round(float(t) * 1e3, 2) for t in fit["translation"]]}
    sk = {}
    if skin:
        sk = skin_correction(fit["rest"], tpl, fit["scale"])
        bones = sk.pop("bones")
        meta["skin_correction"] = {"corrected": int(len(sk["skin_out"])), "support": int(len(sk["skin_support"])),
                                   "bones": bones, "components": int(len(sk["skin_prior"])), "iters": sk["skin_iters"]}
        log(f"skin: {len(sk['skin_out'])} crease vertices re-posed by Anny's skinning, fitted on {len(sk['skin_support'])}")
    return Adapter(**sk, name=name, template_id=tpl.template_id, template_faces_sha256=faces_sha256(tpl.faces),
                   template_num_verts=tpl.num_verts, source_faces=src_f.astype(np.int32),
                   source_num_verts=len(src_v), fwd_face=fwd_face, fwd_bary=fwd_bary, fwd_offset=fwd_off,
                   rev_face=rev_face, rev_bary=rev_bary, rev_offset=rev_off, rotation=R.astype(np.float32),
                   scale=s, up=up, units=units, canonical=fit["rest"], meta=meta, body_scale=fit["scale"])


def add_arguments(p) -> None:
    p.add_argument("--mesh", required=True, help="rest mesh: .obj/.ply/.npz (vertices+faces) or a SMPL/SMPL-X model .npz")
    p.add_argument("--out", required=True, help="adapter file, e.g. adapters/soma.npz (adapters.json beside it is updated)")
    p.add_argument("--name", default=None, help="template name clients send (default: the file's stem)")
    p.add_argument("--up", choices=sorted(UP_ROTATIONS), default="z", help="the source's up axis (y: +z front)")
    p.add_argument("--units", choices=sorted(UNITS), default="m", help="the source's units")
    p.add_argument("--betas", default="", help="comma-separated shape coefficients for a SMPL-family model file")
    p.add_argument("--steps", type=int, default=150, help="Adam fit steps (after the arm multi-start)")
    p.add_argument("--polish", type=int, default=4, help="ICP + L-BFGS rounds after the Adam steps")
    p.add_argument("--fixed-scale", action="store_true",
                   help="fit no global scale (the source is an Anny-sized body in --units)")
    p.add_argument("--skin", action=argparse.BooleanOptionalAction, default=True,
                   help="store the skinning correction (the crease between the legs re-posed per frame by Anny's "
                        "skinning fitted to the mapped body; ~2 ms a frame; on SOMA it takes the worst recovery "
                        "error from 26 to 11 mm); --no-skin leaves it out")
    p.add_argument("--samples", type=int, default=20000, help="surface samples of the source for the fit")
    p.add_argument("--template", default=str(DEFAULT_TEMPLATE), help="the Anny template (.npz) the bundle uses")


def run(args) -> int:
    betas = [float(b) for b in args.betas.split(",") if b.strip()] if args.betas else None
    v, f = read_mesh(args.mesh, betas)
    out = Path(args.out)
    name = args.name or out.stem
    ad = build_adapter(name, v, f, up=args.up, units=args.units, template=BodyTemplate.load(args.template),
                       steps=args.steps, samples=args.samples, polish=args.polish, fit_scale=not args.fixed_scale, skin=args.skin)
    ad.save(out)
    idx = write_index_entry(out.parent, out, ad)
    print(json.dumps({"adapter": str(out), "index": str(idx), **ad.describe(), **ad.meta}))
    return 0
