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
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from drape.frames import skinning_vtransf
from drape.template import BodyTemplate, face_normals, sample_surface_points, vertex_normals

from .archive import (ARCHIVE_VERSION, QUALITY_KEYS, cloth_anchors, decode_cloth, encode_cloth, read_archive,
                      recover_anchors, sequences, write_archive)
from .garments import GARMENTS, ClothMesh, Garment, build_cloth, get_garment, tight_top_offsets
from .motion import FPS, HARD_MOTIONS, MOTIONS, SEATED_MOTIONS, SEGMENT_SECONDS, Segment, chain_motion
from .scene import FLOOR_Z, Scene, Seat, ground_offsets, seat_under
from .sim import SimParams

SETTLE = 0.5  # s simulated before frames are kept (cloth settled from its rest shape)
STRIDE = 2  # keep every 2nd simulated frame (30 fps): neighbouring 60 fps frames are near-copies
SCAN_POINTS = 46000  # sampled before hidden body points are dropped: about 40k remain
MAX_PENETRATION = 0.005  # quality gate: share of cloth samples inside the body, the floor or the seat
MAX_REJECTED_SHARE = 0.2  # a sequence losing more frames than this is simulated again
SEAT_APPEARS_BELOW = 0.08  # m: the seat exists while the hips are this close to their seated height
#: the default dataset's training motions, in the order sequences walk through them (3 a sequence)
TRAIN_CYCLE = ("walk", "kick_front", "turn", "squat", "run", "sit", "side_step", "kneel", "arm_swing",
               "wide_stance", "random", "step_over", "lunge", "kick_side", "run_long", "walk_turn", "sit_stand")
assert set(TRAIN_CYCLE) == set(MOTIONS)
#: motions a garment cannot follow: the simulated cloth ends up inside the legs (the gate rejects
#: 60-100% of the frames, more substeps do not help), measured by simulating each class alone
#: (docs/DATA.md).  A floor-length dress and a tight pencil skirt do not allow long strides, high
#: kicks or deep squats in reality either.
GARMENT_EXCLUDED_MOTIONS = {
    "floor_dress": ("run", "run_long", "kick_front", "kick_side", "squat", "step_over"),
    "pencil_skirt": ("run", "run_long", "kick_front", "kick_side", "squat", "step_over", "wide_stance", "lunge"),
}


def garment_motions(garment: str) -> tuple[str, ...]:
    """The motion classes simulated for a garment, in :data:`TRAIN_CYCLE` order."""
    bad = GARMENT_EXCLUDED_MOTIONS.get(garment, ())
    return tuple(m for m in TRAIN_CYCLE if m not in bad)


#: test sequences (chains), each with a hard class; bodies and motion parameters are new
TEST_CHAINS = (("walk", "kick_front"), ("squat", "turn"), ("sit",), ("random", "wide_stance"),
               ("kneel", "walk_turn"), ("run_long", "kick_side"))
DEFAULT_ARCHIVE = Path(__file__).parent / "archive" / "default"
BUILD_ORDER = ("knee_skirt", "short_flared_skirt", "floor_dress", "pencil_skirt")
DEFAULT_TRAIN_SEQUENCES, DEFAULT_TEST_SEQUENCES = 12, 4


def seq_seed(seed: int, garment: str, index: int) -> int:
    h = hashlib.sha256(f"{seed}/{garment}/{index}".encode()).digest()
    return int.from_bytes(h[:4], "little")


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


@dataclass
class SequenceSpec:
    """What to simulate: a garment, a chained motion and a body (drawn from ``seed``)."""

    garment: Garment
    index: int
    split: str
    segments: list[Segment]
    seed: int  # the sequence seed (body shape, scan sampling), from :func:`seq_seed`

    @property
    def name(self) -> str:
        return f"{self.garment.name}.{self.index:03d}"


def _segments_json(segments) -> list[dict]:
    return [asdict(g) for g in segments]


def archive_path(archive: Path, garment: str, name: str) -> Path:
    return archive / garment / f"{name}.npz"


