"""Adapters (issue 15, docs/ADAPTERS.md): ``drape adapt`` registers Anny's SOMA topology (a body
template nobody licenses, shipped in the anny wheel) onto the Anny template (a small, fast fit);
SOMA bodies posed with the same parameters as Anny bodies map back onto them; the file is plain
arrays, verified by sha256 and template; frames and units; the SMPL-X model reader on a stand-in
in the official file's layout; and the service clothes a SOMA body end to end over HTTP."""

from __future__ import annotations

import json
import shutil
from json import dumps as json_dumps
from json import loads as json_loads
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("anny")

from drape.adapter import Adapter, AdapterError, AdapterSet, load_adapters  # noqa: E402
from drape.template import BodyTemplate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TEMPLATE = ROOT / "models" / "assets" / "anny_default.npz"
BUNDLE = ROOT / "models" / "bundles" / "default"


@pytest.fixture(scope="module")
def tpl():
    return BodyTemplate.load(TEMPLATE)


@pytest.fixture(scope="module")
def soma_adapter(tmp_path_factory):
    """``drape adapt`` on the SOMA rest mesh, the small version (few fit steps, few samples)."""
    from drape.cli import main
    from models.adapt_bodies import soma_rest

    d = tmp_path_factory.mktemp("adapt")
    v, f = soma_rest()
    mesh = d / "soma_rest.npz"
    np.savez(mesh, vertices=v, faces=f)
    out = d / "adapters" / "soma.npz"
    assert main(["adapt", "--mesh", str(mesh), "--out", str(out), "--steps", "8", "--samples", "8000"]) == 0
    return out


@pytest.fixture(scope="module")
def bodies():
    """6 random shapes x poses in both topologies (the same parameters)."""
    from models.body import load_anny, pose_bodies, sample_phenotypes
    from models.motion import random_poses

    ph = sample_phenotypes(6, seed=5)
    P = random_poses(6, seed=6, bone_labels=list(load_anny().bone_labels))
    return pose_bodies(P, ph).verts, pose_bodies(P, ph, topology="soma").verts


def test_adapt_writes_plain_arrays_and_a_verified_index(soma_adapter, tpl):
    with np.load(soma_adapter, allow_pickle=False) as z:  # no pickle anywhere
        assert all(z[k].dtype != object for k in z.files)
    idx = json.loads((soma_adapter.parent / "adapters.json").read_text())
    assert idx["adapters"]["soma"]["num_verts"] == 18056
    ads = load_adapters(soma_adapter.parent, tpl.template_id, tpl.faces)
    ad = ads["soma"]
    assert ad.num_verts == 18056 and ad.fwd_face.shape == (tpl.num_verts,) and ad.rev_face.shape == (18056,)
    assert soma_adapter.stat().st_size < 2_000_000


def test_soma_bodies_recover_anny_bodies(soma_adapter, bodies, tpl):
    """Posed SOMA -> Anny vertices for random shapes and poses (the small adapter of make test; the
    full one's figures are in docs/results/adapters.json)."""
    ad = Adapter.load(soma_adapter)
    anny, soma = bodies
    rec = np.stack([ad.to_anny(s) for s in soma])
    err = np.linalg.norm(rec - anny, axis=-1) * 1e3
    assert err.mean() < 3.0, err.mean()
    assert np.percentile(err, 99) < 15.0
    assert err.max() < 30.0
    # a body that is not the one posted gives large errors: the test can fail
    assert np.linalg.norm(ad.to_anny(soma[1]) - anny[0], axis=-1).mean() * 1e3 > 30
    # and the reverse: Anny vertices -> the SOMA body
    back = ad.to_source(anny[0], tpl.faces)
    assert np.linalg.norm(back - soma[0], axis=-1).mean() * 1e3 < 3.0


