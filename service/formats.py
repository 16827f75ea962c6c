"""Wire formats of the service: request bodies in, point clouds out.

Requests (``Content-Type``):

* ``application/json`` -- ``{"vertices": [[x, y, z], ...], ...}`` (see docs/SERVICE.md).
* ``application/octet-stream`` -- raw little-endian float32 vertices, V x 3 (12 V bytes; a batch
  is B x V x 3), options as query parameters.
* ``application/x-npy`` -- one ``.npy`` array, float32 (V, 3) (a batch: (B, V, 3)), parsed without
  pickle.

Responses (``Accept``, or ``?format=json|bin|npy|ply|glb``):

* ``application/json`` -- points, normals, labels as nested lists (+ counts and timings).
* ``application/octet-stream`` -- planar little-endian blocks, no padding:
  points float32 (N, 3) | normals float32 (N, 3) | labels uint8 (N,), i.e. 25 N bytes; the counts
  are in the headers ``X-Drape-Points`` (N; comma-separated per frame for a batch, whose frames
  follow each other) and ``X-Drape-Layout``.
* ``application/x-npy`` -- float32 (N, 7) = x y z nx ny nz label (a batch: (B, N, 7)).
* ``model/ply`` -- binary little-endian PLY: per vertex float x y z nx ny nz, uchar red green blue
  (a colour per label) and uchar label; readable by trimesh, Open3D, MeshLab and Unity's Pcx.
* ``model/gltf-binary`` -- a .glb with one mesh whose primitive has mode 0 (POINTS) and the
  attributes POSITION, NORMAL, COLOR_0 (label colours) and _LABEL (float scalar); the data are in
  the template frame like every other format, and the node's rotation turns the template's up axis
  into glTF's +y.

WebSocket frames (``/v1/stream``), little-endian, 16-byte header then payload:

=======  =====  =============================================================
offset   type   field
=======  =====  =============================================================
0        4s     magic: ``DRQ1`` (client -> server) / ``DRR1`` (server -> client)
4        u32    frame id (echoed back)
8        u32    count: vertices V (request) / points N (response)
12       u32    flags (request: 0; response: bit 0 = stable selection, bits 8-31 = how many of
                the last points are the per-frame coverage rule's: the points before them are
                the selection)
16       ...    request: float32 (V, 3); response: the octet-stream layout above
=======  =====  =============================================================
"""

from __future__ import annotations

import io
import json
import struct
import sys

import numpy as np

from drape.bundle_format import LABEL_DEFORMED, LABEL_GENERATED, LABEL_UNCLOTHED

from .errors import ApiError

JSON = "application/json"
OCTET = "application/octet-stream"
NPY = "application/x-npy"
PLY = "model/ply"
GLB = "model/gltf-binary"
RESPONSE_TYPES = (JSON, OCTET, NPY, PLY, GLB)
REQUEST_TYPES = (JSON, OCTET, NPY)
ALIASES = {"application/npy": NPY, "application/ply": PLY, "application/x-ply": PLY, "text/json": JSON,
           "model/gltf+binary": GLB}
FORMAT_QUERY = {"json": JSON, "bin": OCTET, "binary": OCTET, "octet-stream": OCTET, "npy": NPY, "ply": PLY,
                "glb": GLB, "gltf": GLB}
LAYOUT = "points:float32[N,3];normals:float32[N,3];labels:uint8[N]"
#: the streams' compact answer (``"layout": "compact"``, :func:`encode_compact`): 16 + 10 N bytes
COMPACT_LAYOUT = "origin:float32[3];scale:float32;points:int16[N,3];normals:int8[N,3];labels:uint8[N]"
COMPACT_HEADER = struct.Struct("<4f")
#: the stream reply's flag bit of a compact answer (bit 0: stable; bits 8-31: coverage points)
FLAG_COMPACT = 2
#: label -> RGB (unclothed skin, deformed body, generated garment)
LABEL_COLOURS = np.array([[230, 190, 160], [70, 110, 200], [220, 60, 60]], np.uint8)
WS_REQUEST_MAGIC, WS_RESPONSE_MAGIC = b"DRQ1", b"DRR1"
WS_HEADER = struct.Struct("<4sIII")
#: the TCP stream's message header (service/tcp.py): payload bytes (u32), kind (u8: the WebSocket
#: opcodes, 1 = a UTF-8 JSON text message, 2 = a binary frame as on the WebSocket)
TCP_HEADER = struct.Struct("<IB")
TCP_TEXT, TCP_BINARY = 1, 2
NPY_MAX_HEADER = 10000

