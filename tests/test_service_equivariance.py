"""Moving and turning the input body (translation + yaw about the up axis) moves and turns the
output by exactly the same transform (within 1e-4 m), for every selection mode and for given or
estimated vtransf."""

from __future__ import annotations

import numpy as np
import pytest

from drape.normalise import axis_angle_matrix
from tests.service_fixtures import bundle_dir, make_client  # noqa: F401

TOL_M = 1e-4


@pytest.fixture(scope="module")
def client(bundle_dir):  # noqa: F811
    with make_client(bundle_dir) as c:
        yield c


def _transform(seed: int):
    rng = np.random.default_rng(seed)
    R = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi))
    t = rng.uniform(-30, 30, 3) * [1, 1, 0.1]
    return R, t


def _apply(v, R, t):
    return (v.astype(np.float64) @ R.T + t).astype(np.float32)


@pytest.mark.parametrize("options", [{}, {"num_points": None}, {"num_points": 200, "selection": "fps"},
                                     {"num_points": 300, "selection": "stable"}],
                         ids=["default", "all-points", "fps", "stable"])
def test_translation_and_yaw_equivariance(client, options):
    names = client.get("/v1/examples").json()["examples"]
    for i, name in enumerate(names):
        ex = client.get(f"/v1/examples/{name}").json()
        v = np.asarray(ex["vertices"], np.float32)
        base = client.post("/v1/clothe", json={**ex, **options}).json()
        P, N = np.asarray(base["points"], np.float64), np.asarray(base["normals"], np.float64)
        for seed in range(2):
            R, t = _transform(10 * i + seed)
            moved = client.post("/v1/clothe", json={**ex, **options, "vertices": _apply(v, R, t).tolist()}).json()
            assert moved["labels"] == base["labels"]
            err = np.abs(np.asarray(moved["points"]) - (P @ R.T + t)).max()
            assert err < TOL_M, (name, seed, err)
            assert np.abs(np.asarray(moved["normals"]) - N @ R.T).max() < 1e-3
            # the reported frame follows the transform
            np.testing.assert_allclose(moved["frame"]["root"], np.asarray(base["frame"]["root"]) @ R.T + t, atol=1e-3)


def test_given_vtransf_is_turned_too(client, bundle_dir):  # noqa: F811
    """A client that sends vtransf (world local->world rotations) gets the same equivariance."""
    from service.bundle import Bundle

    b = Bundle.load(bundle_dir)
    if "vtransf" not in b.examples:
        pytest.skip("the bundle's examples carry no vtransf")
    v, vt = b.examples["vertices"][0], b.examples["vtransf"][0]
    body = {"vertices": v.tolist(), "vtransf": vt.tolist(), "canonical_vertices": b.examples["rest_verts"][0].tolist(),
            "num_points": None}
    base = client.post("/v1/clothe", json=body).json()
    R, t = _transform(99)
    vt2 = np.einsum("ij,vjk->vik", R, vt.astype(np.float64)).astype(np.float32)
    moved = client.post("/v1/clothe", json={**body, "vertices": _apply(v, R, t).tolist(), "vtransf": vt2.tolist()}).json()
    err = np.abs(np.asarray(moved["points"]) - (np.asarray(base["points"]) @ R.T + t)).max()
    assert err < TOL_M, err
    # and given vtransf is close to the estimate (both are the body's frames)
    est = client.post("/v1/clothe", json={k: body[k] for k in ("vertices", "canonical_vertices", "num_points")}).json()
    assert np.abs(np.asarray(est["points"]) - np.asarray(base["points"])).max() < 0.02
