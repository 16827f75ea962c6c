"""Graph-level rewrites of ONNX graphs (ONNX in, ONNX out, the weights untouched).

numpy + onnx (imported when called): the exporter applies them to bundle graphs
(``export.rewrite``), the OpenVINO backend to the bytes it compiles.  The reference twin of every
rewrite is the graph it starts from (``tests/test_rewrite.py`` runs both):

* :func:`gather_points` -- the shape decoder decodes only the body points it is asked for: a new
  input ``point_idx`` (Q,) int64 selects rows of the baked per-point tables (``point_tri``,
  ``point_bary``, ``point_free`` or their constant-folded forms) before anything else, so every
  per-point tensor, the MLP included, has Q rows instead of P, and the outputs are (B, Q, 3).
  ``new(.., idx) == old(..)[:, idx]`` exactly (same arithmetic per row).
* :func:`gather_vertices` -- the pose encoder computes its last feature propagation (the only
  per-vertex stage) at the vertices it is asked for: a new input ``vertex_idx`` (N,) int64, the
  output (B, N, C) = the old output's rows; exact per row.
* :func:`fuse_softplus` -- the export form of softplus ``max(x, log(1 + exp(min(x, 15))))`` (five
  element-wise nodes: Clip, Exp, Add, Log, Max) becomes one ``Softplus`` node, which OpenVINO
  fuses into the preceding MatMul (one pass instead of five over a (Q, 128) tensor).  ONNX
  Runtime's CPU Softplus kernel is slower than the five-op chain (docs/PERFORMANCE.md), so only the
  OpenVINO backend applies it, at load time.  Max difference: about 1e-7 per value.
* :func:`tanh_by_exp` -- ``Tanh(x)`` as ``1 - 2 / (Exp(2x) + 1)``, which OpenVINO's CPU plugin runs
  about five times faster than its Tanh (the generator's output activation); ONNX Runtime's Tanh is
  the faster there, so only the OpenVINO backend applies it, at load time.  About 2e-7 per value.
* :func:`split_corner_sums` -- the decoder's barycentric interpolations and the pose encoder's
  3-nearest-neighbour feature propagations (gather the 3Q corners, reshape, multiply, ReduceSum over
  the middle axis) as three gathers and a weighted sum; same values up to the order of the sum.
* :func:`global_code_bias` -- the garment's global code, broadcast to every decoded point and
  concatenated to its features, becomes a per-sample bias ``code @ W_code + b`` of each layer that
  reads it (the first and the skip layer): one (B, D) product instead of Q of them, and no (B, Q, D)
  broadcast.  Float32 rounding only.
* :func:`split_skip_concat` -- the skip layer's ``MatMul(Concat(X, H), W)`` as ``H @ W_h + X @ W_x``,
  without writing the concatenation.  Float32 rounding only.
* :func:`rewrite_generator` = :func:`drop_se_means` (a squeeze-excite mean of an AdaIN output
  ``N * S + T`` is ``T``: the instance-normalised ``N`` has mean 0) + :func:`affine_instance_norm`
  (the first layer is affine in the (M, 2) grid, so its instance norm comes from the grid's 2 x 2
  covariance) + :func:`moment_variance` (the other norms' variances as ``mean(X^2) - mean(X)^2``, the
  bias before them dropped) + :func:`collapse_affine_chains` (``((X - mu) * r * s + t) * g`` as
  ``X * A + C`` with ``A``, ``C`` per channel); about 1e-6 of the generator's points, its own
  float32 noise level.  The last two take the default generator from ~31-39 to ~24-25 ms on ONNX
  Runtime, one thread; OpenVINO already fuses those chains (no change there).
* :func:`vertex_points` -- the gathered shape decoder's point tables get one row per mesh vertex
  after the P body points (row ``P + v``: vertex ``v`` as one corner of an incident face), so the
  decoder can be asked for its outputs at the vertices (:mod:`drape.vertex_decode`).  Rows below P
  are unchanged, so ``point_idx < P`` decodes exactly as before.
* :func:`matmul_before_gather` -- a layer that reads gathered rows (the pose encoder's groupings and
  propagations) multiplies the table before the gather: ``Gather(F, I) @ W = Gather(F @ W, I)``,
  one product per Concat input instead of the product of the concatenation.  Float32 rounding only.
* :func:`bf16_matmuls` -- the generator's per-patch MLP MatMuls cast to bfloat16 around the op
  (the norms stay float32); the OpenVINO backend applies it at load time under ``bf16``.

``export.rewrite`` applies gather_points, split_corner_sums, global_code_bias, split_skip_concat,
vertex_points, rewrite_generator, gather_vertices and matmul_before_gather to a bundle.
"""

from __future__ import annotations

import numpy as np

#: the shape decoder's baked per-body-point tables (models.networks.ShapeDecoder buffers)
POINT_TABLES = ("point_tri", "point_bary", "point_free")
POINT_IDX = "point_idx"
VERTEX_IDX = "vertex_idx"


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
    g = model.graph
    P = _index_rewrite_size(g, POINT_IDX, num_points, "not a shape decoder graph: outputs are not (B, P, 3)")
    inits = {i.name: i for i in g.initializer}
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
    # per-point tables (point_tri / point_bary / point_free, or their constant-folded reshapes)
    tables = {}
    for name, t in inits.items():
        if name in pvec:
            continue
        layout = _row_layout(list(t.dims), P)
        if layout is not None:
            tables[name] = layout
    if not tables:
        raise ValueError(f"not a shape decoder graph: no per-point tables of {P} rows")
    new_nodes, repl = _gather_tables(g, tables, P, POINT_IDX, "point_idx_count", "q", "rw")
    for name in sorted(pvec):
        repl[name] = f"{name}_q"
        new_nodes += _count_shape(g, consts[name], P, "point_idx_count", repl[name], f"{name}_rw")
    for n in g.node:
        for i, x in enumerate(n.input):
            if x in repl:
                n.input[i] = repl[x]
    old = list(g.node)
    del g.node[:]
    g.node.extend(new_nodes + old)
    return _add_index_input(model, POINT_IDX, P, "Q")


def _row_layout(dims: list, rows: int) -> tuple[str, int] | None:
    """How a constant of shape ``dims`` holds one row per point of ``rows`` points: ("axis", i) for an
    axis of that length, ("flat", k) for a flat row-major (rows, k) table (1 < k <= 9), else None."""
    if rows in dims:
        return "axis", dims.index(rows)
    if len(dims) == 1 and dims[0] % rows == 0 and 1 < dims[0] // rows <= 9:
        return "flat", dims[0] // rows
    return None


def _gather_tables(g, tables: dict, size: int, idx: str, count: str, suffix: str, tag: str) -> tuple[list, dict]:
    """The first nodes of a gathering rewrite: ``count`` = Shape(``idx``), then the rows ``idx`` of
    every table of ``tables`` ({name: (kind, arg)}, :func:`_gather_table`) as ``<name>_<suffix>``;
    returns (nodes, {table: its gathered name})."""
    from onnx import helper

    nodes = [helper.make_node("Shape", [idx], [count], name=f"rewrite_{count}")]
    repl = {}
    for name, (kind, arg) in tables.items():
        repl[name] = f"{name}_{suffix}"
        nodes += _gather_table(g, name, kind, arg, size, idx, repl[name], tag)
    return nodes, repl


def _gather_table(g, name: str, kind: str, arg: int, size: int, idx: str, out: str, tag: str) -> list:
    """Nodes writing ``out``: the rows ``idx`` of a baked per-row table of ``size`` rows -- ``kind``
    "axis" (rows along axis ``arg``) or "flat" (a row-major (size, arg) table stored flat; gathered as
    (size, arg) and flattened again).  ``tag`` names the helper constants it adds."""
    from onnx import helper, numpy_helper

    if kind == "axis":
        return [helper.make_node("Gather", [name, idx], [out], axis=arg, name=f"rewrite_gather_{name}")]
    rows, flat = f"{name}_{tag}_rows", f"{name}_{tag}_flat"
    have = {i.name for i in g.initializer}
    for c, v in ((rows, [size, arg]), (flat, [-1])):
        if c not in have:
            g.initializer.append(numpy_helper.from_array(np.array(v, np.int64), c))
    return [helper.make_node("Reshape", [name, rows], [f"{name}_{tag}_2d"], name=f"rewrite_rows_{name}"),
            helper.make_node("Gather", [f"{name}_{tag}_2d", idx], [f"{name}_{tag}_q2d"], axis=0,
                             name=f"rewrite_gather_{name}"),
            helper.make_node("Reshape", [f"{name}_{tag}_q2d", flat], [out], name=f"rewrite_flat_{name}")]


