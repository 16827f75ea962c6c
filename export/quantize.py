"""The bundle's variants: int8 (dynamic quantisation of MatMul/Gemm) and fp16 (GPU only).

int8 -- ``onnxruntime.quantization.quantize_dynamic`` on the MatMul/Gemm nodes whose second input
is a constant (the Linear layers): weights int8 (QInt8, per tensor), activations quantised at run
time.  MatMuls between two activations (the vtransf rotations of offsets and normals) stay fp32,
and so does every gather, reduction and normalisation.  The serving facts measured here: MatMul
int8 ran 3.6x faster than fp32 on this CPU, while ConvInteger (1x1 Conv) was slower, which is why
the per-point MLPs are Linear layers.

fp16 -- the Linear layers (MatMul/Gemm with constant weights) in float16, everything else in
float32, by a small cast pass of our own (:func:`convert_fp16`; onnxconverter-common is not
installed, and onnxruntime's whole-graph converter put the body geometry in float16).  It is a GPU
variant (tensor-core GEMMs): fp16 ran 2x slower than fp32 on this CPU (serving facts 2.5), so no
speed ratio is claimed; the export checks its accuracy against fp32 on the CPU provider and
records it, or leaves the variant out and says why.

:func:`evaluate_variant` measures what the manifest records for a variant, through the service's
engine (:class:`service.inference.Engine` on the staged bundle, one per graph set, every merged
point): max |variant - fp32| on the parity frames, the change of the chamfer distance against the
GT scans (or, without GT, the chamfer distance between the variant's and fp32's clouds), and the
speed ratio fp32 / variant of the three graphs (the engine's own stage timings) on one frame (one
measurement in one process; never asserted in tests).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .parity import Frame, prepared
from drape.bundle_format import GRAPH_NAMES
from drape.metrics import chamfer

INT8_OPS = ("MatMul", "Gemm")
#: graphs the int8 variant quantises; the generator stays fp32 (the loader falls back to it):
#: its outputs are absolute positions through AdaIN and tanh, and int8 weights moved its points by
#: 1-4 cm on the cpu-preset model (the decoder's 0.01-scaled offsets by < 0.1 mm), for about a
#: tenth of the compute
INT8_GRAPHS = ("pose_encoder", "shape_decoder")


def constant_weight_nodes(model, op_types=INT8_OPS) -> list[str]:
    """Names of the ``op_types`` nodes whose second input is an initializer or a Constant."""
    consts = {i.name for i in model.graph.initializer}
    consts |= {o for n in model.graph.node if n.op_type == "Constant" for o in n.output}
    return [n.name for n in model.graph.node if n.op_type in op_types and len(n.input) > 1 and n.input[1] in consts]


def quantize_int8(src: Path, dst: Path) -> dict:
    """Write the int8 variant of one graph; returns {"quantized_nodes": n, "candidates": m}."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(src))
    for i, n in enumerate(model.graph.node):  # the quantiser selects nodes by name
        if not n.name:
            n.name = f"node_{n.op_type}_{i}"
    nodes = constant_weight_nodes(model)
    named = dst.with_name(dst.stem + ".named.onnx")
    onnx.save(model, str(named))
    dst.parent.mkdir(parents=True, exist_ok=True)
    quiet = logging.getLogger()
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # "consider pre-processing": the graphs are already constant-folded
    try:
        quantize_dynamic(str(named), str(dst), op_types_to_quantize=list(INT8_OPS), nodes_to_quantize=nodes,
                         per_channel=False, reduce_range=False, weight_type=QuantType.QInt8)
    finally:
        quiet.setLevel(level)
        named.unlink(missing_ok=True)
    q = onnx.load(str(dst))
    onnx.checker.check_model(q)
    done = sum(1 for n in q.graph.node if n.op_type in ("MatMulInteger", "DynamicQuantizeMatMul", "ConvInteger",
                                                      "MatMulIntegerToFloat"))
    return {"quantized_nodes": int(done), "candidates": len(nodes)}