assert (LABEL_UNCLOTHED, LABEL_DEFORMED, LABEL_GENERATED) == (0, 1, 2)


# ------------------------------------------------------------------------------------ negotiation
def media_type(header: str | None) -> str:
    """The bare, lower-case media type of a Content-Type header ('' if none), aliases resolved."""
    if not header:
        return ""
    t = header.split(";", 1)[0].strip().lower()
    return ALIASES.get(t, t)


def request_type(header: str | None, allowed=REQUEST_TYPES) -> str:
    """The request body's type, or ApiError 415 naming the supported ones."""
    t = media_type(header)
    if not t:
        t = JSON
    if t not in allowed:
        raise ApiError(415, "unsupported media type", f"Content-Type must be one of {', '.join(allowed)}, got {t!r}")
    return t


def negotiate(accept: str | None, fmt: str | None = None, allowed=RESPONSE_TYPES, default: str = JSON) -> str:
    """The response type for an Accept header (q-values honoured) or a ``format`` query value.

    Raises ApiError 406 when nothing acceptable is offered (or 422 for an unknown ``format``).
    """
    if fmt:
        t = FORMAT_QUERY.get(fmt.lower())
        if t is None or t not in allowed:
            ok = [k for k, v in FORMAT_QUERY.items() if v in allowed]
            raise ApiError(422, "invalid request", f"format must be one of {', '.join(ok)}, got {fmt!r}")
        return t
    if not accept or not accept.strip():
        return default
    offers = []
    for i, part in enumerate(accept.split(",")):
        bits = [b.strip() for b in part.split(";")]
        t = ALIASES.get(bits[0].lower(), bits[0].lower())
        q = 1.0
        for b in bits[1:]:
            if b.startswith("q="):
                try:
                    q = float(b[2:])
                except ValueError:
                    q = 0.0
        if t and q > 0:
            offers.append((-q, i, t))
    for _, _, t in sorted(offers):
        if t in allowed:
            return t
        if t in ("*/*", "application/*") and default in allowed:
            return default
        if t == "model/*":
            return next((a for a in allowed if a.startswith("model/")), default)
    raise ApiError(406, "not acceptable", f"Accept must allow one of {', '.join(allowed)}, got {accept!r}")


# ------------------------------------------------------------------------------------ decoding
def _counts(V) -> list[int]:
    return [int(V)] if np.isscalar(V) else [int(c) for c in V]


def decode_raw(body: bytes, V, batch: bool = False) -> np.ndarray:
    """Raw little-endian float32 vertices -> (V, 3) (or (B, V, 3)); ApiError 422 on a wrong length.

    ``V``: the vertex count, or the accepted counts (the bundle's template and its adapters'): the
    body's length picks one; a batch whose length several of them divide is refused as ambiguous."""
    counts = _counts(V)
    n = len(body)
    if batch:
        fit = [c for c in counts if n and n % (c * 12) == 0]
        if len(fit) > 1:
            raise ApiError(422, "invalid request", f"application/octet-stream batch body of {n} bytes fits "
                           f"{' and '.join(f'B x {c} x 3' for c in fit)}; name the template (?template=)")
        if not fit:
            want = " or ".join(f"B x {c} x 3" for c in counts)
            mult = " or ".join(str(c * 12) for c in counts)
            raise ApiError(422, "invalid request", f"application/octet-stream batch body must be {want} "
                           f"little-endian float32 (a multiple of {mult} bytes), got {n} bytes")
        c = fit[0]
        return np.frombuffer(body, "<f4").reshape(n // (c * 12), c, 3).astype(np.float32)
    fit = [c for c in counts if n == c * 12]
    if not fit:
        got = f"{n} bytes" + (f" ({n // 12} vertices)" if n % 12 == 0 else "")
        want = " or ".join(f"({c}, 3) little-endian float32 = {c * 12} bytes" for c in counts)
        raise ApiError(422, "invalid request", f"application/octet-stream body must be vertices {want}, got {got}")
    return np.frombuffer(body, "<f4").reshape(fit[0], 3).astype(np.float32)


def decode_npy(body: bytes, V, batch: bool = False) -> np.ndarray:
    """One .npy array (float32 (V, 3), or (B, V, 3) for a batch); ApiError 422 otherwise.
    ``V``: the vertex count or the accepted counts (see :func:`decode_raw`)."""
    counts = _counts(V)
    try:
        a = np.load(io.BytesIO(body), allow_pickle=False, max_header_size=NPY_MAX_HEADER)
    except Exception as e:  # noqa: BLE001 - any parse failure is the client's
        raise ApiError(422, "invalid request", f"application/x-npy body must be one .npy array (np.save), "
                       f"could not read it: {type(e).__name__}: {e}") from None
    if not isinstance(a, np.ndarray):
        raise ApiError(422, "invalid request", "application/x-npy body must be one .npy array, got an archive")
    want = " or ".join(f"(B, {c}, 3)" if batch else f"({c}, 3)" for c in counts)
    if a.dtype != np.float32:
        raise ApiError(422, "invalid request", f"vertices must be {want} float32, got dtype {a.dtype} "
                       f"(np.save(f, v.astype(np.float32)))")
    if a.ndim != (3 if batch else 2) or a.shape[-1] != 3 or a.shape[-2] not in counts:
        raise ApiError(422, "invalid request", f"vertices must be {want} float32, got {a.shape}")
    return np.ascontiguousarray(a, np.float32)


def loads_json(body: bytes):
    """Parse a JSON body; ApiError 422 naming the position of a syntax error."""
    import orjson

    if not body:
        raise ApiError(422, "invalid request", "empty body; expected a JSON object")
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError as e:
        raise ApiError(422, "invalid request", f"body is not valid JSON: {e}") from None


def dumps_json(obj) -> bytes:
    """Fast JSON of dicts holding numpy arrays (orjson; float32 printed at float32 precision)."""
    import orjson

    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS, default=_default)


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ------------------------------------------------------------------------------------ encoding
def _c(a, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))


