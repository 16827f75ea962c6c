"""openapi.yaml is exactly what the app serves, and documents every route with examples.

Regenerate after an intended API change:  .venv/bin/drape serve --write-openapi openapi.yaml
"""

from __future__ import annotations

from pathlib import Path

import yaml

from service.app import openapi_document

ROOT = Path(__file__).resolve().parents[1]


def test_openapi_yaml_matches_the_app():
    served = openapi_document()
    committed = yaml.safe_load((ROOT / "openapi.yaml").read_text())
    assert committed == served, ("openapi.yaml differs from the app's OpenAPI document; regenerate it with "
                                 "`drape serve --write-openapi openapi.yaml`")


def _has_example(content: dict) -> bool:
    return any("example" in c or "examples" in c or c.get("schema", {}).get("format") == "binary"
               for c in content.values())


def test_every_route_documented_with_examples():
    doc = openapi_document()
    want = {"/v1/clothe", "/v1/clothe/batch", "/v1/garments", "/v1/template", "/v1/model", "/v1/examples",
            "/v2/health/live", "/v2/health/ready", "/v2/models/{model_name}", "/v2/models/{model_name}/infer",
            "/healthz", "/readyz", "/metrics"}
    assert want <= set(doc["paths"])
    for path, item in doc["paths"].items():
        for method, op in item.items():
            ok = op["responses"].get("200")
            assert ok and _has_example(ok.get("content", {})), (method, path)
            if "requestBody" in op:
                content = op["requestBody"]["content"]
                assert _has_example(content), (method, path)
    body = doc["paths"]["/v1/clothe"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "application/octet-stream", "application/x-npy"}
    out = doc["paths"]["/v1/clothe"]["post"]["responses"]["200"]["content"]
    assert set(out) == {"application/json", "application/octet-stream", "application/x-npy", "model/ply",
                        "model/gltf-binary"}
    assert "binary" in out["application/octet-stream"]["description"] or "25 N" in out["application/octet-stream"]["description"]
    for code in ("413", "415", "422", "503"):
        assert code in doc["paths"]["/v1/clothe"]["post"]["responses"]
    refs = set()

    def walk(o):
        if isinstance(o, dict):
            if "$ref" in o:
                refs.add(o["$ref"].rsplit("/", 1)[-1])
            for v in o.values():
                walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)

    walk(doc)
    assert refs <= set(doc["components"]["schemas"]), refs - set(doc["components"]["schemas"])
