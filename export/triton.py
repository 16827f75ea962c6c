"""``drape export-triton BUNDLE --out REPO``: a Triton Inference Server model repository.

    drape export-triton BUNDLE --out REPO [--variant fp32|int8|fp16] [--max-batch-size 8]
                        [--kind cpu|gpu|auto] [--instances 1] [--force]

One model per graph (``REPO/<graph>/config.pbtxt`` + ``REPO/<graph>/1/model.onnx``, platform
``onnxruntime_onnx``), the bundle's client-side files at the root (``bundle_manifest.json``,
``template.npz``, ``garments.npz``, ``examples.npz``; Triton only treats folders as models) and a
``README.md`` saying what a client does around the graphs.

The pose encoder and the shape decoder batch (``max_batch_size`` > 0, dynamic batching on): their
configs list the dims after the batch axis.  The generator does not: its ``grid`` input (M, 2) has
no batch axis, so it gets ``max_batch_size: 0`` and full shapes with ``-1`` for B, M and K*M.

The configs are checked here and in the tests by parsing them with ``google.protobuf.text_format``
into :func:`model_config_class`, a subset of Triton's ``inference.ModelConfig`` rebuilt with the
same message, field and enum names and numbers (tritonclient's ``model_config_pb2`` is not
installed).  Text-format parsing is strict about names and types, so a misspelt field, a wrong
enum value or a string where a number belongs fails.  Only the bundle loader is used, not torch.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from drape.bundle_format import MANIFEST
from service.bundle import Bundle, BundleError

_DTYPE = {"float32": "TYPE_FP32", "float16": "TYPE_FP16", "int64": "TYPE_INT64", "int32": "TYPE_INT32",
          "uint8": "TYPE_UINT8", "bool": "TYPE_BOOL", "float64": "TYPE_FP64"}
KINDS = {"cpu": "KIND_CPU", "gpu": "KIND_GPU", "auto": "KIND_AUTO"}
BATCHED = ("pose_encoder", "shape_decoder")

_MESSAGE = None


def model_config_class():
    """A protobuf message class for the subset of Triton's ``inference.ModelConfig`` written here.

    Names and numbers follow ``triton-inference-server/common:protobuf/model_config.proto``
    (ModelConfig name=1, platform=2, max_batch_size=4, input=5, output=6, instance_group=7,
    dynamic_batching=11, backend=17; ModelInput name=1, data_type=2, dims=4; ModelOutput name=1,
    data_type=2, dims=3; ModelInstanceGroup name=1, count=2, gpus=3, kind=4;
    ModelDynamicBatching preferred_batch_size=1, max_queue_delay_microseconds=2).
    """
    global _MESSAGE
    if _MESSAGE is not None:
        return _MESSAGE
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="drape_triton_model_config_subset.proto", package="inference",
                                            syntax="proto3")
    dt = fd.enum_type.add(name="DataType")
    for i, n in enumerate(["TYPE_INVALID", "TYPE_BOOL", "TYPE_UINT8", "TYPE_UINT16", "TYPE_UINT32", "TYPE_UINT64",
                           "TYPE_INT8", "TYPE_INT16", "TYPE_INT32", "TYPE_INT64", "TYPE_FP16", "TYPE_FP32",
                           "TYPE_FP64", "TYPE_STRING", "TYPE_BF16"]):
        dt.value.add(name=n, number=i)

    def msg(name, fields, enums=()):
        m = fd.message_type.add(name=name)
        for ename, values in enums:
            e = m.enum_type.add(name=ename)
            for n, v in values:
                e.value.add(name=n, number=v)
        for fname, num, ftype, label, tname in fields:
            f = m.field.add(name=fname, number=num, type=ftype, label=label)
            if tname:
                f.type_name = tname
        return m

    opt, rep = F.LABEL_OPTIONAL, F.LABEL_REPEATED
    msg("ModelInput", [("name", 1, F.TYPE_STRING, opt, None), ("data_type", 2, F.TYPE_ENUM, opt, ".inference.DataType"),
                       ("dims", 4, F.TYPE_INT64, rep, None)])
    msg("ModelOutput", [("name", 1, F.TYPE_STRING, opt, None),
                        ("data_type", 2, F.TYPE_ENUM, opt, ".inference.DataType"), ("dims", 3, F.TYPE_INT64, rep, None)])
    msg("ModelInstanceGroup", [("name", 1, F.TYPE_STRING, opt, None), ("count", 2, F.TYPE_INT32, opt, None),
                               ("gpus", 3, F.TYPE_INT32, rep, None),
                               ("kind", 4, F.TYPE_ENUM, opt, ".inference.ModelInstanceGroup.Kind")],
        enums=[("Kind", [("KIND_AUTO", 0), ("KIND_GPU", 1), ("KIND_CPU", 2), ("KIND_MODEL", 3)])])
    msg("ModelDynamicBatching", [("preferred_batch_size", 1, F.TYPE_INT32, rep, None),
                                 ("max_queue_delay_microseconds", 2, F.TYPE_UINT64, opt, None)])
    msg("ModelConfig", [("name", 1, F.TYPE_STRING, opt, None), ("platform", 2, F.TYPE_STRING, opt, None),
                        ("max_batch_size", 4, F.TYPE_INT32, opt, None),
                        ("input", 5, F.TYPE_MESSAGE, rep, ".inference.ModelInput"),
                        ("output", 6, F.TYPE_MESSAGE, rep, ".inference.ModelOutput"),
                        ("instance_group", 7, F.TYPE_MESSAGE, rep, ".inference.ModelInstanceGroup"),
                        ("dynamic_batching", 11, F.TYPE_MESSAGE, opt, ".inference.ModelDynamicBatching"),
                        ("backend", 17, F.TYPE_STRING, opt, None)])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    _MESSAGE = message_factory.GetMessageClass(pool.FindMessageTypeByName("inference.ModelConfig"))
    return _MESSAGE


def parse_config(text: str):
    """Parse config.pbtxt text into :func:`model_config_class` (raises text_format.ParseError)."""
    from google.protobuf import text_format

    return text_format.Parse(text, model_config_class()())


def _dims(shape, batched: bool) -> list[int]:
    dims = list(shape[1:] if batched else shape)
    return [d if isinstance(d, int) else -1 for d in dims]


def config_text(name: str, inputs, outputs, max_batch_size: int, kind: str, instances: int,
                queue_delay_us: int = 100) -> str:
    """The config.pbtxt of one graph (inputs/outputs: TensorInfo-like name, shape, dtype)."""
    batched = max_batch_size > 0

    def tensors(key, ts):
        items = []
        for t in ts:
            items.append(f'  {{\n    name: "{t.name}"\n    data_type: {_DTYPE[t.dtype]}\n'
                         f'    dims: [ {", ".join(str(d) for d in _dims(t.shape, batched))} ]\n  }}')
        return f"{key} [\n" + ",\n".join(items) + "\n]\n"

    lines = [f'name: "{name}"\n', 'platform: "onnxruntime_onnx"\n', f"max_batch_size: {max_batch_size}\n",
             tensors("input", inputs), tensors("output", outputs)]
    if batched:
        lines.append(f"dynamic_batching {{\n  max_queue_delay_microseconds: {queue_delay_us}\n}}\n")
    lines.append(f"instance_group [\n  {{\n    count: {instances}\n    kind: {kind}\n  }}\n]\n")
    return "".join(lines)


README = """# Triton model repository of the drape bundle "{name}" ({variant} graphs)