def encode_octet(points: np.ndarray, normals: np.ndarray, labels: np.ndarray) -> bytes:
    """The planar octet-stream layout (25 N bytes); the reference of :func:`octet_body`."""
    return _c(points, "f4").tobytes() + _c(normals, "f4").tobytes() + _c(labels, "u1").tobytes()


def encode_compact(points: np.ndarray, normals: np.ndarray, labels: np.ndarray) -> memoryview:
    """The compact answer (:data:`COMPACT_LAYOUT`, 10 N + 16 bytes against 25 N): the points as int16
    steps of ``scale`` from ``origin`` (the box's centre; ``scale`` = its largest half-extent / 32767,
    so a 2 m body is kept to ~0.015 mm), the unit normals as int8 (x 127: within 0.4 degrees).
    :func:`encode_compact_reference` is its one-point-at-a-time twin."""
    p = np.ascontiguousarray(points, np.float32)
    n = len(p)
    if n:  # per-column reductions: numpy's reduce over axis 0 of an (n, 3) array is ~10x slower
        lo = np.array([p[:, k].min() for k in range(3)], np.float32)
        hi = np.array([p[:, k].max() for k in range(3)], np.float32)
        origin = (lo + hi) * np.float32(0.5)
        scale = np.float32(max(float((hi - lo).max()) * 0.5, 1e-9) / 32767.0)
    else:
        origin, scale = np.zeros(3, np.float32), np.float32(1.0)
    buf = np.empty(COMPACT_HEADER.size + 10 * n, np.uint8)
    COMPACT_HEADER.pack_into(buf, 0, *origin.tolist(), float(scale))
    t = np.empty((n, 3), np.float32)  # one scratch array for both (fresh pages cost more than the arithmetic)
    for k in range(3):  # per column: the (3,) broadcast over rows is ~3x slower
        np.subtract(p[:, k], origin[k], out=t[:, k])
    t *= np.float32(1.0) / scale
    np.rint(t, out=t)
    np.minimum(t, 32767, out=t)
    np.maximum(t, -32767, out=t)
    buf[16:16 + 6 * n].view("<i2").reshape(n, 3)[...] = t
    np.multiply(np.asarray(normals, np.float32), np.float32(127.0), out=t)
    np.rint(t, out=t)
    np.minimum(t, 127, out=t)
    np.maximum(t, -127, out=t)
    buf[16 + 6 * n:16 + 9 * n].view(np.int8).reshape(n, 3)[...] = t
    buf[16 + 9 * n:] = labels
    return buf.data