def _count_shape(g, a: np.ndarray, size: int, count: str, out: str, tag: str) -> list:
    """Nodes writing ``out``: the int64 shape vector ``a`` with every entry equal to ``size`` replaced
    by the 1-element tensor ``count`` (a Concat of constant runs and ``count``)."""
    from onnx import helper, numpy_helper

    parts, start = [], 0
    for k, p in enumerate(np.flatnonzero(a == size)):
        if p > start:
            c = f"{tag}_c{k}"
            g.initializer.append(numpy_helper.from_array(a[start:p].astype(np.int64), c))
            parts.append(c)
        parts.append(count)
        start = p + 1
    if start < len(a):
        c = f"{tag}_tail"
        g.initializer.append(numpy_helper.from_array(a[start:].astype(np.int64), c))
        parts.append(c)
    return [helper.make_node("Concat", parts, [out], axis=0, name=f"rewrite_shape_{out}")]


def _index_rewrite_size(g, name: str, size: int | None, not_this: str) -> int:
    """The start of a gathering rewrite: refuse a graph that already takes ``name``; the size of the
    gathered axis, ``size`` or else axis 1 of the first (B, n, C) output (``not_this`` when it has none)."""
    if any(i.name == name for i in g.input):
        raise ValueError(f"the graph already takes {name}")
    if size is None:
        d = g.output[0].type.tensor_type.shape.dim if len(g.output) else []
        if len(d) != 3 or not d[1].HasField("dim_value"):
            raise ValueError(f"{not_this} (pass the size)")
        size = d[1].dim_value
    return int(size)


def _add_index_input(model, name: str, size: int, dim: str):
    """The end of a gathering rewrite: a new (dim,) int64 input ``name`` after the documented inputs
    (before any initializer-backed ones), every output axis of length ``size`` renamed ``dim``,
    stale shape info and unused initializers dropped, the model checked; returns it."""
    import onnx
    from onnx import TensorProto, helper

    g = model.graph
    inits = {i.name for i in g.initializer}
    ins = list(g.input)
    k = next((i for i, v in enumerate(ins) if v.name in inits), len(ins))
    del g.input[:]
    g.input.extend(ins[:k] + [helper.make_tensor_value_info(name, TensorProto.INT64, [dim])] + ins[k:])
    for o in g.output:
        for d in o.type.tensor_type.shape.dim:
            if d.HasField("dim_value") and d.dim_value == size:
                d.Clear()
                d.dim_param = dim
    del g.value_info[:]
    drop_unused_initializers(model)
    onnx.checker.check_model(model)
    return model