def test_a_scaled_body_is_fitted_with_its_scale(bodies, tpl, tmp_path):
    """A SOMA body 1.1x Anny's size and moved (no Anny phenotype is that body): the fit finds the
    scale, and the scaled bodies are recovered within the unscaled tolerance (without the scale the
    phenotype bends and vertices land shifted along the surface); the file keeps the scale."""
    from models.adapt import build_adapter
    from models.adapt_bodies import soma_rest

    k, t = 1.1, np.array([0.03, -0.02, 0.05], np.float32)
    v, f = soma_rest()
    ad = build_adapter("soma-big", v * k + t, f, template=tpl, steps=8, samples=8000, log=lambda *_: None)
    assert abs(ad.body_scale - k) < 0.01 * k, ad.body_scale
    assert abs(np.ptp(ad.canonical[:, 2]) / np.ptp(tpl.verts[:, 2]) - k) < 0.015  # the canonical body at its size
    ad = Adapter.load(ad.save(tmp_path / "soma-big.npz"))
    assert abs(ad.body_scale - k) < 0.01 * k
    anny, soma = bodies
    rec = np.stack([ad.to_anny(s * k + t) for s in soma])
    err = np.linalg.norm(rec - (anny * k + t), axis=-1) * 1e3
    assert err.mean() < 3.0, err.mean()
    assert np.percentile(err, 99) < 15.0
    assert err.max() < 30.0


def test_frames_and_units_go_both_ways(soma_adapter, bodies):
    """A Y-up body in centimetres maps onto the same Anny body; answers go back into its frame."""
    from drape.adapter import UNITS, UP_ROTATIONS
    from models.adapt_bodies import to_frame

    ad = Adapter.load(soma_adapter)
    yc = Adapter(**{**{k: getattr(ad, k) for k in Adapter.__dataclass_fields__},
                    "rotation": UP_ROTATIONS["y"].astype(np.float32), "scale": UNITS["cm"], "up": "y", "units": "cm"})
    soma = bodies[1][0]
    src = to_frame(soma, "y", "cm")
    assert np.ptp(src[:, 1]) > 100  # centimetres, y up
    np.testing.assert_allclose(yc.to_anny(src), ad.to_anny(soma), atol=1e-4)
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    np.testing.assert_allclose(yc.source_to_anny_frame(yc.points_to_source(pts)), pts, atol=1e-5)
    n = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(yc.dirs_to_source(n), axis=1), 1, atol=1e-5)
    assert yc.dirs_to_source(np.array([[0, 0, 1.0]], np.float32))[0] @ [0, 1, 0] > 0.999  # Anny up -> source y


def test_to_anny_takes_any_finite_body(soma_adapter):
    """Garbage in (no body at all) still maps to finite vertices: the skinning fit is ridged and never
    divides by a degenerate spread.  The mapping's cost is a figure of scripts/adapter_figures.py
    (docs/results/adapters.json), not an assertion here."""
    ad = Adapter.load(soma_adapter)
    assert ad.has_skin
    for seed in range(3):
        x = np.random.default_rng(seed).normal(size=(ad.num_verts, 3)).astype(np.float32)
        out = ad.to_anny(x)
        assert out.shape == (13718, 3) and out.dtype == np.float32 and np.isfinite(out).all()


def test_verification_refuses_a_changed_file_or_another_template(soma_adapter, tpl, tmp_path):
    d = tmp_path / "ads"
    shutil.copytree(soma_adapter.parent, d)
    with open(d / "soma.npz", "ab") as f:
        f.write(b"x")
    with pytest.raises(AdapterError, match="sha256"):
        load_adapters(d, tpl.template_id, tpl.faces)
    with pytest.raises(AdapterError, match="made for template"):
        load_adapters(soma_adapter.parent, "smplx", tpl.faces)
    with pytest.raises(AdapterError, match="made for template"):
        load_adapters(soma_adapter.parent, tpl.template_id, tpl.faces[:, ::-1])
    with pytest.raises(AdapterError, match="adapters.json"):
        load_adapters(tmp_path, tpl.template_id, tpl.faces)


