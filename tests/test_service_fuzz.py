"""Hostile input (issue 14): hypothesis drives every decoder the service has -- JSON bodies, raw
float32, .npy, WebSocket frames, OIP tensors (JSON and binary) -- with NaN, Inf, huge magnitudes,
wrong lengths, truncated and trailing bytes, wrong dtypes, deep or enormous JSON, object arrays
and pickles.  Each input either decodes into finite float32 arrays of the bundle's shape or is an
``ApiError`` with a 4xx status and a message; any other exception is a bug (it would be a 500).

The decoders run in-process on the loaded engine (no inference), so many examples fit in seconds.
"""

from __future__ import annotations

import io
import json
import os

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis (the dev extra) drives the fuzzing")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from starlette.datastructures import QueryParams  # noqa: E402

from service import formats as fm  # noqa: E402
from service.errors import ApiError  # noqa: E402
from service.routers import oip  # noqa: E402
from service.routers.clothe import frames_from_body  # noqa: E402
from tests.service_fixtures import fake_bundle_dir, make_client  # noqa: E402,F401

EXAMPLES = int(os.environ.get("DRAPE_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def state(fake_bundle_dir):  # noqa: F811
    with make_client(fake_bundle_dir) as c:
        st_ = c.app.state.drape
        ex = st_.bundle.examples["vertices"][0].astype(np.float32)
        yield st_, ex


def _ok_or_4xx(fn):
    """Run a decoder: its frames must be finite float32 (V, 3), or it raised a 4xx ApiError."""
    try:
        out = fn()
    except ApiError as e:
        assert 400 <= e.status < 500, (e.status, e.error, e.detail)
        assert e.error and e.detail, e.body()
        return None
    return out


def _check_frames(frames, V):
    for f in frames:
        assert f.vertices.dtype == np.float32 and f.vertices.shape == (V, 3)
        assert np.isfinite(f.vertices).all() and np.abs(f.vertices).max() <= 1e4


# ------------------------------------------------------------------------------------ strategies
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.sampled_from([np.nan, np.inf, -np.inf, 3e38, -3e38, 1e-45, 0.0, 1e4, 1.0001e4]))


@st.composite
def damaged_vertices(draw, base):
    v = base.copy()
    for _ in range(draw(st.integers(0, 3))):
        v.reshape(-1)[draw(st.integers(0, v.size - 1))] = draw(floats)
    return v


@st.composite
def raw_bodies(draw, base):
    v = draw(damaged_vertices(base)).astype("<f4").tobytes()
    cut = draw(st.sampled_from(["none", "truncate", "trail", "random", "double"]))
    if cut == "truncate":
        return v[:draw(st.integers(0, len(v) - 1))]
    if cut == "trail":
        return v + draw(st.binary(min_size=1, max_size=20))
    if cut == "random":
        return draw(st.binary(max_size=200))
    if cut == "double":
        return v + v
    return v


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo unpickled > /tmp/drape-fuzz-unpickled",))


@st.composite
def npy_bodies(draw, base):
    kind = draw(st.sampled_from(["ok", "dtype", "shape", "object", "pickle", "truncated", "garbage", "npz",
                                 "fortran", "header"]))
    v = draw(damaged_vertices(base))
    buf = io.BytesIO()
    if kind == "ok":
        np.save(buf, v)
    elif kind == "dtype":
        np.save(buf, v.astype(draw(st.sampled_from(["<f8", ">f4", "<f2", "<i4", "u1", "?", "<c8", "U3"]))))
    elif kind == "shape":
        np.save(buf, v.reshape(draw(st.sampled_from([(-1,), (3, -1), (1, -1, 3)]))))
    elif kind == "object":
        np.save(buf, np.array([[1.0, "x", None]] * 3, dtype=object), allow_pickle=True)
    elif kind == "pickle":
        np.save(buf, np.array([_Evil()], dtype=object), allow_pickle=True)
    elif kind == "fortran":
        np.save(buf, np.asfortranarray(v))
    elif kind == "npz":
        np.savez(buf, v=v)
    elif kind == "header":  # a header claiming a huge shape, no data
        return b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999, 3), }" \
            + b" " * 40 + b"\n"
    else:
        return draw(st.binary(max_size=300))
    raw = buf.getvalue()
    if kind == "truncated" or draw(st.booleans()) and kind != "ok":
        raw = raw[:draw(st.integers(0, len(raw)))]
    return raw


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=False), st.text(max_size=8))
json_values = st.recursive(json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                           max_leaves=20)