def simulate_sequence(spec: SequenceSpec, archive: Path, template: BodyTemplate, settle: float = SETTLE,
                      stride: int = STRIDE, sim_params: SimParams | None = None, retries: int = 1,
                      log=print) -> Path:
    """Simulate one sequence and write its archive record (:mod:`models.archive`); returns its path.

    A sequence that loses more than :data:`MAX_REJECTED_SHARE` of its frames to the quality gate
    is simulated again with 50% more substeps and a 4 mm larger collider, up to ``retries`` times
    (once by default: a second retry never helped in the trials and triples the cost);
    the attempt with the fewest rejected frames is kept and every attempt is recorded.
    Resumable: an existing record is returned untouched.
    """
    path = archive_path(archive, spec.garment.name, spec.name)
    if path.exists():
        return path
    params = sim_params or SimParams()
    attempts = []
    best = None
    for attempt in range(retries + 1):
        res = _simulate_once(spec, template, settle, stride, params)
        attempts.append({"substeps": params.substeps, "proxy_inflate": params.proxy_inflate,
                         "kept": len(res["frames"]), "rejected": res["rejected"],
                         "seconds_per_frame": res["seconds_per_frame"]})
        if best is None or res["rejected"] < best["rejected"]:
            best = res
        total = len(res["frames"]) + res["rejected"]
        if res["rejected"] <= MAX_REJECTED_SHARE * max(total, 1):
            break
        log(f"{spec.name}: {res['rejected']}/{total} frames rejected, simulating again with more substeps")
        params = replace(params, substeps=int(round(params.substeps * 1.5)), proxy_inflate=params.proxy_inflate + 0.004)
    best["meta"]["attempts"] = attempts
    write_archive(path, best)
    m = best["meta"]
    log(f"{spec.name} [{spec.split}, {m['motion']}] kept {len(best['frames'])} frames, rejected {best['rejected']}, "
        f"{m['seconds_per_frame']:.2f} s/frame simulated, penetration max {100 * m['penetration_max']:.2f}%")
    return path


def _simulate_once(spec: SequenceSpec, template: BodyTemplate, settle: float, stride: int, params: SimParams) -> dict:
    from .body import PROXY_TOPOLOGY, load_anny, pose_bodies, sample_phenotypes
    from .sim import ClothSim

    t_start = time.perf_counter()
    garment, s = spec.garment, spec.seed
    motion, label = chain_motion(spec.segments)
    phen = sample_phenotypes(1, s)
    labels = list(load_anny().bone_labels)
    P = motion.pose_parameters(labels)
    T = len(P)
    ph_b = {k: np.repeat(v, T) for k, v in phen.items()}
    body = pose_bodies(P, ph_b)
    # on the floor: the lowest vertex of every frame at z = 0 (a run's bounce is kept)
    shift = ground_offsets(body.verts, lift=motion.root_trans[:, 2]).astype(np.float32)
    P[:, 0, 2, 3] += shift
    body = pose_bodies(P, ph_b)
    proxy = pose_bodies(P, ph_b, topology=PROXY_TOPOLOGY)
    proxy_faces = load_anny(PROXY_TOPOLOGY).faces.numpy().astype(np.int32)
    rest = body.rest[0]
    scene = Scene(radius=params.particle_radius)
    seated = [k for k, g in enumerate(spec.segments) if g.name in SEATED_MOTIONS]
    if seated:
        hips = body.verts[:, template.root_vertices, 2].mean(1)
        in_sit = np.isin(label, seated)
        deepest = int(np.argmin(np.where(in_sit, hips, np.inf)))
        scene.seat = seat_under(body.verts[deepest], template, float(motion.root_yaw[deepest]))
        scene.seat_active = in_sit & (hips < hips[deepest] + SEAT_APPEARS_BELOW)
    cloth = build_sim_cloth(garment, rest, template, params)
    # pins: each waist particle follows its nearest torso or thigh vertex (the hip flesh under a
    # waistband belongs to the thighs' skinning; pinning to the torso alone let the hips swell through it)
    torso_idx = np.flatnonzero(np.isin(template.vert_parts, [5, 8, 9]))
    _, j = cKDTree(rest[torso_idx]).query(cloth.verts[cloth.waist_ring])
    pin_vertex = torso_idx[j]
    pin_offset = cloth.verts[cloth.waist_ring] - rest[pin_vertex]
    # the collider only needs the body below the chest (legs, hips, hanging hands)
    keep_v, proxy_faces = crop_collider(proxy.rest[0], proxy_faces, cloth.waist_z + 0.12)
    proxy_verts = proxy.verts[:, keep_v]
    # the rest tube is built around the canonical body; the simulation starts with it lifted onto
    # the grounded first frame (the first pose is the rest pose)
    lift = np.array([0.0, 0.0, shift[0]], np.float32)
    start = ClothMesh(cloth.verts + lift, cloth.faces, cloth.rings, cloth.cols, cloth.waist_z + shift[0],
                      cloth.hem_z + shift[0])
    sim = ClothSim(start, pin_vertex, pin_offset, proxy.rest[0][keep_v] + lift, proxy_faces, params, scene=scene)
    vtransf = np.stack([skinning_vtransf(body.bone_poses[t], body.rest_bone_poses[t], template.skin_idx,
                                         template.skin_w) for t in range(T)])
    sim.reset_kinematic(sim.kinematic_targets(body.verts[0], vtransf[0], proxy_verts[0]))
    anchors = cloth_anchors(cloth, rest)
    first_kept = int(round(settle * FPS))
    frames, offsets, quality, rejected, reasons = [], [], [], 0, {}
    for t in range(1, T):
        pos = sim.step_frame(sim.kinematic_targets(body.verts[t], vtransf[t], proxy_verts[t]), frame=t)
        if t < first_kept or (t - first_kept) % stride:
            continue
        q = frame_quality(pos, cloth, body.verts[t], template.faces, scene, t, sim.cloth_speed(), pinned=cloth.waist_ring)
        bad = [k for k in ("body_penetration", "floor_penetration", "seat_penetration") if q[k] > MAX_PENETRATION]
        if not q["finite"] or q["max_speed"] > params.max_speed:
            bad.append("unstable")
        if bad:
            rejected += 1
            for k in bad:
                reasons[k] = reasons.get(k, 0) + 1
            if os.environ.get("DRAPE_SYNTH_DEBUG"):
                print(spec.name, t, str(label[t]), {k: round(v, 4) for k, v in q.items()}, flush=True)
            continue
        frames.append(t)
        offsets.append(encode_cloth(pos, body.verts[t], vtransf[t], anchors))
        quality.append(q)
    kept_p = {k: np.array([q[k] for q in quality], np.float32) for k in QUALITY_KEYS}
    meta = {
        "format": ARCHIVE_VERSION, "name": spec.name, "garment": garment.to_json(), "split": spec.split,
        "index": spec.index, "seed": s, "segments": _segments_json(spec.segments), "motion": motion.name,
        "phenotype": {k: float(v[0]) for k, v in phen.items()}, "settle": settle, "stride": stride,
        "sim": asdict(params), "frames_simulated": T - 1, "frames_kept": len(frames), "frames_rejected": rejected,
        "rejected_reasons": reasons,
        "seconds_per_frame": sim.seconds / max(sim.frames, 1), "wall_seconds": time.perf_counter() - t_start,
        "cloth_particles": int(len(cloth.verts)),
        "seat": scene.seat.to_array().tolist() if scene.seat is not None else None,
        **{f"{k}_max": float(v.max(initial=0.0)) for k, v in kept_p.items()},
    }
    active = (scene.seat_active[frames] if scene.seat_active is not None else np.zeros(len(frames), bool))
    return {"meta": meta, "frames": np.array(frames, np.int32), "P": P[frames], "label": label[frames],
            "anchors": anchors,
            "offsets": np.array(offsets, np.float16).reshape(len(frames), len(cloth.verts), 3),
            "seat_active": active, "quality": kept_p, "rejected": rejected,
            "seconds_per_frame": meta["seconds_per_frame"]}