def encode_compact_reference(points, normals, labels) -> bytes:
    """:func:`encode_compact` one value at a time (tests)."""
    n = len(points)
    lo = [min(float(points[i][k]) for i in range(n)) for k in range(3)] if n else [0.0] * 3
    hi = [max(float(points[i][k]) for i in range(n)) for k in range(3)] if n else [0.0] * 3
    origin = [float(np.float32((np.float32(a) + np.float32(b)) * np.float32(0.5))) for a, b in zip(lo, hi)]
    ext = max(float(np.float32(np.float32(b) - np.float32(a))) for a, b in zip(lo, hi))
    scale = float(np.float32(max(ext * 0.5, 1e-9) / 32767.0)) if n else 1.0
    inv = float(np.float32(1.0) / np.float32(scale))
    out = bytearray(COMPACT_HEADER.pack(*origin, scale))
    for i in range(n):
        for k in range(3):
            v = float(np.float32(np.float32(points[i][k]) - np.float32(origin[k])) * np.float32(inv))
            out += struct.pack("<h", int(max(-32767, min(32767, round(v)))))
    for i in range(n):
        for k in range(3):
            out += struct.pack("<b", int(max(-127, min(127, round(float(np.float32(normals[i][k]) * np.float32(127)))))))
    out += bytes(int(x) for x in labels)
    return bytes(out)


def decode_compact(buf, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`encode_compact`'s answer of ``n`` points -> points (n, 3) float32, unit normals (n, 3)
    float32, labels (n,) uint8 (clients, tests)."""
    if len(buf) != COMPACT_HEADER.size + 10 * n:
        raise ValueError(f"expected {COMPACT_HEADER.size + 10 * n} bytes for {n} compact points, got {len(buf)}")
    ox, oy, oz, scale = COMPACT_HEADER.unpack_from(buf)
    p = np.frombuffer(buf, "<i2", 3 * n, 16).reshape(n, 3).astype(np.float32)
    p *= np.float32(scale)
    p += np.array([ox, oy, oz], np.float32)
    q = np.frombuffer(buf, np.int8, 3 * n, 16 + 6 * n).reshape(n, 3).astype(np.float32)
    q /= np.maximum(np.sqrt(np.einsum("ij,ij->i", q, q)), 1e-12)[:, None]
    return p, q, np.frombuffer(buf, np.uint8, n, 16 + 9 * n)


def answer_block(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (n, 3) float32, normals (n, 3) float32 and labels (n,) uint8 to write an answer into.

    On a little-endian host they are views, in that order, of one new 25 n-byte buffer laid out as
    :func:`encode_octet` writes it, so :func:`octet_body` sends that buffer without a copy (the
    engine writes its world-frame answer here: 3 copies of ~1.2 MB fewer per frame).
    """
    if sys.byteorder != "little":  # the layout is little-endian: separate arrays, encoded by copying
        return np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.uint8)
    block = np.empty(25 * n, np.uint8)
    return (block[:12 * n].view(np.float32).reshape(n, 3), block[12 * n:24 * n].view(np.float32).reshape(n, 3),
            block[24 * n:])


def _owner(a: np.ndarray) -> np.ndarray:
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def octet_body(points: np.ndarray, normals: np.ndarray, labels: np.ndarray) -> bytes | memoryview:
    """:func:`encode_octet`'s bytes: the buffer itself (no copy) when the three arrays are still the
    views :func:`answer_block` made, in its order; else encoded by :func:`encode_octet`."""
    n = len(labels)
    block = _owner(labels)
    if (sys.byteorder == "little" and block.dtype == np.uint8 and block.ndim == 1 and block.nbytes == 25 * n
            and points.shape == (n, 3) and normals.shape == (n, 3) and points.dtype == np.float32
            and normals.dtype == np.float32 and labels.dtype == np.uint8
            and all(a.flags.c_contiguous for a in (points, normals, labels))
            and _owner(points) is block and _owner(normals) is block):
        at = block.__array_interface__["data"][0]
        if (points.__array_interface__["data"][0] == at and normals.__array_interface__["data"][0] == at + 12 * n
                and labels.__array_interface__["data"][0] == at + 24 * n):
            return block.data
    return encode_octet(points, normals, labels)


