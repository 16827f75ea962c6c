"""PyTorch vs the service's own engine on held-out frames, run by the export itself.

Frames come from a dataset's test split (``--data``) or, without data, from the bundle's example
bodies.  The exported graphs are run through :class:`service.inference.Engine` on the staged,
verified bundle, i.e. the code the service runs (normalise -> vtransf -> the three graphs -> merge,
all merged points, no selection), and compared with the original PyTorch model (eval mode,
BatchNorm not folded, generator patches separate: the reference) fed the same normalised inputs
and merged by the same rule (:func:`drape.merge.merge`), both in the world frame.  Each frame is run

* in one engine batch of all frames (B >= 2), and
* alone (B = 1),

each with its garment's own grid (M = num_generated // K), as the service runs it.  Each graph is
also run alone through the engine's sessions on the reference's own inputs (``graphs_alone``).
The maxima of |torch - onnx| over all of that are the parity numbers of the manifest.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from drape.normalise import body_frame
from drape.template import BodyTemplate
from drape.bundle_format import unit_grid

#: fp32 limits of the issue: metres on points, unit-vector components on normals
TOL_POINTS_M = 1e-4
TOL_NORMALS = 1e-3


@dataclass
class Frame:
    """One normalised frame: what the graphs take, plus GT when it comes from a dataset."""

    name: str
    garment: int
    cano_verts: np.ndarray  # (V, 3)
    posed_verts: np.ndarray  # (V, 3) normalised
    vtransf: np.ndarray  # (V, 3, 3) normalised
    scan_pc: np.ndarray | None = None
    scan_n: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    #: the world-frame body the service would be sent: vertices, canonical (rest pose), vtransf
    #: (local -> world, or None: the engine estimates it); for a motion model also previous (the
    #: vertices a frame before, or None) and dt (seconds)
    body: dict | None = None
    velocity: np.ndarray | None = None  # (V, 3) normalised, m/s: a motion model's input


def frames_from_examples(examples: dict[str, np.ndarray], tpl: BodyTemplate, num_garments: int) -> list[Frame]:
    """Normalised frames of world-frame example bodies (garments assigned round robin)."""
    out = []
    for e in range(len(examples["vertices"])):
        v = examples["vertices"][e]
        fr = body_frame(v, tpl)
        rest = examples["rest_verts"][e] if "rest_verts" in examples else examples["cano_verts"]
        if "vtransf" in examples:
            vt = fr.frames_to_local(examples["vtransf"][e])
        else:
            from drape.frames import estimate_vtransf

            vt = fr.frames_to_local(estimate_vtransf(v, rest, tpl))
        out.append(Frame(str(examples["names"][e]), e % num_garments, rest.astype(np.float32), fr.to_local(v),
                         vt.astype(np.float32),
                         body={"vertices": np.asarray(v, np.float32), "canonical": np.asarray(rest, np.float32),
                               "vtransf": None if "vtransf" not in examples
                               else np.asarray(examples["vtransf"][e], np.float32)}))
    return out


def frames_from_data(data: str | Path, tpl: BodyTemplate, garment_names: list[str], max_frames: int,
                     split: str = "test", motion: bool = False) -> tuple[list[Frame], dict[str, np.ndarray]]:
    """Up to ``max_frames`` frames of a dataset split, spread over the garments (round robin).
    ``motion``: with each frame's velocity and its body's previous frame (world), where it has one.

    Returns:
        the normalised frames (with GT scans) and the same frames as world-frame example bodies
        (vertices, cano_verts = the template's, names, rest_verts, vtransf, garments).
    """
    from models.data import FrameDataset, load_template, read_frame
    from models.precompute import template_digest

    if template_digest(load_template(data)) != template_digest(tpl):
        raise ValueError(f"{data}/template.npz is not the template the run was trained on")
    available = [g for g in garment_names if any((Path(data) / g / split).glob("*.npz"))]
    if not available:
        raise FileNotFoundError(f"{data}: no {split} frames for the run's garments {garment_names}")
    ds = FrameDataset(data, split, tpl, available, motion=motion)
    by_garment: dict[int, list[int]] = {}
    for i, (gi, _) in enumerate(ds.items):
        by_garment.setdefault(gi, []).append(i)
    order = []
    depth = 0
    while len(order) < max_frames and any(depth < len(v) for v in by_garment.values()):
        for gi in sorted(by_garment):
            if depth < len(by_garment[gi]) and len(order) < max_frames:
                order.append(by_garment[gi][depth])
        depth += 1
    frames, ex = [], {"vertices": [], "rest_verts": [], "vtransf": [], "names": [], "garments": []}
    for i in order:
        gi_ds, path = ds.items[i]
        s = ds[i]
        name = available[gi_ds]
        raw = read_frame(path)
        cano = raw["cano_verts"] if raw["cano_verts"] is not None else tpl.verts
        body = {"vertices": np.asarray(raw["body_verts"], np.float32), "canonical": np.asarray(cano, np.float32),
                "vtransf": np.asarray(raw["vtransf"], np.float32)}
        if motion:
            prev = ds._previous.get(path)
            body["previous"] = None if prev is None else np.asarray(read_frame(prev[0])["body_verts"], np.float32)
            body["dt"] = None if prev is None else prev[1]
        frames.append(Frame(s["scan_name"], garment_names.index(name), s["cano_verts"], s["posed_verts"],
                            s["vtransf"], s["scan_pc"], s["scan_n"], body=body, velocity=s.get("velocity")))
        ex["vertices"].append(body["vertices"])
        ex["rest_verts"].append(body["canonical"])
        ex["vtransf"].append(body["vtransf"])
        ex["names"].append(raw["scan_name"])
        ex["garments"].append(name)
    examples = {k: np.stack(v) if k not in ("names", "garments") else np.asarray(v) for k, v in ex.items()}
    examples["cano_verts"] = tpl.verts.astype(np.float32)
    return frames, examples


def trivial_examples(tpl: BodyTemplate) -> dict[str, np.ndarray]:
    """Example bodies without data: the canonical body at rest, and the same body turned by 90
    degrees about the up axis and moved (a rigid pose; vtransf = that rotation everywhere)."""
    from drape.normalise import axis_angle_matrix

    V = tpl.num_verts
    R = axis_angle_matrix(tpl.up.astype(np.float64), np.pi / 2)
    moved = tpl.verts.astype(np.float64) @ R.T + np.array([0.4, -0.3, 0.05])
    return {"vertices": np.stack([tpl.verts, moved]).astype(np.float32),
            "cano_verts": tpl.verts.astype(np.float32),
            "names": np.asarray(["rest", "turned_and_moved"]),
            "rest_verts": np.stack([tpl.verts, tpl.verts]).astype(np.float32),
            "vtransf": np.stack([np.tile(np.eye(3), (V, 1, 1)), np.tile(R, (V, 1, 1))]).astype(np.float32),
            "garments": np.asarray(["", ""])}


# ----------------------------------------------------------------------------------- runners


def batch_inputs(frames: list[Frame], code_global: np.ndarray, code_local: np.ndarray,
                 motion: bool = False) -> dict[str, np.ndarray]:
    """The graphs' inputs of a batch of frames; ``motion``: with ``velocity`` (zeros for a frame
    without one)."""
    g = np.array([f.garment for f in frames])
    out = {"cano_verts": np.stack([f.cano_verts for f in frames]).astype(np.float32),
           "posed_verts": np.stack([f.posed_verts for f in frames]).astype(np.float32),
           "vtransf": np.stack([f.vtransf for f in frames]).astype(np.float32),
           "code_global": np.ascontiguousarray(code_global[g], np.float32),
           "code_local": np.ascontiguousarray(code_local[g], np.float32)}
    if motion:
        out["velocity"] = np.stack([np.zeros_like(f.posed_verts) if f.velocity is None else f.velocity
                                    for f in frames]).astype(np.float32)
    return out


@torch.no_grad()
def run_torch(model, inputs: dict[str, np.ndarray], grid: np.ndarray | None) -> dict[str, np.ndarray]:
    """The reference: the original model's modules on the same inputs."""
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}
    vel = t.get("velocity")
    pc = model.pose_encoder(t["cano_verts"], t["posed_verts"], velocity=vel)
    pts, nml = model.decoder(pc, t["cano_verts"], t["posed_verts"], t["vtransf"], t["code_global"], t["code_local"])
    out = {"pose_code": pc.numpy(), "points": pts.numpy(), "normals": nml.numpy()}
    if model.generator is not None and grid is not None:
        gp, gn = model.generator(t["cano_verts"], t["posed_verts"], t["code_global"], torch.from_numpy(grid), vel)
        out["gen_points"], out["gen_normals"] = gp.numpy(), gn.numpy()
    return out