def convert_fp16(src: Path, dst: Path) -> dict:
    """Write the fp16 variant of one graph: MatMul/Gemm with float16 weights computing in float16,
    everything else (gathers, geometry, norms, activations, AdaIN statistics) in float32.

    A small pass of our own: each MatMul/Gemm whose weight is a constant gets float16 weights
    (and bias), a Cast of its activation input to float16 before it and a Cast of its result back
    to float32 after it.  The graph's inputs and outputs stay float32.  (onnxruntime's
    ``float16.convert_float_to_float16`` converts the whole graph: posed coordinates in float16
    moved body points by 1 mm and generated points by 2 cm here; with an op block list it produced
    NaNs.)
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(src))
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    users: dict[str, int] = {}
    for n in g.node:
        for i in n.input:
            users[i] = users.get(i, 0) + 1
    converted: dict[str, str] = {}

    def half(name: str) -> str:
        if name not in converted:
            a = numpy_helper.to_array(inits[name]).astype(np.float16)
            t = numpy_helper.from_array(a, f"{name}__fp16")
            g.initializer.append(t)
            converted[name] = t.name
        return converted[name]

    new_nodes, count = [], 0
    for n in g.node:
        weight = n.input[1] if len(n.input) > 1 else ""
        if n.op_type in INT8_OPS and weight in inits and inits[weight].data_type == TensorProto.FLOAT:
            x16 = f"{n.name or n.output[0]}__in16"
            new_nodes.append(helper.make_node("Cast", [n.input[0]], [x16], to=TensorProto.FLOAT16,
                                              name=f"{x16}_cast"))
            ins = [x16, half(weight)]
            if len(n.input) > 2 and n.input[2]:
                bias = n.input[2]
                if bias not in inits:
                    raise ValueError(f"{n.name}: Gemm bias is not a constant")
                ins.append(half(bias))
            y16 = f"{n.output[0]}__out16"
            m = onnx.NodeProto()
            m.CopyFrom(n)
            del m.input[:]
            m.input.extend(ins)
            m.output[0] = y16
            new_nodes.append(m)
            new_nodes.append(helper.make_node("Cast", [y16], [n.output[0]], to=TensorProto.FLOAT,
                                              name=f"{y16}_cast"))
            count += 1
        else:
            new_nodes.append(n)
    del g.node[:]
    g.node.extend(new_nodes)
    still_used = {i for n in g.node for i in n.input}
    keep = [i for i in g.initializer if i.name in still_used]
    del g.initializer[:]
    g.initializer.extend(keep)
    dst.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(dst))
    onnx.checker.check_model(onnx.load(str(dst)), full_check=True)
    return {"fp16_matmuls": count}


# ----------------------------------------------------------------------------- measurements


def evaluate_variant(fp32, variant, frames: list[Frame], timing_runs: int = 5, time_it: bool = True) -> dict:
    """What the manifest records for a variant (see the module docstring).

    Args:
        fp32, variant: :class:`service.inference.Engine` on the same bundle, precision fp32 and the
            variant's (graphs the variant leaves out run in fp32, as in the service).
        frames: parity frames with their world-frame bodies (GT scans used when present; they are
            in the normalised frame, so the clouds are compared there).
        timing_runs: timed runs per variant after one warm-up (median).
    """
    from drape.metrics import cd_nml

    worst_p = worst_n = 0.0
    cd_ref, cd_var, cd_between = [], [], []
    for f in frames:
        (a,), (b,) = fp32.run([prepared(fp32, f)]), variant.run([prepared(variant, f)])
        worst_p = max(worst_p, float(np.abs(a.points - b.points).max()))
        worst_n = max(worst_n, float(np.abs(a.normals - b.normals).max()))
        pa, pb = a.frame.to_local(a.points), b.frame.to_local(b.points)
        cd_between.append(chamfer(pa, pb))
        if f.scan_pc is not None:
            cd_ref.append(cd_nml(pa, a.frame.dirs_to_local(a.normals), f.scan_pc, f.scan_n)[0])
            cd_var.append(cd_nml(pb, b.frame.dirs_to_local(b.normals), f.scan_pc, f.scan_n)[0])
    out = {"max_abs_points_m": worst_p, "max_abs_normals": worst_n,
           "cd_to_fp32_m2": float(np.mean(cd_between)), "frames": len(frames)}
    if cd_ref:
        r, v = float(np.mean(cd_ref)), float(np.mean(cd_var))
        out.update(cd_change=(v - r) / r if r > 0 else 0.0, cd_fp32_1e4m2=r * 1e4, cd_variant_1e4m2=v * 1e4,
                   cd_reference="GT scans of the frames (POP protocol CD, no FPS)")
    else:
        out.update(cd_change=None, cd_reference="no GT frames (no --data): see cd_to_fp32_m2")
    if time_it:
        t_ref = _median_time(fp32, frames[0], timing_runs)
        t_var = _median_time(variant, frames[0], timing_runs)
        out.update(speed_ratio=t_ref / t_var, seconds_fp32=t_ref, seconds_variant=t_var,
                   timing=f"median of {timing_runs} engine runs on one frame (B=1, every merged point), the three "
                          f"graphs' stage times, one process, after a warm-up run; a ratio > 1 means the variant "
                          f"is faster")
    return out


def _median_time(engine, f: Frame, runs: int) -> float:
    """Median seconds of the graphs' stages of ``engine.run`` on one frame."""
    frame = prepared(engine, f)
    engine.run([frame])  # warm-up
    ts = []
    for _ in range(max(1, runs)):
        (o,) = engine.run([frame])
        ts.append(sum(o.timings_ms.get(g, 0.0) for g in GRAPH_NAMES) / 1e3)
    return float(np.median(ts))
