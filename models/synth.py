"""``drape synth``: the synthetic dataset -- simulated loose garments on moving Anny bodies.

Output layout (ReSynth's packed format plus our own keys, so training cannot tell them apart)::

    <out>/template.npz                       the body template (BodyTemplate)
    <out>/<garment>/garment.json             name, description, length, flare, tightness, Ng
    <out>/<garment>/{train,test}/<garment>.<seq>.<frame>.npz
    <out>/<garment>/sequences/<seq>.json     motion, shape, seed, timings and quality figures

Frame keys: ``scan_pc`` (N,3), ``scan_n`` (N,3), ``body_verts`` (V,3), ``vtransf`` (V,3,3),
``scan_name``; ours: ``garment``, ``pose`` (J,4,4), ``shape`` (6,) phenotype values,
``cano_verts`` (V,3) rest vertices of this body, ``garment_verts`` (Nc,3) cloth particles and
``covered`` (P,) bool: body points hidden under the garment (the simulator's known coverage).

Resumable: a sequence is written to a temporary folder and moved into place when complete;
finished sequences are skipped.  Deterministic for a seed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from drape.frames import skinning_vtransf
from drape.template import BodyTemplate, face_normals, sample_surface_points, vertex_normals

from .garments import GARMENTS, ClothMesh, Garment, build_cloth, get_garment, tight_top_offsets
from .motion import FPS, make_motion, mirror

DURATION = 2.5  # s per sequence
SETTLE = 0.8  # s simulated before frames are kept (cloth settled from its rest shape)
SCAN_POINTS = 46000  # sampled before hidden body points are dropped: about 40k remain
#: default dataset: per garment, train and test sequences (motion names); test sequences are
#: separate simulations (other shapes and motion parameters), never seen in training.
TRAIN_MOTIONS = ("walk", "random", "lunge", "sit_stand", "turn", "arm_swing", "run", "side_step")
TEST_MOTIONS = ("walk", "random", "turn", "lunge")


@dataclass
class FrameQuality:
    nan: bool
    penetration: float  # share of cloth particles inside the full-resolution body
    max_speed: float


def seq_seed(seed: int, garment: str, index: int) -> int:
    h = hashlib.sha256(f"{seed}/{garment}/{index}".encode()).digest()
    return int.from_bytes(h[:4], "little")


def inside_body(points: np.ndarray, verts: np.ndarray, normals: np.ndarray, tree: cKDTree,
                depth: float = 0.0) -> np.ndarray:
    """(N,) bool: points behind the surface of a closed body (nearest vertex + its normal)."""
    dist, idx = tree.query(points, k=1)
    signed = np.einsum("ij,ij->i", points - verts[idx], normals[idx])
    return (signed < -depth) & (dist < 0.05)


class Coverage:
    """Which body points lie under the garment, from the cloth's oriented particles.

    A point is hidden when it is behind the nearest cloth particle (against that particle's
    outward normal), unless the nearest particle is on the hem (or waist) ring and the point lies
    beyond that ring along the garment (below the hem, above the waist).
    """

    def __init__(self, cloth: ClothMesh, cloth_pos: np.ndarray):
        self.pos = cloth_pos
        self.normals = vertex_normals(cloth_pos, cloth.faces)
        self.tree = cKDTree(cloth_pos)
        R, C = cloth.rings, cloth.cols
        grid = cloth_pos.reshape(R, C, 3)
        along = np.zeros_like(grid)  # unit direction waist -> hem along each column
        along[1:-1] = grid[2:] - grid[:-2]
        along[0], along[-1] = grid[1] - grid[0], grid[-1] - grid[-2]
        along /= np.maximum(np.linalg.norm(along, axis=-1, keepdims=True), 1e-9)
        self.along = along.reshape(-1, 3)
        self.ring = cloth.ring_of()
        self.R = R

    def hidden(self, points: np.ndarray) -> np.ndarray:
        _, i = self.tree.query(points)
        d = points - self.pos[i]
        behind = np.einsum("ij,ij->i", d, self.normals[i]) < 0
        a = np.einsum("ij,ij->i", d, self.along[i])
        beyond = ((self.ring[i] == self.R - 1) & (a > 0)) | ((self.ring[i] == 0) & (a < 0))
        return behind & ~beyond


def make_scan(body: np.ndarray, faces: np.ndarray, top_offset: np.ndarray, cloth: ClothMesh,
              cloth_pos: np.ndarray, cover: Coverage, seed: int, total: int = SCAN_POINTS):
    """Dense points + normals on the visible clothed surface (garment outside + uncovered body).

    Args:
        body: (V,3) posed body; top_offset: (V,) outward offsets of the tight top.
    Returns:
        scan_pc (N,3) float32, scan_n (N,3) float32.
    """
    vn = vertex_normals(body, faces)
    dressed = body + top_offset[:, None] * vn
    a_body = _area(dressed, faces)
    a_cloth = _area(cloth_pos, cloth.faces)
    n_body = int(total * a_body / (a_body + a_cloth))
    fb, bb = sample_surface_points(dressed, faces, n_body, seed=seed)
    pb = _at(dressed, faces, fb, bb)
    nb = face_normals(dressed, faces)[fb]
    keep = ~cover.hidden(_at(body, faces, fb, bb))
    fc, bc = sample_surface_points(cloth_pos, cloth.faces, total - n_body, seed=seed + 1)
    pc = _at(cloth_pos, cloth.faces, fc, bc)
    nc = face_normals(cloth_pos, cloth.faces)[fc]
    pts = np.concatenate([pb[keep], pc]).astype(np.float32)
    nrm = np.concatenate([nb[keep], nc]).astype(np.float32)
    return pts, nrm


def _area(v, f):
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def _at(v, f, fid, bary):
    return (v[f[fid]] * bary[:, :, None]).sum(1)


def crop_collider(rest: np.ndarray, faces: np.ndarray, max_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep the collider triangles entirely below ``max_z`` at rest.

    Returns:
        (kept vertex ids into ``rest``, re-indexed faces).
    """
    f = faces[(rest[faces, 2] < max_z).all(1)]
    keep = np.unique(f)
    remap = np.full(len(rest), -1, np.int64)
    remap[keep] = np.arange(len(keep))
    return keep, remap[f].astype(np.int32)