@st.composite
def json_bodies(draw, base):
    kind = draw(st.sampled_from(["frame", "junk", "deep", "text", "nan-literal"]))
    if kind == "frame":
        body = {"vertices": draw(damaged_vertices(base)).tolist()}
        for k in draw(st.lists(st.sampled_from(["garment", "num_points", "selection", "canonical_vertices",
                                                 "vtransf", "pose", "extra"]), max_size=3, unique=True)):
            body[k] = draw(json_values)
        if draw(st.booleans()):
            body["vertices"] = draw(st.sampled_from([[], [[0.0, 0.0]], "x", None, [[1, 2, 3]] * 3,
                                                     [[True, 0.0, 0.0]] + body["vertices"][1:],
                                                     [["0.1", 0, 0]] + body["vertices"][1:]]))
        try:
            return json.dumps(body, allow_nan=True).encode()
        except (TypeError, ValueError):
            return b"{}"
    if kind == "junk":
        return json.dumps(draw(json_values)).encode()
    if kind == "deep":
        n = draw(st.integers(500, 20000))
        return b'{"vertices": ' + b"[" * n + b"]" * n + b"}"
    if kind == "nan-literal":
        return b'{"vertices": [[NaN, Infinity, -Infinity]]}'
    return draw(st.binary(max_size=100))


# ------------------------------------------------------------------------------------ the decoders
@FUZZ
@given(data=st.data())
def test_raw_float32_decoder(state, data):
    s, ex = state
    body = data.draw(raw_bodies(ex))
    batch = data.draw(st.booleans())
    frames = _ok_or_4xx(lambda: frames_from_body(s, fm.OCTET, body, QueryParams(""), batch))
    if frames is not None:
        _check_frames(frames, s.engine.V)
        assert len(body) == 12 * s.engine.V * len(frames)


@FUZZ
@given(data=st.data())
def test_npy_decoder(state, data):
    s, ex = state
    body = data.draw(npy_bodies(ex))
    frames = _ok_or_4xx(lambda: frames_from_body(s, fm.NPY, body, QueryParams(""), False))
    if frames is not None:
        _check_frames(frames, s.engine.V)
    assert not os.path.exists("/tmp/drape-fuzz-unpickled"), "a pickle in a .npy body was loaded"


@FUZZ
@given(data=st.data())
def test_json_decoder(state, data):
    s, ex = state
    body = data.draw(json_bodies(ex))
    batch = data.draw(st.booleans())
    if batch and body.startswith(b"{\"vertices\""):
        body = b'{"frames": [' + body + b"]}"
    frames = _ok_or_4xx(lambda: frames_from_body(s, fm.JSON, body, QueryParams(""), batch))
    if frames is not None:
        _check_frames(frames, s.engine.V)


@FUZZ
@given(data=st.data())
def test_query_options(state, data):
    s, ex = state
    q = data.draw(st.dictionaries(st.sampled_from(["garment", "num_points", "selection", "format", "x"]),
                                  st.text(max_size=10), max_size=3))
    frames = _ok_or_4xx(lambda: frames_from_body(s, fm.OCTET, ex.tobytes(), QueryParams(q), False))
    if frames is not None:
        _check_frames(frames, s.engine.V)


@FUZZ
@given(data=st.data())
def test_websocket_frame_decoder(state, data):
    s, ex = state
    V = s.engine.V
    v = data.draw(damaged_vertices(ex))
    msg = fm.ws_encode_request(data.draw(st.integers(0, 2**32 - 1)), v)
    kind = data.draw(st.sampled_from(["ok", "magic", "count", "truncate", "trail", "short", "random"]))
    if kind == "magic":
        msg = b"DRR1" + msg[4:]
    elif kind == "count":
        msg = msg[:8] + int(data.draw(st.integers(0, 2**32 - 1))).to_bytes(4, "little") + msg[12:]
    elif kind == "truncate":
        msg = msg[:data.draw(st.integers(16, len(msg) - 1))]
    elif kind == "trail":
        msg += data.draw(st.binary(min_size=1, max_size=8))
    elif kind == "short":
        msg = msg[:data.draw(st.integers(0, 15))]
    elif kind == "random":
        msg = data.draw(st.binary(max_size=64))

    def decode():
        from service.inference import PreparedFrame

        _, verts = fm.ws_decode_request(msg, V)
        f = PreparedFrame(verts, s.engine.resolve_garment(None), None, None, -1, "stable")
        return [s.engine.validate_frame(f)]

    frames = _ok_or_4xx(decode)
    if frames is not None:
        _check_frames(frames, V)