def build_sim_cloth(garment: Garment, rest: np.ndarray, template: BodyTemplate, params: SimParams) -> ClothMesh:
    """The garment's rest tube, starting clear of the collider's contact zone.

    The collider is the proxy body inflated by ``proxy_inflate``; a particle that starts within
    it (or within its own radius of it) is pushed to the wrong side by the contact solver and ends
    up inside the body, so every ring, the pinned waist included, starts 3 mm beyond both.
    """
    clear = params.proxy_inflate + params.particle_radius + 0.003
    return build_cloth(garment, rest, template, waist_margin=clear, margin=clear)


def frame_quality(pos: np.ndarray, cloth: ClothMesh, verts: np.ndarray, faces: np.ndarray, scene: Scene, frame: int,
                  max_speed: float, pinned: np.ndarray | None = None) -> dict:
    """The quality gate's figures of one frame.

    ``penetration`` is the share of cloth samples that are inside the closed full-resolution body
    at any depth (particles and triangle midpoints), below the floor or inside the seat (particles,
    1 mm tolerance).  Midpoints are not held against the seat: a 3-4 cm cloth triangle draped over
    the box's sharp edge cuts its corner by up to 2.5 cm with every particle outside.  ``pinned``
    particles (the waistband, moved with the body, not simulated) are not held against the body:
    at a 90 degree hip flex the skinned body folds over its own hip crease and over them.
    """
    finite = bool(np.isfinite(pos).all())
    if not finite:
        return {"finite": False, "penetration": 1.0, "body_penetration": 1.0, "floor_penetration": 1.0,
                "seat_penetration": 1.0, "max_speed": float("inf")}
    samples = cloth_samples(pos, cloth)
    body = body_samples_inside(pos, cloth, verts, faces, pinned=pinned, samples=samples)
    floor = samples[:, 2] < FLOOR_Z - 0.001
    seat = np.zeros(len(samples), bool)
    if scene.seat is not None and scene.seat_active is not None and scene.seat_active[frame]:
        seat[: len(pos)] = scene.seat.inside(pos, margin=0.001)
    return {"finite": True, "penetration": float((body | floor | seat).mean()), "body_penetration": float(body.mean()),
            "floor_penetration": float(floor.mean()), "seat_penetration": float(seat.mean()),
            "max_speed": float(max_speed)}


