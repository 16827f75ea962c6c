"""Schemathesis hooks (``SCHEMATHESIS_HOOKS=tests.schemathesis_hooks``): bodies for the binary
media types that a JSON schema cannot describe.

openapi.yaml says ``application/octet-stream`` is ``format: binary`` (any bytes) and cannot say
"V x 3 little-endian float32 for this bundle's V".  These strategies send, besides schemathesis'
own random bytes, well-formed bodies (an example body of the bundle, moved and scaled) and
malformed ones: NaN / Inf / huge coordinates, truncated and trailing bytes, a batch of several
frames, the wrong vertex count; and for ``application/x-npy`` valid arrays, wrong dtypes and
shapes, object arrays with a pickle, truncated headers.

Settings (environment, set by tests/test_service_contract.py and scripts/soak.py):
``DRAPE_ST_EXAMPLE`` -- a file with one example body as raw float32 (V x 3).
"""

from __future__ import annotations

import io
import os

import numpy as np
import schemathesis
from hypothesis import strategies as st

_EXAMPLE = os.environ.get("DRAPE_ST_EXAMPLE")
BASE = np.fromfile(_EXAMPLE, "<f4").reshape(-1, 3) if _EXAMPLE else np.zeros((4, 3), np.float32)
V = len(BASE)


@st.composite
def vertices(draw) -> np.ndarray:
    """A plausible body: the example, moved, turned about z and scaled a little."""
    t = np.array(draw(st.tuples(*[st.floats(-5, 5, allow_nan=False)] * 3)), np.float32)
    yaw = draw(st.floats(-np.pi, np.pi))
    s = draw(st.floats(0.8, 1.2))
    c, n = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -n, 0], [n, c, 0], [0, 0, 1]], np.float32)
    return (s * BASE @ R.T + t).astype(np.float32)


@st.composite
def float32_bodies(draw) -> bytes:
    """Well-formed and malformed raw float32 bodies."""
    v = draw(vertices())
    kind = draw(st.sampled_from(["ok", "ok", "batch", "nan", "inf", "huge", "truncated", "trailing", "fewer",
                                 "empty", "big-endian", "random"]))
    if kind == "ok":
        return v.tobytes()
    if kind == "batch":
        return np.stack([v] * draw(st.integers(1, 3))).tobytes()
    if kind in ("nan", "inf", "huge"):
        i = draw(st.integers(0, v.size - 1))
        v.reshape(-1)[i] = {"nan": np.nan, "inf": draw(st.sampled_from([np.inf, -np.inf])), "huge": 3e38}[kind]
        return v.tobytes()
    raw = v.tobytes()
    if kind == "truncated":
        return raw[:draw(st.integers(0, len(raw) - 1))]
    if kind == "trailing":
        return raw + draw(st.binary(min_size=1, max_size=16))
    if kind == "fewer":
        return raw[:12 * draw(st.integers(1, max(1, V - 1)))]
    if kind == "empty":
        return b""
    if kind == "big-endian":
        return v.astype(">f4").tobytes()
    return draw(st.binary(max_size=64))


def _npy(a, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=allow_pickle)
    return buf.getvalue()


class _Boom:
    def __reduce__(self):
        return (os.system, ("echo pickle-ran > /tmp/drape-pickle-ran",))


@st.composite
def npy_bodies(draw) -> bytes:
    """Valid and hostile .npy bodies (object dtype with a pickle that would run a command)."""
    v = draw(vertices())
    kind = draw(st.sampled_from(["ok", "ok", "float64", "int", "shape", "object", "pickle", "truncated", "npz",
                                 "random"]))
    if kind == "ok":
        return _npy(v)
    if kind == "float64":
        return _npy(v.astype(np.float64))
    if kind == "int":
        return _npy(v.astype(np.int32))
    if kind == "shape":
        return _npy(v.reshape(-1))
    if kind == "object":
        return _npy(np.array([1, "a", None], dtype=object), allow_pickle=True)
    if kind == "pickle":
        return _npy(np.array([_Boom()], dtype=object), allow_pickle=True)
    if kind == "truncated":
        raw = _npy(v)
        return raw[:draw(st.integers(0, 200))]
    if kind == "npz":
        buf = io.BytesIO()
        np.savez(buf, v=v)
        return buf.getvalue()
    return draw(st.binary(max_size=64))


schemathesis.openapi.media_type("application/octet-stream", float32_bodies())
schemathesis.openapi.media_type("application/x-npy", npy_bodies(), aliases=["application/npy"])