def simulate_sequence(garment_name: "str | Garment", index: int, split: str, motion_name: str, out: Path, seed: int,
                      template: BodyTemplate, duration: float = DURATION, settle: float = SETTLE,
                      stride: int = 1, scan_points: int = SCAN_POINTS, log=print, sim_params=None) -> dict:
    """Simulate one sequence and write its kept frames.  Returns the sequence record."""
    from .body import PROXY_TOPOLOGY, load_anny, pose_bodies, sample_phenotypes
    from .sim import ClothSim

    garment = garment_name if isinstance(garment_name, Garment) else get_garment(garment_name)
    garment_name = garment.name
    s = seq_seed(seed, garment_name, index)
    rng = np.random.default_rng(s)
    name = f"{garment_name}.{index:03d}"
    final = out / garment_name / split
    done_marker = out / garment_name / "sequences" / f"{name}.json"
    if done_marker.exists():
        return json.loads(done_marker.read_text())
    t_start = time.perf_counter()
    motion = make_motion(motion_name, duration, s)
    if rng.random() < 0.5:
        motion = mirror(motion)
    phen = sample_phenotypes(1, s)
    labels = list(load_anny().bone_labels)
    P = motion.pose_parameters(labels)
    T = len(P)
    ph_b = {k: np.repeat(v, T) for k, v in phen.items()}
    body = pose_bodies(P, ph_b)
    proxy = pose_bodies(P, ph_b, topology=PROXY_TOPOLOGY)
    proxy_faces = load_anny(PROXY_TOPOLOGY).faces.numpy().astype(np.int32)
    rest = body.rest[0]
    cloth = build_cloth(garment, rest, template)
    top = tight_top_offsets(rest, template, cloth.waist_z, seed=s)
    # pins: each waist particle follows its nearest torso vertex
    torso_idx = np.flatnonzero(template.vert_parts == 5)
    _, j = cKDTree(rest[torso_idx]).query(cloth.verts[cloth.waist_ring])
    pin_vertex = torso_idx[j]
    pin_offset = cloth.verts[cloth.waist_ring] - rest[pin_vertex]
    # the collider only needs the body below the chest (legs, hips, hanging hands)
    keep_v, proxy_faces = crop_collider(proxy.rest[0], proxy_faces, cloth.waist_z + 0.12)
    proxy_verts = proxy.verts[:, keep_v]
    sim = ClothSim(cloth, pin_vertex, pin_offset, proxy.rest[0][keep_v], proxy_faces, sim_params)
    vtransf = np.stack([skinning_vtransf(body.bone_poses[t], body.rest_bone_poses[t], template.skin_idx,
                                         template.skin_w) for t in range(T)])
    sim.reset_kinematic(sim.kinematic_targets(body.verts[0], vtransf[0], proxy_verts[0]))
    tmp = out / garment_name / f".tmp-{name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    first_kept = int(round(settle * FPS))
    stats = {"penetration": [], "max_speed": [], "kept": 0, "rejected": 0}
    faces = template.faces
    for t in range(1, T):
        pos = sim.step_frame(sim.kinematic_targets(body.verts[t], vtransf[t], proxy_verts[t]))
        if t < first_kept or (t - first_kept) % stride:
            continue
        verts_t = body.verts[t]
        vn = vertex_normals(verts_t, faces)
        q = FrameQuality(nan=bool(~np.isfinite(pos).all()),
                         penetration=float(inside_body(pos, verts_t, vn, cKDTree(verts_t), depth=0.001).mean()),
                         max_speed=sim.cloth_speed())
        stats["penetration"].append(q.penetration)
        stats["max_speed"].append(q.max_speed)
        if q.nan or q.penetration > 0.005 or q.max_speed > sim.p.max_speed:
            stats["rejected"] += 1
            continue
        cover = Coverage(cloth, pos)
        scan_pc, scan_n = make_scan(verts_t, faces, top, cloth, pos, cover, seed=s * 1000 + t, total=scan_points)
        covered = cover.hidden(template.points_on(verts_t))
        frame_name = f"{name}.{t:05d}"
        np.savez_compressed(
            tmp / f"{frame_name}.npz", scan_pc=scan_pc, scan_n=scan_n, body_verts=verts_t.astype(np.float32),
            vtransf=vtransf[t].astype(np.float32), scan_name=np.array(frame_name), garment=np.array(garment_name),
            pose=P[t].astype(np.float32), shape=np.array([phen[k][0] for k in sorted(phen)], np.float32),
            cano_verts=rest.astype(np.float32), garment_verts=pos.astype(np.float32), covered=covered)
        stats["kept"] += 1
    final.mkdir(parents=True, exist_ok=True)
    for f in sorted(tmp.glob("*.npz")):
        os.replace(f, final / f.name)
    shutil.rmtree(tmp, ignore_errors=True)
    record = {
        "name": name, "garment": garment_name, "split": split, "motion": motion.name, "seed": s,
        "phenotype": {k: float(v[0]) for k, v in phen.items()}, "frames_simulated": T - 1,
        "frames_kept": stats["kept"], "frames_rejected": stats["rejected"],
        "cloth_particles": int(len(cloth.verts)), "seconds_per_frame": sim.seconds / max(sim.frames, 1),
        "penetration_max": float(max(stats["penetration"], default=0.0)),
        "penetration_mean": float(np.mean(stats["penetration"])) if stats["penetration"] else 0.0,
        "max_speed": float(max(stats["max_speed"], default=0.0)), "wall_seconds": time.perf_counter() - t_start,
        "cloth_faces": cloth.faces.tolist(),
    }
    done_marker.parent.mkdir(parents=True, exist_ok=True)
    done_marker.write_text(json.dumps(record))
    log(f"{name} [{split}, {motion.name}] kept {stats['kept']} frames, {record['seconds_per_frame']:.2f} s/frame "
        f"simulated, penetration max {100 * record['penetration_max']:.2f}%, max speed {record['max_speed']:.1f} m/s")
    return record


