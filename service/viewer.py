"""The browser viewer: ``GET /viewer`` (a page, its script and style, three.js vendored beside them) and
``GET /viewer/motion`` (a short walk clip of the bundle's rig for the page's stream mode).

Nothing here is fetched from the network at run time: three.js is vendored from npm at a pinned
version by ``scripts/vendor-three.sh`` into ``service/static/viewer/vendor/three`` (its licence and
version beside it).  The page talks to the service's public API only (``/v1/garments``,
``/v1/examples``, ``/v1/clothe``, ``WS /v1/stream``).  These routes are not part of the API contract
(``include_in_schema=False``: they are not in openapi.yaml).

Include it with ``app.include_router(service.viewer.router)``.
"""

from __future__ import annotations

import mimetypes
from pathlib import Path

import anyio
import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response

STATIC = Path(__file__).resolve().parent / "static" / "viewer"

#: motion clip: frames per second and number of frames (one stride a second, looped by the page)
MOTION_FPS = 30
MOTION_FRAMES = 30

router = APIRouter(include_in_schema=False)

# ES modules must come as JavaScript whatever the host's mime.types says
_TYPES = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
          ".html": "text/html; charset=utf-8", "": "text/plain; charset=utf-8"}


def static_files() -> dict[str, Path]:
    """URL path under /viewer/static/ -> file, for every shipped file (nothing else is served)."""
    return {p.relative_to(STATIC).as_posix(): p for p in sorted(STATIC.rglob("*")) if p.is_file()}


_FILES = static_files()


def _error(status: int, error: str, detail: str) -> JSONResponse:
    return JSONResponse({"error": error, "detail": detail}, status_code=status)


@router.get("/viewer")
async def viewer_page():
    return FileResponse(STATIC / "index.html", media_type=_TYPES[".html"], headers={"Cache-Control": "no-cache"})


@router.get("/viewer/")
async def viewer_slash():
    return RedirectResponse("/viewer", status_code=307)


@router.get("/viewer/static/{path:path}")
async def viewer_static(path: str):
    f = _FILES.get(path)
    if f is None:
        return _error(404, "not found", f"no viewer file {path!r}")
    media = _TYPES.get(f.suffix) or mimetypes.guess_type(f.name)[0] or "application/octet-stream"
    return FileResponse(f, media_type=media, headers={"Cache-Control": "no-cache"})


def walk_clip(rig, frames: int = MOTION_FRAMES, fps: int = MOTION_FPS) -> np.ndarray:
    """(F, V, 3) float32: one walking stride in place (hips +-26 deg, knees up to 29 deg), looping."""
    out = []
    for k in range(frames):
        ph = 2 * np.pi * k / frames  # one stride over the clip; frames / fps seconds
        rot = {"upperleg01.L": [-0.45 * np.sin(ph), 0, 0], "upperleg01.R": [0.45 * np.sin(ph), 0, 0],
               "lowerleg01.L": [0.5 * max(0.0, np.sin(ph + 1.2)), 0, 0],
               "lowerleg01.R": [0.5 * max(0.0, -np.sin(ph + 1.2)), 0, 0],
               "upperarm01.L": [0.3 * np.sin(ph), 0, 0], "upperarm01.R": [-0.3 * np.sin(ph), 0, 0]}
        rot = {b: r for b, r in rot.items() if b in rig.index}
        out.append(rig.pose({"rotations": rot, "translation": [0.0, 0.0, 0.0]})[0])
    return np.stack(out).astype(np.float32)


_CLIPS: dict[int, bytes] = {}


@router.get("/viewer/motion")
async def viewer_motion(request: Request):
    """The walk clip as raw float32 F x V x 3 (headers X-Drape-Frames, X-Drape-Fps); 204 (no content, the reason
    in X-Drape-Motion) when the bundle has no rig to pose: the page then interpolates between the example bodies
    (204 rather than 404, which browsers log as a console error)."""
    state = getattr(request.app.state, "drape", None)
    rig = getattr(state, "rig", None)
    if rig is None:
        why = getattr(state, "rig_error", "") or "the service has no posable rig"
        return Response(status_code=204, headers={"X-Drape-Motion": f"none: {why}"[:200]})
    key = id(rig)
    if key not in _CLIPS:
        _CLIPS.clear()
        _CLIPS[key] = (await anyio.to_thread.run_sync(walk_clip, rig)).tobytes()
    return Response(_CLIPS[key], media_type="application/octet-stream",
                    headers={"X-Drape-Frames": str(MOTION_FRAMES), "X-Drape-Fps": str(MOTION_FPS),
                             "X-Drape-Motion": "walk in place, one stride a second", "Cache-Control": "no-cache"})