@st.composite
def oip_requests(draw, base):
    V = len(base)
    v = draw(damaged_vertices(base))
    binary = draw(st.booleans())
    dt = draw(st.sampled_from(["FP32", "FP32", "FP64", "FP16", "INT32", "BOOL", "BYTES", "NOPE", 5, None]))
    shape = draw(st.sampled_from([[1, V, 3], [V, 3], [2, V, 3], [1, V, 4], [], [-1, 3], [10**12, 10**12], "x"]))
    t = {"name": draw(st.sampled_from(["vertices", "vertices", "canonical_vertices", "vtransf", "garment", "", 3])),
         "shape": shape, "datatype": dt}
    tail = b""
    if binary:
        raw = v.astype("<f4").tobytes()
        raw = raw[:draw(st.integers(0, len(raw)))] if draw(st.booleans()) else raw
        t["parameters"] = draw(st.sampled_from([{"binary_data_size": len(raw)}, {"binary_data_size": -1},
                                                {"binary_data_size": "12"}, {"binary_data_size": 2**70},
                                                [None], {"binary_data_size": len(raw) + 4}]))
        tail = raw + draw(st.sampled_from([b"", b"\x00" * 3]))
    else:
        t["data"] = draw(st.sampled_from([v.reshape(-1).tolist(), v.tolist(), [], None, "x",
                                          [True] * (3 * V), ["0.1"] * (3 * V), [1.5] * (3 * V)]))
    req = {"inputs": draw(st.sampled_from([[t], [t, t], t, [], None, [None]]))}
    if draw(st.booleans()):
        req["parameters"] = draw(st.one_of(json_values, st.fixed_dictionaries(
            {"num_points": st.one_of(json_leaf, st.just("5"), st.just(" 5"))})))
    if draw(st.booleans()):
        req["outputs"] = draw(json_values)
    return req, tail


@FUZZ
@given(data=st.data())
def test_oip_tensor_decoder(state, data):
    s, ex = state
    req, tail = data.draw(oip_requests(ex))
    if data.draw(st.booleans()):  # through the binary framing: JSON header + tail, as on the wire
        head = json.dumps(req, allow_nan=True).encode()
        hlen = data.draw(st.sampled_from([str(len(head)), str(len(head) + 1), "0", "x", None]))

        def decode():
            h, t = oip._split(head + tail, hlen)
            r = fm.loads_json(h)
            if not isinstance(r, dict):
                raise ApiError(422, "invalid request", "not an object")
            return oip.parse(s, r, t)
    else:
        def decode():
            return oip.parse(s, req, tail)
    frames = _ok_or_4xx(decode)
    if frames is not None:
        _check_frames(frames, s.engine.V)


# ------------------------------------------------------------------------------------ named cases
def test_deep_and_enormous_json_are_clear_4xx(state):
    s, _ = state
    for body in (b"[" * 100_000 + b"]" * 100_000, b'{"vertices": ' + b"[" * 2000 + b"]" * 2000 + b"}",
                 b'{"a": ' * 5000 + b"1" + b"}" * 5000):
        with pytest.raises(ApiError) as e:
            frames_from_body(s, fm.JSON, body, QueryParams(""), False)
        assert e.value.status == 422, e.value.body()
    with pytest.raises(ApiError, match="number is infinity"):
        fm.loads_json(b'{"vertices": 1e999}')


def test_npy_pickle_is_refused_and_never_loaded(state, tmp_path):
    s, _ = state
    marker = tmp_path / "ran"

    class Boom:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    buf = io.BytesIO()
    np.save(buf, np.array([Boom()], dtype=object), allow_pickle=True)
    with pytest.raises(ApiError) as e:
        fm.decode_npy(buf.getvalue(), s.engine.V)
    assert e.value.status == 422 and "Object arrays cannot be loaded" in e.value.detail
    assert not marker.exists()


@FUZZ
@given(data=st.data())
def test_websocket_config_messages(state, data):
    """Text messages on the stream: {"type": "config", ...} with any values, or anything else."""
    from service.requests import StreamConfig
    from service.routers.stream import StreamSettings

    s, ex = state
    cfg = StreamSettings(s, QueryParams(""))
    msg = data.draw(st.one_of(
        st.fixed_dictionaries({"type": st.just("config")}, optional={
            "garment": json_values, "num_points": json_values, "selection": json_values,
            "smoothing": st.one_of(json_leaf, st.sampled_from([0.5, 1.0, -0.1, float("nan"), "0.3"])),
            "canonical_vertices": st.one_of(json_values, st.just(ex.tolist())), "x": json_values}),
        json_values))

    def apply():
        if not isinstance(msg, dict) or msg.get("type") != "config":
            raise ApiError(422, "invalid request", "not a config message")
        cfg.apply(StreamConfig.parse(msg))
        return cfg.describe()

    out = _ok_or_4xx(apply)
    if out is not None:
        assert out["type"] == "config" and 0 <= out["smoothing"] < 1
        json.dumps(out)  # what the server sends back is JSON
