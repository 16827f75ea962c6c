"""``drape export``: a trained run -> an ONNX model bundle (docs/BUNDLE.md).

    drape export RUN --out BUNDLE [--data DIR] [--int8] [--fp16] [--name NAME] [--force]
                 [--frames N] [--examples E] [--opset 18] [--exporter dynamo|torchscript]

Steps: rebuild the model from ``RUN`` (``models.train.load_run``: checkpoint.pt, template.npz,
tables.npz), fold BatchNorm and fuse the generator's patches (:mod:`export.graphs`), export the
three graphs with a dynamic batch axis ``B`` (traced at B = 2; the generator's grid has a dynamic
``M``), check them with ``onnx.checker``, compare them with PyTorch on held-out frames
(:mod:`export.parity`: test split of ``--data``, else the example bodies), write the codes,
template and examples, the requested variants (:mod:`export.quantize`) and the manifest, load the
result with the service's loader, and only then move the folder to ``BUNDLE``.  A bundle that
fails parity (1e-4 m on points, 1e-3 on normals) or verification is not written.

Exporters: ``dynamo`` (default; ``torch.onnx.export(..., dynamo=True)``, the supported path in
torch 2.13) or ``torchscript`` (the legacy tracer, deprecated in torch but about 30x faster; the
test helper uses it).  Both go through the same post-processing, checks and parity.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from .bundle_writer import (build_manifest, garment_entries, publish, staging_dir, write_codes, write_examples,
                            write_manifest, write_template)
from .graphs import GRAPH_NAMES, export_modules, graph_specs
from .parity import batch_inputs, compare, frames_from_data, frames_from_examples, trivial_examples
from .stable import write_stable
from drape.bundle_format import grid_shape, sha256_file, unit_grid
from service.bundle import Bundle

DEFAULT_OPSET = 18
EXPORTERS = ("dynamo", "torchscript")
_DTYPES = {"float32": 1, "int64": 7}


class ExportError(RuntimeError):
    """The export failed a check; nothing was written to the destination."""


# ------------------------------------------------------------------------------------- one graph


def to_onnx(module: torch.nn.Module, args: tuple, spec: dict, path: Path, exporter: str = "dynamo",
            opset: int = DEFAULT_OPSET, name: str = "graph"):
    """Export one module to ``path`` with the names and dynamic axes of ``spec``; returns the ModelProto."""
    import onnx

    in_names = [t.name for t in spec["inputs"]]
    out_names = [t.name for t in spec["outputs"]]
    if exporter == "dynamo":
        from torch.export import Dim

        dims = {"B": Dim("B", min=1, max=1 << 16), "M": Dim("M", min=1, max=1 << 22),
                "R": Dim("R", min=1, max=1 << 16), "Mq": Dim("Mq", min=1, max=1 << 22)}
        dynamic_shapes = {t.name: {a: dims[d] for a, d in enumerate(t.shape) if isinstance(d, str)}
                          for t in spec["inputs"]}
        from onnxscript import ir
        import onnxscript.optimizer as oso

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # optimize=False: the default optimizer's no-op rewrite rule "x + 0 -> x" also matches
            # "x + 1e-12" (onnxscript 0.7.2), dropping the epsilon of the normalisations, which
            # changes the normals of degenerate triangles (caught by parity on the Anny template).
            # Only constant folding and dead-node removal are applied; ONNX Runtime does the rest.
            prog = torch.onnx.export(module, args, None, dynamo=True, opset_version=opset, input_names=in_names,
                                     output_names=out_names, dynamic_shapes=dynamic_shapes, external_data=False,
                                     optimize=False, verbose=False)
            model = prog.model
            if len(model.functions):
                oso.inline(model)
            oso.fold_constants(model)
            oso.remove_unused_nodes(model)
        proto = ir.serde.serialize_model(model)
    elif exporter == "torchscript":
        axes = {t.name: {a: d for a, d in enumerate(t.shape) if isinstance(d, str)}
                for t in list(spec["inputs"]) + list(spec["outputs"])}
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, buf, dynamo=False, opset_version=opset, input_names=in_names,
                              output_names=out_names, dynamic_axes=axes, do_constant_folding=True)
        proto = onnx.load_from_string(buf.getvalue())
    else:
        raise ValueError(f"exporter must be one of {EXPORTERS}, got {exporter!r}")
    finalize(proto, spec, name, opset)
    onnx.save(proto, str(path))
    return proto


def finalize(proto, spec: dict, name: str, opset: int) -> None:
    """Give the graph exactly the documented interface and check it.

    Inputs in the documented order (an input the tracer dropped because the graph does not use it
    is put back: an unused input is valid ONNX and keeps the interface documented), every input and
    output with its documented dtype and shape (``B``, ``M``, ``KM`` as dimension names), no stale
    intermediate shape annotations, only the standard operator domain, no control flow; then
    ``onnx.checker.check_model(full_check=True)``.
    """
    import onnx
    from onnx import helper

    g = proto.graph
    inits = {i.name for i in g.initializer}
    present = {v.name: v for v in g.input if v.name not in inits}
    new_inputs = []
    for t in spec["inputs"]:
        v = present.get(t.name) or helper.make_tensor_value_info(t.name, _DTYPES[t.dtype], list(t.shape))
        new_inputs.append(v)
    extra = [n for n in present if n not in {t.name for t in spec["inputs"]}]
    if extra:
        raise ExportError(f"{name}: the exported graph has undocumented inputs {extra}")
    rest = [v for v in g.input if v.name in inits]
    del g.input[:]
    g.input.extend(new_inputs + rest)
    outs = {v.name: v for v in g.output}
    if [v.name for v in g.output] != [t.name for t in spec["outputs"]]:
        raise ExportError(f"{name}: outputs {[v.name for v in g.output]} != {[t.name for t in spec['outputs']]}")
    for vi_list, specs in ((new_inputs, spec["inputs"]), ([outs[t.name] for t in spec["outputs"]], spec["outputs"])):
        for v, t in zip(vi_list, specs):
            tt = v.type.tensor_type
            tt.elem_type = _DTYPES[t.dtype]
            tt.shape.Clear()
            for d in t.shape:
                dim = tt.shape.dim.add()
                if isinstance(d, str):
                    dim.dim_param = d
                else:
                    dim.dim_value = int(d)
    del g.value_info[:]
    g.name = name
    proto.doc_string = f"drape {name} (docs/BUNDLE.md)"
    domains = {o.domain for o in proto.opset_import} | {n.domain for n in g.node}
    if domains - {"", "ai.onnx"}:
        raise ExportError(f"{name}: non-standard operator domains {sorted(domains - {'', 'ai.onnx'})}")
    std = [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")]
    if std != [opset]:
        raise ExportError(f"{name}: exported opset {std}, wanted {opset}")
    loops = {n.op_type for n in g.node} & {"Loop", "If", "Scan"}
    if loops:
        raise ExportError(f"{name}: control flow in the graph ({sorted(loops)})")
    onnx.checker.check_model(proto, full_check=True)


# ------------------------------------------------------------------------------------- bundle


def _metrics(eval_json: Path | None, step: int) -> dict:
    if eval_json is None or not eval_json.is_file():
        return {}
    res = json.loads(eval_json.read_text())
    out = {k: res[k] for k in ("overall", "garments", "units", "split", "num_points", "step", "variant")
           if k in res}
    out["file"] = str(eval_json)
    if res.get("step") is not None and int(res["step"]) != int(step):
        out["warning"] = f"evaluated at step {res['step']}, the checkpoint is at step {step}"
    return out


def export_bundle(run: str | Path, out: str | Path, *, data: str | Path | None = None, int8: bool = False,
                  fp16: bool = False, name: str | None = None, force: bool = False, frames: int = 4,
                  examples: int = 4, opset: int = DEFAULT_OPSET, exporter: str = "dynamo",
                  eval_json: str | Path | None = None, threads: int = 0, timing_runs: int = 5,
                  time_variants: bool = True, generated: dict[str, int] | None = None, even: bool = False,
                  plan_frames: int = 8, plan_grid_share: float = 0.0, log=None) -> dict:
    """Export a run folder to a bundle folder; returns the manifest.  See the module docstring.

    ``generated``: {garment: points} the generator makes for a garment in this bundle instead of the
    checkpoint's count (a multiple of the patch count K; the generator reads any grid).  The default
    bundle's floor dress serves 24,576 rather than 32,768: the stable selection threw 29 % of the
    32,768 away, and scored through the service the smaller count is closer to the scans
    (docs/PERFORMANCE.md, round 7).

    ``even``: the generator graph decodes sampling plans (:mod:`export.sampling_plan`), one per
    garment, chosen on ``plan_frames`` training frames of ``data`` so that its points are even on the
    garment instead of as dense as each patch is stretched; the plans go to ``plans.npz``.

    Raises:
        ExportError: parity or a check failed (nothing written to ``out``).
        FileExistsError: ``out`` exists and ``force`` is off.
    """
    from models.config import to_dict
    from models.precompute import template_digest
    from models.train import load_run

    log = log or (lambda msg: print(f"drape export: {msg}", file=sys.stderr, flush=True))
    run, out = Path(run), Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force to replace it")
    if exporter not in EXPORTERS:
        raise ValueError(f"exporter must be one of {EXPORTERS}, got {exporter!r}")
    model, ckpt = load_run(run)
    tpl, cfg = ckpt["template"], ckpt["cfg"]
    garments = ckpt["garments"]
    names = [g["name"] for g in garments]
    K = model.cfg.generator.num_patches if model.generator is not None else 0
    garments, changed = with_generated(garments, generated or {}, K)
    code_global = model.codes.global_codes.detach().numpy().astype(np.float32)
    code_local = model.codes.local_codes.detach().numpy().astype(np.float32)
    cut_maps = model.cut_labels.numpy().astype(np.uint8)
    default_m = max(1, cfg.train.generated_points // K) if K else None

    stage = staging_dir(out)
    try:
        # held-out frames and example bodies
        if data is not None:
            fr, ex = frames_from_data(data, tpl, names, max(frames, examples), motion=cfg.model.motion)
            parity_frames, source = fr[:frames], f"{data} (test split)"
            ex = {k: (v[:examples] if k != "cano_verts" else v) for k, v in ex.items()}
        else:
            ex = trivial_examples(tpl)
            parity_frames, source = frames_from_examples(ex, tpl, len(names)), "example bodies (no --data)"
        log(f"{len(parity_frames)} parity frames from {source}")

        # the graphs
        if even and (K == 0 or data is None):
            raise ValueError("--even-sampling needs a model with a generator and --data (the plans are "
                             "chosen on its training frames)")
        specs = graph_specs(model, even)
        modules = export_modules(model, even)
        trace = parity_frames[:2] if len(parity_frames) >= 2 else parity_frames * 2  # B = 2
        x = {k: torch.from_numpy(v) for k, v in batch_inputs(trace, code_global, code_local, cfg.model.motion).items()}
        vel = (x["velocity"],) if cfg.model.motion else ()  # a motion model's graphs take the velocity last
        with torch.no_grad():
            pose_code = modules["pose_encoder"](x["cano_verts"], x["posed_verts"], *vel)
        args = {"pose_encoder": (x["cano_verts"], x["posed_verts"], *vel),
                "shape_decoder": (pose_code, x["cano_verts"], x["posed_verts"], x["vtransf"], x["code_global"],
                                  x["code_local"]),
                "generator": (x["cano_verts"], x["posed_verts"], x["code_global"],
                              torch.from_numpy(_grid(default_m or 1)), *vel)}
        if even:
            from drape.sampling import stats_grid, stats_grid_shape

            stats = stats_grid(default_m)
            g0 = _grid(default_m)
            args["generator"] = (x["cano_verts"], x["posed_verts"], x["code_global"], torch.from_numpy(stats),
                                 torch.from_numpy(np.ascontiguousarray(np.broadcast_to(g0, (K,) + g0.shape))),
                                 torch.arange(K), *vel)
        files = {}
        for g in GRAPH_NAMES:
            if g not in modules:
                continue
            files[g] = f"{g}.onnx"
            to_onnx(modules[g], args[g], specs[g], stage / files[g], exporter, opset, g)
            log(f"{files[g]}: {(stage / files[g]).stat().st_size / 2 ** 20:.2f} MB ({exporter})")

        # the files, and a first manifest (no parity yet) so that the service's loader and engine can run
        template = write_template(tpl, stage)
        template["digest"] = template_digest(tpl)
        codes = write_codes(code_global, code_local, cut_maps, stage)
        examples_entry = write_examples(ex, stage, source)
        graphs = {g: {"file": f, "sha256": sha256_file(stage / f),
                      "inputs": [t.to_json() for t in specs[g]["inputs"]],
                      "outputs": [t.to_json() for t in specs[g]["outputs"]],
                      "bytes": (stage / f).stat().st_size} for g, f in files.items()}
        generator = None
        if K:
            generator = {"patches": K, "default_grid": list(grid_shape(default_m)), "points_per_patch": default_m,
                         "grid": "service.bundle.unit_grid(M) == models.networks.unit_grid(M); K*M points out"}
        if even:
            rows, cols = stats_grid_shape(default_m)
            generator["stats_grid"] = {"reference": int(default_m), "rows": int(rows), "cols": int(cols)}
            generator["plans"] = write_plans(modules["generator"].gen, data, tpl, garments, code_global,
                                             stats, stage, plan_frames, plan_grid_share, log)
        ck = run / "checkpoint.pt" if (run / "checkpoint.pt").exists() else run / "weights.pt"
        training = {"preset": cfg.preset, "variant": ckpt["variant"], "data": str(data) if data else None,
                    "checkpoint": str(ck), "checkpoint_sha256": sha256_file(ck),
                    "step": int(ckpt["step"]), "garments": names,
                    # the architecture (a distilled generator's widths differ from the preset's): what
                    # drape bench rebuilds in PyTorch to compare like for like
                    "model": to_dict(cfg)["model"],
                    "metrics": _metrics(Path(eval_json) if eval_json else run / "eval.json", ckpt["step"])}
        extra = {
            "normalisation": {"function": "drape.normalise.body_frame", "undo_yaw": True,
                              "note": "graphs take and give the normalised body frame"},
            "export": {"exporter": exporter, "torch_version": torch.__version__,
                       **({"generated": changed} if changed else {}),
                       "onnx_version": __import__("onnx").__version__,
                       "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")},
        }

        def manifest_with(parity: dict, variants: dict, skipped: dict) -> dict:
            m = build_manifest(name=name or out.name, template=template, garments=garment_entries(garments, K),
                               codes=codes, generator=generator, num_output_points=cfg.eval.num_points,
                               graphs=graphs, variants=variants, opset=opset, parity=parity, training=training,
                               examples=examples_entry, extra={**extra, "variants_left_out": skipped} if skipped
                               else extra)
            write_manifest(m, stage)
            return m

        manifest_with({}, {}, {})

        # parity: PyTorch against the service's engine on the staged bundle
        fp32 = _engine(stage, "fp32", threads)
        parity = compare(model, fp32, parity_frames, ckpt["variant"])
        parity["source"] = source
        log(f"parity: points {parity['max_abs_points_m']:.2e} m, normals {parity['max_abs_normals']:.2e} "
            f"(limits {parity['tolerance']['points_m']:g}, {parity['tolerance']['normals']:g})")
        if not parity["passed"]:
            raise ExportError(f"parity failed: max |torch - onnx| {parity['max_abs_points_m']:.3e} m on points, "
                              f"{parity['max_abs_normals']:.3e} on normals (limits 1e-4 m, 1e-3); "
                              f"per output {parity['outputs']}")

        # the default body's stable subsets, chosen once here on the reference path (export.stable)
        extra["stable"] = write_stable(stage, fp32)
        manifest_with(parity, {}, {})

        # variants
        variants, skipped = {}, {}
        for vname, wanted in (("int8", int8), ("fp16", fp16)):
            if not wanted:
                continue
            try:
                variants[vname] = _variant(vname, stage, files, fp32, parity_frames, threads, timing_runs,
                                           time_variants, lambda v: manifest_with(parity, v, skipped), variants)
                v = variants[vname]
                log(f"{vname}: max |{vname} - fp32| points {v['max_abs_points_m']:.2e} m, normals "
                    f"{v['max_abs_normals']:.2e}, cd_change {v['cd_change']}, speed ratio {v.get('speed_ratio')}")
            except _VariantUnavailable as e:
                variants.pop(vname, None)
                shutil.rmtree(stage / vname, ignore_errors=True)
                skipped[vname] = str(e)
                log(f"{vname}: left out ({e})")

        manifest = manifest_with(parity, variants, skipped)
        Bundle.load(stage)  # exactly what the service will check
        publish(stage, out, force)
        total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        log(f"wrote {out} ({total / 2 ** 20:.2f} MB)")
        return manifest
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)


def write_plans(fg, data, tpl, garments: list[dict], code_global: np.ndarray, stats: np.ndarray, stage: Path,
                frames: int, grid_share: float, log) -> dict:
    """``plans.npz`` in ``stage``: each generated garment's plan (:func:`export.sampling_plan.build`)
    on ``frames`` of its training frames (seeded); returns the manifest entry."""
    from drape.sampling import PLANS_FILE, save

    from .sampling_plan import CANDIDATES, ROW, build, training_poses

    plans, counts = {}, {}
    for i, g in enumerate(garments):
        n = int(g["num_generated"])
        posed = training_poses(data, g["name"], tpl, frames, seed=i) if n else None
        if posed is None:
            continue
        plans[g["name"]] = p = build(fg, posed, code_global[i], n, stats, grid_share=grid_share)
        counts[g["name"]] = np.bincount(p.patch, minlength=fg.K).tolist()
        log(f"plan {g['name']}: {n} points in {len(p.query)} rows of {p.query.shape[1]}, per patch {counts[g['name']]}")
    save(stage / PLANS_FILE, plans)
    return {"file": PLANS_FILE, "sha256": sha256_file(stage / PLANS_FILE), "frames": int(frames),
            "candidates": CANDIDATES, "row": ROW, "grid_share": float(grid_share), "points_per_patch": counts,
            "rule": f"export.sampling_plan: farthest point sampling of a {CANDIDATES} x {CANDIDATES} midpoint lattice "
                    "per patch on its mean position over training frames, from the unit grid of grid_share of the points"}


def _grid(m: int) -> np.ndarray:

    return unit_grid(m)


class _VariantUnavailable(RuntimeError):
    pass


def _engine(stage: Path, precision: str, threads: int):
    """The service's engine on the staged bundle (verified by the service's loader), ORT CPU."""
    from service.backends import create_backend
    from service.inference import Engine

    # the graphs are what parity checks: every body point decoded, also the never-clothed parts that
    # the service serves as the posed surface by default (Engine's fixed_points)
    return Engine(Bundle.load(stage), create_backend("cpu", threads=threads), precision=precision,
                  fixed_points="decoder")


def _variant(vname, stage, files, fp32, frames, threads, timing_runs, time_it, write, done) -> dict:
    """Write one variant's graphs, stage a manifest naming them, and measure it through the engine
    (:func:`export.quantize.evaluate_variant`) against the fp32 engine ``fp32``."""
    from .quantize import INT8_GRAPHS, convert_fp16, evaluate_variant, quantize_int8

    (stage / vname).mkdir(exist_ok=True)
    entries, info = {}, {}
    for g, f in files.items():
        if vname == "int8" and g not in INT8_GRAPHS:
            continue
        dst = stage / vname / f
        try:
            info[g] = quantize_int8(stage / f, dst) if vname == "int8" else convert_fp16(stage / f, dst)
        except Exception as e:  # noqa: BLE001 - report which graph and why
            raise _VariantUnavailable(f"{g}: conversion failed ({type(e).__name__}: {e})") from e
        entries[g] = {"file": f"{vname}/{f}", "sha256": sha256_file(dst), "bytes": dst.stat().st_size, **info[g]}
    write({**done, vname: {"graphs": entries}})  # graphs the variant leaves out run in fp32, as in the service
    try:
        engine = _engine(stage, vname, threads)
    except Exception as e:  # noqa: BLE001
        if vname == "fp16":
            raise _VariantUnavailable(f"ONNX Runtime's CPU provider cannot run it here ({str(e)[:200]}); "
                                      f"the fp16 variant is for GPU providers and was not validated") from e
        raise
    res = evaluate_variant(fp32, engine, frames, timing_runs, time_it=time_it and vname == "int8")
    res = {"graphs": entries, **res}
    if vname == "int8":
        res["method"] = ("onnxruntime.quantization.quantize_dynamic, MatMul/Gemm with constant weights, QInt8 "
                         "weights per tensor, activations quantised at run time")
        res["device"] = "cpu"
        kept = [g for g in files if g not in entries]
        if kept:
            res["fp32_graphs"] = kept
            res["fp32_graphs_reason"] = ("the generator's outputs are absolute positions through AdaIN and tanh: int8 "
                                         "weights moved its points by centimetres; it is about a tenth of the compute")
    else:
        res["method"] = ("MatMul/Gemm with constant weights in float16 (Cast in and out), everything else "
                         "float32 (export.quantize.convert_fp16)")
        res["device"] = "gpu"
        res["speed_ratio"] = None
        res["note"] = ("for CUDA/TensorRT providers; accuracy checked here on the CPU provider, speed not measured "
                       "(fp16 is slower than fp32 on CPUs)")
    return res


def with_generated(garments: list[dict], generated: dict[str, int], K: int) -> tuple[list[dict], dict]:
    """The checkpoint's garment records with the generator point counts of ``generated`` ({name:
    points}) -> (records, {name: {"checkpoint": old, "bundle": new}} of the changed ones).

    Raises:
        ValueError: an unknown garment, a model without a generator, or a count that is not a positive
            multiple of the K patches.
    """
    names = [g["name"] for g in garments]
    unknown = sorted(set(generated) - set(names))
    if unknown:
        raise ValueError(f"--generated: unknown garments {unknown}; the run has {names}")
    if generated and not K:
        raise ValueError("--generated: this model has no generator")
    out, changed = [], {}
    for g in garments:
        n = generated.get(g["name"])
        if n is None or int(n) == int(g["num_generated"]):
            out.append(g)
            continue
        if isinstance(n, bool) or int(n) != n or n < K or n % K:
            raise ValueError(f"--generated {g['name']}: points must be a positive multiple of the {K} patches, got {n}")
        changed[g["name"]] = {"checkpoint": int(g["num_generated"]), "bundle": int(n)}
        out.append({**g, "num_generated": int(n)})
    return out, changed


def parse_generated(items: list[str] | None) -> dict[str, int]:
    """``["floor_dress=24576", ...]`` -> {name: points} (ValueError naming the bad item)."""
    out = {}
    for item in items or []:
        name, sep, n = item.partition("=")
        if not sep or not name or not n.strip().isdigit():
            raise ValueError(f"--generated must be GARMENT=POINTS (e.g. floor_dress=24576), got {item!r}")
        out[name.strip()] = int(n)
    return out


# ------------------------------------------------------------------------------------- cli


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run folder of drape train (checkpoint.pt, template.npz, tables.npz)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--data", help="dataset folder: parity frames and examples from its test split")
    p.add_argument("--int8", action="store_true", help="add the int8 variant (dynamic quantisation of MatMul/Gemm)")
    p.add_argument("--fp16", action="store_true", help="add the fp16 variant (for GPU providers)")
    p.add_argument("--name", help="bundle name in the manifest (default: the folder name)")
    p.add_argument("--force", action="store_true", help="replace an existing bundle folder")
    p.add_argument("--frames", type=int, default=4, help="parity / variant frames (default 4)")
    p.add_argument("--examples", type=int, default=4, help="example bodies from --data (default 4)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset, >= 18 (default {DEFAULT_OPSET})")
    p.add_argument("--exporter", choices=EXPORTERS, default="dynamo", help="torch.onnx exporter (default dynamo)")
    p.add_argument("--eval", dest="eval_json", help="eval JSON of the run (default RUN/eval.json if present)")
    p.add_argument("--threads", type=int, default=0, help="torch and ONNX Runtime threads (default: theirs)")
    p.add_argument("--timing-runs", type=int, default=5, help="timed runs for a variant's speed ratio")
    p.add_argument("--generated", action="append", metavar="GARMENT=POINTS",
                   help="points the generator makes for a garment in this bundle (a multiple of its patch "
                        "count; default: the checkpoint's); repeatable")
    p.add_argument("--even-sampling", action="store_true",
                   help="a sampling plan per garment (export.sampling_plan): generated points even on the garment, "
                        "chosen on training frames of --data")
    p.add_argument("--plan-frames", type=int, default=8, help="training frames a plan is chosen on (default 8)")
    p.add_argument("--plan-grid-share", type=float, default=0.0,
                   help="share of a plan's points left on the regular grid (the model's own density); FPS "
                        "spends the rest where they are farthest from those (default 0: all even)")


def run(args: argparse.Namespace) -> int:
    if args.opset < 18:
        print("drape export: --opset must be 18 or newer", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        export_bundle(args.run, args.out, data=args.data, int8=args.int8, fp16=args.fp16, name=args.name,
                      force=args.force, frames=args.frames, examples=args.examples, opset=args.opset,
                      exporter=args.exporter, eval_json=args.eval_json, threads=args.threads,
                      timing_runs=args.timing_runs, generated=parse_generated(args.generated),
                      even=args.even_sampling, plan_frames=args.plan_frames,
                      plan_grid_share=args.plan_grid_share)
    except (ExportError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"drape export: {e}", file=sys.stderr)
        return 1
    return 0
