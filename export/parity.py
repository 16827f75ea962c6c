"""PyTorch vs ONNX Runtime on held-out frames, run by the export itself.

Frames come from a dataset's test split (``--data``) or, without data, from the bundle's example
bodies (normalised as the service normalises a request).  Each frame is run

* in one batch of all frames (B >= 2, the default grid), and
* alone (B = 1) with its garment's own grid (M = num_generated // K),

through the original PyTorch model (eval mode, BatchNorm not folded, generator patches separate:
the reference) and through the exported graphs chained as the service chains them (the ONNX pose
code feeds the ONNX decoder).  Each graph is also compared on the reference's own inputs.
The maxima of |torch - onnx| over all of that are the parity numbers of the manifest.
"""

from __future__ import annotations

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
                         vt.astype(np.float32)))
    return out


def frames_from_data(data: str | Path, tpl: BodyTemplate, garment_names: list[str], max_frames: int,
                     split: str = "test") -> tuple[list[Frame], dict[str, np.ndarray]]:
    """Up to ``max_frames`` frames of a dataset split, spread over the garments (round robin).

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
    ds = FrameDataset(data, split, tpl, available)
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
        frames.append(Frame(s["scan_name"], garment_names.index(name), s["cano_verts"], s["posed_verts"],
                            s["vtransf"], s["scan_pc"], s["scan_n"]))
        raw = read_frame(path)
        ex["vertices"].append(np.asarray(raw["body_verts"], np.float32))
        cano = raw["cano_verts"] if raw["cano_verts"] is not None else tpl.verts
        ex["rest_verts"].append(np.asarray(cano, np.float32))
        ex["vtransf"].append(np.asarray(raw["vtransf"], np.float32))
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


def batch_inputs(frames: list[Frame], code_global: np.ndarray, code_local: np.ndarray) -> dict[str, np.ndarray]:
    g = np.array([f.garment for f in frames])
    return {"cano_verts": np.stack([f.cano_verts for f in frames]).astype(np.float32),
            "posed_verts": np.stack([f.posed_verts for f in frames]).astype(np.float32),
            "vtransf": np.stack([f.vtransf for f in frames]).astype(np.float32),
            "code_global": np.ascontiguousarray(code_global[g], np.float32),
            "code_local": np.ascontiguousarray(code_local[g], np.float32)}


def _feed(sess, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {i.name: values[i.name] for i in sess.get_inputs()}


def run_onnx(sessions: dict, inputs: dict[str, np.ndarray], grid: np.ndarray | None,
             pose_code: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The graphs chained as the service chains them (``pose_code`` given: the decoder takes it)."""
    vals = dict(inputs)
    out = {}
    out["pose_code"] = sessions["pose_encoder"].run(None, _feed(sessions["pose_encoder"], vals))[0]
    vals["pose_code"] = out["pose_code"] if pose_code is None else pose_code
    out["points"], out["normals"] = sessions["shape_decoder"].run(None, _feed(sessions["shape_decoder"], vals))
    if "generator" in sessions and grid is not None:
        vals["grid"] = grid
        out["gen_points"], out["gen_normals"] = sessions["generator"].run(None, _feed(sessions["generator"], vals))
    return out


@torch.no_grad()
def run_torch(model, inputs: dict[str, np.ndarray], grid: np.ndarray | None) -> dict[str, np.ndarray]:
    """The reference: the original model's modules on the same inputs."""
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}
    pc = model.pose_encoder(t["cano_verts"], t["posed_verts"])
    pts, nml = model.decoder(pc, t["cano_verts"], t["posed_verts"], t["vtransf"], t["code_global"], t["code_local"])
    out = {"pose_code": pc.numpy(), "points": pts.numpy(), "normals": nml.numpy()}
    if model.generator is not None and grid is not None:
        gp, gn = model.generator(t["cano_verts"], t["posed_verts"], t["code_global"], torch.from_numpy(grid))
        out["gen_points"], out["gen_normals"] = gp.numpy(), gn.numpy()
    return out


def _maxdiff(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        raise AssertionError(f"shape {a.shape} != {b.shape}")
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max()) if a.size else 0.0


def compare(model, sessions: dict, frames: list[Frame], code_global: np.ndarray, code_local: np.ndarray,
            default_m: int | None, num_patches: int, num_generated: list[int]) -> dict:
    """Max |torch - onnx| per output over the batched run and each frame alone.

    Returns:
        dict with max_abs_points_m, max_abs_normals (all points and normals, chained), per-graph
        maxima (``graphs``), batch sizes, frame names.
    """
    if len(frames) < 1:
        raise ValueError("parity needs at least one frame")
    runs = []
    batch = frames if len(frames) >= 2 else frames * 2  # B >= 2 in the batched run
    runs.append((batch, unit_grid(default_m) if default_m else None))
    for f in frames:
        m = max(1, num_generated[f.garment] // num_patches) if num_patches else None
        runs.append(([f], unit_grid(m) if m else None))
    worst: dict[str, float] = {}
    per_graph: dict[str, float] = {}
    for fs, grid in runs:
        x = batch_inputs(fs, code_global, code_local)
        ref = run_torch(model, x, grid)
        chained = run_onnx(sessions, x, grid)
        isolated = run_onnx(sessions, x, grid, pose_code=ref["pose_code"])
        for k, v in ref.items():
            worst[k] = max(worst.get(k, 0.0), _maxdiff(chained[k], v))
        g = {"pose_encoder": _maxdiff(isolated["pose_code"], ref["pose_code"]),
             "shape_decoder": max(_maxdiff(isolated["points"], ref["points"]),
                                  _maxdiff(isolated["normals"], ref["normals"]))}
        if "gen_points" in ref:
            g["generator"] = max(_maxdiff(isolated["gen_points"], ref["gen_points"]),
                                 _maxdiff(isolated["gen_normals"], ref["gen_normals"]))
        for k, v in g.items():
            per_graph[k] = max(per_graph.get(k, 0.0), v)
    pts = max(worst["points"], worst.get("gen_points", 0.0))
    nml = max(worst["normals"], worst.get("gen_normals", 0.0))
    return {"max_abs_points_m": pts, "max_abs_normals": nml, "max_abs_pose_code": worst["pose_code"],
            "outputs": worst, "graphs_alone": per_graph, "batch_sizes": sorted({len(fs) for fs, _ in runs}),
            "frames": [f.name for f in frames], "tolerance": {"points_m": TOL_POINTS_M, "normals": TOL_NORMALS},
            "passed": bool(pts <= TOL_POINTS_M and nml <= TOL_NORMALS)}