def plan(garments, train_sequences: int, test_sequences: int) -> list[tuple[str, int, str, str]]:
    """(garment, index, split, motion) for every sequence of the dataset."""
    jobs = []
    for gi, g in enumerate(garments):  # motions rotate across garments so that every motion is seen
        for i in range(train_sequences):
            jobs.append((g, i, "train", TRAIN_MOTIONS[(i + 3 * gi) % len(TRAIN_MOTIONS)]))
        for k in range(test_sequences):
            jobs.append((g, 100 + k, "test", TEST_MOTIONS[(k + gi) % len(TEST_MOTIONS)]))
    # longest simulations first so the two workers finish together
    return sorted(jobs, key=lambda j: -get_garment(j[0]).rings)


def _worker(job_and_cfg):
    (g, i, split, motion), cfg = job_and_cfg
    template = BodyTemplate.load(cfg["template"])
    return simulate_sequence(g, i, split, motion, Path(cfg["out"]), cfg["seed"], template, duration=cfg["duration"],
                             stride=cfg["stride"], scan_points=cfg["scan_points"])


def write_garment_info(out: Path, garments) -> None:
    for g in garments:
        d = out / g
        d.mkdir(parents=True, exist_ok=True)
        (d / "garment.json").write_text(json.dumps(get_garment(g).to_json(), indent=2))


