"""Graph-level rewrites of ONNX graphs (ONNX in, ONNX out, the weights untouched).

numpy + onnx (imported when called): the exporter applies them to bundle graphs
(``export.rewrite``), the OpenVINO backend to the bytes it compiles.  The reference twin of every
rewrite is the graph it starts from (``tests/test_rewrite.py`` runs both):

* :func:`gather_points` -- the shape decoder decodes only the body points it is asked for: a new
  input ``point_idx`` (Q,) int64 selects rows of the baked per-point tables (``point_tri``,
  ``point_bary``, ``point_free`` or their constant-folded forms) before anything else, so every
  per-point tensor, the MLP included, has Q rows instead of P, and the outputs are (B, Q, 3).
  ``new(.., idx) == old(..)[:, idx]`` exactly (same arithmetic per row).
* :func:`fuse_softplus` -- the export form of softplus ``max(x, log(1 + exp(min(x, 15))))`` (five
  element-wise nodes: Clip, Exp, Add, Log, Max) becomes one ``Softplus`` node, which OpenVINO
  fuses into the preceding MatMul (one pass instead of five over a (Q, 128) tensor).  ONNX
  Runtime's CPU Softplus kernel is slower than the five-op chain (docs/PERFORMANCE.md), so only the
  OpenVINO backend applies it, at load time.  Max difference: about 1e-7 per value.
"""

from __future__ import annotations

import numpy as np

#: the shape decoder's baked per-body-point tables (models.networks.ShapeDecoder buffers)
POINT_TABLES = ("point_tri", "point_bary", "point_free")
POINT_IDX = "point_idx"


def _const_arrays(g) -> dict:
    from onnx import numpy_helper

    out = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    for n in g.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    out[n.output[0]] = numpy_helper.to_array(a.t)
                elif a.name == "value_ints":
                    out[n.output[0]] = np.asarray(list(a.ints), np.int64)
    return out


