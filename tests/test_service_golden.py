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


def _selected(out: dict, labels: np.ndarray) -> int:
    """How many leading points are the selection: the response's own count (``coverage_points``), or
    for answers that carry none (OIP) up to the last generated point (the coverage points follow it)."""
    if out.get("coverage_points") is not None:
        return len(labels) - int(out["coverage_points"])
    gen = np.flatnonzero(labels == 2)
    return int(gen[-1]) + 1 if len(gen) else len(labels)


def golden_check(name: str, out: dict, bundle: Path, tol: dict | None = None) -> None:
    """Compare a /v1/clothe JSON response with tests/golden/<name>.npz (or write it when regenerating).

    The selection (the leading points) is compared point by point.  The coverage points after it
    (``DRAPE_COVERAGE=stable``) come from a per-frame test against distance thresholds, which another
    CPU's last-ulp differences could tip for a point lying on one: their count may differ by
    ``max(3, 2 %)``, and their values are compared when the counts agree.

    Args:
        name: golden file stem.
        out: the response (points, normals, labels; coverage_points when it has them).
        bundle: the bundle folder that produced it (its manifest hash is stored alongside).
        tol: max abs difference per array (labels are compared exactly).
    """
    tol = {**TOL, **(tol or {})}
    path = GOLDEN / f"{name}.npz"
    arrays = {"points": np.asarray(out["points"], np.float32), "normals": np.asarray(out["normals"], np.float32),
              "labels": np.asarray(out["labels"], np.uint8)}
    k = _selected(out, arrays["labels"])
    sha = _manifest_sha(bundle)
    if REGEN:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, manifest_sha256=np.str_(sha), selected=np.int64(k), **arrays)
        return
    if not path.exists():
        pytest.fail(f"{path} is missing; create it with DRAPE_REGEN_GOLDEN=1 (see this module's docstring)")
    with np.load(path, allow_pickle=False) as z:
        ref = {n: z[n] for n in z.files}
    changed = str(ref.pop("manifest_sha256")) != sha
    k_ref = int(ref.pop("selected", len(ref["labels"])))
    hint = (" -- the bundle changed since the golden file was written: regenerate it" if changed else
            " -- same bundle: the service's output changed")
    assert k == k_ref, f"{name}: {k} selected points != golden {k_ref}{hint}"
    tail, tail_ref = len(arrays["labels"]) - k, len(ref["labels"]) - k_ref
    assert abs(tail - tail_ref) <= max(3, 0.02 * tail_ref), f"{name}: {tail} coverage points != golden {tail_ref}{hint}"
    assert (arrays["labels"][k:] == 1).all(), f"{name}: the coverage points must be labelled 1 (deformed)"
    parts = [(slice(0, k), slice(0, k_ref))] + ([(slice(k, None), slice(k_ref, None))] if tail == tail_ref else [])
    for mine, theirs in parts:
        for n, a in arrays.items():
            a, b = a[mine], ref[n][theirs]
            assert a.shape == b.shape, f"{name}: {n} shape {a.shape} != golden {b.shape}{hint}"
            if n == "labels":
                assert (a == b).all(), f"{name}: labels differ at {int((a != b).sum())} points{hint}"
            else:
                err = float(np.abs(a - b).max()) if a.size else 0.0
                assert err <= tol[n], f"{name}: {n} differ by {err:.3g} > {tol[n]}{hint}"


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
