"""``python -m export.rewrite BUNDLE``: rewrite a bundle's graphs (fp32 and its variants) in place,
keeping the weights, and update the manifest's specs and checksums:

* shape decoder: decode only the points it is asked for (:func:`drape.graph_rewrite.gather_points`),
  barycentric corner sums as three gathers (:func:`drape.graph_rewrite.split_corner_sums`), the
  garment's global code as a per-sample bias of the layers that read it instead of a column block
  of every point (:func:`drape.graph_rewrite.global_code_bias`), the skip layer's Concat as two
  products (:func:`drape.graph_rewrite.split_skip_concat`), and one pseudo point per mesh vertex
  after the body points (:func:`drape.graph_rewrite.vertex_points`; the manifest's
  ``vertex_points``), so the engine can decode at the vertices (:mod:`drape.vertex_decode`);
* pose encoder: its 3-nearest-neighbour feature propagations as three gathers
  (:func:`drape.graph_rewrite.split_corner_sums`, as the decoder's corner sums), its last
  propagation only at the vertices asked for (:func:`drape.graph_rewrite.gather_vertices`), and
  the first layer of each grouping and propagation multiplied before the rows are gathered
  (:func:`drape.graph_rewrite.matmul_before_gather`);
* generator: squeeze-excite means read the AdaIN shift, the first layer's instance norm from the
  grid's covariance, the other norms' variances from the second moment, per-channel affine chains
  as one ``X * A + C`` (:func:`drape.graph_rewrite.rewrite_generator`), and the part encoder's
  grouped layers multiplied before the gather (:func:`drape.graph_rewrite.matmul_before_gather`).

Each is checked against the graph it starts from in ``tests/test_rewrite.py``; running it again
changes nothing.  Used on the committed default bundle, whose checkpoint is not committed (a fresh
``drape export`` can do the same after exporting).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drape.graph_rewrite import (POINT_IDX, VERTEX_IDX, fuse_softplus, gather_points,  # noqa: F401
                                 gather_vertices, global_code_bias, matmul_before_gather, rewrite_generator,
                                 split_corner_sums, split_skip_concat, vertex_points)


# ------------------------------------------------------------------------------------ the bundle
def rewrite_bundle(bundle: str | Path, log=print) -> dict:
    """Apply the rewrites to a bundle's shape decoder(s) and generator(s) and update the manifest.

    Returns {file: {"before_sha256", "after_sha256", "rewrites"}} for the files that changed.  A
    graph that already has a rewrite is left as it is (each rewrite finds nothing to do twice).
    """
    import onnx

    from drape.bundle_format import sha256_file

    bundle = Path(bundle)
    mpath = bundle / "manifest.json"
    man = json.loads(mpath.read_text())
    done = {}
    P = int(man["template"]["num_points"])
    V = int(man["template"]["num_verts"])
    from drape.template import BodyTemplate
    from drape.vertex_decode import vertex_digest, vertex_faces, vertex_tables

    tpl = BodyTemplate.load(bundle / man["template"]["file"])
    vtri, vbary = vertex_tables(tpl.verts, tpl.faces)
    vdigest = vertex_digest(*vertex_faces(tpl.verts, tpl.faces))

    def entries(name):
        out = [man["graphs"][name]] if name in man["graphs"] else []
        for v in man.get("variants", {}).values():
            if name in v.get("graphs", {}):
                out.append(v["graphs"][name])
        return out

    def decoder(m):
        steps = {}
        if not any(i.name == POINT_IDX for i in m.graph.input):
            gather_points(m, P)
            steps["gather_points"] = 1
        _, n = split_corner_sums(m)
        if n:
            steps["split_corner_sums"] = n
        # after the corner sums: both read the Concat those feed (an int8 graph has neither to do)
        for name, fn in (("global_code_bias", global_code_bias), ("split_skip_concat", split_skip_concat)):
            _, n = fn(m)
            if n:
                steps[name] = n
        _, n = vertex_points(m, vtri, vbary, tpl.faces[tpl.point_face], tpl.point_bary)
        if n:
            steps["vertex_points"] = n
        return steps

    def generator(m):
        if any(i.name == "query" for i in m.graph.input):
            # a plan graph (FusedGenerator.forward_plan) is written in these forms already, and the
            # patterns, made for the grid graph, would match across its statistics and query branches
            return {}
        _, counts = rewrite_generator(m)
        _, counts["matmul_before_gather"] = matmul_before_gather(m)  # the part encoder's groupings
        return {k: v for k, v in counts.items() if v}

    def pose_encoder(m):
        _, n = split_corner_sums(m)  # first: it matches the exported propagations' constant tables
        steps = {"split_corner_sums": n} if n else {}
        if not any(i.name == VERTEX_IDX for i in m.graph.input):
            gather_vertices(m, V)
            steps["gather_vertices"] = 1
        _, n = matmul_before_gather(m)  # last: it reads the gathers the two above write
        if n:
            steps["matmul_before_gather"] = n
        return steps

    for name, fn in (("shape_decoder", decoder), ("generator", generator), ("pose_encoder", pose_encoder)):
        for e in entries(name):
            path = bundle / e["file"]
            m = onnx.load(str(path))
            steps = fn(m)
            if not steps:
                log(f"{e['file']}: nothing to rewrite")
                continue
            before = e["sha256"]
            onnx.save(m, str(path))
            e["sha256"] = sha256_file(path)
            e["bytes"] = path.stat().st_size
            done[e["file"]] = {"before_sha256": before, "after_sha256": e["sha256"], "rewrites": steps}
            log(f"{e['file']}: {steps} ({before[:12]} -> {e['sha256'][:12]})")
    dec = man["graphs"]["shape_decoder"]
    if not any(t["name"] == POINT_IDX for t in dec["inputs"]):
        dec["inputs"].append({"name": POINT_IDX, "shape": ["Q"], "dtype": "int64"})
    for t in dec["outputs"]:
        t["shape"] = [d if not (isinstance(d, int) and d == P) else "Q" for d in t["shape"]]
    enc = man["graphs"]["pose_encoder"]  # the variants' entries carry a file, not specs
    if not any(t["name"] == VERTEX_IDX for t in enc["inputs"]):
        enc["inputs"].append({"name": VERTEX_IDX, "shape": ["N"], "dtype": "int64"})
    for t in enc["outputs"]:
        t["shape"] = [t["shape"][0], "N", *t["shape"][2:]]
    # rows P .. P + V - 1 of every decoder's point tables are the mesh's vertices (vertex_points)
    man["vertex_points"] = {"first_row": P, "rows": V, "digest": vdigest,
                            "what": "point_idx P + v decodes at vertex v (one corner of the incident face whose rest "
                                    "normal is nearest the vertex normal): drape.vertex_decode"}
    rw = man.setdefault("rewrites", {})
    whats = {"shape_decoder": ("drape.graph_rewrite.gather_points, split_corner_sums, global_code_bias, "
                               "split_skip_concat, vertex_points",
                               "point_idx (Q,) selects the body points to decode before the MLP; outputs (B, Q, 3); "
                               "barycentric corner sums as three gathers; the global code as a per-sample bias; the "
                               "skip Concat as two products; the mesh's vertices as point rows P .. P + V - 1"),
             "pose_encoder": ("drape.graph_rewrite.split_corner_sums, drape.graph_rewrite.gather_vertices, "
                              "drape.graph_rewrite.matmul_before_gather",
                              "the 3-nearest-neighbour feature propagations as three gathers and a weighted sum; "
                              "vertex_idx (N,) selects the vertices whose code the last propagation computes; "
                              "output (B, N, C); each grouping's and propagation's first layer multiplies the "
                              "rows before they are gathered"),
             "generator": ("drape.graph_rewrite.rewrite_generator, drape.graph_rewrite.matmul_before_gather",
                           "squeeze-excite means read the AdaIN shift; the first layer's instance norm from the "
                           "grid's covariance; the other norms' variances as mean(X^2) - mean(X)^2 (their bias "
                           "dropped); per-channel affine chains as X * A + C; the part encoder's grouped layers "
                           "multiply the rows before they are gathered")}
    for name, (fn_name, what) in whats.items():
        files = {f: d for f, d in done.items() if any(f == e["file"] for e in entries(name))}
        if not files and name not in rw:
            continue
        old = rw.get(name, {}).get("files", {})
        # a second round on a rewritten file: keep its first before_sha256 and add up the counts
        merged = {f: {**old.get(f, {}), **d, "before_sha256": old.get(f, d)["before_sha256"],
                      "rewrites": {**old.get(f, {}).get("rewrites", {}), **d["rewrites"]}} for f, d in files.items()}
        rw[name] = {"function": fn_name, "what": what, "files": {**old, **merged}}
    mpath.write_text(json.dumps(man, indent=1) + "\n")
    return done


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.rewrite", description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    a = p.parse_args(argv)
    rewrite_bundle(a.bundle)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