Written by `drape export-triton` from `{bundle}`.  Models (platform `onnxruntime_onnx`):

{models}

The graphs are the bundle's (docs/BUNDLE.md); Triton runs only them.  A client does the rest,
exactly as the drape service does, with the numpy-only `drape` package (`drape.template`,
`drape.normalise`, `drape.frames`) and the files next to this README (`template.npz`,
`garments.npz`, `bundle_manifest.json`):

1. **Validate** the posed body: `(V, 3)` = `({V}, 3)` float32 vertices in the template's vertex
   order (`template.npz`, template `{template}`), finite.
2. **Normalise**: `frame = drape.normalise.body_frame(posed, template)` (root to the origin, yaw
   undone); `posed_local = frame.to_local(posed)`.  Every graph input is in this frame.
3. **vtransf** (per-vertex local-to-world rotations, `(V, 3, 3)`): if the client has them,
   `frame.frames_to_local(vtransf)`; otherwise estimate them from the posed and the rest body:
   `drape.frames.estimate_vtransf(posed_local, rest, template)` (rest = `template.verts` or the
   body's own rest shape; a rotation of the posed body rotates the estimate, so estimating in the
   normalised frame gives local frames directly).
4. **Codes**: garment `g` (index in `bundle_manifest.json` "garments") -> `code_global[g]`
   `(Cg,)`, `code_local[g]` `(V, Cl)` from `garments.npz`; a mix of garments is a weighted sum of
   codes.  Add the batch axis to every input.