def gather_vertices(model, num_verts: int | None = None):
    """Rewrite a pose-encoder ModelProto (in place) to take ``vertex_idx`` (N,) int64; returns it.

    The encoder's last feature propagation (coarsest-to-vertex: a 3-nearest-neighbour
    interpolation from the first level's centroids with baked (V, 3) tables ``fp0_idx`` /
    ``fp0_w``, concatenated with the vertices' own input features, then its MLP) is the only part
    computed per vertex; after the rewrite it runs on the ``vertex_idx`` rows only (the tables are
    gathered first, the per-vertex input features at the Concat that meets them), so the output
    ``pose_code`` is (B, N, C) = the old output's rows ``vertex_idx`` (same arithmetic per row).
    Everything before it (the set abstractions over all V vertices) is unchanged.  The service asks
    for the vertices under the body points its decoder moves (3,851 of Anny's 13,718).  Applied
    after :func:`split_corner_sums` (``export.rewrite``'s order: the propagation is then gathers of
    rows, whose reshape targets are constants).  Raises ValueError when the graph has no (V, k)
    per-vertex tables or already takes ``vertex_idx``.
    """
    from onnx import helper

    g = model.graph
    V = _index_rewrite_size(g, VERTEX_IDX, num_verts, "not a pose encoder graph: the output is not (B, V, C)")
    shapes = _static_shapes(model)
    consts = _const_arrays(g)
    # per-vertex tables: (V, k...) with at most 9 entries a row, or their flat (V * k,) fold
    tables = {}
    for i in g.initializer:
        d = list(i.dims)
        if len(d) >= 2 and d[0] == V and int(np.prod(d[1:])) <= 9:
            tables[i.name] = ("axis", 0)
        elif len(d) == 1 and d[0] % V == 0 and 1 < d[0] // V <= 9:
            tables[i.name] = ("flat", d[0] // V)
    if not tables:
        raise ValueError(f"not a pose encoder graph: no per-vertex tables of {V} rows")
    new_nodes, repl = _gather_tables(g, tables, V, VERTEX_IDX, "vertex_idx_count", "v", "v")
    down = set(tables) | set(repl.values())  # tensors computed from the tables (per gathered vertex)
    for n in g.node:
        if any(x in down for x in n.input):
            down.update(n.output)
    k = 0
    held = list(g.node)  # the nodes stay these wrappers (ids) while this list lives
    before: dict[int, list] = {}  # nodes to put just before a node (gathers of its data inputs)
    for n in held:
        for i, x in enumerate(n.input):
            if x in repl:
                n.input[i] = repl[x]
        if n.op_type in ("Reshape", "Expand") and n.input[0] in down:
            a = consts.get(n.input[1])
            if a is not None and a.dtype == np.int64 and a.ndim == 1 and (a == V).any():
                out = f"rewrite_vshape_{k}"
                new_nodes += _count_shape(g, a, V, "vertex_idx_count", out, out)
                n.input[1] = out
                k += 1
        elif n.op_type == "Concat" and any(x in down for x in n.input):
            for i, x in enumerate(n.input):
                dims = shapes.get(x)
                if x in down or not dims or V not in dims:
                    continue
                out = f"{x}_v{k}"
                before.setdefault(id(n), []).append(helper.make_node(
                    "Gather", [x, VERTEX_IDX], [out], axis=dims.index(V), name=f"rewrite_gather_rows_{k}"))
                n.input[i] = out
                k += 1
    order = list(new_nodes)
    for n in held:
        order += before.get(id(n), []) + [n]
    del g.node[:]
    g.node.extend(order)
    return _add_index_input(model, VERTEX_IDX, V, "N")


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


def tanh_by_exp(model) -> tuple[object, int]:
    """Replace every ``Tanh(x)`` by ``1 - 2 / (Exp(2 x) + 1)`` (in place).

    Returns (model, number of replaced nodes).  OpenVINO's CPU Tanh costs ~5.6 ns a value on this
    AVX2 machine, its Exp chain ~1 ns: the generator's output activation over (8, 3072, 6) values
    0.82 -> 0.17 ms on one thread (docs/PERFORMANCE.md, round 20).  ONNX Runtime's Tanh is faster
    than the chain, so only the OpenVINO backend applies it, at load time.  Exact at the ends
    (``Exp`` overflows to inf: 1; underflows to 0: -1); about 2e-7 off ``tanh`` near 0.
    """
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    nodes, k = [], 0
    for n in g.node:
        if n.op_type != "Tanh":
            nodes.append(n)
            continue
        p = f"tanh_exp{k}"
        x, y = n.input[0], n.output[0]
        nodes += [helper.make_node("Mul", [x, "tanh_exp_two"], [f"{p}_2x"], name=f"{p}_mul"),
                  helper.make_node("Exp", [f"{p}_2x"], [f"{p}_e"], name=f"{p}_exp"),
                  helper.make_node("Add", [f"{p}_e", "tanh_exp_one"], [f"{p}_e1"], name=f"{p}_add"),
                  helper.make_node("Div", ["tanh_exp_two", f"{p}_e1"], [f"{p}_q"], name=f"{p}_div"),
                  helper.make_node("Sub", ["tanh_exp_one", f"{p}_q"], [y], name=f"{p}_sub")]
        k += 1
    if k:
        del g.node[:]
        g.node.extend(nodes)
        have = {i.name for i in g.initializer}
        g.initializer.extend([numpy_helper.from_array(np.array(v, np.float32), name)
                              for name, v in (("tanh_exp_two", 2.0), ("tanh_exp_one", 1.0)) if name not in have])
        onnx.checker.check_model(model)
    return model, k


# ------------------------------------------------------------------------------------ generator
def _uses(g) -> dict[str, list]:
    out: dict[str, list] = {}
    for n in g.node:
        for x in n.input:
            out.setdefault(x, []).append(n)
    return out


def _reduce_axes(n, consts) -> list[int] | None:
    """A ReduceMean's axes (attribute before opset 18, input after), or None when not constant."""
    for a in n.attribute:
        if a.name == "axes":
            return list(a.ints)
    if len(n.input) > 1 and n.input[1]:
        a = consts.get(n.input[1])
        return None if a is None else [int(v) for v in np.asarray(a).reshape(-1)]
    return None


def _axis(n, default: int | None = 0) -> int | None:
    """A node's ``axis`` attribute (``default`` when it has none)."""
    return next((a.i for a in n.attribute if a.name == "axis"), default)


def _keepdims(n) -> int:
    return next((a.i for a in n.attribute if a.name == "keepdims"), 1)


def _instance_norms(g):
    """Instance norms ``D = X - ReduceMean(X, ax); V = ReduceMean(D * D, ax)`` of the graph.

    Yields (mean node, sub node D, var node V, axes); keepdims=1 reductions only.
    """
    consts = _const_arrays(g)
    prod = _producer(g)
    for sub in g.node:
        if sub.op_type != "Sub":
            continue
        mean = prod.get(sub.input[1])
        if mean is None or mean.op_type != "ReduceMean" or mean.input[0] != sub.input[0] or not _keepdims(mean):
            continue
        axes = _reduce_axes(mean, consts)
        if axes is None:
            continue
        for sq in g.node:
            if sq.op_type == "Mul" and list(sq.input) == [sub.output[0]] * 2:
                for var in g.node:
                    if (var.op_type == "ReduceMean" and var.input[0] == sq.output[0] and _keepdims(var)
                            and _reduce_axes(var, consts) == axes):
                        yield mean, sub, var, axes


def _normalised_by(g, sub, var) -> str | None:
    """The output of ``D * 1/sqrt(V + eps)`` (the exported instance norm), or None."""
    uses = _uses(g)
    prod = _producer(g)
    for n in uses.get(sub.output[0], []):
        if n.op_type != "Mul" or list(n.input) == [sub.output[0]] * 2:
            continue
        other = n.input[1] if n.input[0] == sub.output[0] else n.input[0]
        rec = prod.get(other)
        sqrt = prod.get(rec.input[0]) if rec is not None and rec.op_type == "Reciprocal" else None
        add = prod.get(sqrt.input[0]) if sqrt is not None and sqrt.op_type == "Sqrt" else None
        if add is not None and add.op_type == "Add" and var.output[0] in add.input:
            return n.output[0]
    return None


def _static_shapes(model) -> dict[str, list]:
    """Inferred shapes {tensor: [dim_value or dim_param or None]} (onnx shape inference)."""
    from onnx import shape_inference

    m = shape_inference.infer_shapes(model, data_prop=True)
    out = {}
    for v in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        t = v.type.tensor_type
        if t.HasField("shape"):
            out[v.name] = [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in t.shape.dim]
    return out


def drop_se_means(model):
    """Replace squeeze-excite means of AdaIN outputs by the AdaIN shift (in place); returns (model, n).

    The generator's layers are ``A = N * S + T`` with ``N`` instance-normalised over the grid axis
    and the AdaIN scale ``S`` / shift ``T`` constant along it, followed by a squeeze-excite gate
    on ``ReduceMean(A, grid axis)``.  Since ``mean(N) = 0``, that mean is ``T`` (to rounding:
    about 1e-7 of ``S``), so one full pass over the (B, K, M, C) activations per layer goes.
    Only rewritten where shape inference shows ``S`` and ``T`` with size 1 on the reduced axis
    and ``T`` with the mean's shape.
    """
    import onnx

    g = model.graph
    shapes = _static_shapes(model)
    prod = _producer(g)
    consts = _const_arrays(g)
    uses = _uses(g)
    n_done = 0
    for mean, sub, var, axes in list(_instance_norms(g)):
        nrm = _normalised_by(g, sub, var)
        if nrm is None:
            continue
        for mul in uses.get(nrm, []):
            if mul.op_type != "Mul":
                continue
            s = mul.input[1] if mul.input[0] == nrm else mul.input[0]
            for add in uses.get(mul.output[0], []):
                if add.op_type != "Add":
                    continue
                t = add.input[1] if add.input[0] == mul.output[0] else add.input[0]
                for se in uses.get(add.output[0], []):
                    if se.op_type != "ReduceMean" or not _keepdims(se) or _reduce_axes(se, consts) != axes:
                        continue
                    a_shape, s_shape, t_shape = shapes.get(add.output[0]), shapes.get(s), shapes.get(t)
                    m_shape = shapes.get(se.output[0])
                    if None in (a_shape, s_shape, t_shape, m_shape) or not (len(a_shape) == len(s_shape) == len(t_shape)):
                        continue
                    r = len(a_shape)
                    ax = [a % r for a in axes]
                    if any(s_shape[a] != 1 or t_shape[a] != 1 for a in ax) or t_shape != m_shape:
                        continue
                    for n in g.node:  # the mean's readers read the shift instead
                        for i, x in enumerate(n.input):
                            if x == se.output[0]:
                                n.input[i] = t
                    n_done += 1
    if n_done:
        drop_dead_nodes(model)
        onnx.checker.check_model(model)
    del prod
    return model, n_done


def affine_instance_norm(model):
    """Instance norms of an affine map of a small input, from the input's covariance (in place).

    ``X = G @ W + b`` (``G`` (M, c) with c <= 4, e.g. the generator's (M, 2) grid; ``W`` a constant
    (..., c, C); ``b`` constant along M) normalised over M: ``X - mean(X) = (G - mean(G)) @ W``
    and ``var(X) = sum_ij W_i Cov(G)_ij W_j`` with the (c, c) covariance of ``G``, so the two
    reductions over the (K, M, C) tensor and its square become reductions over (M, c).
    Returns (model, number rewritten).
    """
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    consts = _const_arrays(g)
    prod = _producer(g)
    shapes = _static_shapes(model)
    done = 0
    for mean, sub, var, axes in list(_instance_norms(g)):
        x = sub.input[0]
        add = prod.get(x)
        if add is None or add.op_type != "Add":
            continue
        mm = next((prod[i] for i in add.input if i in prod and prod[i].op_type == "MatMul"), None)
        if mm is None:
            continue
        b = add.input[1] if add.input[0] == mm.output[0] else add.input[0]
        G, W = mm.input
        if W not in consts or consts.get(b) is None:
            continue
        gs, ws, xs = shapes.get(G), np.asarray(consts[W]).shape, shapes.get(x)
        bs = np.asarray(consts[b]).shape
        if gs is None or xs is None or len(gs) != 2 or not isinstance(gs[1], int) or gs[1] > 4 or len(ws) < 2:
            continue
        r = len(xs)
        if [a % r for a in axes] != [r - 2]:  # normalised over the M axis
            continue
        if len(bs) >= 2 and bs[-2] != 1:  # b must be constant along M
            continue
        p = f"{sub.name or sub.output[0]}_cov"
        nodes = [
            helper.make_node("ReduceMean", [G, f"{p}_ax0"], [f"{p}_gmean"], keepdims=1, name=f"{p}_gmean"),
            helper.make_node("Sub", [G, f"{p}_gmean"], [f"{p}_gc"], name=f"{p}_gc"),
            helper.make_node("MatMul", [f"{p}_gc", W], [f"{p}_d"], name=f"{p}_d"),               # X - mean(X)
            helper.make_node("Unsqueeze", [f"{p}_gc", f"{p}_axm1"], [f"{p}_gcol"], name=f"{p}_gcol"),
            helper.make_node("Unsqueeze", [f"{p}_gc", f"{p}_axm2"], [f"{p}_grow"], name=f"{p}_grow"),
            helper.make_node("Mul", [f"{p}_gcol", f"{p}_grow"], [f"{p}_outer"], name=f"{p}_outer"),  # (M, c, c)
            helper.make_node("ReduceMean", [f"{p}_outer", f"{p}_ax0"], [f"{p}_cov"], keepdims=0, name=f"{p}_covm"),
            helper.make_node("MatMul", [f"{p}_cov", W], [f"{p}_cw"], name=f"{p}_cw"),            # (..., c, C)
            helper.make_node("Mul", [f"{p}_cw", W], [f"{p}_wcw"], name=f"{p}_wcw"),
            helper.make_node("ReduceSum", [f"{p}_wcw", f"{p}_axm2"], [f"{p}_var"], keepdims=1, name=f"{p}_var"),
        ]
        g.initializer.extend([numpy_helper.from_array(np.array([0], np.int64), f"{p}_ax0"),
                              numpy_helper.from_array(np.array([-1], np.int64), f"{p}_axm1"),
                              numpy_helper.from_array(np.array([-2], np.int64), f"{p}_axm2")])
        repl = {sub.output[0]: f"{p}_d", var.output[0]: f"{p}_var"}
        for n in g.node:
            for i, v in enumerate(n.input):
                if v in repl:
                    n.input[i] = repl[v]
        # insert right after the MatMul's inputs exist: before the first reader of the replacements
        first = min(i for i, n in enumerate(g.node) if any(v in repl.values() for v in n.input))
        old = list(g.node)
        del g.node[:]
        g.node.extend(old[:first] + nodes + old[first:])
        done += 1
    if done:
        drop_dead_nodes(model)
        onnx.checker.check_model(model)
    return model, done


def _replace_nodes(model, held: list, replace: dict[int, list]) -> None:
    """Rebuild the node list in one pass: each node of ``held`` (``list(graph.node)``, taken before
    the ``id`` keys were) whose ``id`` is in ``replace`` becomes that list of nodes (empty: removed),
    in its place; then drop what nothing reads and check the model.  ``held`` must be the list the
    caller held while it took the ids: a protobuf node's Python wrapper (and so its ``id``) lives only
    while something references it.  One pass, because re-filling ``graph.node`` copies the messages
    and leaves earlier references stale."""
    import onnx

    g = model.graph
    new = []
    for n in held:
        new.extend(replace.get(id(n), [n]))
    del g.node[:]
    g.node.extend(new)
    drop_dead_nodes(model)
    onnx.checker.check_model(model)


def moment_variance(model):
    """Instance-norm variances as ``mean(X * X) - mean(X)^2`` (in place); returns (model, n).

    ``V = ReduceMean((X - mu)^2)`` reads the centred ``D = X - mu`` a second time; ``mean(X^2) - mu^2``
    (clamped at 0) reads ``X`` once, so :func:`collapse_affine_chains` can fold ``D``'s Sub into the
    per-channel affine that follows.  Where ``X = MatMul(..) + b`` with ``b`` constant along the
    normalised axis and nothing else reads ``X``, the bias Add goes too (an instance norm removes any
    constant along its axis).  float32 cancellation: relative variance error ~1e-7 x mu^2 / var
    (the generator's layers: ~1e-6 of its points, tests/test_rewrite.py).
    """
    from onnx import helper

    g = model.graph
    consts = _const_arrays(g)
    prod = _producer(g)
    shapes = _static_shapes(model)
    outputs = {o.name for o in g.output}
    held = list(g.node)  # the ids below stay those of these wrappers while this list lives
    uses = _uses(g)
    insert: dict[int, list] = {}  # id(old variance node) -> the nodes that replace it
    rewire: dict[str, str] = {}  # old variance output -> new
    for mean, sub, var, axes in list(_instance_norms(g)):
        x = sub.input[0]
        # the bias before the norm: X = MatMul + b, b constant along the normalised axis, X read by
        # the norm alone -> the norm reads the MatMul's output
        add, src = prod.get(x), x
        if add is not None and add.op_type == "Add" and x not in outputs:
            mm = next((i for i in add.input if i in prod and prod[i].op_type == "MatMul"), None)
            b = None if mm is None else (add.input[1] if add.input[0] == mm else add.input[0])
            bs, xs = (list(np.shape(consts[b])) if b in consts else None), shapes.get(x)
            readers = uses.get(x, [])
            if (mm is not None and b in consts and bs is not None and xs is not None
                    and not (len(bs) == len(xs) and any(bs[a % len(xs)] != 1 for a in axes))
                    and all(n is mean or n is sub for n in readers)):
                src = mm
                for n in (mean, sub):
                    n.input[0] = mm
        p = f"{var.name or var.output[0]}_mom"
        ex2 = helper.make_node("ReduceMean", [f"{p}_xx"] + list(var.input[1:]), [f"{p}_ex2"], name=f"{p}_ex2")
        ex2.attribute.extend(var.attribute)  # keepdims (and axes on older opsets), as the old variance
        insert[id(var)] = [helper.make_node("Mul", [src, src], [f"{p}_xx"], name=f"{p}_xx"), ex2,
                           helper.make_node("Mul", [mean.output[0], mean.output[0]], [f"{p}_mu2"], name=f"{p}_mu2"),
                           helper.make_node("Sub", [f"{p}_ex2", f"{p}_mu2"], [f"{p}_d"], name=f"{p}_d"),
                           helper.make_node("Relu", [f"{p}_d"], [f"{p}_var"], name=f"{p}_var")]
        rewire[var.output[0]] = f"{p}_var"
    if insert:
        for n in g.node:
            for i, v in enumerate(n.input):
                if v in rewire:
                    n.input[i] = rewire[v]
        _replace_nodes(model, held, insert)
    return model, len(insert)


def collapse_affine_chains(model, axis: int = -2):
    """Chains of element-wise Mul / Add / Sub of a big tensor by small ones as one ``X * A + C``
    (in place); returns (model, number of chains).

    "Small": a tensor of size 1 on ``axis`` (the generator's grid axis: per-channel scales, shifts,
    gates of shape (B, K, 1, C)) or of lower rank.  ``((X - mu) * r * s + t) * g`` becomes
    ``X * A + C`` with ``A = r s g`` and ``C = (t - mu r s) g`` computed on the small tensors: two
    passes over X instead of five.  Only single-reader links are followed, so no intermediate that
    anything else reads is lost.  Same arithmetic up to reassociation (~1e-7 relative).
    """
    from onnx import helper

    g = model.graph
    shapes = _static_shapes(model)
    outputs = {o.name for o in g.output}
    held = list(g.node)  # the ids below stay those of these wrappers while this list lives
    uses = _uses(g)

    def small(t, big):
        st, sb = shapes.get(t), shapes.get(big)
        if st is None or sb is None or len(sb) < 2 or sb[axis] == 1:
            return False
        return len(st) < -axis or st[axis] == 1  # broadcast: no dimension there, or size 1

    def link(n):  # (big input, small input) of a chain op X (*|+|-) s or s (*|+) X, or None
        if n.op_type not in ("Mul", "Add", "Sub") or len(n.input) != 2:
            return None
        a, b = n.input
        if small(b, a):
            return a, b
        if n.op_type != "Sub" and small(a, b):
            return b, a
        return None

    consumed: set[int] = set()
    plans = []
    for n in held:
        if id(n) in consumed or link(n) is None:
            continue
        chain = [n]
        while True:
            out = chain[-1].output[0]
            rd = uses.get(out, [])
            if out in outputs or len(rd) != 1 or id(rd[0]) in consumed:
                break
            nx = link(rd[0])
            if nx is None or nx[0] != out:
                break
            chain.append(rd[0])
        if len(chain) < 2 or [c.op_type for c in chain] == ["Mul", "Add"]:  # already X * A + C (a rerun)
            continue
        consumed.update(id(c) for c in chain)
        plans.append(chain)
    replace: dict[int, list] = {}  # id(chain node) -> what replaces it (the last one: the new nodes)
    for k, chain in enumerate(plans):
        p = f"affine_chain{k}"
        big = link(chain[0])[0]
        A = C = None  # running X * A + C (None: A = 1, C = 0)
        nodes = []

        def op(kind, a, b, tag):
            name = f"{p}_{tag}{len(nodes)}"
            nodes.append(helper.make_node(kind, [a, b], [name], name=name))
            return name

        for c in chain:
            _, sm = link(c)
            if c.op_type == "Mul":
                A = sm if A is None else op("Mul", A, sm, "a")
                C = None if C is None else op("Mul", C, sm, "c")
            elif c.op_type == "Add":
                C = sm if C is None else op("Add", C, sm, "c")
            else:  # X - s
                if C is None:
                    C = f"{p}_neg{len(nodes)}"
                    nodes.append(helper.make_node("Neg", [sm], [C], name=C))
                else:
                    C = op("Sub", C, sm, "c")
        last = chain[-1].output[0]
        if A is not None and C is not None:
            nodes += [helper.make_node("Mul", [big, A], [f"{p}_xa"], name=f"{p}_xa"),
                      helper.make_node("Add", [f"{p}_xa", C], [last], name=f"{p}_out")]
        elif A is not None:
            nodes.append(helper.make_node("Mul", [big, A], [last], name=f"{p}_out"))
        else:
            nodes.append(helper.make_node("Add", [big, C], [last], name=f"{p}_out"))
        replace[id(chain[-1])] = nodes
        replace.update({id(c): [] for c in chain[:-1]})
    if plans:
        _replace_nodes(model, held, replace)
    return model, len(plans)


def bf16_matmuls(model, min_channels: int = 32):
    """The per-patch MLP MatMuls of the generator in bfloat16, everything else float32 (in place);
    returns (model, number rewritten).  OpenVINO only (ONNX Runtime's CPU provider has no bf16 MatMul).

    ``Y = X @ W`` with a constant 3-D weight (K, Cin, Cout), both channel counts >= ``min_channels``
    (the generator's (K, M, 128) -> 64 and 64 -> 32 layers over every grid point; not the output
    layer (32 -> 6), the squeeze-excite gates or the encoder) becomes
    ``Cast(Cast(X, bf16) @ Cast(W, bf16), float32)``: OpenVINO runs those on AMX with f32 accumulation
    while the instance norms stay f32 (a bf16 hint on the whole generator moved its points by 5 mm on
    average).  Only even input widths (AMX packs bf16 pairs along K).  Measured on the default
    generator, one thread: 18.6 -> 13.2 ms, its points moved by 0.65 mm mean / 5.1 mm max against f32;
    the paper preset's (1026 -> 513 cast, 513 -> 256 not): 246 -> ~140 ms on two threads
    (docs/PERFORMANCE.md).
    """
    from onnx import TensorProto, helper

    g = model.graph
    consts = _const_arrays(g)
    shapes = _static_shapes(model)
    held = list(g.node)  # the ids below stay those of these wrappers while this list lives
    replace: dict[int, list] = {}
    for n in held:
        w = consts.get(n.input[1]) if n.op_type == "MatMul" and len(n.input) == 2 else None
        xs = shapes.get(n.input[0]) if w is not None else None
        if xs is not None and len(xs) >= 2 and xs[-2] == 1:  # a squeeze-excite gate's single row
            w = None
        # AMX packs bf16 in pairs along K: an odd input width (the paper preset's 513) ran its bf16
        # MatMul on AVX512 without AMX at 1.5x the f32 time, so odd widths stay f32
        if (w is not None and w.ndim == 3 and min(w.shape[1:]) >= min_channels and w.shape[1] % 2 == 0
                and w.dtype == np.float32):
            a, b = n.input
            p = f"{n.name or n.output[0]}_bf16"
            replace[id(n)] = [
                helper.make_node("Cast", [a], [f"{p}_x"], to=TensorProto.BFLOAT16, name=f"{p}_x"),
                helper.make_node("Cast", [b], [f"{p}_w"], to=TensorProto.BFLOAT16, name=f"{p}_w"),
                helper.make_node("MatMul", [f"{p}_x", f"{p}_w"], [f"{p}_y"], name=f"{p}_mm"),
                helper.make_node("Cast", [f"{p}_y"], list(n.output), to=TensorProto.FLOAT, name=f"{p}_out")]
    if replace:
        _replace_nodes(model, held, replace)
    return model, len(replace)


def drop_dead_nodes(model) -> int:
    """Remove nodes whose outputs nothing reads (and then unused initializers); returns how many."""
    g = model.graph
    need = {o.name for o in g.output}
    keep = []
    for n in reversed(list(g.node)):
        if any(o in need for o in n.output):
            keep.append(n)
            need.update(x for x in n.input if x)
    dropped = len(g.node) - len(keep)
    del g.node[:]
    g.node.extend(reversed(keep))
    drop_unused_initializers(model)
    return dropped


def rewrite_generator(model):
    """The generator rewrites in order; returns (model, {rewrite: count})."""
    model, s = drop_se_means(model)  # first: it matches the exported instance norms
    model, a = affine_instance_norm(model)
    model, v = moment_variance(model)  # the remaining norms
    model, c = collapse_affine_chains(model)  # last: it folds what the others leave
    return model, {"affine_instance_norm": a, "drop_se_means": s, "moment_variance": v, "collapse_affine_chains": c}


def _reshape_target(rs, consts, prod, rank: int) -> list:
    """The target shape of a Reshape as far as constants give it: [int or None] * rank (the exporter
    writes ``Reshape(x, Concat(batch, c1, c2, ...))`` with a dynamic batch and constant rest)."""
    t = consts.get(rs.input[1])
    if t is not None:
        return [int(d) if d > 0 else None for d in np.asarray(t).reshape(-1)][:rank] + [None] * (rank - np.size(t))
    cat = prod.get(rs.input[1])
    out: list = []
    if cat is not None and cat.op_type == "Concat":
        for i in cat.input:
            c = consts.get(i)
            out += [int(d) if d > 0 else None for d in np.asarray(c).reshape(-1)] if c is not None else [None]
    return (out + [None] * rank)[:rank] if len(out) == rank else [None] * rank


# ------------------------------------------------------------------------------------ shape decoder
def split_corner_sums(model):
    """Barycentric corner sums as three gathers and a weighted sum (in place); returns (model, n).

    The exported interpolation at the body points is ``ReduceSum(Reshape(Gather(X, I, axis=1),
    (B, Q, 3, ...)) * Wt, axis=2)`` with ``I`` the flattened (Q, 3) corner indices and ``Wt`` the
    barycentric weights (size 3 on axis 2): it writes the (B, 3Q, C) gathered corners, multiplies
    them and reduces over a middle axis (OpenVINO's slowest reduction here).  The same sum is
    ``sum_j Gather(X, I[:, j]) * Wt[:, :, j]``, which the backends fuse into one pass.  Same
    arithmetic up to the order of the three-term sum (about 1 ulp).
    """
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    consts = _const_arrays(g)
    prod = _producer(g)
    shapes = _static_shapes(model)
    new_consts = False
    done = 0
    for red in list(g.node):
        if red.op_type != "ReduceSum" or _keepdims(red) or _reduce_axes(red, consts) != [2]:
            continue
        mul = prod.get(red.input[0])
        if mul is None or mul.op_type != "Mul":
            continue
        for a, w in ((mul.input[0], mul.input[1]), (mul.input[1], mul.input[0])):
            rs = prod.get(a)
            if rs is None or rs.op_type != "Reshape":
                continue
            ga = prod.get(rs.input[0])
            if ga is None or ga.op_type != "Gather" or _axis(ga) != 1:
                continue
            gs, rs_s, ws = shapes.get(ga.output[0]), shapes.get(rs.output[0]), shapes.get(w)
            if ws is None and w in consts:
                ws = list(np.shape(consts[w]))
            if rs_s is not None:  # dims shape inference left symbolic, read from a Concat of constants
                rs_s = [a if isinstance(a, int) else b for a, b in zip(rs_s, _reshape_target(rs, consts, prod, len(rs_s)))]
            if gs is None or rs_s is None or ws is None or len(rs_s) != len(gs) + 1 or len(ws) not in (len(rs_s), len(rs_s) - 1):
                continue
            wax = 2 - (len(rs_s) - len(ws))  # the corner axis of the weights (they may lack the batch axis)
            if rs_s[2] != 3 or ws[wax] != 3 or rs_s[3:] != gs[2:] or any(not isinstance(d, int) for d in gs[2:]):
                continue
            if any(d != 1 for d in ws[wax + 1:]) or (wax == 2 and ws[0] not in (1, rs_s[0])):
                continue
            X, I = ga.input
            p = f"{red.output[0]}_corners"
            if not new_consts:
                g.initializer.extend([numpy_helper.from_array(np.array([-1, 3], np.int64), "rw_corner_rows"),
                                      numpy_helper.from_array(np.array([2], np.int64), "rw_corner_ax2")]
                                     + [numpy_helper.from_array(np.array(j, np.int64), f"rw_corner_{j}") for j in range(3)])
                new_consts = True
            nodes = [helper.make_node("Reshape", [I, "rw_corner_rows"], [f"{p}_tri"], name=f"{p}_tri")]
            terms = []
            for j in range(3):
                nodes += [
                    helper.make_node("Gather", [f"{p}_tri", f"rw_corner_{j}"], [f"{p}_i{j}"], axis=1, name=f"{p}_i{j}"),
                    helper.make_node("Gather", [X, f"{p}_i{j}"], [f"{p}_x{j}"], axis=1, name=f"{p}_x{j}"),
                    helper.make_node("Gather", [w, f"rw_corner_{j}"], [f"{p}_w{j}"], axis=wax, name=f"{p}_w{j}"),
                    helper.make_node("Mul", [f"{p}_x{j}", f"{p}_w{j}"], [f"{p}_t{j}"], name=f"{p}_t{j}"),
                ]
                terms.append(f"{p}_t{j}")
            nodes += [helper.make_node("Add", [terms[0], terms[1]], [f"{p}_s01"], name=f"{p}_s01"),
                      helper.make_node("Add", [f"{p}_s01", terms[2]], [red.output[0]], name=f"{p}_sum")]
            idx = list(g.node).index(red)
            old = list(g.node)
            del g.node[:]
            g.node.extend(old[:idx] + nodes + old[idx + 1:])
            prod = _producer(g)
            done += 1
            break
    if done:
        drop_dead_nodes(model)
        onnx.checker.check_model(model)
    return model, done


def global_code_bias(model, code: str = "code_global"):
    """The shape decoder's per-garment code as a bias of its layers (in place); returns (model, n).

    The exported decoder broadcasts ``code`` (B, D) to every point, ``Expand(Unsqueeze(code, 1))``
    (B, Q, D), concatenates it to the per-point features and multiplies the whole by each layer's
    weights (the first layer and the skip layer read the input).  The code's rows of a weight matrix
    give the same term for every point: ``[X, code] @ [[Wx], [Wc]] + b = X @ Wx + (code @ Wc + b)``,
    one (B, D) @ (D, C) product instead of Q of them.  Each Concat that holds the broadcast (also
    through a Concat of it) loses it; each MatMul reading one loses the code's rows of its weights,
    and its bias Add takes ``Unsqueeze(code @ Wc + b, 1)`` (B, 1, C).  For the default decoder that
    is 2 x 32 x 64 of its ~28k multiply-adds a point.  Same values up to float32 rounding (the sum's
    order).  Finds nothing (n = 0, the graph untouched) where the broadcast feeds anything else than
    Concats and constant-weight MatMuls (an int8 graph), or where a width is not static.
    """
    from onnx import helper, numpy_helper

    g = model.graph
    consts = _const_arrays(g)
    held = list(g.node)  # the ids below stay those of these wrappers while this list lives
    prod = _producer(g)
    uses = _uses(g)
    shapes = _static_shapes(model)

    def width(t):
        s = shapes.get(t)
        return s[-1] if s and isinstance(s[-1], int) else None

    for exp in held:
        if exp.op_type != "Expand":
            continue
        un = prod.get(exp.input[0])
        if un is None or un.op_type != "Unsqueeze" or un.input[0] != code:
            continue
        ax = [int(v) for v in np.asarray(consts.get(un.input[1], [])).reshape(-1)] if len(un.input) > 1 else \
            next((list(a.ints) for a in un.attribute if a.name == "axes"), [])
        D = width(exp.output[0])
        if ax != [1] or D is None:
            continue
        # walk the Concats that hold the broadcast ({tensor: its first column there}) and the MatMuls reading them
        spans, matmuls, concats, todo = {exp.output[0]: 0}, [], [], [exp.output[0]]
        ok = True
        while todo and ok:
            t = todo.pop()
            for n in uses.get(t, []):
                if n.op_type == "Concat" and _axis(n, None) in (-1, len(shapes.get(t, [])) - 1):
                    ws = [width(x) for x in n.input]
                    if any(w is None for w in ws) or n.output[0] in spans:
                        ok = False  # a width shape inference left open, or the broadcast twice
                        continue
                    k = list(n.input).index(t)
                    spans[n.output[0]] = sum(ws[:k]) + spans[t]
                    concats.append(n)
                    todo.append(n.output[0])
                elif n.op_type == "MatMul" and n.input[0] == t and n.input[1] in consts and t != exp.output[0]:
                    matmuls.append(n)
                else:
                    ok = False
        if not ok or not matmuls:
            continue
        new = {}  # old concat output -> the concat without the broadcast
        replace: dict[int, list] = {}  # id(old node) -> the nodes in its place
        for c in concats:
            ins = [new.get(x, x) for x in c.input if x != exp.output[0]]
            new[c.output[0]] = f"{c.output[0]}_nocode"
            replace[id(c)] = [helper.make_node("Concat", ins, [new[c.output[0]]], axis=_axis(c, None),
                                               name=f"{c.name}_nocode")]
        one = "rw_code_axis1"
        inits = [numpy_helper.from_array(np.array([1], np.int64), one)]
        for mm in matmuls:
            W = consts[mm.input[1]]
            s = spans[mm.input[0]]
            rows = np.r_[0:s, s + D:W.shape[0]]
            p = f"{mm.name}_code"
            inits += [numpy_helper.from_array(np.ascontiguousarray(W[rows]), f"{p}_wx"),
                      numpy_helper.from_array(np.ascontiguousarray(W[s:s + D]), f"{p}_wc")]
            nodes = [helper.make_node("MatMul", [new[mm.input[0]], f"{p}_wx"], [f"{p}_x"], name=f"{p}_x"),
                     helper.make_node("MatMul", [code, f"{p}_wc"], [f"{p}_c"], name=f"{p}_c")]
            after = uses.get(mm.output[0], [])
            add = after[0] if len(after) == 1 and after[0].op_type == "Add" else None
            bias = None if add is None else next((x for x in add.input if x != mm.output[0] and x in consts), None)
            if bias is not None and np.shape(consts[bias]) == (W.shape[1],):
                # in the bias Add's place (right after the MatMul): the new Concat is made before both
                replace[id(mm)] = []
                replace[id(add)] = nodes + [
                    helper.make_node("Add", [f"{p}_c", bias], [f"{p}_cb"], name=f"{p}_cb"),
                    helper.make_node("Unsqueeze", [f"{p}_cb", one], [f"{p}_b"], name=f"{p}_b"),
                    helper.make_node("Add", [f"{p}_x", f"{p}_b"], [add.output[0]], name=f"{p}_add")]
            else:
                replace[id(mm)] = nodes + [
                    helper.make_node("Unsqueeze", [f"{p}_c", one], [f"{p}_b"], name=f"{p}_b"),
                    helper.make_node("Add", [f"{p}_x", f"{p}_b"], [mm.output[0]], name=f"{p}_add")]
        g.initializer.extend(inits)
        _replace_nodes(model, held, replace)
        return model, len(matmuls)
    return model, 0


def split_skip_concat(model):
    """A skip layer's Concat as two products (in place); returns (model, n).

    ``MatMul(Concat(X, H), W)`` with ``X`` a tensor that another MatMul also reads (the decoder's
    input, which the skip layer sees again beside the trunk's output ``H``) becomes
    ``MatMul(H, W_h) + MatMul(X, W_x)``: the same sum without writing the (B, Q, |X| + |H|)
    concatenation (a copy pass that OpenVINO runs as a reference kernel).  Same values up to float32
    rounding.  The Concat must be read by that MatMul alone and its weights be constant.
    """
    from onnx import helper, numpy_helper

    g = model.graph
    consts = _const_arrays(g)
    shapes = _static_shapes(model)
    held = list(g.node)  # the ids below stay those of these wrappers while this list lives
    prod, uses = _producer(g), _uses(g)
    replace: dict[int, list] = {}  # id(skip MatMul) -> the two products and their sum
    for mm in held:
        if mm.op_type != "MatMul" or mm.input[1] not in consts:
            continue
        cat = prod.get(mm.input[0])
        if cat is None or cat.op_type != "Concat" or len(cat.input) != 2 or len(uses.get(cat.output[0], [])) != 1:
            continue
        rank = len(shapes.get(cat.output[0]) or [])
        if _axis(cat, None) not in (-1, rank - 1):
            continue
        X, H = cat.input
        if not any(n.op_type == "MatMul" and n is not mm and n.input[0] == X for n in uses.get(X, [])):
            continue
        wx = (shapes.get(X) or [None])[-1]
        W = consts[mm.input[1]]
        if not isinstance(wx, int) or not 0 < wx < W.shape[0]:
            continue
        p = f"{mm.name}_split"
        g.initializer.extend([numpy_helper.from_array(np.ascontiguousarray(W[:wx]), f"{p}_wx"),
                              numpy_helper.from_array(np.ascontiguousarray(W[wx:]), f"{p}_wh")])
        replace[id(mm)] = [helper.make_node("MatMul", [X, f"{p}_wx"], [f"{p}_x"], name=f"{p}_x"),
                           helper.make_node("MatMul", [H, f"{p}_wh"], [f"{p}_h"], name=f"{p}_h"),
                           helper.make_node("Add", [f"{p}_h", f"{p}_x"], [mm.output[0]], name=f"{p}_add")]
    if replace:  # the Concats nothing reads any more go with drop_dead_nodes
        _replace_nodes(model, held, replace)
    return model, len(replace)




def _gathered_part(P: str, prod: dict, consts: dict, shapes: dict):
    """How a Concat input ``P`` was gathered, if it was: ("rows", F, I, reshape node) for
    ``Reshape(Gather(F, I, axis=1), (B, S, K, C))`` (a set abstraction's grouped features), or
    ("corners", X, [(index, weight)] * 3) for ``sum_j Gather(X, i_j, axis=1) * w_j`` with per-row
    weights (a feature propagation after :func:`split_corner_sums`); None otherwise."""
    n = prod.get(P)
    if n is None:
        return None
    if n.op_type == "Reshape":
        ga = prod.get(n.input[0])
        if ga is None or ga.op_type != "Gather" or _axis(ga) != 1:
            return None
        F, I = ga.input
        fs, gs, rs = shapes.get(F), shapes.get(ga.output[0]), shapes.get(P)
        if not fs or not gs or not rs or len(fs) != 3 or len(gs) != 3 or len(rs) != 4:
            return None
        target = _reshape_target(n, consts, prod, 4)
        if not all(isinstance(d, int) for d in target[1:]) or target[3] != fs[2]:
            return None
        if not (isinstance(fs[1], int) and isinstance(gs[1], int) and fs[1] < gs[1] == target[1] * target[2]):
            return None  # only worth it when the table has fewer rows than the grouped tensor
        return "rows", F, I, target
    if n.op_type != "Add":
        return None
    terms, todo = [], [n]
    while todo and len(terms) <= 3:
        a = todo.pop()
        for x in a.input:
            m = prod.get(x)
            if m is not None and m.op_type == "Add":
                todo.append(m)
            elif m is not None and m.op_type == "Mul":
                terms.append(m)
            else:
                return None
    if len(terms) != 3:
        return None
    X, pairs = None, []
    for t in terms:
        for gx, w in ((t.input[0], t.input[1]), (t.input[1], t.input[0])):
            ga = prod.get(gx)
            ws = shapes.get(w) or (list(np.shape(consts[w])) if w in consts else None)
            if ga is not None and ga.op_type == "Gather" and _axis(ga) == 1 and ws and ws[-1] == 1:
                break
        else:
            return None
        if X is not None and ga.input[0] != X:
            return None
        X = ga.input[0]
        pairs.append((ga.input[1], w))
    xs, ps = shapes.get(X), shapes.get(P)
    if not xs or not ps or len(xs) != 3 or not isinstance(xs[1], int):
        return None
    if isinstance(ps[1], int) and ps[1] <= xs[1]:
        return None  # as many rows out as in: nothing saved
    return "corners", X, pairs


def matmul_before_gather(model):
    """A layer that reads gathered rows multiplies the rows before they are gathered (in place);
    returns (model, n).

    The pose encoder's set abstractions group each centroid's K neighbours (``Gather`` of the previous
    level's N features into S x K rows) and concatenate their relative positions before the first
    layer; its feature propagations interpolate the coarse level's features at the finer points (three
    gathers and a weighted sum, :func:`split_corner_sums`) and concatenate the finer level's own. In
    both, ``MatMul(Concat(A, B, ..), W)`` reads rows that were gathered from a smaller table, and a
    row's product does not depend on where it is gathered to: ``Gather(F, I) @ W_F = Gather(F @ W_F,
    I)``, and for the interpolation ``(sum_j w_j Gather(X, i_j)) @ W_X = sum_j w_j Gather(X @ W_X,
    i_j)``. So the layer becomes one product per Concat input, each gathered input's on its table
    (N rows instead of S x K, the coarse rows instead of the fine ones), summed; the Concat is not
    written (OpenVINO runs it as a reference kernel).  On the default pose encoder that is ~55 M of
    its 267 M multiply-adds.  The generator's part encoder groups its features without a Concat
    (``MatMul(Reshape(Gather(F, I)), W)``): the same, one product.  Same values up to float32
    rounding.  Only inputs that a single MatMul with constant weights reads are changed, and only
    when at least one was gathered from a table with fewer rows and is no narrower than the layer
    (a table multiplied first is gathered at the layer's width).  OpenVINO, one thread, interleaved:
    the default pose encoder 9.18 -> 7.81 ms (7 layers), the generator 17.52 -> 17.19 (3).  A
    ``MatMul(Concat(..))`` of gathered rows none of which qualifies (the first grouping: relative
    positions and the 6 input channels) is still split into one product per input, on the gathered
    rows, so the Concat is not written: the half-width pose encoder 4.89 -> 4.64 ms
    (docs/PERFORMANCE.md, round 20).
    """
    from onnx import helper, numpy_helper

    g = model.graph
    consts = _const_arrays(g)
    shapes = _static_shapes(model)
    held = list(g.node)
    prod, uses = _producer(g), _uses(g)
    replace: dict[int, list] = {}
    for mm in held:
        if mm.op_type != "MatMul" or mm.input[1] not in consts:
            continue
        cat = prod.get(mm.input[0])
        if cat is None or len(uses.get(cat.output[0], [])) != 1:
            continue
        if cat.op_type == "Concat":
            rank = len(shapes.get(cat.output[0]) or [])
            if _axis(cat, None) not in (-1, rank - 1):
                continue
            inputs = list(cat.input)
        elif cat.op_type == "Reshape":  # grouped rows read without a Concat (the part encoder's levels)
            inputs = [mm.input[0]]
        else:
            continue
        widths = [(shapes.get(x) or [None])[-1] for x in inputs]
        W = consts[mm.input[1]]
        if W.ndim != 2 or not all(isinstance(w, int) and w > 0 for w in widths) or sum(widths) != W.shape[0]:
            continue
        # a table multiplied first is gathered at the layer's width: only where that is no wider than
        # its own (the 6 input channels of a first grouping would be gathered as 32: slower)
        gathered = [_gathered_part(x, prod, consts, shapes) for x in inputs]
        parts = [part if part is not None and W.shape[1] <= w else None for part, w in zip(gathered, widths)]
        # with no table multiplied first (the first grouping: its 6 channels would be gathered as 32) a
        # Concat of gathered rows still becomes one product per input, on the gathered rows: the Concat,
        # a reference kernel on OpenVINO (~0.5 ms for the first grouping's 16,384 x 9 rows), is not written
        if not any(parts) and not (cat.op_type == "Concat" and any(gathered)):
            continue
        p = f"{mm.name}_mbg"
        nodes, terms, row = [], [], 0
        for k, (x, w, part) in enumerate(zip(inputs, widths, parts)):
            wk = f"{p}_w{k}"
            g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(W[row:row + w]), wk))
            row += w
            out = f"{p}_t{k}"
            if part is None:
                nodes.append(helper.make_node("MatMul", [x, wk], [out], name=out))
            elif part[0] == "rows":
                _, F, I, target = part
                shp = f"{p}_shape{k}"
                g.initializer.append(numpy_helper.from_array(
                    np.array([0, target[1], target[2], W.shape[1]], np.int64), shp))  # 0: the batch as it is
                nodes += [helper.make_node("MatMul", [F, wk], [f"{out}_f"], name=f"{out}_f"),
                          helper.make_node("Gather", [f"{out}_f", I], [f"{out}_g"], axis=1, name=f"{out}_g"),
                          helper.make_node("Reshape", [f"{out}_g", shp], [out], name=out)]
            else:
                _, X, pairs = part
                nodes.append(helper.make_node("MatMul", [X, wk], [f"{out}_x"], name=f"{out}_x"))
                ts = []
                for j, (i, wt) in enumerate(pairs):
                    nodes += [helper.make_node("Gather", [f"{out}_x", i], [f"{out}_g{j}"], axis=1, name=f"{out}_g{j}"),
                              helper.make_node("Mul", [f"{out}_g{j}", wt], [f"{out}_m{j}"], name=f"{out}_m{j}")]
                    ts.append(f"{out}_m{j}")
                nodes += [helper.make_node("Add", [ts[0], ts[1]], [f"{out}_s"], name=f"{out}_s"),
                          helper.make_node("Add", [f"{out}_s", ts[2]], [out], name=out)]
            terms.append(out)
        if len(terms) == 1:  # the one product is the output
            nodes[-1].output[0] = mm.output[0]
        acc = terms[0]
        for k, t in enumerate(terms[1:], 1):
            dst = mm.output[0] if k == len(terms) - 1 else f"{p}_sum{k}"
            nodes.append(helper.make_node("Add", [acc, t], [dst], name=f"{p}_sum{k}"))
            acc = dst
        replace[id(mm)] = nodes
    if replace:  # the Concats and gathers nothing reads any more go with drop_dead_nodes
        _replace_nodes(model, held, replace)
    return model, len(replace)


