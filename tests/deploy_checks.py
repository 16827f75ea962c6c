"""Checks of a running deployment, shared by tests/test_deploy.py (nginx in front of two local
replicas) and tests/test_docker.py (the image, alone and under compose).

:func:`golden_over_binary_http` clothes the bundle's first example body -- posed vertices and its
rest pose -- over binary HTTP (the Open Inference Protocol's binary tensor extension: raw float32 in,
raw float32/uint8 out) and compares the answer with the stored golden response
(tests/golden/default_<example>.npz, written by tests/test_service_golden.py from the same request
in JSON).
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = ROOT / "models" / "bundles" / "default"


def oip_binary_request(vertices: np.ndarray, canonical: np.ndarray | None, garment: str | None,
                       num_points="all") -> tuple[bytes, dict]:
    """(body, headers) of a binary OIP infer request for one frame."""
    inputs, blobs = [], []
    for name, a in (("vertices", vertices), ("canonical_vertices", canonical)):
        if a is None:
            continue
        raw = np.ascontiguousarray(a, "<f4")[None].tobytes()
        inputs.append({"name": name, "datatype": "FP32", "shape": [1, *a.shape],
                       "parameters": {"binary_data_size": len(raw)}})
        blobs.append(raw)
    params = {"num_points": num_points, "binary_data_output": True}
    if garment is not None:
        params["garment"] = garment
    head = json.dumps({"inputs": inputs, "parameters": params}).encode()
    return head + b"".join(blobs), {"Content-Type": "application/octet-stream",
                                    "Inference-Header-Content-Length": str(len(head))}


def oip_binary_outputs(r: httpx.Response) -> dict[str, np.ndarray]:
    """The binary outputs of an OIP answer, by name, with their shapes (batch axis dropped)."""
    n = int(r.headers["Inference-Header-Content-Length"])
    head = json.loads(r.content[:n])
    out, off = {}, n
    for t in head["outputs"]:
        size = t["parameters"]["binary_data_size"]
        dt = {"FP32": "<f4", "UINT8": "u1"}[t["datatype"]]
        out[t["name"]] = np.frombuffer(r.content[off:off + size], dt).reshape(t["shape"])[0]
        off += size
    assert off == len(r.content), "bytes left over after the outputs"
    return out


def golden_over_binary_http(url: str, bundle: Path = DEFAULT_BUNDLE, timeout: float = 120) -> str:
    """Clothe the first example over binary HTTP at ``url`` and compare with its golden file.

    Returns the example's name; raises AssertionError (golden_check's message) on a difference.
    """
    from tests.test_service_golden import golden_check

    with httpx.Client(base_url=url, timeout=timeout) as c:
        name = c.get("/v1/examples").json()["examples"][0]
        ex = c.get(f"/v1/examples/{name}").json()
        body, headers = oip_binary_request(np.asarray(ex["vertices"], np.float32),
                                           np.asarray(ex["canonical_vertices"], np.float32)
                                           if ex.get("canonical_vertices") is not None else None,
                                           ex.get("garment"))
        r = c.post("/v2/models/drape/infer", content=body, headers=headers)
        assert r.status_code == 200, f"{r.status_code}: {r.text[:300]}"
    golden_check(f"default_{name}", oip_binary_outputs(r), bundle)
    return name