def test_vertex_count_matching_names_every_accepted_count(soma_adapter):
    ad = Adapter.load(soma_adapter)
    s = AdapterSet({"soma": ad}, "anny-default", 13718)
    assert s.resolve(None, 13718) is None and s.resolve(None, 18056) is ad and s.resolve("soma", 5) is ad
    with pytest.raises(ValueError, match=r"\(13718, 3\) \(anny-default\) or \(18056, 3\) \(template 'soma'\)"):
        s.resolve(None, 100)
    with pytest.raises(ValueError, match="unknown template 'smplx'"):
        s.resolve("smplx", 18056)
    twin = AdapterSet({"soma": ad, "soma2": ad}, "anny-default", 13718)
    with pytest.raises(ValueError, match="name one"):
        twin.resolve(None, 18056)


def test_smplx_model_file_reader_on_a_stand_in(tmp_path):
    """The official SMPLX_*.npz layout: v_template (V, 3), f (F, 3), shapedirs (V, 3, 400) and object
    arrays beside them (never unpickled); betas add shape directions."""
    from models.adapt import read_mesh

    rng = np.random.default_rng(0)
    V = 40
    v = rng.normal(size=(V, 3))
    f = rng.integers(0, V, size=(60, 3)).astype(np.uint32)
    sd = rng.normal(size=(V, 3, 400)) * 0.01
    p = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(p, v_template=v, f=f, shapedirs=sd, joint2num=np.array({"pelvis": 0}, dtype=object),
             allow_pickle=True)
    got_v, got_f = read_mesh(p)
    np.testing.assert_allclose(got_v, v, atol=1e-6)
    np.testing.assert_array_equal(got_f, f)
    got_b, _ = read_mesh(p, betas=[1.0, -2.0])
    np.testing.assert_allclose(got_b, v + sd[:, :, 0] - 2 * sd[:, :, 1], atol=1e-5)
    bad = tmp_path / "other.npz"
    np.savez(bad, something=v)
    with pytest.raises(ValueError, match="v_template"):
        read_mesh(bad)


# ------------------------------------------------------------------------------------ the service
def test_service_clothes_a_soma_body_over_http(soma_adapter, bodies):
    """A real uvicorn with DRAPE_ADAPTERS: GET /v1/templates, a SOMA body clothed (matched by vertex
    count and by name), its answer near the directly clothed Anny body, and the 4xx naming counts."""
    import httpx

    from tests.live import LiveServer

    with LiveServer(BUNDLE, api_key="", adapters=soma_adapter.parent, log_format="json", warmup="off") as srv, \
            httpx.Client(base_url=srv.url, timeout=120) as c:
        assert srv.proc.poll() is None, srv.log()[-3000:]
        t = c.get("/v1/templates").json()
        assert t["default"] == "anny-default"
        by = {e["name"]: e for e in t["templates"]}
        assert by["anny-default"]["num_verts"] == 13718 and by["soma"]["num_verts"] == 18056
        assert by["soma"]["up"] == "z" and by["soma"]["adapter"] is True
        anny, soma = bodies
        shift = np.array([0.4, -1.0, 0.2], np.float32)  # anywhere in the world
        opts = {"garment": "knee_skirt", "num_points": None, "selection": "fps"}
        direct = c.post("/v1/clothe", json={"vertices": (anny[2] + shift).tolist(), **opts})
        via = c.post("/v1/clothe", json={"vertices": (soma[2] + shift).tolist(), **opts})
        named = c.post("/v1/clothe", json={"vertices": (soma[2] + shift).tolist(), "template": "soma",
                                           "num_points": 500})
        assert direct.status_code == via.status_code == named.status_code == 200, via.text
        d, v = direct.json(), via.json()
        pd, pv = np.asarray(d["points"]), np.asarray(v["points"])
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(pd).query(pv)
        assert np.median(dist) < 0.004 and np.percentile(dist, 95) < 0.015  # the same clothed body
        assert len(named.json()["points"]) == 500
        wrong = c.post("/v1/clothe", json={"vertices": np.zeros((100, 3)).tolist()})
        assert wrong.status_code == 422
        assert "(13718, 3)" in wrong.json()["detail"] and "(18056, 3)" in wrong.json()["detail"]
        unknown = c.post("/v1/clothe", json={"vertices": soma[2].tolist(), "template": "smplx"})
        assert unknown.status_code == 422 and "soma" in unknown.json()["detail"]
        batch = c.post("/v1/clothe/batch", json={"frames": [{"vertices": soma[0].tolist()},
                                                            {"vertices": anny[0].tolist()}], "num_points": 300})
        assert batch.status_code == 200 and len(batch.json()["frames"]) == 2