def plan(garments, train_sequences: int, test_sequences: int, seed: int = 0,
         segments_per_sequence: int = 3) -> list[SequenceSpec]:
    """Every sequence of the dataset: chained motions, a new body (seed) for each.

    Training sequences walk through the garment's classes (:func:`garment_motions`: every one is
    seen when ``train_sequences * segments_per_sequence`` covers them); each test sequence comes
    from the :data:`TEST_CHAINS` the garment allows (a hard class in each), with its own seeds, so
    neither bodies nor motion parameters are shared with training.  Garments are simulated one
    after the other (knee skirt first), so a partial build holds whole garments.
    """
    specs = []
    for gi, gname in enumerate(garments):
        g = gname if isinstance(gname, Garment) else get_garment(gname)
        cycle = garment_motions(g.name)
        n = len(cycle)
        chains = [c for c in TEST_CHAINS if all(m in cycle for m in c)]
        for i in range(train_sequences):
            s = seq_seed(seed, g.name, i)
            rng = np.random.default_rng(s)
            # a garment with a multiple of segments_per_sequence classes (the pencil skirt: 9) would
            # repeat the same few chains; each pass over its cycle then starts one class later
            shift = (segments_per_sequence * i) // n if n % segments_per_sequence == 0 else 0
            names = [cycle[(segments_per_sequence * i + 5 * gi + shift + k) % n] for k in range(segments_per_sequence)]
            segs = [Segment(m, SEGMENT_SECONDS.get(m, 1.4), int(rng.integers(2**31)), bool(rng.random() < 0.5))
                    for m in names]
            specs.append(SequenceSpec(g, i, "train", segs, s))
        for k in range(test_sequences):
            s = seq_seed(seed, g.name, 100 + k)
            rng = np.random.default_rng(s)
            names = chains[(k + gi) % len(chains)]
            segs = [Segment(m, SEGMENT_SECONDS.get(m, 1.4), int(rng.integers(2**31)), bool(rng.random() < 0.5))
                    for m in names]
            specs.append(SequenceSpec(g, 100 + k, "test", segs, s))
    # garment by garment (a partial build is useful), longest simulations first within each
    order = {g: i for i, g in enumerate(BUILD_ORDER)}
    return sorted(specs, key=lambda sp: (order.get(sp.garment.name, len(order)),
                                         -sum(x.duration for x in sp.segments)))


def _worker(job):
    spec, cfg = job
    template = BodyTemplate.load(cfg["template"])
    path = simulate_sequence(spec, Path(cfg["archive"]), template, stride=cfg["stride"],
                             log=lambda *a: None if cfg.get("quiet") else print(*a, flush=True))
    return rebuild_sequence(path, Path(cfg["out"]), template, scan_points=cfg["scan_points"])


def _rebuild_worker(job):
    path, cfg = job
    template = BodyTemplate.load(cfg["template"])
    return rebuild_sequence(Path(path), Path(cfg["out"]), template, scan_points=cfg["scan_points"])


