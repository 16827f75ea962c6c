"""Golden responses: a fixed request's output is compared with a stored file under tests/golden/.

Regenerate (after an intended change of the model, the bundle or the pipeline):

    DRAPE_REGEN_GOLDEN=1 .venv/bin/python -m pytest -q tests/test_service_golden.py

A golden file stores the output arrays plus the manifest sha256 of the bundle that made it, so a
failure says whether the bundle changed (regenerate) or the service did (investigate).

* ``fake_stride``: the hand-written fake bundle (deterministic graphs): guards the pipeline itself
  (normalisation, vtransf estimate, merge, stable selection, restore).
* ``default_<example>``: the committed default bundle (models/bundles/default), first example body,
  first garment -- skipped until that bundle exists.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from tests.service_fixtures import fake_bundle_dir, make_client  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
DEFAULT_BUNDLE = ROOT / "models" / "bundles" / "default"
REGEN = os.environ.get("DRAPE_REGEN_GOLDEN", "") in ("1", "true", "yes")
TOL = {"points": 1e-4, "normals": 1e-3}


def _manifest_sha(bundle: Path) -> str:
    return hashlib.sha256((Path(bundle) / "manifest.json").read_bytes()).hexdigest()


def golden_check(name: str, out: dict, bundle: Path, tol: dict | None = None) -> None:
    """Compare a /v1/clothe JSON response with tests/golden/<name>.npz (or write it when regenerating).

    Args:
        name: golden file stem.
        out: the response (points, normals, labels).
        bundle: the bundle folder that produced it (its manifest hash is stored alongside).
        tol: max abs difference per array (labels are compared exactly).
    """
    tol = {**TOL, **(tol or {})}
    path = GOLDEN / f"{name}.npz"
    arrays = {"points": np.asarray(out["points"], np.float32), "normals": np.asarray(out["normals"], np.float32),
              "labels": np.asarray(out["labels"], np.uint8)}
    sha = _manifest_sha(bundle)
    if REGEN:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, manifest_sha256=np.str_(sha), **arrays)
        return
    if not path.exists():
        pytest.fail(f"{path} is missing; create it with DRAPE_REGEN_GOLDEN=1 (see this module's docstring)")
    with np.load(path, allow_pickle=False) as z:
        ref = {k: z[k] for k in z.files}
    changed = str(ref.pop("manifest_sha256")) != sha
    hint = (" -- the bundle changed since the golden file was written: regenerate it" if changed else
            " -- same bundle: the service's output changed")
    for k, a in arrays.items():
        assert a.shape == ref[k].shape, f"{name}: {k} shape {a.shape} != golden {ref[k].shape}{hint}"
        if k == "labels":
            assert (a == ref[k]).all(), f"{name}: labels differ at {int((a != ref[k]).sum())} points{hint}"
        else:
            err = float(np.abs(a - ref[k]).max()) if a.size else 0.0
            assert err <= tol[k], f"{name}: {k} differ by {err:.3g} > {tol[k]}{hint}"


def test_golden_fake_bundle(fake_bundle_dir):  # noqa: F811
    with make_client(fake_bundle_dir, coverage="stable") as c:  # the service's default
        ex = c.get("/v1/examples/stride").json()
        out = c.post("/v1/clothe", json={**ex, "garment": "dress", "num_points": 300, "selection": "stable"}).json()
    golden_check("fake_stride", out, fake_bundle_dir)


@pytest.mark.skipif(not (DEFAULT_BUNDLE / "manifest.json").exists(), reason="models/bundles/default not committed yet")
def test_golden_default_bundle():
    with make_client(DEFAULT_BUNDLE, coverage="stable") as c:  # what a deployment serves (tests/deploy_checks.py)
        name = c.get("/v1/examples").json()["examples"][0]
        ex = c.get(f"/v1/examples/{name}").json()
        # all merged points (no point selection): a farthest-point choice could flip on another CPU's
        # last-ulp differences, the merged cloud itself is compared within the tolerances
        out = c.post("/v1/clothe", json={**ex, "num_points": None})
        assert out.status_code == 200, out.text[:300]
    golden_check(f"default_{name}", out.json(), DEFAULT_BUNDLE)
