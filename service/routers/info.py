"""What the loaded bundle offers: /v1/garments, /v1/template, /v1/model, /v1/examples[/{name}]."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from .. import API_VERSION, schemas
from .. import formats as fm
from ..errors import ApiError
from ..inference import example_record, examples_of
from ..state import ServiceState, get_state

router = APIRouter(tags=["info"])


@router.get("/v1/garments", summary="The bundle's garments", responses=schemas.responses(200, schemas.Garments))
async def garments(state: ServiceState = Depends(get_state)):
    eng = state.require_engine()
    out = []
    for i, g in enumerate(state.bundle.garments):
        cut = np.bincount(state.bundle.cut_maps[i], minlength=3)
        fields = {k: getattr(g, k) for k in schemas.GarmentSpec.model_fields}
        out.append({**fields, "num_generated": eng.garment(i).num_generated,
                    "merged_points": eng.merged_count(eng.garment(i)),
                    "cut_map": {"unclothed": int(cut[0]), "deformed": int(cut[1]), "generated": int(cut[2])}})
    return {"default": eng.default_garment, "garments": out,
            "code": {"global_dim": int(state.bundle.code_global.shape[1]),
                     "local_dim": int(state.bundle.code_local.shape[2])},
            "mix_rule": schemas.MIX_RULE}


@router.get("/v1/template", summary="The body template (JSON), or its canonical mesh as PLY",
            responses=schemas.TEMPLATE_RESPONSES)
async def template(request: Request, format: str | None = None, state: ServiceState = Depends(get_state)):
    eng = state.require_engine()
    media = fm.negotiate(request.headers.get("accept"), format, allowed=(fm.JSON, fm.PLY))
    tpl = eng.tpl
    if media == fm.PLY:
        return Response(fm.encode_mesh_ply(tpl.verts, tpl.faces, comment=f"drape template {tpl.template_id}"),
                        media_type=fm.PLY, headers={"Content-Disposition": f'inline; filename="{tpl.template_id}.ply"'})
    return {"id": tpl.template_id, "num_verts": tpl.num_verts, "num_faces": tpl.num_faces,
            "num_points": tpl.num_points, "units": "m", "up_axis": tpl.up_axis, "front_axis": tpl.front_axis,
            "left_axis": "+x" if tpl.front_axis == "-y" and tpl.up_axis == "+z" else None,
            "vertex_order": "the rows of the bundle's template.npz 'verts' (the canonical mesh served as PLY)",
            "has_skinning": tpl.has_skinning, "pose_input": state.rig is not None,
            "pose_input_note": state.rig_error or None,
            "bones": [str(b) for b in tpl.bone_names] if tpl.has_skinning else []}


@router.get("/v1/model", summary="Bundle manifest summary and the backend that runs",
            responses=schemas.responses(200, schemas.ModelInfo))
async def model(state: ServiceState = Depends(get_state)):
    from ..backends import available

    eng = state.require_engine()
    b, settings = state.bundle, state.settings
    m = b.manifest
    return {"name": b.name, "format_version": b.format_version, "bundle": str(settings.bundle),
            "template": m.get("template"), "garments": b.garment_names, "num_output_points": b.num_output_points,
            "opset": b.opset, "onnxruntime_version_exported": m.get("onnxruntime_version"),
            "training": b.training, "parity": b.parity, "variants": b.variant_info,
            "backend": eng.backend.describe(), "engine": eng.describe(), "backends_available": available(),
            "ready": state.ready, "warmup_s": state.warmup_s, "concurrency": state.concurrency,
            "settings": settings.public(),
            "service_version": API_VERSION}


@router.get("/v1/examples", summary="Names of the example bodies shipped in the bundle",
            responses=schemas.responses(200, schemas.Examples))
async def examples(state: ServiceState = Depends(get_state)):
    state.require_engine()
    return {"examples": list(examples_of(state.bundle))}


@router.get("/v1/examples/{name}", summary="One example body, ready to post to /v1/clothe",
            responses=schemas.EXAMPLE_RESPONSES)
async def example(name: str, request: Request, format: str | None = None, state: ServiceState = Depends(get_state)):
    eng = state.require_engine()
    rec = example_record(state.bundle, name)
    if rec is None:
        raise ApiError(404, "unknown example", f"no example {name!r}; examples: {', '.join(examples_of(state.bundle))}")
    media = fm.negotiate(request.headers.get("accept"), format, allowed=(fm.JSON, fm.OCTET, fm.NPY))
    v = rec["vertices"]
    if media == fm.OCTET:
        return Response(np.ascontiguousarray(v, "<f4").tobytes(), media_type=fm.OCTET)
    if media == fm.NPY:
        return Response(fm.encode_npy(v.astype(np.float32)), media_type=fm.NPY)
    rec.setdefault("garment", eng.default_garment)
    return Response(fm.dumps_json(rec), media_type=fm.JSON)