def rebuild_sequence(path: Path, out: Path, template: BodyTemplate, scan_points: int = SCAN_POINTS) -> dict:
    """Write the ReSynth-format frames of one archived sequence (deterministic); returns its record.

    Each frame: ``scan_pc``/``scan_n`` sampled on the visible clothed surface, ``body_verts``,
    ``vtransf``, ``cano_verts``, ``covered``, ``garment_verts``/``garment_faces``, ``pose``, ``shape``,
    and the scene (``floor_z``, ``seat`` (7,), ``seat_active``) plus the motion class (``motion``).
    Resumable: a sequence whose record exists in ``out`` is skipped.
    """
    rec = read_archive(path)
    m = rec["meta"]
    g = Garment(**m["garment"])
    name, split, s = m["name"], m["split"], m["seed"]
    marker = out / g.name / "sequences" / f"{name}.json"
    if marker.exists():
        return json.loads(marker.read_text())
    tmp = out / g.name / f".tmp-{name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if not (out / g.name / "garment.json").exists():  # the garment's spec travels in the archive
        (out / g.name / "garment.json").write_text(json.dumps(g.to_json(), indent=2))
    frames = rec["frames"]
    phen = m["phenotype"]
    shape = np.array([phen[k] for k in sorted(phen)], np.float32)
    seat = np.asarray(m["seat"] if m["seat"] is not None else np.zeros(7), np.float32)
    if len(frames):
        body, cloth = archived_body_and_cloth(rec, template)
        rest = body.rest[0]
        top = tight_top_offsets(rest, template, cloth.waist_z, seed=s)
        anchors = rec["anchors"] if rec["anchors"] is not None else archived_anchors(rec, body, cloth, template)
        if len(anchors) != len(cloth.verts):
            raise ValueError(f"{path}: {len(anchors)} anchors for a garment of {len(cloth.verts)} particles")
    for k, t in enumerate(frames):
        verts = body.verts[k]
        vt = skinning_vtransf(body.bone_poses[k], body.rest_bone_poses[k], template.skin_idx, template.skin_w)
        pos = decode_cloth(rec["cloth"][k], verts, vt, anchors)
        if k == len(frames) // 2:  # the simulator's own figure says whether this is its cloth
            check_rebuilt_cloth(f"{name} frame {int(t)}", pos, cloth, verts, template.faces,
                                float(rec["quality"]["body_penetration"][k]))
        cover = Coverage(cloth, pos)
        scan_pc, scan_n = make_scan(verts, template.faces, top, cloth, pos, cover, seed=s * 1000 + int(t),
                                    total=scan_points)
        frame_name = f"{name}.{int(t):05d}"
        np.savez_compressed(
            tmp / f"{frame_name}.npz", scan_pc=scan_pc, scan_n=scan_n, body_verts=verts.astype(np.float32),
            vtransf=vt.astype(np.float32), scan_name=np.array(frame_name), garment=np.array(g.name),
            pose=rec["P"][k].astype(np.float32), shape=shape, cano_verts=rest.astype(np.float32),
            garment_verts=pos, garment_faces=cloth.faces, covered=cover.hidden(template.points_on(verts)),
            floor_z=np.float32(FLOOR_Z), seat=seat, seat_active=np.bool_(rec["seat_active"][k]),
            motion=np.array(m["segments"][int(rec["label"][k])]["name"]))
    final = out / g.name / split
    final.mkdir(parents=True, exist_ok=True)
    for f in sorted(tmp.glob("*.npz")):
        os.replace(f, final / f.name)
    shutil.rmtree(tmp, ignore_errors=True)
    record = {k: v for k, v in m.items() if k not in ("garment",)}
    record["garment"] = g.name
    record["archive"] = str(path)
    record["motions"] = sorted({seg["name"] for seg in m["segments"]})
    record["kept_seconds"] = (m["frames_simulated"] + 1 - int(round(m["settle"] * FPS))) / FPS
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(record))
    return record


def archived_body_and_cloth(rec: dict, template: BodyTemplate):
    """An archived sequence's posed Anny (``pose_bodies``, its phenotype on every kept frame) and its
    garment's rest tube on that body (:func:`build_sim_cloth`, the archived simulator settings)."""
    from .body import pose_bodies

    m = rec["meta"]
    body = pose_bodies(rec["P"], {k: np.full(len(rec["frames"]), v, np.float32) for k, v in m["phenotype"].items()})
    return body, build_sim_cloth(Garment(**m["garment"]), body.rest[0], template, SimParams(**m["sim"]))


def archived_anchors(rec: dict, body, cloth: ClothMesh, template: BodyTemplate, frames: int = 10) -> np.ndarray:
    """(Nc,) int64 a format-1 record's anchors (:func:`models.archive.recover_anchors`), from up to
    ``frames`` of its frames spread over the sequence; ``body`` is its posed Anny (``pose_bodies``)."""
    K = len(rec["frames"])
    pick = np.unique(np.linspace(0, K - 1, min(K, frames)).round().astype(np.int64))
    vts = np.stack([skinning_vtransf(body.bone_poses[k], body.rest_bone_poses[k], template.skin_idx, template.skin_w)
                    for k in pick])
    return recover_anchors(cloth, body.rest[0], rec["cloth"][pick], body.verts[pick], vts)


class RebuildMismatch(ValueError):
    """A rebuilt frame's cloth is not the cloth the simulator archived."""


