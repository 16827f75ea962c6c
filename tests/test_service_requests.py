"""One request model for every transport (service/requests.py): the same rules for JSON bodies,
query strings, batch defaults, OIP parameters and the stream's config."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service import formats as fm
from service import schemas
from service.errors import ApiError
from service.requests import BatchInput, FrameInput, FrameOptions, StreamConfig, check_batch
from service.routers.oip import OipParameters
from tests.service_fixtures import fake_bundle_dir, make_client  # noqa: F401

MODELS = (FrameInput, FrameOptions, OipParameters, StreamConfig)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("sent,want", [(None, None), ("all", None), ("None", None), ("null", None), (12, 12),
                                       (-1, -1)])
def test_num_points_same_rule_everywhere(model, sent, want):
    assert model.parse({"num_points": sent}).num_points == want
    assert model.parse({"num_points": sent}, text=True).num_points == want


@pytest.mark.parametrize("model", MODELS)
def test_num_points_digits_only_as_text(model):
    """Digits in a string are a number only where values are text (query strings, OIP parameters);
    in a JSON body "12" is refused rather than read as 12, and text is ASCII digits only."""
    assert model.parse({"num_points": "12"}, text=True).num_points == 12
    assert model.parse({"num_points": "-1"}, text=True).num_points == -1
    with pytest.raises(ApiError, match="not a number in a string"):
        model.parse({"num_points": "12"})
    for sent in (" 5", "5 ", "1_000", "\uff15", "+5", "0x10", "1e3", "9" * 30):
        with pytest.raises(ApiError, match="num_points must be an integer or 'all'"):
            model.parse({"num_points": sent}, text=True)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("sent", [True, 1.5, "x", [3]])
def test_num_points_refused_everywhere(model, sent):
    with pytest.raises(ApiError) as e:
        model.parse({"num_points": sent})
    assert e.value.status == 422 and "num_points" in e.value.detail


@pytest.mark.parametrize("model", MODELS)
def test_garment_json_string_and_selection(model):
    o = model.parse({"garment": ' {"mix": {"a": 1}}', "selection": "fps"})
    assert o.garment == {"mix": {"a": 1}} and o.selection == "fps"
    with pytest.raises(ApiError, match="stable, fps"):
        model.parse({"selection": "random"})
    with pytest.raises(ApiError, match="not valid JSON"):
        model.parse({"garment": '{"mix": '})


def test_unknown_fields_name_what_is_expected():
    with pytest.raises(ApiError) as e:
        FrameInput.parse({"vertices": [], "colour": "red"}, "frames[3]: ")
    assert e.value.detail.startswith("frames[3]: unknown fields ['colour']") and "vertices" in e.value.detail
    with pytest.raises(ApiError, match="JSON object"):
        FrameInput.parse([1, 2])
    with pytest.raises(ApiError, match="unknown query parameters"):
        FrameOptions.from_query({"colour": "red"})
    assert StreamConfig.parse({"type": "config", "smoothing": 0.5}).smoothing == 0.5
    with pytest.raises(ApiError, match=r"\[0, 1\)"):
        StreamConfig.parse({"smoothing": 1.0})


def test_batch_defaults_and_limit():
    b = BatchInput.parse({"frames": [{"vertices": [1]}, {"vertices": [2], "num_points": None}], "num_points": 7,
                          "garment": "g"})
    f0, f1 = b.frame_inputs(max_batch=2)
    assert f0.merged(b) == {"garment": "g", "num_points": 7, "selection": None}
    assert f1.merged(b) == {"garment": "g", "num_points": None, "selection": None}
    with pytest.raises(ApiError, match=r"1\.\.1 frames"):
        b.frame_inputs(max_batch=1)
    with pytest.raises(ApiError, match="batch size"):
        check_batch(0, 8)


def test_documented_frame_is_the_parsed_frame():
    """The OpenAPI document describes the JSON bodies with the models that parse them (field for
    field, with JSON types), and those types document without constraining what is parsed."""
    from service.app import openapi_document

    doc = openapi_document()
    for path, model in (("/v1/clothe", FrameInput), ("/v1/clothe/batch", BatchInput)):
        body = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
        assert body == {"$ref": f"#/components/schemas/{model.__name__}"}
        props = doc["components"]["schemas"][model.__name__]["properties"]
        assert set(props) == set(model.model_fields)
        assert all(p.get("description") for k, p in props.items() if k != "canonical_vertices" or model is FrameInput)
    frame = doc["components"]["schemas"]["FrameInput"]["properties"]
    assert frame["vertices"]["anyOf"][0] == {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
    assert frame["selection"]["anyOf"][0]["enum"] == ["stable", "fps"]
    assert doc["components"]["schemas"]["BatchInput"]["properties"]["frames"]["items"] == {
        "$ref": "#/components/schemas/FrameInput"}
    v = np.zeros((4, 3), np.float32)  # a binary body's array passes through as sent, for prepare() to check
    assert FrameInput.parse({"vertices": v}).vertices is v
    assert schemas.MIX_RULE in doc["components"]["schemas"]["MixGarment"]["properties"]["mix"]["description"]


def test_transports_agree_on_defaults(fake_bundle_dir):  # noqa: F811
    """DRAPE_DEFAULT_SELECTION reaches the stream too, and OIP takes null for all points as REST does."""
    with make_client(fake_bundle_dir, default_selection="fps") as c:
        v = np.asarray(c.get(f"/v1/examples/{c.get('/v1/examples').json()['examples'][0]}").json()["vertices"],
                       np.float32)
        rest = c.post("/v1/clothe", json={"vertices": v.tolist(), "num_points": None}).json()
        assert rest["selection"] == "fps"
        with c.websocket_connect("/v1/stream") as ws:
            assert json.loads(ws.receive_text())["selection"] == "fps"
        for n in (None, "none", "all"):
            r = c.post("/v2/models/drape/infer", json={
                "inputs": [{"name": "vertices", "shape": list(v.shape), "datatype": "FP32", "data": v.ravel().tolist()}],
                "parameters": {"num_points": n}})
            assert r.status_code == 200, r.text[:300]
            assert r.json()["parameters"]["num_points"] == rest["num_points"] == rest["merged_points"]
        r = c.post("/v1/clothe?num_points=all", content=v.tobytes(), headers={"content-type": fm.OCTET})
        assert r.headers["x-drape-points"] == str(rest["merged_points"])


def test_the_merged_count_is_kept_per_garment_and_bounded(fake_bundle_dir):  # noqa: F811
    """Every request's validation asks for its garment's merged count (num_points' range): kept per
    garment, the same as counting the cut map, and at most 256 kept (code garments are unbounded)."""
    import dataclasses

    from drape.merge import merged_count
    from service.backends import create_backend
    from service.bundle import Bundle
    from service.inference import Engine

    e = Engine(Bundle.load(fake_bundle_dir), create_backend("cpu", 1))
    for i in range(len(e.names)):
        g = e.garment(i)
        want = merged_count(g.cut_map, g.num_generated, e.variant)
        assert e.merged_count(g) == want == e.merged_count(g)
    g = e.garment(0)
    for i in range(300):
        assert e.merged_count(dataclasses.replace(g, key=("test", i))) == e.merged_count(g)
    assert len(e._merged_counts) == 256