5. **Run** `pose_encoder` (cano_verts = rest, posed_verts = posed_local) -> `pose_code`; then
   `shape_decoder` (pose_code, cano_verts, posed_verts, vtransf, code_global, code_local) ->
   body `points`, `normals` `(B, P, 3)` for all P = {P} template body points{gen_step}
6. **Merge**: keep the body points whose cut-map label (`garments.npz` `cut_maps[g]`) is not 2
   (label 0 = unclothed, 1 = deformed; model variant `{model_variant}`: {merge_rule}), append the
   generated points with label 2, and optionally reduce to `num_output_points` = {N} points by
   farthest point sampling (e.g. `fpsample.bucket_fps_kdline_sampling`), the step the service does
   in numpy (it is not an ONNX graph: an in-graph FPS loop is slower than the whole model on CPU).
   For the default body, `stable.npz` (when the bundle has it) holds the subset the service serves
   every frame: per garment name, the indices into the merged cloud in this order.
7. **Undo the normalisation**: `frame.to_world(points)`, `frame.dirs_to_world(normals)`.

Batching: `pose_encoder` and `shape_decoder` have `max_batch_size` {mbs} and dynamic batching
(configs list the dims after the batch axis).  `generator` has `max_batch_size: 0` because its
`grid` input has no batch axis: send the batch axis yourself (dims `-1` = B, M, K*M).  Requests
only batch when every input has the same shape; all shapes here are fixed by the template except
B (and M for the generator).  An ensemble (encoder -> decoder inside Triton) is possible for the
two batched models; the merge and FPS stay outside (or in a Python backend).
"""


def write_repository(bundle: str | Path, out: str | Path, *, variant: str = "fp32", max_batch_size: int = 8,
                     kind: str = "cpu", instances: int = 1, queue_delay_us: int = 100, force: bool = False) -> Path:
    """Write the repository; returns its path.  The bundle is verified first (BundleError)."""
    b = Bundle.load(bundle)
    out = Path(out)
    if out.exists():
        if not force:
            raise FileExistsError(f"{out} exists; pass --force to replace it")
        shutil.rmtree(out)
    if variant not in b.variants:
        raise KeyError(f"unknown variant {variant!r}; the bundle has {', '.join(b.variants)}")
    if max_batch_size < 1:
        raise ValueError("--max-batch-size must be >= 1 (the generator is written unbatched regardless)")
    tmp = out.with_name(f".{out.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    models = []
    for g in b.graphs:
        info = b.graph(g, variant)
        mbs = max_batch_size if g in BATCHED else 0
        text = config_text(g, info.inputs, info.outputs, mbs, KINDS[kind], instances, queue_delay_us)
        parse_config(text)  # must parse as Triton's protobuf text
        (tmp / g / "1").mkdir(parents=True)
        (tmp / g / "config.pbtxt").write_text(text)
        shutil.copyfile(info.file, tmp / g / "1" / "model.onnx")
        ins = ", ".join(t.name for t in info.inputs)
        outs = ", ".join(t.name for t in info.outputs)
        models.append(f"- `{g}/` ({'max_batch_size ' + str(mbs) if mbs else 'unbatched'}): {ins} -> {outs}")
    shutil.copyfile(b.path / MANIFEST, tmp / "bundle_manifest.json")
    for key in ("template", "codes", "examples", "stable"):
        if key in b.manifest:  # stable (the default body's stable subsets) is optional
            shutil.copyfile(b.path / b.manifest[key]["file"], tmp / Path(b.manifest[key]["file"]).name)
    plans = (b.manifest.get("generator") or {}).get("plans")
    if plans:  # the sampling plans a plan graph decodes (drape.sampling)
        shutil.copyfile(b.path / plans["file"], tmp / Path(plans["file"]).name)
    merge = {"hybrid": "region-2 body points are dropped, the generator replaces them",
             "no-cutmap": "all body points are kept (ignore the labels for dropping) and the generated ones added",
             "deform-only": "all body points are kept; there is no generator"}[b.model_variant]
    gen_step = "."
    if b.has_generator:
        gen_step = (f"; and `generator` (cano_verts, posed_verts, code_global, grid) -> `points`, `normals` "
                    f"`(B, K*M, 3)`, K = {b.num_patches}, with `grid = service.bundle.unit_grid(M)`, "
                    f"M = num_generated // K of the garment (default grid {b.default_grid}).")
        if getattr(b, "generator_plan", False):
            gen_step += (" This bundle's generator decodes sampling plans: it also takes `query` (R, Mq, 2) and "
                         "`query_patch` (R,) int64, and `grid` only sets its normalisation; for a garment with a "
                         "plan send `grid = drape.sampling.stats_grid(...)` (manifest `generator.stats_grid`) and "
                         "the garment's `query`, `query_patch` from `plans.npz`, and keep the output rows `keep`; "
                         "for any other garment send the unit grid as `grid`, the same grid tiled K times as "
                         "`query` and `query_patch = 0..K-1`.")
    (tmp / "README.md").write_text(README.format(
        name=b.name, variant=variant, bundle=b.path, models="\n".join(models), V=b.template.num_verts,
        P=b.template.num_points, template=b.template.template_id, gen_step=gen_step, model_variant=b.model_variant,
        merge_rule=merge, N=b.num_output_points, mbs=max_batch_size))
    tmp.replace(out)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", help="bundle folder (drape export)")
    p.add_argument("--out", required=True, help="model repository folder to write")
    p.add_argument("--variant", default="fp32", help="graph variant: fp32 (default) or one of the bundle's")
    p.add_argument("--max-batch-size", type=int, default=8, help="for the pose encoder and shape decoder")
    p.add_argument("--kind", choices=sorted(KINDS), default="cpu", help="instance kind (default cpu)")
    p.add_argument("--instances", type=int, default=1, help="instances per model (default 1)")
    p.add_argument("--queue-delay-us", type=int, default=100, help="dynamic batching queue delay")
    p.add_argument("--force", action="store_true", help="replace an existing repository folder")


def run(args: argparse.Namespace) -> int:
    try:
        out = write_repository(args.bundle, args.out, variant=args.variant, max_batch_size=args.max_batch_size,
                               kind=args.kind, instances=args.instances, queue_delay_us=args.queue_delay_us,
                               force=args.force)
    except (BundleError, FileExistsError, KeyError, ValueError) as e:
        print(f"drape export-triton: {e}", file=sys.stderr)
        return 1
    print(f"drape export-triton: wrote {out}")
    return 0