def check_rebuilt_cloth(what: str, pos: np.ndarray, cloth: ClothMesh, verts: np.ndarray, faces: np.ndarray,
                        archived: float) -> float:
    """The rebuilt cloth ``pos`` (Nc, 3) on the body ``verts`` (V, 3) against the simulator's body
    penetration of that frame (``archived``, a share of cloth samples); returns the rebuilt share.

    Raises :class:`RebuildMismatch` when they differ by more than 3 samples: the frames would not be
    the simulated ones (a wrong anchor moves a particle to the other leg: format 1's rebuild on another
    CPU put 1.3 % of a pencil skirt inside the body where the simulator had 0.14 %)."""
    inside = body_samples_inside(pos, cloth, verts, faces)
    got = float(inside.mean())
    if abs(got - archived) > 3.0 / len(inside):
        raise RebuildMismatch(f"{what}: the rebuilt cloth is {100 * got:.2f} % inside the body, the simulator "
                              f"archived {100 * archived:.2f} %: the archive does not rebuild the simulated cloth")
    return got


def cloth_samples(pos: np.ndarray, cloth: ClothMesh) -> np.ndarray:
    """(Nc + T, 3) the quality gate's cloth samples: the particles (Nc, 3), then the triangle midpoints."""
    return np.concatenate([pos, pos[cloth.faces].mean(1)])


def body_samples_inside(pos: np.ndarray, cloth: ClothMesh, verts: np.ndarray, faces: np.ndarray,
                        pinned: np.ndarray | None = None, samples: np.ndarray | None = None) -> np.ndarray:
    """(Nc + T,) bool the quality gate's cloth samples (:func:`cloth_samples`, or ``samples`` when
    the caller has them) inside the closed body (V, 3) at any depth; ``pinned`` particles never
    count (None: the waistband, as the gate has it)."""
    from .meshquery import inside_mesh

    body = inside_mesh(cloth_samples(pos, cloth) if samples is None else samples, verts, faces)
    body[cloth.waist_ring if pinned is None else pinned] = False
    return body


def upgrade_archive(archive: Path, template: BodyTemplate, log=print) -> int:
    """Write the anchors into every format-1 sequence of ``archive`` (format 2, in place, atomic),
    recovered from the sequence's own offsets; returns how many were upgraded."""
    done = 0
    for path in sequences(archive):
        rec = read_archive(path)
        if rec["anchors"] is not None:
            continue
        m = rec["meta"]
        frames = rec["frames"]
        if len(frames):
            body, cloth = archived_body_and_cloth(rec, template)
            anchors = archived_anchors(rec, body, cloth, template)
            nearest = cloth_anchors(cloth, body.rest[0])
        else:
            anchors = nearest = np.zeros(0, np.int64)
        write_archive(path, {"meta": m, "frames": frames, "P": rec["P"], "label": rec["label"],
                             "offsets": rec["cloth"], "seat_active": rec["seat_active"], "quality": rec["quality"],
                             "anchors": anchors})
        log(f"{path.name}: {len(anchors)} anchors, {int((anchors != nearest).sum())} not this machine's nearest vertex")
        done += 1
    return done


def write_garment_info(out: Path, garments) -> None:
    for g in garments:
        d = out / g
        d.mkdir(parents=True, exist_ok=True)
        (d / "garment.json").write_text(json.dumps(get_garment(g).to_json(), indent=2))