def dataset_report(root: Path) -> dict:
    """Per garment: frames, rejected frames, seconds per simulated frame, penetration, cut-map IoU, size."""
    report = {}
    for gdir in sorted(p for p in root.iterdir() if (p / "garment.json").exists()):
        recs = [json.loads(f.read_text()) for f in sorted((gdir / "sequences").glob("*.json"))]
        frames = {s: sum(r["frames_kept"] for r in recs if r["split"] == s) for s in ("train", "test")}
        g = {"frames": frames, "sequences": [
            {k: r[k] for k in ("name", "split", "motion", "frames_kept", "frames_rejected", "seconds_per_frame",
                               "penetration_max", "penetration_mean", "max_speed", "cloth_particles")} for r in recs],
             "seconds_per_frame": float(np.mean([r["seconds_per_frame"] for r in recs])) if recs else None,
             "bytes": int(sum(f.stat().st_size for f in gdir.rglob("*.npz")))}
        cm = gdir / "cut_map.npz"
        if cm.exists():
            with np.load(cm, allow_pickle=False) as z:
                g["cut_map"] = json.loads(str(z["meta"]))
        report[gdir.name] = g
    return report


def render_examples(root: Path, garments, out_dir: Path, per_garment: int = 3) -> list[Path]:
    """One PNG per garment: front/back normal-coloured renders of a few frames (normalised frame)."""
    from drape.normalise import body_frame

    from .render import render_clouds

    template = BodyTemplate.load(root / "template.npz")
    paths = []
    for g in garments:
        files = sorted((root / g / "train").glob("*.npz"))
        if not files:
            continue
        clouds = []
        for f in files[:: max(1, len(files) // per_garment)][:per_garment]:
            with np.load(f, allow_pickle=False) as z:
                fr = body_frame(z["body_verts"], template)
                clouds.append((f.stem, fr.to_local(z["scan_pc"]), fr.dirs_to_local(z["scan_n"])))
        paths.append(render_clouds(clouds, out_dir / f"data_{g}.png", title=f"{g}: simulated scans"))
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--garment", action="append", choices=sorted(GARMENTS), help="garment(s) to simulate")
    p.add_argument("--all", action="store_true", help="the default dataset: every garment")
    p.add_argument("--sequences", type=int, default=3, help="training sequences per garment")
    p.add_argument("--test-sequences", type=int, default=1, help="test sequences per garment")
    p.add_argument("--duration", type=float, default=DURATION, help="seconds per sequence")
    p.add_argument("--stride", type=int, default=1, help="keep every n-th frame after settling")
    p.add_argument("--scan-points", type=int, default=SCAN_POINTS)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="parallel simulations")
    p.add_argument("--template", type=Path, default=None, help="template .npz (default: the shipped Anny one)")
    p.add_argument("--png-dir", type=Path, default=None, help="also render a few frames per garment here")


def default_template_path() -> Path:
    return Path(__file__).parent / "assets" / "anny_default.npz"


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    garments = sorted(GARMENTS) if args.all else (args.garment or [])
    if not garments:
        raise SystemExit("drape synth: name --garment NAME (repeatable) or --all")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tpl_path = args.template or default_template_path()
    shutil.copyfile(tpl_path, out / "template.npz")
    write_garment_info(out, garments)
    jobs = plan(garments, args.sequences, args.test_sequences)
    cfg = {"template": str(out / "template.npz"), "out": str(out), "seed": args.seed, "duration": args.duration,
           "stride": args.stride, "scan_points": args.scan_points}
    records = []
    with tqdm(total=len(jobs), desc="sequences", unit="seq") as bar:
        if args.jobs > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(args.jobs, maxtasksperchild=4) as pool:
                for r in pool.imap_unordered(_worker, [(j, cfg) for j in jobs]):
                    records.append(r)
                    bar.update()
                    bar.set_postfix(s_per_frame=f"{r['seconds_per_frame']:.2f}")
        else:
            for j in jobs:
                records.append(_worker((j, cfg)))
                bar.update()
    summary = {
        "sequences": len(records),
        "frames": {s: int(sum(r["frames_kept"] for r in records if r["split"] == s)) for s in ("train", "test")},
        "rejected_frames": int(sum(r["frames_rejected"] for r in records)),
        "seconds_per_frame": float(np.mean([r["seconds_per_frame"] for r in records])),
        "penetration_max": float(max(r["penetration_max"] for r in records)),
    }
    print(json.dumps(summary, indent=2))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.png_dir:
        for p in render_examples(out, garments, args.png_dir):
            print("wrote", p)
    return 0