_FUSED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _fused(generator):
    """The :class:`export.graphs.FusedGenerator` of a model's generator, made once per generator."""
    from .graphs import FusedGenerator

    fg = _FUSED.get(generator)
    if fg is None:
        fg = _FUSED[generator] = FusedGenerator(generator)
    return fg


@torch.no_grad()
def run_plan(model, inputs: dict[str, np.ndarray], plan_inputs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The generator's reference on plan rows: (points, normals) (B, R*Mq, 3) of
    :meth:`export.graphs.FusedGenerator.forward_plan` on the model's own generator."""
    fg = _fused(model.generator)
    t = {k: torch.from_numpy(np.array(v)) for k, v in {**inputs, **plan_inputs}.items()}
    gp, gn = fg.forward_plan(t["cano_verts"], t["posed_verts"], t["code_global"], t["grid"], t["query"],
                             t["query_patch"], t.get("velocity"))
    return gp.numpy(), gn.numpy()


def _maxdiff(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        raise AssertionError(f"shape {a.shape} != {b.shape}")
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max()) if a.size else 0.0


def prepared(engine, f: Frame):
    """A parity frame as the service receives it (:class:`service.inference.PreparedFrame`, every
    merged point, validated by the engine)."""
    from service.inference import PreparedFrame

    if f.body is None:
        raise ValueError(f"parity frame {f.name}: no world-frame body")
    from service.inference import DEFAULT_DT

    b = f.body
    return engine.validate_frame(PreparedFrame(b["vertices"], engine.garment(f.garment), canonical=b["canonical"],
                                               vtransf=b["vtransf"], num_points=None, previous=b.get("previous"),
                                               dt=b.get("dt") or DEFAULT_DT))


def normalised(engine, f: Frame) -> Frame:
    """The frame normalised as the engine normalises it (:func:`drape.normalise.body_frame` with the
    bundle's ``undo_yaw``; vtransf turned into that frame, or estimated): the reference's inputs."""
    from drape.frames import estimate_vtransf

    b = f.body
    fr = body_frame(b["vertices"], engine.tpl, engine.undo_yaw)
    posed = fr.to_local(b["vertices"])
    vt = fr.frames_to_local(b["vtransf"]) if b["vtransf"] is not None else \
        estimate_vtransf(posed, b["canonical"], engine.tpl)
    vel = None
    if getattr(engine, "motion", False):
        from drape.normalise import body_velocity
        from service.inference import DEFAULT_DT

        vel = np.zeros_like(posed) if b.get("previous") is None else \
            body_velocity(posed, b["previous"], fr, b.get("dt") or DEFAULT_DT)
    n = Frame(f.name, f.garment, b["canonical"], posed.astype(np.float32), np.asarray(vt, np.float32), f.scan_pc,
              f.scan_n, f.extra, b, vel)
    n.extra = {**f.extra, "frame": fr}
    return n


def reference(model, engine, f: Frame, model_variant: str):
    """The torch reference of one frame: (merged cloud in the world frame, raw outputs, inputs, grid)."""
    from drape.merge import merge

    n = normalised(engine, f)
    g = engine.garment(f.garment)
    grid = unit_grid(g.num_generated // engine.K) if g.num_generated else None
    x = batch_inputs([n], engine.data.code_global, engine.data.code_local, getattr(engine, "motion", False))
    ref = run_torch(model, x, grid)
    keep = None
    if grid is not None and getattr(engine.data, "generator_plan", False) and "gen_points" in ref:
        # a plan graph: the reference decodes the same plan rows (FusedGenerator.forward_plan, tested
        # equal to the model's generator on a regular grid)
        grid, keep = engine.generator_inputs(g)
        ref["gen_points"], ref["gen_normals"] = run_plan(model, x, grid)
    gp = ref["gen_points"][0] if "gen_points" in ref else None
    gn = ref["gen_normals"][0] if "gen_normals" in ref else None
    if keep is not None:
        gp, gn = gp[keep], gn[keep]
    m = merge(ref["points"][0], ref["normals"][0], g.cut_map, gp, gn, variant=model_variant)
    fr = n.extra["frame"]
    return (fr.to_world(m.points), fr.dirs_to_world(m.normals), m.labels), ref, x, grid


def graphs_alone(engine, x: dict[str, np.ndarray], grid: np.ndarray | None, ref: dict) -> dict[str, float]:
    """Each graph through the engine's sessions on the reference's own inputs: max |torch - onnx|."""
    s = engine.sessions
    feeds = dict(x, pose_code=ref["pose_code"])
    if "vertex_idx" in s["pose_encoder"].input_names:  # a gathering encoder (export.rewrite): every vertex
        feeds["vertex_idx"] = np.arange(engine.V, dtype=np.int64)
    out = {"pose_encoder": _maxdiff(s["pose_encoder"].run(feeds)["pose_code"], ref["pose_code"])}
    if "point_idx" in s["shape_decoder"].input_names:  # a gathering decoder (export.rewrite): every point
        feeds["point_idx"] = np.arange(engine.P, dtype=np.int64)
    dec = s["shape_decoder"].run(feeds)
    out["shape_decoder"] = max(_maxdiff(dec["points"], ref["points"]), _maxdiff(dec["normals"], ref["normals"]))
    if "gen_points" in ref and "generator" in s:
        gen = s["generator"].run(dict(feeds, **grid) if isinstance(grid, dict) else dict(feeds, grid=grid))
        out["generator"] = max(_maxdiff(gen["points"], ref["gen_points"]), _maxdiff(gen["normals"], ref["gen_normals"]))
    return out


def compare(model, engine, frames: list[Frame], model_variant: str) -> dict:
    """Max |torch - engine| per output over one batched engine run and each frame alone.

    Args:
        model: the PyTorch model (eval mode).
        engine: a :class:`service.inference.Engine` on the staged, verified bundle (fp32).
        frames: parity frames with their world-frame bodies.
        model_variant: hybrid, deform-only or no-cutmap (the merge rule).
    Returns:
        dict with max_abs_points_m, max_abs_normals (every merged point, world frame), per-output
        maxima (``outputs``: points / normals of the body points, gen_points / gen_normals of the
        generated ones, pose_code), per-graph maxima (``graphs_alone``), batch sizes, frame names.
    """
    from drape.bundle_format import LABEL_GENERATED

    if len(frames) < 1:
        raise ValueError("parity needs at least one frame")
    refs = [reference(model, engine, f, model_variant) for f in frames]
    worst: dict[str, float] = {}
    per_graph: dict[str, float] = {}
    for (_, ref, x, grid) in refs:
        for k, v in graphs_alone(engine, x, grid, ref).items():
            per_graph[k] = max(per_graph.get(k, 0.0), v)
    worst["pose_code"] = per_graph["pose_encoder"]  # the pose encoder takes only the body
    batch = list(range(len(frames))) if len(frames) >= 2 else [0, 0]  # B >= 2 in the batched run
    runs = [batch] + [[i] for i in range(len(frames))]
    for rows in runs:
        outs = engine.run([prepared(engine, frames[i]) for i in rows])
        for i, o in zip(rows, outs):
            pts, nml, labels = refs[i][0]
            if not np.array_equal(o.labels, labels):
                raise AssertionError(f"{frames[i].name}: the engine's labels differ from the merge rule's")
            gen = labels == LABEL_GENERATED
            for kp, kn, sel in (("points", "normals", ~gen), ("gen_points", "gen_normals", gen)):
                if sel.any():
                    worst[kp] = max(worst.get(kp, 0.0), _maxdiff(o.points[sel], pts[sel]))
                    worst[kn] = max(worst.get(kn, 0.0), _maxdiff(o.normals[sel], nml[sel]))
    pts = max(worst.get("points", 0.0), worst.get("gen_points", 0.0))
    nml = max(worst.get("normals", 0.0), worst.get("gen_normals", 0.0))
    return {"max_abs_points_m": pts, "max_abs_normals": nml, "max_abs_pose_code": worst["pose_code"],
            "outputs": worst, "graphs_alone": per_graph, "batch_sizes": sorted({len(r) for r in runs}),
            "frames": [f.name for f in frames], "tolerance": {"points_m": TOL_POINTS_M, "normals": TOL_NORMALS},
            "through": "service.inference.Engine (all merged points, world frame)",
            "passed": bool(pts <= TOL_POINTS_M and nml <= TOL_NORMALS)}
