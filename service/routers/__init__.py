"""One APIRouter per resource: ops (probes, metrics), info (garments, template, model, examples),
clothe (one frame, a batch), stream (WebSocket), oip (Open Inference Protocol)."""