def gather_points(model, num_points: int | None = None):
    """Rewrite a shape-decoder ModelProto (in place) to take ``point_idx`` (Q,) int64; returns it.

    Every shape constant that holds the body-point count P (the Reshape / Expand targets the
    exporter baked) is rebuilt from ``Shape(point_idx)``.  Raises ValueError when the graph does
    not look like a shape decoder (no point tables) or already takes ``point_idx``.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    g = model.graph
    if any(i.name == POINT_IDX for i in g.input):
        raise ValueError("the graph already takes point_idx")
    inits = {i.name: i for i in g.initializer}
    if num_points is None:  # the documented outputs are (B, P, 3)
        d = g.output[0].type.tensor_type.shape.dim if len(g.output) else []
        if len(d) != 3 or not d[1].HasField("dim_value"):
            raise ValueError("not a shape decoder graph: outputs are not (B, P, 3) (pass num_points)")
        num_points = d[1].dim_value
    P = int(num_points)
    consts = _const_arrays(g)
    # shape vectors holding P (Reshape / Expand targets the exporter baked) become dynamic
    shape_ops = {"Reshape": 1, "Expand": 1, "Concat": None, "Tile": 1, "ConstantOfShape": 0}
    pvec = set()
    for n in g.node:
        if n.op_type not in shape_ops:
            continue
        slots = range(len(n.input)) if shape_ops[n.op_type] is None else [shape_ops[n.op_type]]
        for s_ in slots:
            name = n.input[s_] if s_ < len(n.input) else ""
            a = consts.get(name)
            if a is not None and a.dtype == np.int64 and a.ndim == 1 and a.size <= 8 and (a == P).any():
                pvec.add(name)
    # per-point tables: an axis of length P (point_tri / point_bary / point_free, or their
    # constant-folded reshapes), or a flat row-major (P, k) table of P * k entries (k <= 9)
    tables = {}
    for name, t in inits.items():
        if name in pvec:
            continue
        dims = list(t.dims)
        if P in dims:
            tables[name] = ("axis", dims.index(P))
        elif len(dims) == 1 and dims[0] % P == 0 and 1 < dims[0] // P <= 9:
            tables[name] = ("flat", dims[0] // P)
    if not tables:
        raise ValueError(f"not a shape decoder graph: no per-point tables of {P} rows")
    new_nodes = [helper.make_node("Shape", [POINT_IDX], ["point_idx_count"], name="rewrite_point_count")]
    repl = {}
    for name, (kind, arg) in tables.items():
        out = f"{name}_q"
        if kind == "axis":
            new_nodes.append(helper.make_node("Gather", [name, POINT_IDX], [out], axis=arg, name=f"rewrite_gather_{name}"))
        else:
            shp = f"{name}_rw_rows"
            g.initializer.append(numpy_helper.from_array(np.array([P, arg], np.int64), shp))
            flat = f"{name}_rw_flat"
            if flat not in inits:
                g.initializer.append(numpy_helper.from_array(np.array([-1], np.int64), flat))
            new_nodes += [helper.make_node("Reshape", [name, shp], [f"{name}_rw_2d"], name=f"rewrite_rows_{name}"),
                          helper.make_node("Gather", [f"{name}_rw_2d", POINT_IDX], [f"{name}_rw_q2d"], axis=0,
                                           name=f"rewrite_gather_{name}"),
                          helper.make_node("Reshape", [f"{name}_rw_q2d", flat], [out], name=f"rewrite_flat_{name}")]
        repl[name] = out
    for name in sorted(pvec):
        a = consts[name]
        parts = []
        pos = np.flatnonzero(a == P)
        start = 0
        for k, p in enumerate(pos):
            if p > start:
                c = f"{name}_rw_c{k}"
                g.initializer.append(numpy_helper.from_array(a[start:p].astype(np.int64), c))
                parts.append(c)
            parts.append("point_idx_count")
            start = p + 1
        if start < len(a):
            c = f"{name}_rw_tail"
            g.initializer.append(numpy_helper.from_array(a[start:].astype(np.int64), c))
            parts.append(c)
        out = f"{name}_q"
        new_nodes.append(helper.make_node("Concat", parts, [out], axis=0, name=f"rewrite_shape_{name}"))
        repl[name] = out
    for n in g.node:
        for i, x in enumerate(n.input):
            if x in repl:
                n.input[i] = repl[x]
    old = list(g.node)
    del g.node[:]
    g.node.extend(new_nodes + old)
    # inputs: point_idx after the documented ones (before any initializer-backed inputs)
    pi = helper.make_tensor_value_info(POINT_IDX, TensorProto.INT64, ["Q"])
    ins = list(g.input)
    k = next((i for i, v in enumerate(ins) if v.name in inits), len(ins))
    del g.input[:]
    g.input.extend(ins[:k] + [pi] + ins[k:])
    for o in g.output:
        dims = o.type.tensor_type.shape.dim
        for d in dims:
            if d.HasField("dim_value") and d.dim_value == P:
                d.Clear()
                d.dim_param = "Q"
    del g.value_info[:]
    drop_unused_initializers(model)
    onnx.checker.check_model(model)
    return model


def drop_unused_initializers(model) -> int:
    """Remove initializers no node reads (left behind by a rewrite); returns how many."""
    g = model.graph
    used = {x for n in g.node for x in n.input} | {o.name for o in g.output}
    keep = [i for i in g.initializer if i.name in used]
    n = len(g.initializer) - len(keep)
    del g.initializer[:]
    g.initializer.extend(keep)
    return n


def _producer(g) -> dict:
    return {o: n for n in g.node for o in n.output}


def fuse_softplus(model) -> tuple[object, int]:
    """Replace every ``Max(x, Log(Add(Exp(Clip(x, _, 15)), 1)))`` by ``Softplus(x)`` (in place).

    Returns (model, number of fused activations).  The intermediate nodes are removed when nothing
    else reads them.
    """
    import onnx
    from onnx import helper

    g = model.graph
    consts = _const_arrays(g)
    prod = _producer(g)
    uses: dict[str, int] = {}
    for n in g.node:
        for x in n.input:
            uses[x] = uses.get(x, 0) + 1
    for o in g.output:
        uses[o.name] = uses.get(o.name, 0) + 1

    def scalar(name, value):
        a = consts.get(name)
        return a is not None and a.size == 1 and abs(float(a.reshape(())) - value) < 1e-6

    drop, fused = set(), 0
    replace: dict[int, object] = {}
    for idx, n in enumerate(g.node):
        if n.op_type != "Max" or len(n.input) != 2:
            continue
        for x, y in ((n.input[0], n.input[1]), (n.input[1], n.input[0])):
            log = prod.get(y)
            if log is None or log.op_type != "Log":
                continue
            add = prod.get(log.input[0])
            if add is None or add.op_type != "Add":
                continue
            exp_in = [a for a in add.input if a in prod and prod[a].op_type == "Exp"]
            one = [a for a in add.input if a not in exp_in]
            if len(exp_in) != 1 or len(one) != 1 or not scalar(one[0], 1.0):
                continue
            exp = prod[exp_in[0]]
            clip = prod.get(exp.input[0])
            if clip is None or clip.op_type != "Clip" or clip.input[0] != x:
                continue
            if len(clip.input) < 3 or not scalar(clip.input[2], 15.0) or (len(clip.input) > 1 and clip.input[1]):
                continue
            chain = [log, add, exp, clip]
            if any(uses.get(c.output[0], 0) != 1 for c in chain):
                continue
            replace[idx] = helper.make_node("Softplus", [x], [n.output[0]], name=(n.name or "max") + "_softplus")
            drop.update(id(c) for c in chain)
            fused += 1
            break
    nodes = [replace.get(i, n) for i, n in enumerate(g.node) if id(n) not in drop]
    del g.node[:]
    g.node.extend(nodes)
    drop_unused_initializers(model)
    onnx.checker.check_model(model)
    return model, fused