def dataset_report(root: Path) -> dict:
    """Per garment, the figures of ``docs/results/dataset.json``, measured from the sequence records.

    ``train_seconds``: simulated motion kept for training (after the settle); ``rejected_share``:
    frames the quality gate rejected over frames gated; ``penetration_max`` / ``floor_penetration_max``
    over kept frames; ``cut_map_iou`` from the cut map's check (``drape cutmap``) when it exists.
    """
    report = {}
    for gdir in sorted(p for p in root.iterdir() if (p / "garment.json").exists()):
        recs = [json.loads(f.read_text()) for f in sorted((gdir / "sequences").glob("*.json"))]
        train = [r for r in recs if r["split"] == "train"]
        test = [r for r in recs if r["split"] == "test"]
        kept = sum(r["frames_kept"] for r in recs)
        rej = sum(r["frames_rejected"] for r in recs)
        g = {
            "train_seconds": round(float(sum(r["kept_seconds"] for r in train)), 2),
            "train_bodies": len({json.dumps(r["phenotype"], sort_keys=True) for r in train}),
            "motions": sorted({mo for r in train for mo in r["motions"]}),
            "test_sequences": len(test),
            "test_hard_sequences": sum(any(mo in HARD_MOTIONS for mo in r["motions"]) for r in test),
            "frames": {sp: int(sum(r["frames_kept"] for r in recs if r["split"] == sp)) for sp in ("train", "test")},
            "rejected_share": round(rej / max(kept + rej, 1), 4),
            "rejected_share_per_sequence": {r["name"]: round(r["frames_rejected"] / max(r["frames_kept"] + r["frames_rejected"], 1), 4)
                                            for r in recs},
            "penetration_max": float(max((r["penetration_max"] for r in recs), default=0.0)),
            "floor_penetration_max": float(max((r["floor_penetration_max"] for r in recs), default=0.0)),
            "seat_penetration_max": float(max((r["seat_penetration_max"] for r in recs), default=0.0)),
            "seconds_per_frame": float(np.mean([r["seconds_per_frame"] for r in recs])) if recs else None,
            "resimulated_sequences": sum(len(r.get("attempts", [])) > 1 for r in recs),
        }
        cm = gdir / "cut_map.npz"
        if cm.exists():
            with np.load(cm, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
            g["cut_map_iou"] = meta.get("iou_vs_rays")
        report[gdir.name] = g
    return report


def scene_points(seat: np.ndarray | None, centre: np.ndarray, half: float = 0.55, step: float = 0.015):
    """Points + normals of the floor around ``centre`` (3,) and of an active seat box, for pictures."""
    g = np.arange(-half, half + 1e-9, step)
    gx, gy = np.meshgrid(g + centre[0], g + centre[1])
    pts = [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, FLOOR_Z)], 1)]
    nrm = [np.tile([0.0, 0.0, 1.0], (gx.size, 1))]
    if seat is not None:
        box = Seat.from_array(seat)
        rng = np.random.default_rng(0)
        for axis in range(3):
            for sgn in (-1.0, 1.0):
                if axis == 2 and sgn < 0:
                    continue  # the bottom lies on the floor
                n_pts = 4000
                loc = rng.uniform(-1, 1, (n_pts, 3)) * box.half
                loc[:, axis] = sgn * box.half[axis]
                nl = np.zeros((n_pts, 3))
                nl[:, axis] = sgn
                pts.append(box.to_world_dirs(loc) + box.center)
                nrm.append(box.to_world_dirs(nl))
    return np.concatenate(pts).astype(np.float32), np.concatenate(nrm).astype(np.float32)