def decode_octet(buf: bytes, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_octet` for ``n`` points (clients, tests)."""
    if len(buf) != 25 * n:
        raise ValueError(f"expected {25 * n} bytes for {n} points, got {len(buf)}")
    p = np.frombuffer(buf, "<f4", 3 * n).reshape(n, 3)
    q = np.frombuffer(buf, "<f4", 3 * n, 12 * n).reshape(n, 3)
    lab = np.frombuffer(buf, "u1", n, 24 * n)
    return p, q, lab


def parse_server_timing(header: str | None) -> dict[str, float]:
    """A ``Server-Timing`` header as the service writes it (``stage;dur=ms, ...``) -> {stage: ms};
    entries without a duration are skipped."""
    out: dict[str, float] = {}
    for part in (header or "").split(","):
        name, _, dur = part.strip().partition(";dur=")
        if name and dur:
            out[name] = float(dur)
    return out


def packed(points: np.ndarray, normals: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(N, 7) float32: x y z nx ny nz label."""
    return np.concatenate([points, normals, labels[:, None].astype(np.float32)], 1).astype(np.float32)


def encode_npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def encode_ply(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, comment: str = "drape") -> bytes:
    """Binary little-endian PLY point cloud with normals, label colours and labels.

    The header follows what Unity's Pcx reads (``ply``, then exactly ``format binary_little_endian
    1.0``, LF line ends, only float/uchar properties on the vertex element).
    """
    n = len(points)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                   ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1")])
    rec = np.empty(n, dt)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["nx"], rec["ny"], rec["nz"] = normals[:, 0], normals[:, 1], normals[:, 2]
    col = LABEL_COLOURS[np.minimum(labels, 2)]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    rec["label"] = labels
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"comment {comment}\ncomment label: 0 unclothed body, 1 deformed body, 2 generated garment\n"
              f"element vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar label\n"
              "end_header\n")
    return header.encode("ascii") + rec.tobytes()


def encode_mesh_ply(verts: np.ndarray, faces: np.ndarray, comment: str = "drape template") -> bytes:
    """Binary little-endian PLY triangle mesh (float x y z; uchar-count int vertex_indices)."""
    n, f = len(verts), len(faces)
    header = (f"ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {f}\nproperty list uchar int vertex_indices\nend_header\n")
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    fr = np.empty(f, fdt)
    fr["n"] = 3
    fr["i"] = faces
    return header.encode("ascii") + _c(verts, "f4").tobytes() + fr.tobytes()


#: node rotations (x, y, z, w) taking a template's up axis to glTF's +y
UP_TO_GLTF = {"+z": [-0.7071067811865476, 0.0, 0.0, 0.7071067811865476], "+y": None}


def encode_glb(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, name: str = "drape",
               up_axis: str = "+z") -> bytes:
    """glTF 2.0 binary with one POINTS primitive (POSITION with min/max, NORMAL, COLOR_0, _LABEL).

    The accessors hold the points exactly as the other formats (the template frame); the node
    carries the rotation that makes the template's up axis glTF's +y (for ``+z``: -90 degrees about
    x, i.e. (x, y, z) -> (x, z, -y)), so viewers show the body upright.
    """
    n = len(points)
    pos = _c(points, "f4").tobytes()
    nrm = _c(normals, "f4").tobytes()
    rgba = np.concatenate([LABEL_COLOURS[np.minimum(labels, 2)], np.full((n, 1), 255, np.uint8)], 1)
    col = _c(rgba, "u1").tobytes()
    lab = _c(labels, "f4").tobytes()
    blobs = [pos, nrm, col, lab]
    views, offset = [], 0
    for b in blobs:
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(b), "target": 34962})
        offset += len(b)  # every blob is a multiple of 4 bytes
    lo = points.min(0).tolist() if n else [0.0, 0.0, 0.0]
    hi = points.max(0).tolist() if n else [0.0, 0.0, 0.0]
    gltf = {
        "asset": {"version": "2.0", "generator": "drape"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name, **({"rotation": UP_TO_GLTF[up_axis]} if UP_TO_GLTF.get(up_axis) else {})}],
        "meshes": [{"name": name, "primitives": [{"mode": 0, "attributes": {
            "POSITION": 0, "NORMAL": 1, "COLOR_0": 2, "_LABEL": 3}}]}],
        "buffers": [{"byteLength": offset}],
        "bufferViews": views,
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": n, "type": "VEC3", "min": lo, "max": hi},
            {"bufferView": 1, "componentType": 5126, "count": n, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5121, "normalized": True, "count": n, "type": "VEC4"},
            {"bufferView": 3, "componentType": 5126, "count": n, "type": "SCALAR"},
        ],
        "extras": {"labels": "0 unclothed body, 1 deformed body, 2 generated garment"},
    }
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(blobs)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js
            + struct.pack("<I4s", len(binary), b"BIN\x00") + binary)


# ------------------------------------------------------------------------------------ WebSocket
def ws_decode_request(msg: bytes, V) -> tuple[int, np.ndarray]:
    """A binary stream frame -> (frame id, (V, 3) float32).  ApiError 422 naming what is wrong.
    ``V``: the vertex count, or the accepted counts (the header's count picks one)."""
    if len(msg) < WS_HEADER.size:
        raise ApiError(422, "invalid frame", f"a frame starts with a {WS_HEADER.size}-byte header "
                       f"(magic DRQ1, u32 frame id, u32 vertex count, u32 flags), got {len(msg)} bytes")
    magic, fid, count, _flags = WS_HEADER.unpack_from(msg)
    if magic != WS_REQUEST_MAGIC:
        raise ApiError(422, "invalid frame", f"frame magic must be {WS_REQUEST_MAGIC!r}, got {magic!r}")
    counts = _counts(V)
    if count not in counts:
        raise ApiError(422, "invalid frame", f"frame {fid}: vertex count must be {' or '.join(map(str, counts))}, "
                       f"got {count}")
    V = count
    want = WS_HEADER.size + 12 * V
    if len(msg) != want:
        raise ApiError(422, "invalid frame", f"frame {fid}: must be {want} bytes (16-byte header + {V} x 3 float32), "
                       f"got {len(msg)}")
    return fid, np.frombuffer(msg, "<f4", 3 * V, WS_HEADER.size).reshape(V, 3).astype(np.float32)


def ws_frame_id(msg: bytes) -> int | None:
    """The frame id of a stream message (its header's second u32), None when it is too short to have one."""
    return int.from_bytes(msg[4:8], "little") if len(msg) >= 8 else None


def ws_encode_request(frame_id: int, vertices: np.ndarray) -> bytes:
    return WS_HEADER.pack(WS_REQUEST_MAGIC, frame_id, len(vertices), 0) + _c(vertices, "f4").tobytes()


def ws_response_parts(frame_id: int, points, normals, labels, stable: bool, coverage_points: int = 0,
                      compact: bool = False) -> tuple[bytes, bytes | memoryview]:
    """A stream answer as (its 16-byte header, its body) -- the body the answer buffer itself where
    :func:`octet_body` can (the TCP stream sends the two without joining them); ``compact``: the
    body in :func:`encode_compact`'s layout (flag :data:`FLAG_COMPACT`)."""
    if not 0 <= coverage_points <= min(len(points), (1 << 24) - 1):
        raise ValueError(f"coverage_points must be in 0..{min(len(points), (1 << 24) - 1)}, got {coverage_points}")
    flags = int(stable) | (FLAG_COMPACT if compact else 0) | (coverage_points << 8)
    return (WS_HEADER.pack(WS_RESPONSE_MAGIC, frame_id, len(points), flags),
            encode_compact(points, normals, labels) if compact else octet_body(points, normals, labels))


def ws_encode_response(frame_id: int, points, normals, labels, stable: bool, coverage_points: int = 0,
                       compact: bool = False) -> bytes:
    return b"".join(ws_response_parts(frame_id, points, normals, labels, stable, coverage_points, compact))


def ws_decode_response(msg: bytes) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, int]:
    """(frame id, points, normals, labels, flags) of a server frame (clients, tests)."""
    magic, fid, n, flags = WS_HEADER.unpack_from(msg)
    if magic != WS_RESPONSE_MAGIC:
        raise ValueError(f"not a drape response frame (magic {magic!r})")
    p, q, lab = (decode_compact if flags & FLAG_COMPACT else decode_octet)(msg[WS_HEADER.size:], n)
    return fid, p, q, lab, flags


# ------------------------------------------------------------------------------------ TCP stream
def tcp_header(kind: int, size: int) -> bytes:
    """The 5-byte header of a TCP stream message (``kind`` :data:`TCP_TEXT` or :data:`TCP_BINARY`)."""
    if kind not in (TCP_TEXT, TCP_BINARY):
        raise ValueError(f"kind must be {TCP_TEXT} (text) or {TCP_BINARY} (binary), got {kind}")
    return TCP_HEADER.pack(size, kind)
