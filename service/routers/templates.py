"""The body templates a frame may come in: GET /v1/templates (the bundle's own and every adapter;
docs/ADAPTERS.md)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from .. import schemas
from ..state import ServiceState, get_state

router = APIRouter(tags=["info"])


@router.get("/v1/templates", summary="Body templates accepted (the bundle's and its adapters')",
            responses=schemas.responses(200, schemas.Templates))
async def templates(state: ServiceState = Depends(get_state)):
    tpl = state.require_engine().tpl
    own = {"name": tpl.template_id, "num_verts": tpl.num_verts, "num_faces": tpl.num_faces,
           "up": tpl.up_axis.lstrip("+-"), "front": tpl.front_axis, "units": "m", "adapter": False,
           "template_id": tpl.template_id}
    out = [own]
    for name, ad in state.adapters.adapters.items():
        d = ad.describe()
        out.append({"name": name, "num_verts": d["num_verts"], "num_faces": d["num_faces"], "up": d["up"],
                    "front": d["front"], "units": d["units"], "adapter": True, "template_id": d["template_id"]})
    return {"default": tpl.template_id, "templates": out}