def vertex_points(model, tri: np.ndarray, bary: np.ndarray, point_tri: np.ndarray, point_bary: np.ndarray):
    """Append one pseudo body point per mesh vertex to a gathered shape decoder's per-point tables
    (in place); returns (model, V appended, or 0 when the tables already hold P + V rows).

    ``tri`` (V, 3) int64 and ``bary`` (V, 3) float32 are each vertex's face and one-hot corner
    (:func:`drape.vertex_decode.vertex_tables`); ``point_tri`` (P, 3) and ``point_bary`` (P, 3) are
    the body points' own (the template's), which identify each table: the exporter keeps them as
    ``point_tri`` / ``point_bary`` / ``point_free`` or folds them into reshaped copies (flat corner
    ids, (1, P, 3, 1) weights, ``point_free * offset_scale`` as (1, P, 1)).  A table equal to the
    corner ids gets ``tri``, one equal to the weights gets ``bary``, a one-column table of values in
    {0, c} gets c (the offset decoded); anything else is refused.  Rows below P are untouched: the
    decoder's outputs there are bit-identical.  Raises ValueError on a graph without ``point_idx``
    (:func:`gather_points` first) or with a per-point table it does not recognise.
    """
    from onnx import numpy_helper

    g = model.graph
    if not any(i.name == POINT_IDX for i in g.input):
        raise ValueError(f"vertex_points needs a gathered shape decoder (an input {POINT_IDX!r}); run gather_points first")
    tri = np.asarray(tri, np.int64)
    bary = np.asarray(bary, np.float32)
    point_tri = np.asarray(point_tri, np.int64)
    V, P = len(tri), len(point_tri)
    if tri.shape != (V, 3) or bary.shape != (V, 3) or point_tri.shape != (P, 3) or np.shape(point_bary) != (P, 3):
        raise ValueError(f"vertex and point tables must be (V, 3) and (P, 3), got {tri.shape}, {bary.shape}, "
                         f"{point_tri.shape}, {np.shape(point_bary)}")

    tables = []
    for t in g.initializer:
        dims = list(t.dims)
        if not dims:
            continue
        layout = _row_layout(dims, P)
        if layout is None:
            if _row_layout(dims, P + V) is not None:
                tables.append((t, None, None))  # already appended
            continue
        a = numpy_helper.to_array(t)
        ax = layout[1] if layout[0] == "axis" else -1  # -1: flat row-major (P, k)
        rows = a.reshape(P, -1) if ax == -1 else np.moveaxis(a, ax, 0).reshape(P, -1)
        if rows.shape[1] == 3 and a.dtype.kind in "iu" and np.array_equal(rows, point_tri):
            new = tri
        elif rows.shape[1] == 3 and a.dtype.kind == "f" and np.allclose(rows, point_bary, atol=1e-6):
            new = bary
        elif rows.shape[1] == 1 and a.dtype.kind == "f" and len(np.setdiff1d(np.unique(rows), [0.0, rows.max()])) == 0:
            new = np.full((V, 1), rows.max())
        else:
            raise ValueError(f"vertex_points: per-point table {t.name!r} {list(a.shape)} is neither the corner ids, "
                             f"the barycentric weights nor a 0/c mask")
        tables.append((t, a, (ax, new)))
    if not tables:
        raise ValueError(f"not a gathered shape decoder: no per-point tables of {P} rows")
    todo = [x for x in tables if x[2] is not None]
    if not todo:
        return model, 0
    if len(todo) != len(tables):
        raise ValueError("vertex_points: some per-point tables have the vertex rows and some do not")
    for t, a, (ax, new) in todo:
        if ax == -1:
            out = np.concatenate([a, new.astype(a.dtype).ravel()])
        else:
            moved = np.moveaxis(a, ax, 0)
            add = new.astype(a.dtype).reshape((V,) + moved.shape[1:])
            out = np.moveaxis(np.concatenate([moved, add]), 0, ax)
        t.CopyFrom(numpy_helper.from_array(np.ascontiguousarray(out), t.name))
    # a flat table is gathered as (P, k) rows (gather_points' Reshape): now (P + V, k)
    flat = {t.name for t, _, (ax, _) in todo if ax == -1}
    consts = _const_arrays(g)
    for n in g.node:
        if n.op_type == "Reshape" and n.input[0] in flat:
            a = consts.get(n.input[1])
            if a is not None and a.ndim == 1 and len(a) == 2 and a[0] == P:
                name = f"{n.input[1]}_vertex_rows"
                if name not in consts:
                    g.initializer.append(numpy_helper.from_array(np.array([P + V, a[1]], np.int64), name))
                    consts[name] = None
                n.input[1] = name
    return model, V