def contact_sheet(root: Path, garment: str, out: Path, per_sheet: int = 8, size: int = 300) -> Path | None:
    """One PNG per garment: training and test frames across motion classes, front and side views,
    with the floor and (while sitting) the seat drawn in.  Each frame is moved so its hips are over
    the origin (the floor stays at z = 0)."""
    from drape.render import render_png

    template = BodyTemplate.load(root / "template.npz")
    by_motion: dict[tuple[str, str], list[Path]] = {}
    for split in ("train", "test"):
        for f in sorted((root / garment / split).glob("*.npz")):
            with np.load(f, allow_pickle=False) as z:
                key = (split, str(z["motion"]) if "motion" in z.files else "?")
            by_motion.setdefault(key, []).append(f)
    if not by_motion:
        return None
    # seated / deepest frames are the interesting ones: take each class's frame with the lowest hips
    picks = []
    for (split, motion), files in sorted(by_motion.items(), key=lambda kv: (kv[0][0] != "test", kv[0][1])):
        best, best_h = None, np.inf
        for f in files[:: max(1, len(files) // 6)]:
            with np.load(f, allow_pickle=False) as z:
                h = float(z["body_verts"][template.root_vertices, 2].mean())
            if h < best_h:
                best, best_h = f, h
        picks.append((split, motion, best))
    picks = picks[:per_sheet]
    clouds = []
    for split, motion, f in picks:
        with np.load(f, allow_pickle=False) as z:
            c = z["body_verts"][template.root_vertices].mean(0)
            c[2] = 0.0
            seat = z["seat"] if bool(z["seat_active"]) else None
            sp, sn = scene_points(seat, c)
            pts = np.concatenate([z["scan_pc"], sp]) - c
            nrm = np.concatenate([z["scan_n"], sn])
        clouds.append((f"{split} {motion}", pts, nrm))
    return render_png(clouds, out, size=size, radius=1, views=("front", "side"),
                      title=f"{garment}: simulated scans (front and left side), floor and seat drawn in")


def render_examples(root: Path, garments, out_dir: Path) -> list[Path]:
    """:func:`contact_sheet` of every garment into ``out_dir/data_<garment>.png``."""
    paths = [contact_sheet(root, g, out_dir / f"data_{g}.png") for g in garments]
    return [p for p in paths if p is not None]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--garment", action="append", choices=sorted(GARMENTS), help="garment(s) to simulate")
    p.add_argument("--all", action="store_true", help="the default dataset: every garment, archived in models/archive/default")
    p.add_argument("--rebuild", type=Path, default=None, metavar="ARCHIVE",
                   help="rebuild the ReSynth-format frames of an archive (no simulator needed)")
    p.add_argument("--archive", type=Path, default=None,
                   help=f"where simulated sequences are archived (default with --all: {DEFAULT_ARCHIVE})")
    p.add_argument("--sequences", type=int, default=DEFAULT_TRAIN_SEQUENCES, help="training sequences per garment")
    p.add_argument("--test-sequences", type=int, default=DEFAULT_TEST_SEQUENCES, help="test sequences per garment")
    p.add_argument("--stride", type=int, default=STRIDE, help="keep every n-th frame after settling")
    p.add_argument("--scan-points", type=int, default=SCAN_POINTS)
    p.add_argument("--upgrade-archive", type=Path, default=None, metavar="ARCHIVE",
                   help="write the anchors into an archive's format-1 sequences (in place) and stop")
    p.add_argument("--out", type=Path, help="dataset folder (required but with --upgrade-archive)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="parallel simulations")
    p.add_argument("--template", type=Path, default=None, help="template .npz (default: the shipped Anny one)")
    p.add_argument("--png-dir", type=Path, default=None, help="also render a few frames per garment here")


def default_template_path() -> Path:
    return Path(__file__).parent / "assets" / "anny_default.npz"


def _pool_map(fn, jobs, n_jobs: int, desc: str):
    """Run ``fn`` over ``jobs`` in ``n_jobs`` spawned processes, with a progress bar; yields results."""
    from tqdm import tqdm

    with tqdm(total=len(jobs), desc=desc, unit="seq") as bar:
        if n_jobs > 1 and len(jobs) > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(n_jobs, maxtasksperchild=4) as pool:
                for r in pool.imap_unordered(fn, jobs):
                    bar.update()
                    bar.set_postfix(s_per_frame=f"{r['seconds_per_frame']:.2f}")
                    yield r
        else:
            for j in jobs:
                r = fn(j)
                bar.update()
                yield r


def run(args: argparse.Namespace) -> int:
    if args.upgrade_archive:
        n = upgrade_archive(args.upgrade_archive, BodyTemplate.load(args.template or default_template_path()))
        print(f"{n} sequences of {args.upgrade_archive} upgraded to archive format {ARCHIVE_VERSION}")
        return 0
    if args.out is None:
        raise SystemExit("drape synth: --out DIR is required")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tpl_path = args.template or default_template_path()
    shutil.copyfile(tpl_path, out / "template.npz")
    cfg = {"template": str(out / "template.npz"), "out": str(out), "stride": args.stride,
           "scan_points": args.scan_points, "quiet": False}
    if args.rebuild:
        paths = sequences(args.rebuild)
        if not paths:
            raise SystemExit(f"drape synth --rebuild: {args.rebuild} holds no archived sequences (<garment>/<name>.npz)")
        garments = sorted({p.parent.name for p in paths})
        records = list(_pool_map(_rebuild_worker, [(str(p), cfg) for p in paths], args.jobs, "rebuild"))
    else:
        garments = sorted(GARMENTS) if args.all else (args.garment or [])
        if not garments:
            raise SystemExit("drape synth: name --garment NAME (repeatable), --all, or --rebuild ARCHIVE")
        archive = args.archive or (DEFAULT_ARCHIVE if args.all else out / "archive")
        cfg["archive"] = str(archive)
        write_garment_info(out, garments)
        specs = plan(garments, args.sequences, args.test_sequences, seed=args.seed)
        records = list(_pool_map(_worker, [(sp, cfg) for sp in specs], args.jobs, "sequences"))
    summary = {
        "sequences": len(records),
        "frames": {s: int(sum(r["frames_kept"] for r in records if r["split"] == s)) for s in ("train", "test")},
        "rejected_frames": int(sum(r["frames_rejected"] for r in records)),
        "seconds_per_frame": float(np.mean([r["seconds_per_frame"] for r in records])),
        "penetration_max": float(max(r["penetration_max"] for r in records)),
        "floor_penetration_max": float(max(r["floor_penetration_max"] for r in records)),
    }
    print(json.dumps(summary, indent=2))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.png_dir:
        for p in render_examples(out, garments, args.png_dir):
            print("wrote", p)
    return 0