def test_answer_comes_back_in_the_source_frame(soma_adapter, bodies):
    """Y-up centimetre SOMA bodies: the answer is in centimetres, y up, where the body is."""
    from fastapi.testclient import TestClient

    from drape.adapter import UNITS, UP_ROTATIONS, write_index_entry
    from models.adapt_bodies import to_frame
    from service.app import create_app
    from service.settings import Settings

    ad = Adapter.load(soma_adapter)
    yc = Adapter(**{**{k: getattr(ad, k) for k in Adapter.__dataclass_fields__}, "name": "soma-cm-yup",
                    "rotation": UP_ROTATIONS["y"].astype(np.float32), "scale": UNITS["cm"], "up": "y", "units": "cm"})
    d = soma_adapter.parent.parent / "ycm"
    p = yc.save(d / "soma-cm-yup.npz")
    write_index_entry(d, p, yc)
    app = create_app(Settings(_env_file=None, bundle=BUNDLE, adapters=d, warmup="off", api_key=None, coverage="off"))
    src = to_frame(bodies[1][3], "y", "cm") + np.array([300.0, 0.0, -50.0], np.float32)
    with TestClient(app) as c:
        r = c.post("/v1/clothe", json={"vertices": src.tolist(), "num_points": 2000, "selection": "fps"})
        assert r.status_code == 200, r.text
        pts = np.asarray(r.json()["points"])
        assert abs(np.median(pts[:, 0]) - np.median(src[:, 0])) < 10  # cm, where the body is
        assert 100 < np.ptp(pts[:, 1]) < 250  # a body's height in cm along y
        assert c.get("/v1/templates").json()["templates"][1]["units"] == "cm"


def test_every_transport_takes_an_adapter_body(soma_adapter, bodies):
    """Raw float32, .npy, OIP and the WebSocket stream clothe a SOMA body as JSON does: by vertex
    count or by name (``?template=``, ``parameters.template``, the stream's config), and each
    refusal names the accepted counts."""
    import io

    from fastapi.testclient import TestClient

    from service import formats as fm
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(_env_file=None, bundle=BUNDLE, adapters=soma_adapter.parent, warmup="off", coverage="off",
                              api_key=None))
    soma = bodies[1][2] + np.array([0.3, -0.5, 0.0], np.float32)
    opts = {"num_points": 400, "selection": "stable"}
    with TestClient(app) as c:
        want = np.asarray(c.post("/v1/clothe", json={"vertices": soma.tolist(), **opts}).json()["points"], np.float32)
        ref = c.post("/v1/clothe", json={"vertices": bodies[0][2].tolist(), **opts})
        assert not np.allclose(np.asarray(ref.json()["points"]), want, atol=1e-3)  # a different body indeed

        def raw(body, ctype, params=""):
            r = c.post(f"/v1/clothe?num_points=400&selection=stable&format=bin{params}", content=body,
                       headers={"content-type": ctype})
            assert r.status_code == 200, r.text
            return np.frombuffer(r.content[: 400 * 12], "<f4").reshape(400, 3)

        buf = io.BytesIO()
        np.save(buf, soma)
        for got in (raw(soma.tobytes(), fm.OCTET), raw(soma.tobytes(), fm.OCTET, "&template=soma"),
                    raw(buf.getvalue(), fm.NPY)):
            np.testing.assert_allclose(got, want, atol=2e-5)
        batch = c.post("/v1/clothe/batch?num_points=400&selection=stable", content=np.stack([soma, soma]).tobytes(),
                       headers={"content-type": fm.OCTET})
        assert batch.status_code == 200 and len(batch.json()["frames"]) == 2
        np.testing.assert_allclose(np.asarray(batch.json()["frames"][1]["points"]), want, atol=2e-5)
        bad = c.post("/v1/clothe", content=np.zeros((100, 3), np.float32).tobytes(), headers={"content-type": fm.OCTET})
        assert bad.status_code == 422 and "(13718, 3)" in bad.text and "(18056, 3)" in bad.text
        wrong = c.post("/v1/clothe?template=soma", content=bodies[0][2].tobytes(), headers={"content-type": fm.OCTET})
        assert wrong.status_code == 422 and "(18056, 3)" in wrong.text
        unknown = c.post("/v1/clothe?template=smplx", content=soma.tobytes(), headers={"content-type": fm.OCTET})
        assert unknown.status_code == 422 and "soma" in unknown.json()["detail"]

        # OIP (KServe v2), matched by count and by parameters.template
        for params in ({"num_points": 400, "selection": "stable"}, {"num_points": 400, "template": "soma"}):
            r = c.post("/v2/models/drape/infer", json={"inputs": [
                {"name": "vertices", "datatype": "FP32", "shape": [1, len(soma), 3], "data": soma.ravel().tolist()}],
                "parameters": params})
            assert r.status_code == 200, r.text
            out = {o["name"]: o for o in r.json()["outputs"]}
            np.testing.assert_allclose(np.asarray(out["points"]["data"], np.float32).reshape(-1, 3), want, atol=2e-5)
        meta = c.get("/v2/models/drape").json()["parameters"]
        assert meta["templates"]["soma"] == 18056 and "template" in meta["request_parameters"]

        # the stream: by count, then with the template named in the config
        for query, cfg in (("", None), ("", {"type": "config", "template": "soma"}), ("&template=soma", None)):
            with c.websocket_connect(f"/v1/stream?num_points=400&selection=stable{query}") as ws:
                hello = json_loads(ws.receive_text())
                if cfg is not None:
                    ws.send_text(json_dumps(cfg))
                    hello = json_loads(ws.receive_text())
                ws.send_bytes(fm.ws_encode_request(7, soma))
                fid, pts, _, _, _ = fm.ws_decode_response(ws.receive_bytes())
                assert fid == 7
                np.testing.assert_allclose(pts, want, atol=2e-5)
                if query or cfg:
                    assert hello["template"] == "soma" and hello["vertices"] == 18056
                    ws.send_bytes(fm.ws_encode_request(8, bodies[0][2]))  # the other template: refused, named
                    err = json_loads(ws.receive_text())
                    assert err["type"] == "error" and "18056" in err["detail"]


def test_skin_correction_lowers_the_worst_recovery_error(soma_adapter, bodies, tmp_path):
    """``drape adapt`` stores the per-frame skinning correction by default (Anny's skinning fitted to the
    mapped body around the crease between the legs, re-posing it): it lowers the worst recovery error
    on posed SOMA bodies, a file without it (older adapters, ``--no-skin``) still loads and maps, and
    the fast fit equals the plain reference."""
    from drape.adapter import SKIN_ARRAYS, skin_fit, skin_fit_reference

    ad = Adapter.load(soma_adapter)
    assert ad.has_skin and ad.meta["skin_correction"]["support"] == len(ad.skin_support) <= 192
    plain = Adapter.load(soma_adapter)
    for k in SKIN_ARRAYS:
        setattr(plain, k, None)
    plain.skin_iters = 0
    plain = Adapter.load(plain.save(tmp_path / "soma-plain.npz"))
    assert not plain.has_skin
    anny, soma = bodies
    off = np.linalg.norm(np.stack([plain.to_anny(s) for s in soma]) - anny, axis=-1) * 1e3
    np.testing.assert_allclose(np.stack([ad.to_anny(s, skin=False) for s in soma]),
                               np.stack([plain.to_anny(s) for s in soma]), atol=1e-6)
    on = np.linalg.norm(np.stack([ad.to_anny(s) for s in soma]) - anny, axis=-1) * 1e3
    assert on.max() < off.max() - 1.0, (on.max(), off.max())
    assert on.mean() < 3.0
    v = ad.to_anny(soma[0], skin=False)
    fast = ad.skin_correct(v, fit=lambda *a: skin_fit(*a[:5], 2))
    ref = ad.skin_correct(v, fit=lambda *a: skin_fit_reference(*a[:5], 2))
    assert np.abs(fast - ref).max() < 1e-4
