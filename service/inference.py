"""The per-frame pipeline, batched: validate -> normalise -> vtransf -> pose encoder -> shape
decoder -> drop region 2 (cut map) -> generator -> merge -> point selection -> restore the frame.

numpy + the backend sessions only (no torch, no models/, no web framework).  Coordinates:

* the client's ``vertices`` are in the world, in the bundle template's vertex order, anywhere and
  facing any way;
* :func:`drape.normalise.body_frame` gives the body's frame (root translation + yaw about the up
  axis); the graphs see the body in that normalised frame (exactly as in training) and every
  output point and normal is mapped back, so moving / turning the input moves / turns the output
  by the same rigid transform;
* ``canonical_vertices`` (the body's rest pose) are in the template frame and are not moved;
  ``vtransf`` is given in the world (local -> world rotations) and turned into the normalised
  frame, or estimated from posed vs canonical vertices (:func:`drape.frames.estimate_vtransf`).

Garments: a bundle name, ``{"mix": {name: weight}}`` (weights normalised to sum 1; codes
interpolated; cut map: a body point is region 2 if it is region 2 for ANY garment with a positive
weight, region 1 if it is region 1 for any of them, else 0 -- i.e. the element-wise maximum over
the garments in the mix, so the union of the loose regions is generated; generator points: the
largest ``num_generated`` among them), or ``{"code": [...]}`` (a raw global code; see
:meth:`Engine.resolve_garment`).

Point selection (``drape.merge``): ``stable`` -- the subset is chosen once per garment, body and
``num_points`` by FPS of the rest-pose result and reused, so index i is the same surface point in
every frame; ``fps`` -- farthest point sampling of each frame's merged cloud.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drape.frames import estimate_vtransf, vtransf_rows
from drape.coverage import DEFAULT_RULE, inside_body, limit_reach, uncovered
from drape.merge import (LABEL_DEFORMED, LABEL_GENERATED, SELECTIONS, ServedSet, StableSelector,
                         merge_served, merged_count, select_fps, served_set)
from drape.normalise import Frame, body_frame, body_velocity
from drape.template import UNCLOTHED_PARTS, vertex_normals
from drape.vertex_decode import ArrayCache, VertexPlan, VertexRule, vertex_digest, vertex_faces
from drape.bundle_format import GRAPH_NAMES, unit_grid

from .errors import ApiError, bad
from .formats import answer_block

#: largest |coordinate| accepted, metres (beyond it float32 loses millimetres)
MAX_COORD = 1.0e4


# ------------------------------------------------------------------------------------ the bundle
def examples_of(bundle) -> dict[str, np.ndarray]:
    """{name: (V, 3) posed world vertices} of the bundle's example bodies."""
    ex = bundle.examples
    names = [str(n) for n in ex.get("names", [])] or [f"example_{i}" for i in range(len(ex["vertices"]))]
    return dict(zip(names, ex["vertices"]))


def example_record(bundle, name: str) -> dict | None:
    """An example as a /v1/clothe JSON body: vertices, its rest pose and garment when the bundle has them."""
    names = list(examples_of(bundle))
    if name not in names:
        return None
    i = names.index(name)
    ex = bundle.examples
    rec = {"vertices": ex["vertices"][i]}
    if "rest_verts" in ex:
        rec["canonical_vertices"] = ex["rest_verts"][i]
    if "garments" in ex and str(ex["garments"][i]) in bundle.garment_names:
        rec["garment"] = str(ex["garments"][i])
    return rec


# ------------------------------------------------------------------------------------ inputs
def as_array(value, shape: tuple, name: str, dtype=np.float32) -> np.ndarray:
    """A JSON value (nested lists) or array as a finite float32 array of ``shape``; ApiError otherwise.

    ``shape`` may contain None for a free axis.
    """
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")
    if value is None:
        raise bad(f"{name} must be {want} float32, got null")
    if isinstance(value, np.ndarray):
        a = value
        if a.dtype != np.float32:
            raise bad(f"{name} must be {want} float32, got dtype {a.dtype}")
    else:
        try:
            a = np.asarray(value)  # no dtype: strings and booleans stay what they are, and are refused
        except (ValueError, TypeError):
            a = None
        if a is None or a.dtype.kind not in "iuf" or _has_bool(value, a.ndim):
            kind = {"U": "strings", "S": "strings", "b": "booleans"}.get(getattr(a, "dtype", np.dtype("O")).kind,
                                                                           "a ragged or non-numeric array")
            raise bad(f"{name} must be {want} float32 (nested lists of JSON numbers), got {kind}") from None
        a = a.astype(np.float64)
        with np.errstate(over="ignore", invalid="ignore"):  # too large -> inf, refused below
            a = a.astype(np.float32)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise bad(f"{name} must be {want} float32, got {tuple(a.shape)}")
    if not np.isfinite(a).all():
        bad_rows = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(1)) if a.ndim else []
        raise bad(f"{name} must be finite, got NaN or Inf (first at row {int(bad_rows[0]) if len(bad_rows) else 0})")
    if np.abs(a).max(initial=0.0) > MAX_COORD and name != "vtransf":
        raise bad(f"{name} must be metres within +-{MAX_COORD:g}, got a coordinate of {float(np.abs(a).max()):g}")
    return np.ascontiguousarray(a)


def _has_bool(value, ndim: int) -> bool:
    """Whether nested lists hold a JSON true/false among numbers (numpy would read it as 1/0)."""
    if not isinstance(value, (list, tuple)) or ndim < 1:
        return isinstance(value, bool)
    flat = value
    for _ in range(ndim - 1):
        flat = itertools.chain.from_iterable(flat)
    return bool in set(map(type, flat))


def check_rotations(vt: np.ndarray, name: str = "vtransf", tol: float = 1e-2) -> None:
    """ApiError unless every (3, 3) block is a rotation within ``tol``."""
    err = np.abs(np.einsum("vji,vjk->vik", vt, vt) - np.eye(3, dtype=np.float32)).max(axis=(1, 2))
    det = np.linalg.det(vt)
    badv = np.flatnonzero((err > tol) | (det < 0))
    if len(badv):
        raise bad(f"{name} must be rotation matrices (orthonormal, det +1, local -> world), vertex {int(badv[0])} "
                  f"is not (|R^T R - I| = {float(err[badv[0]]):.3g}, det = {float(det[badv[0]]):.3g})")


@dataclass(frozen=True)
class Garment:
    """A resolved garment: codes, cut map and generator size."""

    key: tuple  # identifies it for the stable-selection cache
    label: str  # as reported back
    code_global: np.ndarray  # (Cg,)
    code_local: np.ndarray  # (V, Cl)
    cut_map: np.ndarray  # (P,) uint8
    num_generated: int  # K * M (a multiple of the patch count)


#: seconds between a frame and the previous one when a client does not say (30 frames a second,
#: the training data's rate)
DEFAULT_DT = 1.0 / 30.0


@dataclass
class PreparedFrame:
    """One frame to clothe, resolved against the bundle (world frame); requests arrive as
    :class:`service.requests.FrameInput` and become this in ``FrameInput.prepare``."""

    vertices: np.ndarray  # (V, 3) float32
    garment: Garment
    canonical: np.ndarray | None = None  # (V, 3) rest pose, template frame
    vtransf: np.ndarray | None = None  # (V, 3, 3) world local -> world rotations
    num_points: int | None = -1  # -1: the bundle default; None: all merged points
    selection: str = "stable"
    #: (V, 3) float32 the body's vertices in the frame before, world (a motion bundle's velocity,
    #: :func:`drape.normalise.body_velocity`); None: a still pose (zero velocity)
    previous: np.ndarray | None = None
    #: seconds from ``previous`` to this frame; None: the bundle's (``Engine.default_dt``: its
    #: ``model.motion_lag``, else 1/30)
    dt: float | None = None


@dataclass
class FrameOutput:
    points: np.ndarray  # (N, 3) float32 world
    normals: np.ndarray  # (N, 3) float32 unit
    labels: np.ndarray  # (N,) uint8
    merged: int  # points before selection
    frame: Frame
    timings_ms: dict[str, float]
    garment: str
    selection: str
    #: the last ``coverage_points`` points are the ``stable`` coverage mode's (label deformed); the
    #: ones before them are the selection, in its order
    coverage_points: int = 0


@dataclass(frozen=True)
class _FixedSplit:
    """A point set's decoded part ``moved`` (ids), its fixed part ``at`` (ids), the gather ``order``
    that puts [decoded; fixed] back in the set's order, and the fixed part's surface tables."""

    moved: np.ndarray
    at: np.ndarray
    order: np.ndarray
    tables: tuple


class _Generated(threading.Event):
    """Set by the generator's thread once its points exist: ``points`` = (points, normals) per frame.

    With ``world`` (the frames' :class:`drape.normalise.Frame` s, restore mode "auto"), the answer's
    restore is shared (:meth:`Engine._restore_generated`): whichever thread gets there first
    :meth:`claim` s it.  The generator's thread, through first, allocates each frame's answer buffer,
    publishes it (``blocks``: (points, normals, labels, Q) per frame, then ``blocks_ready``) and
    writes its own rows (generated, then coverage points) while the calling thread writes the body's
    first Q rows; the calling thread, through first, restores beside the coverage test as before."""

    points: tuple | None = None
    world: list | None = None
    blocks: list | None = None

    def __init__(self):
        super().__init__()
        self.blocks_ready = threading.Event()
        self._owner: str | None = None
        self._lock = threading.Lock()

    def claim(self, who: str) -> bool:
        """Take the answer's restore for ``who`` ("pool" or "caller"): True for the first to ask."""
        with self._lock:
            if self._owner is None:
                self._owner = who
            return self._owner == who


@dataclass
class WorldBlock:
    """A frame whose served points (body, then generated) are already in the world frame, made by the
    calling thread while the generator's thread ran the coverage test (:meth:`Engine._forward` with
    ``world``): points, normals (K, 3) float32 world, labels (K,) uint8; ``extra``: the coverage
    points (points, normals) (E, 3) in the normalised frame, or None.  The answer is the block, then
    ``extra`` restored: what ``merge_served(..., extra_last=True)`` followed by the restore gives."""

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    extra: tuple | None = None
    #: the block is the whole answer, coverage points included, in :func:`service.formats.answer_block`'s
    #: buffer (:meth:`Engine._world_answer`): ``run`` sends it as it is
    complete: bool = False

    def __len__(self) -> int:
        return len(self.points) + (0 if self.extra is None else len(self.extra[0]))


#: how the engine serves the never-clothed body points (Engine's ``fixed_points``)
FIXED_POINTS = ("surface", "decoder")
#: the per-frame coverage rule's modes (Engine's ``coverage``)
COVERAGE = ("off", "on", "stable")
#: region-2 candidates the ``stable`` coverage mode tests per frame at most (every k-th one): a
#: KD-tree query costs ~0.9 us a point here, so the test stays at ~3 ms beside the decoder; the kept
#: points are then ~2 cm apart on a leg (the floor dress: every 10th), under the 3 cm of the leg-hole check
COVERAGE_CANDIDATES = 2048
#: ... against every k-th served generated point.  Every 4th was served until the kept points were
#: held within 2 cm of the body; since then the test decides where a leg shows.  A sparse set's
#: nearest point to a bare leg lies off to the side on the convex skirt, so the leg read as "behind
#: the garment" and was dropped: of 52 hole vertices of a sitting frame, 42 were uncovered against
#: every point and 6 against every 4th.  Every point, 276 held-out frames (docs/RESULTS.md): leg
#: holes 1.35 -> 0.42 %, worst class 2.3 -> 0.8 %, CD 5.899 -> 5.900; the KD-tree build costs ~2.5 ms
#: more in the generator's thread (3.5 -> 6.3 ms for the floor dress's coverage stage).  Every 2nd
#: point: 0.81 %, worst class 1.6 %, worst frame 4.3 %: half the build, twice the holes
COVERAGE_GEN_STRIDE = 1


def coverage_mode(value) -> str:
    """``coverage`` as one of :data:`COVERAGE` (booleans: True = "on", False = "off")."""
    if isinstance(value, (bool, np.bool_)):
        return "on" if value else "off"
    if value not in COVERAGE:
        raise ValueError(f"coverage must be one of {', '.join(COVERAGE)} (or a bool), got {value!r}")
    return str(value)


#: sizes per power of two that a decoder call's rows are rounded up to on a static-shape backend:
#: the served points (fixed per garment and count), and the point sets that change every frame (the
#: rough faces' points, the coverage points; coarser, so a stream alternating garments reuses a few
#: compiled shapes instead of compiling one every few frames: docs/PERFORMANCE.md, round 16)
ROW_STEPS = 8
PER_FRAME_ROW_STEPS = 2
#: a gathered decoder call on a backend that compiles each shape gets at least this many rows (a
#: per-frame set of 1-15 points would otherwise be a shape of its own)
MIN_ROWS = 16
#: the warm-up compiles every per-frame row bucket up to this many rows (Engine.warm_up)
WARM_PER_FRAME_ROWS = 512


def row_bucket(n: int, steps: int = 8) -> int:
    """``n`` rounded up to one of ``steps`` sizes per power of two (at most 1 / steps more rows): the
    decoder's row counts on a backend that compiles every new shape (OpenVINO), so varying point
    counts (``num_points`` per request, the coverage rule's extra points) reuse a few compiled shapes."""
    n = int(n)
    unit = 1 << max(n.bit_length() - 1 - (steps.bit_length() - 1), 0)
    return -(-n // unit) * unit


# ------------------------------------------------------------------------------------ the engine
class Engine:
    """Sessions + bundle arrays + the stable-selection cache.  Thread-safe; one per process.

    Args:
        data: the verified bundle (:meth:`service.bundle.Bundle.load`).
        backend: a :class:`service.backends.Backend`.
        precision: ``fp32``, ``int8`` / ``fp16`` (the bundle's variant graphs where it has them,
            fp32 for the others) or ``bf16`` (a backend hint; the fp32 files).
        observe: optional callback ``(stage, seconds)`` for metrics.
        max_generated: upper bound for a raw code's ``num_generated``.
        stable_cache: stable subsets kept.
        concurrent: run the generator (and the stable coverage test) in a pool thread while the
            calling thread estimates vtransf and runs the pose encoder and the shape decoder, whose
            chunks the pool thread joins once the generator's work is done (every runtime releases
            the GIL; two threads on two cores, :meth:`_forward`); pays when the
            backend's threads leave cores idle: on 2 idle cores, one thread per graph, 46.0 vs 61.6
            ms a frame for the default bundle against the sequential engine on 2 threads per graph
            (docs/PERFORMANCE.md, round 3); the split decoder took ONNX Runtime's concurrent frame
            from 91 to 71 ms (round 4).
            The service turns it on when it has 2 or more threads (``DRAPE_CONCURRENT=auto``).
        coverage: the per-frame coverage rule (:mod:`drape.coverage`), one of :data:`COVERAGE`
            (True / False read as ``"on"`` / ``"off"``):
            ``"on"``: the rule as training sees it: uncovered region-2 body points are decoded and
            placed after the served body points (label deformed), generated points inside the posed
            body are dropped; ``drape eval --bundle`` scores with it.
            ``"stable"`` (the service's default): the served points first, exactly the stable subset
            in its order (so its indices hold every frame), then the uncovered region-2 points of at
            most :data:`COVERAGE_CANDIDATES` candidates, tested against every
            :data:`COVERAGE_GEN_STRIDE`-th served generated point; nothing is dropped.  The test runs in the
            generator's thread right after the generator, beside the shape decoder, so only the
            extra points' decoding is added to the frame.
        fixed_points: the body points of the never-clothed parts (head, hands, feet:
            :data:`drape.template.UNCLOTHED_PARTS`, the model's ``point_free`` mask, whose offset the
            shape decoder zeroes by construction): ``"surface"`` (default) serves them as the posed
            body's own points with its face normals, computed here, so the decoder runs only on the
            points it moves (37 % fewer rows for the floor dress); ``"decoder"`` decodes them too
            (the model's predicted normals; the same points).  The scans' body points carry those
            face normals, so the surface ones are what the ground truth has.
    """

    def __init__(self, data, backend, precision: str = "fp32",
                 observe: Callable[[str, float], None] | None = None, max_generated: int = 65536,
                 stable_cache: int = 64, concurrent: bool = False, coverage: bool | str = False,
                 fixed_points: str = "surface", kept_reach: float | None = None,
                 vertex_decode: VertexRule | None = None):
        if fixed_points not in FIXED_POINTS:
            raise ValueError(f"fixed_points must be one of {FIXED_POINTS}, got {fixed_points!r}")
        self.fixed_points = fixed_points
        #: metres a coverage-kept body point may move from the naked body (drape.coverage.limit_reach)
        self.kept_reach = DEFAULT_RULE.kept_reach if kept_reach is None else float(kept_reach)
        #: the generator's regular-grid inputs per grid size (:meth:`generator_inputs`)
        self._grid_inputs: dict[int, dict[str, np.ndarray]] = {}
        self.data = data
        self.coverage = coverage_mode(coverage)
        self.tpl = data.template
        self.backend = backend
        self.observe = observe or (lambda stage, s: None)
        self.max_generated = int(max_generated)
        self.precision = precision
        self.graph_set = precision if precision in ("int8", "fp16") else "fp32"
        if self.graph_set not in data.variants:
            raise ValueError(f"DRAPE_PRECISION={precision} needs the bundle's {self.graph_set} variant; "
                             f"{data.path} has {', '.join(data.variants)}")
        self.graph_files = {name: data.graph(name, self.graph_set).file for name in GRAPH_NAMES if name in data.graphs}
        # built from the bytes whose sha256 was checked (Bundle.graph_bytes), not by reopening the path
        self.sessions = {name: backend.load(data.graph_bytes(name, self.graph_set), name) for name in self.graph_files}
        self.K = int(data.num_patches) if data.has_generator else 1
        self.variant = data.model_variant
        #: the graphs take the body's vertex velocity (a ``model.motion`` bundle): frames may carry
        #: their previous frame (PreparedFrame.previous)
        self.motion = bool(getattr(data, "motion", False))
        #: seconds back to the body the velocity is read from (``model.motion_lag``; 0: the frame
        #: before): a client sends the body that long before, a stream keeps that much history
        self.motion_lag = float(getattr(data, "motion_lag", 0.0))  # 0.0 without motion (Bundle.motion_lag)
        #: a frame's ``dt`` when its client sends ``previous_vertices`` without one
        self.default_dt = self.motion_lag or DEFAULT_DT
        self.num_generated = np.array([g.num_generated for g in data.garments], np.int64)
        # normalise exactly as the model was trained (the manifest records it; default: undo the yaw)
        self.undo_yaw = bool((data.manifest.get("normalisation") or {}).get("undo_yaw", True))
        self.V, self.P = self.tpl.num_verts, self.tpl.num_points
        self._fixed = self.tpl.part_mask(UNCLOTHED_PARTS, points=True)  # (P,) bool: offset zero in the model
        self._fixed.setflags(write=False)
        #: the vertices whose vtransf the decoder reads: those under the points it decodes (the estimate
        #: leaves the others at the identity; "decoder" mode reads every row)
        self._vt_rows = (np.unique(self.tpl.faces[self.tpl.point_face[~self._fixed]]).astype(np.int64)
                         if fixed_points == "surface" else None)
        self._all_rows = np.arange(self.V, dtype=np.int64)
        for a in (self._vt_rows, self._all_rows):
            if a is not None:
                a.setflags(write=False)
        self._vt_fit = (vtransf_rows(self.tpl, self._vt_rows)
                        if self._vt_rows is not None and self.tpl.has_skinning else None)
        self.stable = StableSelector(stable_cache)
        self._merged_counts: dict = {}  # (garment key, num_generated) -> merged points (merged_count)
        self._canon_default = self.tpl.verts.astype(np.float32)
        self._canon_default.setflags(write=False)  # every frame's graphs read it (a view, run)
        self._eye = np.broadcast_to(np.eye(3, dtype=np.float32), (self.V, 3, 3))
        self._lock = threading.Lock()
        self.names = data.garment_names
        self._index = {n: i for i, n in enumerate(self.names)}
        self.default_garment = self.names[0] if self.names else None
        # the bundle's own stable subsets (export chose them once on ONNX Runtime fp32): the default
        # body's subsets at the default count are then the same on every backend, precision and
        # replica; other bodies and counts are chosen here, on this backend (self.stable)
        self._pinned = {}
        for name, idx in data.stable_subsets.items():
            g = self.garment(self._index[name])
            if len(idx) < self.merged_count(g):  # all merged points need no subset
                self._pinned[((g.key, self.body_key(None), g.num_generated), len(idx))] = idx.astype(np.int64)
        self.ready = threading.Event()
        # decoders rewritten by export.rewrite.gather_points decode only the served points
        self.gathers = "point_idx" in self.sessions["shape_decoder"].input_names
        self.concurrent = bool(concurrent)
        self._pool = ThreadPoolExecutor(2, thread_name_prefix="drape-graph") if self.concurrent else None
        # frames running in :meth:`run`, and whether another engine serves now (:meth:`retire`)
        self._runs_lock = threading.Lock()
        self._running = 0
        self._retired = False
        #: where a concurrent engine runs the vtransf estimate: "auto" moves it to the generator's
        #: thread, ahead of the generator, while that thread's work is measured shorter than the
        #: calling thread's by more than the estimate takes (a narrow generator); "caller" / "pool" pin it
        self.vtransf_thread = "auto"
        self._lane_slack: float | None = None  # EWMA ms: calling thread's work - the generator thread's
        self._lane_vt: float | None = None  # EWMA ms: the vtransf estimate
        self._lane_surf: float | None = None  # EWMA ms: the served set's fixed points (_surface_beside)
        self._lane_work: tuple[float, float] | None = None  # EWMA ms: each thread's whole work (lane_balance)
        #: where the served set's fixed points are made: "auto" (_surface_beside), "caller" or "pool"
        #: (the latter only where the estimate runs there too)
        self.surface_thread = "auto"
        #: concurrent engines decode the body points in chunks shared with a pool thread (_decode_graph)
        self.split_decoder = True
        self.min_split = 1024
        self.decode_chunks = 4
        #: where a concurrent stable-mode frame restores its answer to the world frame:
        #: "beside" the coverage test (the served part, WorldBlock; the coverage points after), at the
        #: "end" in one pass into the answer's buffer (_world_answer), or "auto": whichever thread is
        #: through first takes it (_Generated.claim): the generator's thread makes the answer's buffer
        #: and writes its rows while the calling thread writes the body's (_restore_generated), or the
        #: calling thread restores beside the coverage test
        self.restore_mode = "auto"
        self._served: dict = {}
        #: decode at the mesh vertices and blend where the faces are smooth (drape.vertex_decode): a
        #: bundle whose decoder has the vertex rows (export.rewrite, the manifest's vertex_points), in
        #: "surface" mode; None decodes every served point
        vp = data.manifest.get("vertex_points") or {}
        self.vertex_rows = self.gathers and vp.get("first_row") == self.P and vp.get("rows") == self.V
        self._vertex_face = None
        if self.vertex_rows and vertex_decode is not None and fixed_points == "surface":
            vface, vcorner = vertex_faces(self.tpl.verts, self.tpl.faces)
            # the rows were made with the same choice of faces (else: every point decoded)
            self.vertex_rows = vp.get("digest") == vertex_digest(vface, vcorner)
            self._vertex_face = vface
        self.vertex_rule = vertex_decode if self.vertex_rows and self._vertex_face is not None else None
        #: decode at the vertices only where they are at most this share of the points (a body
        #: sampled more sparsely than its mesh decodes its points)
        self.vertex_max_share = 0.5
        #: (vertices decoded, points decoded exactly, points) of the last vertex-path decodes
        self.vertex_stats: deque = deque(maxlen=256)
        self._vplans = ArrayCache(self.stable.capacity)  # served ids -> VertexPlan
        self._splits = ArrayCache(self.stable.capacity)  # served ids -> _FixedSplit or None

    # -------------------------------------------------------------- garments
    def garment(self, index: int) -> Garment:
        n_gen = int(self.num_generated[index])
        return Garment(("name", self.names[index]), self.names[index], self.data.code_global[index],
                       self.data.code_local[index], self.data.cut_maps[index], self._round_generated(n_gen))

    def _round_generated(self, n: int) -> int:
        if "generator" not in self.sessions:
            return 0
        return self.K * max(1, int(n) // self.K)

    def _unknown(self, name) -> ApiError:
        return bad(f"unknown garment {name!r}; valid garments: {', '.join(self.names)} "
                   f"(or {{\"mix\": {{name: weight}}}} or {{\"code\": [...]}})", error="unknown garment")

    def resolve_garment(self, spec) -> Garment:
        """A request's ``garment`` value -> :class:`Garment`.  ApiError (422) naming what is wrong.

        Accepted:
            * ``"name"`` (or None: the bundle's first garment);
            * ``{"mix": {"name": weight, ...}}``: weights >= 0, finite, sum > 0 (normalised);
            * ``{"code": [Cg numbers], "local_code": [[Cl] x V] | null, "cut_map": name | [P ints]
              | null, "num_generated": int | null}``: a raw global code; the local code defaults
              to zeros; the cut map and generator size default to those of the garment whose
              global code is nearest (L2).
        """
        if spec is None:
            if self.default_garment is None:
                raise bad("this bundle has no garments; send {\"code\": [...]}")
            return self.garment(0)
        if isinstance(spec, str):
            if spec not in self._index:
                raise self._unknown(spec)
            return self.garment(self._index[spec])
        if not isinstance(spec, dict):
            raise bad(f"garment must be a name ({', '.join(self.names)}), {{\"mix\": {{...}}}} or {{\"code\": [...]}}, "
                      f"got {type(spec).__name__}")
        keys = set(spec)
        if "mix" in spec:
            if keys - {"mix"}:
                raise bad(f"garment mix takes only 'mix', got extra keys {sorted(keys - {'mix'})}")
            return self._mix(spec["mix"])
        if "code" in spec:
            extra = keys - {"code", "local_code", "cut_map", "num_generated"}
            if extra:
                raise bad(f"garment code takes code, local_code, cut_map, num_generated; got extra keys {sorted(extra)}")
            return self._code(spec)
        raise bad(f"garment object must have 'mix' or 'code', got keys {sorted(keys)}")

    def _mix(self, mix) -> Garment:
        if not isinstance(mix, dict) or not mix:
            raise bad("garment mix must be a non-empty object {name: weight}", error="bad mix weights")
        w = {}
        for name, v in mix.items():
            if name not in self._index:
                raise self._unknown(name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise bad(f"mix weight of {name!r} must be a finite number >= 0, got {v!r}", error="bad mix weights")
            w[name] = float(v)
        total = sum(w.values())
        if total <= 0:
            raise bad(f"mix weights must sum to more than 0, got {total:g}", error="bad mix weights")
        w = {k: v / total for k, v in sorted(w.items()) if v > 0}
        idx = np.array([self._index[k] for k in w])
        wt = np.array(list(w.values()), np.float32)
        cg = np.tensordot(wt, self.data.code_global[idx], 1).astype(np.float32)
        cl = np.tensordot(wt, self.data.code_local[idx], 1).astype(np.float32)
        cut = self.data.cut_maps[idx].max(0).astype(np.uint8)  # union of loose regions
        n_gen = self._round_generated(int(self.num_generated[idx].max()))
        if len(w) == 1:
            return self.garment(int(idx[0]))
        key = ("mix", tuple((k, round(v, 6)) for k, v in w.items()))
        label = "mix(" + ", ".join(f"{k}={v:.3g}" for k, v in w.items()) + ")"
        return Garment(key, label, cg, cl, cut, n_gen)

    def _code(self, spec: dict) -> Garment:
        Cg, Cl = self.data.code_global.shape[1], self.data.code_local.shape[2]
        cg = as_array(spec["code"], (Cg,), "garment code")
        if spec.get("local_code") is None:
            cl = np.zeros((self.V, Cl), np.float32)
        else:
            cl = as_array(spec["local_code"], (self.V, Cl), "garment local_code")
        near = int(np.argmin(((self.data.code_global - cg) ** 2).sum(1))) if len(self.names) else None
        cm = spec.get("cut_map")
        if cm is None:
            if near is None:
                raise bad("garment code needs a cut_map (a garment name or a list of region ids) in this bundle")
            cut = self.data.cut_maps[near]
        elif isinstance(cm, str):
            if cm not in self._index:
                raise self._unknown(cm)
            cut = self.data.cut_maps[self._index[cm]]
        else:
            try:
                cut = np.asarray(cm)
            except (ValueError, TypeError):
                cut = np.zeros(0)
            if cut.shape != (self.P,) or cut.dtype.kind not in "iu" or cut.min(initial=0) < 0 or cut.max(initial=0) > 2:
                raise bad(f"garment cut_map must be a garment name or ({self.P},) integers in 0..2, got "
                          f"{cut.shape} {cut.dtype}")
            cut = cut.astype(np.uint8)
        ng = spec.get("num_generated")
        if ng is None:
            ng = int(self.num_generated[near]) if near is not None else self.K * 256
        if isinstance(ng, bool) or not isinstance(ng, int) or not self.K <= ng <= self.max_generated:
            raise bad(f"garment num_generated must be an integer in {self.K}..{self.max_generated}, got {ng!r}")
        h = hashlib.sha1(cg.tobytes() + cl.tobytes() + cut.tobytes()).hexdigest()[:16]
        return Garment(("code", h), f"code:{h}", cg, cl, np.asarray(cut, np.uint8), self._round_generated(ng))

    # -------------------------------------------------------------- counts
    def merged_count(self, g: Garment) -> int:
        """The points a frame of ``g`` merges (:func:`drape.merge.merged_count`, a sum over the cut
        map: ~45 us, on every request's validation), kept per garment (at most 256 kept)."""
        key = (g.key, int(g.num_generated))
        n = self._merged_counts.get(key)
        if n is None:
            n = merged_count(g.cut_map, g.num_generated, self.variant)
            if len(self._merged_counts) < 256:
                self._merged_counts[key] = n
        return n

    def check_num_points(self, n, g: Garment) -> int | None:
        """Validate a request's num_points (-1: default) -> int | None.  ApiError if out of range."""
        total = self.merged_count(g)
        if n is None:
            return None
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise bad(f"num_points must be an integer in 1..{total} or null (all merged points), got {n!r}",
                      error="num_points out of range")
        if n == -1:
            return min(self.data.num_output_points, total)
        if not 1 <= n <= total:
            raise bad(f"num_points must be in 1..{total} (merged points of garment {g.label}) or null, got {n}",
                      error="num_points out of range")
        return int(n)

    def validate_frame(self, f: PreparedFrame) -> PreparedFrame:
        V = self.V
        f.vertices = as_array(f.vertices, (V, 3), "vertices")
        if f.canonical is not None:
            f.canonical = as_array(f.canonical, (V, 3), "canonical_vertices")
        if f.vtransf is not None:
            f.vtransf = as_array(f.vtransf, (V, 3, 3), "vtransf")
            check_rotations(f.vtransf)
        if f.selection not in SELECTIONS:
            raise bad(f"selection must be one of {', '.join(SELECTIONS)}, got {f.selection!r}")
        if f.previous is not None:
            f.previous = as_array(f.previous, (V, 3), "previous_vertices")
        if f.dt is None:
            f.dt = self.default_dt
        if isinstance(f.dt, bool) or not isinstance(f.dt, (int, float)) or not math.isfinite(f.dt) \
                or not 1e-4 <= f.dt <= 1.0:
            raise bad(f"dt must be the seconds since the previous frame, in [0.0001, 1], got {f.dt!r}")
        f.dt = float(f.dt)
        f.num_points = self.check_num_points(f.num_points, f.garment)
        return f

    # -------------------------------------------------------------- running
    def _timed(self, timings: dict, stage: str, fn, *a, **kw):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        dt = time.perf_counter() - t0
        timings[stage] = timings.get(stage, 0.0) + dt * 1e3
        self.observe(stage, dt)
        return out

    def served(self, f: PreparedFrame) -> ServedSet:
        """The points frame ``f`` serves (:func:`drape.merge.served_set`): with stable selection
        the cached subset, so only those body points are decoded; with ``fps`` or all points every
        merged point (fps selects after the merge)."""
        g = f.garment
        if f.num_points is not None and f.selection == "stable":
            skey, idx = self.stable_subset(g, f.canonical, f.num_points)
        else:
            idx, skey = None, (g.key, g.num_generated, "all")
        s = self._served.get(skey)
        if s is None:
            s = served_set(g.cut_map, g.num_generated, self.variant, idx)
            if len(self._served) >= 4 * self.stable.capacity:
                self._served.clear()
            self._served[skey] = s
        return s

    def stable_subset(self, g: Garment, canonical: np.ndarray | None, n: int) -> tuple[tuple, np.ndarray]:
        """(cache key, ascending indices into ``g``'s merged cloud): the stable subset of ``n`` points
        on the body ``canonical`` (None: the default body) -- the bundle's own (``stable.npz``) where
        it has one for that body and count, else chosen here by FPS of the rest cloud (cached)."""
        key = (g.key, self.body_key(canonical), g.num_generated)
        idx = self._pinned.get((key, n))
        if idx is None:
            idx = self.stable.get(key, lambda: self._rest_points(g, canonical), n)
        return (key, n), idx

    def _plan(self, g: Garment):
        """The bundle's sampling plan for a named garment at its own count (drape.sampling), or None."""
        if not self.data.generator_plan or g.key[0] != "name":
            return None
        plan = self.data.plans.get(g.key[1])
        return plan if plan is not None and plan.n == g.num_generated else None

    def _generator_key(self, g: Garment) -> tuple:
        return ("plan", g.key[1]) if self._plan(g) is not None else ("grid", g.num_generated // self.K)

    def generator_inputs(self, g: Garment) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """The generator's UV inputs for a garment and the rows of its output to keep (None: all).

        A plan graph (``query`` input) decodes a named garment's sampling plan, normalised by the
        bundle's statistics grid, and keeps ``plan.keep``; any other garment (a raw code, another
        count) gets the regular grid as both statistics and points, which is the plain generator's
        output exactly.  A plain graph takes ``grid`` (M, 2)."""
        m = max(1, g.num_generated // self.K)
        plan = self._plan(g) if self.data.generator_plan else None
        if plan is not None:
            return {"grid": self.data.stats_grid, "query": plan.query, "query_patch": plan.query_patch}, plan.keep
        inputs = self._grid_inputs.get(m)
        if inputs is None:  # made once per grid size (read-only: every frame shares them)
            grid = unit_grid(m)
            inputs = {"grid": grid}
            if self.data.generator_plan:
                inputs.update(query=np.ascontiguousarray(np.broadcast_to(grid, (self.K, m, 2))),
                              query_patch=np.arange(self.K, dtype=np.int64))
            for a in inputs.values():
                a.setflags(write=False)
            self._grid_inputs[m] = inputs
        return inputs, None

    def generated_patch(self, g: Garment) -> np.ndarray:
        """(num_generated,) int64 the patch of each generated point, in the generator's output order."""
        plan = self._plan(g)
        if plan is not None:
            return plan.patch
        return np.arange(g.num_generated, dtype=np.int64) // max(1, g.num_generated // self.K)

    def _generate(self, cano, posed, cg, garments, timings, served: list | None = None,
                  feeds: dict | None = None, ready: threading.Event | None = None,
                  generated: threading.Event | None = None) -> tuple[list, list, list]:
        """See :meth:`_generate_points`.  ``generated`` (a :class:`_Generated`) is set once the
        generator's points are in its ``points``, before the coverage test, or when the call failed
        (``points`` None)."""
        try:
            out = self._generate_points(cano, posed, cg, garments, timings, served, feeds, ready, generated)
            if generated is not None and generated.world is not None and generated.points is not None \
                    and generated.claim("pool"):
                self._restore_generated(generated, out, served, timings)
            return out
        finally:
            if generated is not None:
                generated.set()
                generated.blocks_ready.set()  # nobody waits for buffers that were never made

    def _restore_generated(self, generated: _Generated, out: tuple, served: list, timings: dict) -> None:
        """The generator's thread, through before the calling thread: each frame's answer buffer
        (:func:`service.formats.answer_block`, Q body + G generated + E coverage rows), published
        for the calling thread's body rows, then its own rows restored into it, as
        :meth:`_world_answer` writes them (the same arithmetic per row)."""
        t0 = time.perf_counter()
        gen_pts, gen_nml, extra = out
        blocks, todo = [], []
        for i, (s, fr) in enumerate(zip(served, generated.world)):
            Q = len(s.body_idx)
            rows, n = self._answer_tail(s, gen_pts[i], gen_nml[i], extra[i], Q)
            block = answer_block(n)
            blocks.append((*block, Q))
            todo.append((fr, block, rows))
        generated.blocks = blocks
        generated.blocks_ready.set()
        for fr, block, rows in todo:
            self._write_world(fr, block, rows)
        dt = time.perf_counter() - t0
        timings["restore_generated"] = dt * 1e3  # beside the calling thread's work
        self.observe("restore_generated", dt)

    def _generate_points(self, cano, posed, cg, garments, timings, served, feeds, ready,
                         generated: threading.Event | None) -> tuple[list, list, list]:
        """The generator's points and normals per frame, and with ``served`` (the ``stable``
        coverage mode) each frame's extra points: the uncovered region-2 body points
        (:meth:`_uncovered_ids`), tested here in the generator's thread as soon as its points
        exist, then decoded here too once ``ready`` says ``feeds`` has the pose code and vtransf
        (the calling thread is decoding the served points meanwhile) -> [(points, normals) or None]
        (a decoder of all points, older bundles: the ids, whose rows the caller takes from its output)."""
        B = len(garments)
        gen_pts: list = [None] * B
        gen_nml: list = [None] * B
        extra: list = [None] * B
        if self._generates:
            by_m: dict[tuple, list[int]] = {}
            for i, g in enumerate(garments):
                by_m.setdefault(self._generator_key(g), []).append(i)
            for _, rows in by_m.items():  # one generator call per grid size or plan
                inputs, keep = self.generator_inputs(garments[rows[0]])
                sub = {"cano_verts": cano[rows], "posed_verts": posed[rows], "code_global": cg[rows], **inputs}
                if self.motion:
                    sub["velocity"] = feeds["velocity"][rows] if feeds is not None and "velocity" in feeds \
                        else np.zeros_like(posed[rows])
                out = self._timed(timings, "generator", self.sessions["generator"].run, sub)
                for j, i in enumerate(rows):
                    p, n = out["points"][j], out["normals"][j]
                    gen_pts[i], gen_nml[i] = (p, n) if keep is None else (p[keep], n[keep])
        if generated is not None:
            generated.points = (gen_pts, gen_nml)  # read by the calling thread once it is set
            generated.set()
        if served is not None:
            for i, (g, s) in enumerate(zip(garments, served)):
                if gen_pts[i] is None:
                    continue
                ids = self._timed(timings, "coverage", self._uncovered_ids, posed[i], g, s, gen_pts[i], gen_nml[i])
                if len(ids) and not self.gathers:  # a decoder of all points: the rows are taken from it
                    extra[i] = ids
                elif len(ids):
                    if ready is not None:
                        ready.wait()
                    dec = self._decode({k: v[i:i + 1] for k, v in feeds.items()}, ids, timings, per_frame=True)
                    extra[i] = (self._limit(posed[i], ids, dec["points"][0]), dec["normals"][0])
        return gen_pts, gen_nml, extra

    def _vtransf_then_generate(self, vt, box: Future, *args, surface: tuple | None = None) -> tuple[list, list, list]:
        """The generator's thread when the estimate runs there (:meth:`_vtransf_beside`): the vtransf
        estimate into ``box`` first (the calling thread waits for it after the pose encoder), then
        with ``surface`` = (future, posed, fixed split, timings) the served set's fixed points
        (:meth:`_surface`, :meth:`_surface_beside`) into that future, then :meth:`_generate` with ``args``."""
        boxes = [box] + ([] if surface is None else [surface[0]])
        try:
            box.set_result(vt())
            if surface is not None:
                fut, posed, sp, timings = surface
                fut.set_result(self._surface(posed, sp.at, timings, sp.tables))
        except BaseException as e:
            for b in boxes:
                if not b.done():
                    b.set_exception(e)
            if args[-1] is not None:  # the _Generated event: nobody waits on a generator that never ran
                args[-1].set()
            raise
        return self._generate(*args)

    def _vtransf_beside(self) -> bool:
        """Whether this frame's vtransf estimate runs in the generator's thread: pinned by
        :attr:`vtransf_thread`, else while the measured slack (the calling thread's work less the
        generator thread's, both without the estimate) exceeds what the estimate takes."""
        if self.vtransf_thread != "auto":
            return self.vtransf_thread == "pool"
        return self._lane_slack is not None and self._lane_slack > self._lane_vt

    def lane_balance(self) -> float | None:
        """A concurrent engine's measured balance: the shorter thread's work over the longer one's
        (EWMAs over the frames run so far; 1: both threads busy the whole frame, near 0: one thread
        does nearly everything), or None before a frame has measured it.  Side by side, a frame takes
        about the longer thread's work; one after the other on both threads, the sum over the
        threads' speed-up ``s``: side by side pays while ``s < 1 + balance`` (service.state.choose_concurrency)."""
        if self._lane_work is None:
            return None
        a, b = self._lane_work
        return min(a, b) / max(a, b, 1e-9)

    def time_frames(self, frames: int = 8) -> float:
        """Median wall ms of ``frames`` frames through :meth:`run` (each posed example body of the
        bundle in turn, else the default body; the first garment, the default selection)."""
        bodies = [np.asarray(v, np.float32) for v in examples_of(self.data).values()] or [self._canon_default]
        g = self.garment(0)
        ts = []
        for i in range(max(1, int(frames))):
            f = self.validate_frame(PreparedFrame(bodies[i % len(bodies)].copy(), g))
            t0 = time.perf_counter()
            self.run([f])
            ts.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(ts))

    def _surface_beside(self) -> bool:
        """Whether the served set's fixed points (the posed surface, :meth:`_surface`) run in the
        generator's thread too, after the estimate there: while the measured slack exceeds what both
        take (moving work of ``x`` ms to the shorter thread shortens the frame while the slack is
        more than ``x``).  Only with the estimate there and ``surface_thread`` "auto"."""
        if not self._vtransf_beside():
            return False
        if self.surface_thread != "auto":
            return self.surface_thread == "pool"
        return self._lane_surf is not None and self._lane_slack > self._lane_vt + self._lane_surf

    def _observe_lanes(self, caller_ms: float, pool_ms: float, vt_ms: float, surf_ms: float | None = None,
                       alpha: float = 0.2, work: tuple[float, float] | None = None) -> None:
        """Fold one frame's work per thread (ms, without the estimate and the served set's surface) into
        :meth:`_vtransf_beside`'s and :meth:`_surface_beside`'s EWMAs; ``work``: (calling thread, pool
        thread) ms with the estimate and the surface wherever they ran, for :meth:`lane_balance`."""
        if work is not None:
            w = self._lane_work
            self._lane_work = work if w is None else tuple((1 - alpha) * a + alpha * b for a, b in zip(w, work))
        slack = caller_ms - pool_ms
        self._lane_slack = slack if self._lane_slack is None else (1 - alpha) * self._lane_slack + alpha * slack
        self._lane_vt = vt_ms if self._lane_vt is None else (1 - alpha) * self._lane_vt + alpha * vt_ms
        if surf_ms is not None:
            self._lane_surf = surf_ms if self._lane_surf is None else (1 - alpha) * self._lane_surf + alpha * surf_ms

    def _forward(self, posed: np.ndarray, cano: np.ndarray, vt, garments: list[Garment],
                 served: list[ServedSet], timings: dict, coverage: bool = True,
                 vel: np.ndarray | None = None, world: list | None = None) -> list:
        """Normalised batch (B, V, 3) / (B, V, 3, 3) -> the served clouds in the normalised frame.

        ``vel``: (B, V, 3) float32 m/s, a motion bundle's velocity input (None: zeros where the
        graphs take it).

        ``vt`` is the (B, V, 3, 3) array or a zero-argument callable that makes it: it is called
        after the generator has been started (it needs no vtransf), so on a concurrent engine the
        estimate overlaps it.  A concurrent engine keeps two threads busy, one per core: the
        generator (then the stable coverage test and its points' decoding) in a pool thread, the
        vtransf estimate, the pose encoder and the decoder in the calling thread; the pool thread
        joins the decoder once the generator's work is done (:meth:`_decode_graph`).  The estimate
        moves to the pool thread, ahead of the generator, while that thread is measured the shorter
        one by more than the estimate takes (:meth:`_vtransf_beside`; the pose encoder does not read
        it, the decoder waits for it).  The pose
        encoder runs beside the estimate only when there is no generator (deform-only): a third
        graph on two cores slowed the generator, the longer path, more than it saved (default
        bundle, OpenVINO bf16: 25.8 -> 21.8 ms a frame).  ``coverage`` applies the per-frame
        coverage rule (when the engine has it on); the stable subset is chosen on the rule-free
        merged order, so its rest cloud is made without it.

        ``world``: the frames' :class:`drape.normalise.Frame` s.  On a concurrent engine in the
        ``stable`` coverage mode, the calling thread, done with its decoding before the generator's
        thread is done with the coverage test, then restores the body and generated points to the
        world frame meanwhile: those frames come back as :class:`WorldBlock` (the coverage points,
        which exist only after the test, still in the normalised frame), the others as
        :class:`drape.merge.Merged` in the normalised frame.  That takes the merge and most of the
        restore (~1 ms) off the end of the frame (docs/PERFORMANCE.md, round 17).  When the generator's
        thread is through first (``restore_mode`` "auto"), it makes each frame's answer buffer and
        writes its generated and coverage rows there while the calling thread is still decoding, so
        the calling thread writes only the body's rows at the end (:meth:`_restore_generated`,
        complete :class:`WorldBlock` s; round 21: 0.64 -> 0.27 ms on the frame's path); "end" writes
        the whole answer once at the end (:meth:`_world_answer`, round 19)."""
        feeds = self._graph_feeds(posed, cano, garments, vel)
        cg = feeds["code_global"]
        gen_timings: dict = {}
        pose_timings: dict = {}
        mode = self._coverage_mode(coverage)
        # the stable mode's test and its points' decoding beside the served points' decoding
        tail = served if mode == "stable" else None
        ready = threading.Event()  # feeds has pose_code and vtransf (set in any case: no waiting forever)
        job = pose_job = vt_box = None
        generated = (_Generated() if world is not None and self._pool is not None and tail is not None and self.gathers
                     and self._generates else None)
        if generated is not None and self.restore_mode == "auto":
            generated.world = world  # the restore goes to whichever thread is through first
        lanes = callable(vt) and self._pool is not None and self._generates  # two threads to balance
        # the served set's fixed points (one set for the whole batch): where they are made
        whole = self.gathers and self.fixed_points == "surface" and (
            len(served) == 1 or len({s.key for s in served}) == 1)
        sp = self._fixed_split(served[0].body_idx) if whole else None
        surf = None  # (future, posed, split, timings) when the generator's thread makes them
        surf_timings: dict = {}
        t_start = time.perf_counter()
        vt_wait = 0.0
        try:
            if self._pool is not None:
                args = (cano, posed, cg, garments, gen_timings, tail, feeds, ready, generated)
                if lanes and self._vtransf_beside():  # the estimate ahead of the generator, in its thread
                    vt_box = Future()
                    if sp is not None and len(sp.at) and self._surface_beside():
                        surf = (Future(), posed, sp, surf_timings)
                    job = self._pool.submit(self._vtransf_then_generate, vt, vt_box, *args, surface=surf)
                else:
                    job = self._pool.submit(self._generate, *args)
                if not self._generates:  # a core to spare
                    pose_job = self._pool.submit(self._timed, pose_timings, "pose_encoder", self._encode, dict(feeds))
            if vt_box is not None:  # the pose encoder needs no vtransf; the decoder does
                feeds["pose_code"] = self._timed(pose_timings, "pose_encoder", self._encode, feeds)
                t0 = time.perf_counter()
                feeds["vtransf"] = vt_box.result()
                vt_wait = time.perf_counter() - t0
            else:
                feeds["vtransf"] = vt() if callable(vt) else vt
                if pose_job is not None:
                    feeds["pose_code"] = pose_job.result()
                else:
                    feeds["pose_code"] = self._timed(pose_timings, "pose_encoder", self._encode, feeds)
        finally:
            ready.set()
        timings.update(pose_timings)
        body: list = [None] * len(garments)
        if self.gathers:
            groups: dict = {}
            for i, s in enumerate(served):  # one decoder call per distinct point set
                groups.setdefault(s.key, []).append(i)
            for rows in groups.values():  # the whole batch in order: the feeds as they are (no copies)
                sub = feeds if rows == list(range(len(served))) else {k: v[rows] for k, v in feeds.items()}
                dec = self._decode(sub, served[rows[0]].body_idx, timings, after=job,
                                   surface=None if surf is None else surf[0])
                for j, i in enumerate(rows):
                    body[i] = (dec["points"][j], dec["normals"][j])
        else:  # a decoder of all P points (older bundles): keep the served rows
            dec = self._timed(timings, "shape_decoder", self.sessions["shape_decoder"].run, feeds)
            for i, s in enumerate(served):
                body[i] = (dec["points"][i][s.body_idx], dec["normals"][i][s.body_idx])
                self._surface_rows(feeds["posed_verts"][i:i + 1], s.body_idx, body[i], timings)
        t_caller = time.perf_counter() - t_start - vt_wait  # the calling thread's work, the estimate's too if here
        blocks = None
        # the generator's thread already through (the calling thread was the longer one): nothing to
        # restore beside, so the answer is written once, into its buffer, at the end (_world_answer)
        direct = generated is not None and job is not None and (
            self.restore_mode == "end" or (self.restore_mode == "auto" and job.done()))
        shared = None  # the answer buffers the generator's thread made and is filling (_restore_generated)
        if generated is not None and generated.world is not None and job is not None \
                and not generated.claim("caller"):
            t0 = time.perf_counter()
            generated.blocks_ready.wait()
            if generated.blocks is not None:
                shared = [self._world_body(b, s, blk, fr)
                          for b, s, blk, fr in zip(body, served, generated.blocks, world)]
            job.result()  # its rows are written (or its error raised here)
            if shared is not None:
                dt = time.perf_counter() - t0
                timings["restore_direct"] = dt * 1e3  # the answer's restore on the frame's path
                self.observe("restore_direct", dt)
            direct = shared is None and direct
        elif generated is not None and generated.world is not None:
            direct = False  # claimed here before the generator's thread was through: beside the coverage test
        if generated is not None and not direct and shared is None:
            generated.wait()  # the generator's points, while its thread runs the coverage test
            if generated.points is not None:
                t0 = time.perf_counter()
                blocks = self._world_blocks(body, *generated.points, served, world)
                dt = time.perf_counter() - t0
                timings["restore_overlap"] = dt * 1e3  # beside the coverage test (drape bench counts it as outside)
                self.observe("restore_overlap", dt)
        if job is not None:
            gen_pts, gen_nml, tail_extra = job.result()
        else:
            gen_pts, gen_nml, tail_extra = self._generate(cano, posed, cg, garments, gen_timings, tail, feeds)
        # the served set's fixed points: made here (timings) or in the generator's thread (surf_timings)
        surf_ms = (surf_timings if surf is not None else timings).get("surface") if sp is not None else None
        for k, v in surf_timings.items():
            timings[k] = timings.get(k, 0.0) + v
        if lanes:
            vt_ms = timings.get("vtransf", 0.0)
            pool_ms = sum(gen_timings.values())
            self._observe_lanes(t_caller * 1e3 - (0.0 if vt_box is not None else vt_ms)
                                - (0.0 if surf is not None or surf_ms is None else surf_ms),
                                pool_ms, vt_ms, surf_ms,
                                work=(t_caller * 1e3, pool_ms + (vt_ms if vt_box is not None else 0.0)
                                      + (surf_ms if surf is not None and surf_ms is not None else 0.0)))
        for k, v in gen_timings.items():
            timings[k] = timings.get(k, 0.0) + v
        if shared is not None:  # the whole answer, written by both threads
            return shared
        if blocks is not None:  # stable mode: the coverage points follow the block (merge_served, extra_last)
            for b, e in zip(blocks, tail_extra):
                b.extra = e if e is not None and len(e[0]) else None
            return blocks
        if direct:
            t0 = time.perf_counter()
            out = [self._world_answer(b, gen_pts[i], gen_nml[i], s, tail_extra[i], fr)
                   for i, (b, s, fr) in enumerate(zip(body, served, world))]
            dt = time.perf_counter() - t0
            timings["restore_direct"] = dt * 1e3  # the answer's one restore (drape bench: outside the model)
            self.observe("restore_direct", dt)
            return out
        t0 = time.perf_counter()
        extra: list = [None] * len(garments)
        keep: list = [None] * len(garments)
        if mode == "on":
            for i, (g, s) in enumerate(zip(garments, served)):
                if gen_pts[i] is not None:
                    extra[i], keep[i] = self._coverage(feeds, i, g, s, gen_pts[i], gen_nml[i], timings)
        elif mode == "stable":
            extra = tail_extra
            if not self.gathers:
                extra = [None if e is None else (self._limit(posed[i], e, dec["points"][i][e]), dec["normals"][i][e])
                         for i, e in enumerate(extra)]
        res = [merge_served(b[0], b[1], s, gen_pts[i], gen_nml[i], extra[i], keep[i], extra_last=mode == "stable")
               for i, (b, s) in enumerate(zip(body, served))]
        dt = time.perf_counter() - t0
        timings["merge"] = timings.get("merge", 0.0) + dt * 1e3
        self.observe("merge", dt)
        return res

    def _graph_feeds(self, posed: np.ndarray, cano: np.ndarray, garments: list[Garment],
                     vel: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The graphs' per-frame inputs but vtransf and the pose code: the normalised bodies (B, V, 3),
        the garments' codes (B, Cg) / (B, V, Cl) float32, and for a motion bundle the velocity
        (``vel``, None: zeros)."""
        feeds = {"cano_verts": cano, "posed_verts": posed,
                 "code_global": np.stack([g.code_global for g in garments]).astype(np.float32),
                 "code_local": np.stack([g.code_local for g in garments]).astype(np.float32)}
        if self.motion:
            feeds["velocity"] = np.zeros_like(posed) if vel is None else np.ascontiguousarray(vel, np.float32)
        return feeds

    def _world_blocks(self, body: list, gen_pts: list, gen_nml: list, served: list[ServedSet],
                      world: list) -> list[WorldBlock]:
        """Each frame's served body points, then its served generated rows (``merge_served`` without
        the coverage points, which follow the block), restored to the world frame by ``world[i]``."""
        out = []
        for i, ((bp, bn), s, fr) in enumerate(zip(body, served, world)):
            m = merge_served(bp, bn, s, gen_pts[i], gen_nml[i])
            out.append(WorldBlock(fr.to_world(m.points), fr.dirs_to_world(m.normals), m.labels))
        return out

    @staticmethod
    def _answer_tail(s: ServedSet, gen_pts, gen_nml, extra, Q: int) -> tuple[list, int]:
        """What follows a frame's Q served body rows in its answer: [(points, normals, label, first
        row, end row)] for the served generated rows of ``gen_pts`` / ``gen_nml`` (G, 3), then the
        coverage points ``extra`` (E, 3) or None; and the answer's row count Q + G + E."""
        if not s.num_generated or gen_pts is None:
            gp = gn = None
        elif s.gen_rows is None:
            gp, gn = gen_pts, gen_nml
        else:
            gp, gn = (np.take(a, s.gen_rows, axis=0) for a in (gen_pts, gen_nml))
        G = 0 if gp is None else len(gp)
        E = 0 if extra is None else len(extra[0])
        rows = []
        if G:
            rows.append((gp, gn, LABEL_GENERATED, Q, Q + G))
        if E:
            rows.append((extra[0], extra[1], LABEL_DEFORMED, Q + G, Q + G + E))
        return rows, Q + G + E

    @staticmethod
    def _write_world(fr: Frame, block: tuple, rows: list) -> None:
        """``rows`` [(points, normals, label, first row, end row)] restored to the world frame by
        ``fr`` into an answer buffer ``block`` (points, normals, labels): one float32 rotation per
        row, then the root (Frame.to_world), each slice the merged rows' arithmetic."""
        pts, nml, lab = block[:3]
        for p, n, label, a, z in rows:
            fr.to_world(p, out=pts[a:z])
            fr.dirs_to_world(n, out=nml[a:z])
            lab[a:z] = label

    @staticmethod
    def _world_body(body: tuple, s: ServedSet, block: tuple, fr: Frame) -> WorldBlock:
        """The calling thread's part of a restore the generator's thread shares
        (:meth:`_restore_generated`): the served body points ``body`` (Q, 3) into the first Q rows
        of ``block`` (points, normals, labels, Q), the rest of which that thread writes."""
        (bp, bn), Q = body, block[3]
        if len(bp) != Q:
            raise RuntimeError(f"the shared answer buffer has {Q} body rows, the frame {len(bp)}")
        Engine._write_world(fr, block, [(bp, bn, s.body_labels, 0, Q)])
        return WorldBlock(*block[:3], complete=True)

    @staticmethod
    def _world_answer(body: tuple, gen_pts, gen_nml, s: ServedSet, extra, fr: Frame) -> WorldBlock:
        """A frame's whole answer restored to the world frame by ``fr``, written once into its
        :func:`service.formats.answer_block` buffer: the served body points ``body`` (points, normals)
        (Q, 3), the served generated rows of ``gen_pts`` / ``gen_nml`` (G, 3), then the coverage
        points ``extra`` (E, 3) or None; the order and the arithmetic (one float32 rotation per row,
        then the root) of ``merge_served(..., extra_last=True)`` followed by the restore, without the
        merged copy in between (tested bit for bit)."""
        bp, bn = body
        Q = len(bp)
        rows, n = Engine._answer_tail(s, gen_pts, gen_nml, extra, Q)
        block = answer_block(n)
        Engine._write_world(fr, block, [(bp, bn, s.body_labels, 0, Q)] + rows)
        return WorldBlock(*block, complete=True)

    @property
    def _generates(self) -> bool:
        """Whether a frame runs the generator (a generator graph, a variant that uses it)."""
        return "generator" in self.sessions and self.variant != "deform-only"

    def _coverage_mode(self, coverage: bool) -> str:
        """The coverage mode a call runs: the engine's, unless the call asks for none (``coverage``
        False) or the model has nothing to cover with (not ``hybrid``)."""
        return self.coverage if coverage and self.variant == "hybrid" else "off"

    def decoder_rows(self, s: ServedSet) -> np.ndarray:
        """The body points of ``s`` the shape decoder runs on (not the fixed ones in "surface" mode)."""
        if self.fixed_points != "surface":
            return s.body_idx
        return s.body_idx[~self._fixed[s.body_idx]]

    @property
    def encoder_rows(self) -> np.ndarray | None:
        """The vertices a gathering pose encoder is asked for (None: every vertex)."""
        return self._vt_rows if "vertex_idx" in self.sessions["pose_encoder"].input_names else None

    def _encode(self, feeds: dict) -> np.ndarray:
        """The pose code (B, V, C) of every vertex the decoder reads.  A pose encoder rewritten to
        code only the vertices asked for (``vertex_idx``, :func:`drape.graph_rewrite.gather_vertices`)
        gets the rows under the points the decoder moves (:attr:`_vt_rows`; every vertex in
        ``decoder`` mode); the other rows of the result are zero and never read."""
        pose = self.sessions["pose_encoder"]
        if "vertex_idx" not in pose.input_names:
            return pose.run(feeds)["pose_code"]
        if self._vt_rows is None:
            return pose.run({**feeds, "vertex_idx": self._all_rows})["pose_code"]
        code = pose.run({**feeds, "vertex_idx": self._vt_rows})["pose_code"]  # (B, N, C)
        out = np.zeros((code.shape[0], self.V, code.shape[2]), np.float32)
        out[:, self._vt_rows] = code
        return out

    def _decode(self, feeds: dict, idx: np.ndarray, timings: dict, after=None, split: bool = True,
                per_frame: bool = False, surface: Future | None = None) -> dict:
        """The body points ``idx`` (Q,) -> {points, normals} (B, Q, 3): the shape decoder on the
        points it moves, the posed surface (points and face normals) on the fixed ones
        (``fixed_points="surface"``, the class docstring; timed as the ``surface`` stage).
        ``after``, ``split``: :meth:`_decode_graph`'s.  ``per_frame``: a point set that changes
        every frame (the coverage points): decoded per point, not split, its row count rounded to
        the coarse :data:`PER_FRAME_ROW_STEPS` (fewer compiled shapes on OpenVINO).  ``surface``: a
        future of the fixed points' (points, normals), made in the generator's thread
        (:meth:`_surface_beside`), instead of making them here."""
        if per_frame:
            split = False
        steps = PER_FRAME_ROW_STEPS if per_frame else ROW_STEPS
        def decode(ids):  # the served points at the vertices where the engine does that
            if split and self.vertex_rule is not None:
                return self._decode_vertices(feeds, ids, timings, after, split)
            return self._decode_graph(feeds, ids, timings, after, split, steps)

        if self.fixed_points != "surface":
            return decode(idx)
        sp = self._fixed_split(idx, cache=not per_frame)
        if sp is None:
            return decode(idx)
        posed = feeds["posed_verts"]

        def fixed():  # made in the generator's thread when a future is given
            return surface.result() if surface is not None else self._surface(posed, sp.at, timings, sp.tables)
        if not len(sp.moved):
            return dict(zip(("points", "normals"), fixed()))
        dec = decode(sp.moved)
        surf = fixed()
        # the rows back in idx's order by one gather (np.take) of [decoded; surface]: a scatter of
        # (Q, 3) rows into an (B, Q, 3) array costs numpy ~5x as much
        return {k: np.take(np.concatenate([dec[k], sv], axis=1), sp.order, axis=1)
                for k, sv in zip(("points", "normals"), surf)}

    def _fixed_split(self, idx: np.ndarray, cache: bool = True) -> "_FixedSplit | None":
        """The body points ``idx`` (Q,) split into those the decoder moves and the fixed ones served
        as the posed surface (None: no fixed point), with the gather that puts them back in ``idx``'s
        order and the fixed points' surface tables.  Cached per point set (a served set is the same
        every frame: ~0.4 ms of index work and table gathers a frame otherwise); ``cache`` False for
        the per-frame coverage points."""
        if cache:
            return self._splits.get(idx, lambda: self._fixed_split(idx, cache=False))
        fixed = self._fixed[idx]
        if not fixed.any():
            return None
        moved, at = np.flatnonzero(~fixed), np.flatnonzero(fixed)
        order = np.empty(len(idx), np.int64)
        order[np.concatenate([moved, at])] = np.arange(len(idx))
        parts = (idx[moved], idx[at], order, *self.tpl.surface_tables(idx[at]))
        for a in parts:
            a.setflags(write=False)
        return _FixedSplit(*parts[:3], parts[3:])

    def vertex_plan(self, idx: np.ndarray) -> VertexPlan:
        """The (cached) :class:`drape.vertex_decode.VertexPlan` of the body points ``idx`` (Q,).

        Looked up by a few of its ids and confirmed by comparing all of them (~0.03 ms for the floor
        dress's 17,214), not by hashing them every frame (blake2b: 0.34 ms)."""
        return self._vplans.get(idx, lambda: VertexPlan(self.tpl.faces, self.tpl.point_face, self.tpl.point_bary,
                                                        idx, self._vertex_face))

    def _decode_vertices(self, feeds: dict, idx: np.ndarray, timings: dict, after=None, split: bool = True) -> dict:
        """As :meth:`_decode_graph` on the body points ``idx``, the decoder run at the vertices under
        them and blended over the smooth faces; the points on rough faces (``vertex_rule``) decoded
        exactly in a second call (:mod:`drape.vertex_decode`).  Blending is timed as ``vertex_blend``."""
        plan = self.vertex_plan(idx)
        if len(plan.verts) > self.vertex_max_share * len(idx):
            return self._decode_graph(feeds, idx, timings, after, split)
        # neither call is cut into chunks for the pool thread: it is busy with the generator, the
        # longer path, until they are done, and each chunk size would be one more compiled shape
        at_v = self._decode_graph(feeds, self.P + plan.verts, timings, after, split=False)
        t0 = time.perf_counter()
        rough = plan.rough(at_v["points"], at_v["normals"], feeds["posed_verts"], self.vertex_rule)  # (B, Q)
        pts, nml = plan.interpolate(at_v["points"], at_v["normals"], feeds["cano_verts"], feeds["vtransf"])
        dt = time.perf_counter() - t0
        union = np.flatnonzero(rough.any(0))  # one call for the batch; each sample takes its own rows
        if len(union):
            ex = self._decode_graph(feeds, idx[union], timings, after, split=False, steps=PER_FRAME_ROW_STEPS)
            for b in range(len(pts)):
                own = rough[b, union]
                pts[b, union[own]], nml[b, union[own]] = ex["points"][b, own], ex["normals"][b, own]
        timings["vertex_blend"] = timings.get("vertex_blend", 0.0) + dt * 1e3
        self.vertex_stats.append((len(plan.verts), len(union), len(idx)))
        self.observe("vertex_blend", dt)
        return {"points": pts, "normals": nml}

    def _surface(self, posed: np.ndarray, ids: np.ndarray, timings: dict,
                 tables: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The posed surface (points, face normals) (B, M, 3) at the fixed body points ``ids`` (M,),
        timed as the ``surface`` stage (``tables``: their ``BodyTemplate.surface_tables``, kept)."""
        t0 = time.perf_counter()
        p, n = self.tpl.surface_at(posed, *tables) if tables is not None else self.tpl.surface_on(posed, ids)
        dt = time.perf_counter() - t0
        timings["surface"] = timings.get("surface", 0.0) + dt * 1e3
        self.observe("surface", dt)
        return p, n

    def _surface_rows(self, posed: np.ndarray, idx: np.ndarray, out: tuple, timings: dict) -> None:
        """Write the posed surface (points, face normals) into the rows of ``out`` = (points,
        normals), (Q, 3), whose body points ``idx`` (Q,) are fixed (``fixed_points`` "surface"; a
        no-op for "decoder"): the path of a decoder of all points (older bundles)."""
        if self.fixed_points != "surface":
            return
        at = np.flatnonzero(self._fixed[idx])
        if not len(at):
            return
        p, n = self._surface(posed, idx[at], timings)
        out[0][at], out[1][at] = p[0], n[0]

    def _decode_graph(self, feeds: dict, idx: np.ndarray, timings: dict, after=None, split: bool = True,
                      steps: int = ROW_STEPS) -> dict:
        """The gathered shape decoder on the body points ``idx`` (Q,) -> {points, normals} (B, Q, 3).

        On a concurrent engine (``split``, at least ``2 * min_split`` points) the points are cut into
        ``decode_chunks`` chunks that the calling thread and one pool thread take in turn; the pool
        thread starts taking once ``after`` (the generator's job, a future) is done, so the two
        cores never run three graphs: until then the calling thread decodes alone, then both share
        what is left (without a generator, at once).  Each row is the same arithmetic either way
        (the MLP is per point).  The pool thread's own decode (the stable coverage points) passes
        ``split=False``: it must not wait for a pool thread itself."""
        run = self.sessions["shape_decoder"].run
        if getattr(self.backend, "static_shapes", False):
            run = self._padded(run, steps)
        if self._pool is None or not self.split_decoder or not split or len(idx) < 2 * self.min_split:
            return self._timed(timings, "shape_decoder", run, {**feeds, "point_idx": idx})
        n = max(2, min(self.decode_chunks, len(idx) // self.min_split))
        bounds = np.linspace(0, len(idx), n + 1).astype(np.int64)
        parts: list = [None] * n
        errors: list = []
        state = {"next": 0, "done": 0}
        cond = threading.Condition()

        def take() -> None:  # decode chunks until none is left
            while True:
                with cond:
                    k = state["next"]
                    state["next"] += 1
                if k >= n:
                    return
                try:
                    parts[k] = run({**feeds, "point_idx": idx[bounds[k]:bounds[k + 1]]})
                except BaseException as e:  # re-raised by the calling thread
                    errors.append(e)
                with cond:
                    state["done"] += 1
                    cond.notify_all()

        def helper() -> None:
            if after is not None:
                wait([after])  # its own errors are the caller's to raise (job.result())
            take()

        def chunks() -> dict:  # timed as one stage: its wall time in the calling thread
            self._pool.submit(helper)
            take()
            with cond:  # only the chunks still in flight in the pool thread
                cond.wait_for(lambda: state["done"] >= n)
            if errors:
                raise errors[0]
            return {k: np.concatenate([p[k] for p in parts], axis=1) for k in ("points", "normals")}

        return self._timed(timings, "shape_decoder", chunks)

    @staticmethod
    def _padded(run, steps: int = ROW_STEPS):
        """``run`` of the gathered decoder with ``point_idx`` padded to :func:`row_bucket` rows
        (``steps`` sizes per power of two; the last index repeated) and the outputs cut back: the
        same rows (each row is its own arithmetic)."""
        def padded(feeds: dict) -> dict:
            idx = feeds["point_idx"]
            n = len(idx)
            m = max(row_bucket(n, steps), MIN_ROWS)
            if m == n or n == 0:
                return run(feeds)
            out = run({**feeds, "point_idx": np.concatenate([idx, np.repeat(idx[-1:], m - n)])})
            return {k: v[:, :n] for k, v in out.items()}
        return padded

    def _coverage(self, feeds: dict, i: int, g: Garment, s: ServedSet, gen_pts: np.ndarray, gen_nml: np.ndarray,
                  timings: dict):
        """The per-frame coverage rule (:mod:`drape.coverage`) for frame ``i`` of the batch.

        Region-2 candidates (every ``stride``-th one when a stable subset is served, so their
        density matches the subset's) are tested on the naked posed body; only the uncovered ones
        are decoded.  Returns (extra (points, normals) or None, (G',) bool generated rows kept).
        """
        t0 = time.perf_counter()
        posed = feeds["posed_verts"][i]
        rows = gen_pts if s.gen_rows is None else np.take(gen_pts, s.gen_rows, axis=0)
        nrm = gen_nml if s.gen_rows is None else np.take(gen_nml, s.gen_rows, axis=0)
        vn = vertex_normals(posed, self.tpl.faces)
        keep = ~inside_body(rows, posed, vn)
        cand = self._candidates(g, s)
        cand_pts = self.tpl.points_on(posed, ids=cand)
        ids = cand[uncovered(cand_pts, np.compress(keep, rows, axis=0), np.compress(keep, nrm, axis=0))]
        extra = None
        if len(ids):
            if self.gathers:
                dec = self._decode({k: v[i:i + 1] for k, v in feeds.items()}, ids, timings, per_frame=True)
                extra = (self._limit(posed, ids, dec["points"][0]), dec["normals"][0])
            else:
                dec = self.sessions["shape_decoder"].run({k: v[i:i + 1] for k, v in feeds.items()})
                extra = (self._limit(posed, ids, dec["points"][0][ids]), dec["normals"][0][ids])
        dt = time.perf_counter() - t0
        timings["coverage"] = timings.get("coverage", 0.0) + dt * 1e3
        self.observe("coverage", dt)
        return extra, keep

    def _limit(self, posed: np.ndarray, ids: np.ndarray, points: np.ndarray) -> np.ndarray:
        """The coverage-kept body points ``ids`` (decoded ``points`` (E, 3)) within ``kept_reach`` of
        the naked posed body (V, 3) (:func:`drape.coverage.limit_reach`)."""
        if self.kept_reach <= 0:
            return points
        return limit_reach(points, self.tpl.points_on(posed, ids=ids), self.kept_reach)

    def _uncovered_ids(self, posed: np.ndarray, g: Garment, s: ServedSet, gen_pts: np.ndarray,
                       gen_nml: np.ndarray) -> np.ndarray:
        """The ``stable`` coverage mode's test for one frame: (E,) int64 region-2 body points (of at most
        :data:`COVERAGE_CANDIDATES` candidates) that the served generated points (every
        :data:`COVERAGE_GEN_STRIDE`-th of ``gen_pts`` (G, 3) + normals) do not cover
        (:func:`drape.coverage.uncovered`, on the naked posed body (V, 3))."""
        if s.gen_rows is None:  # every served generated point (a view: no copy)
            pts, nml = gen_pts[::COVERAGE_GEN_STRIDE], gen_nml[::COVERAGE_GEN_STRIDE]
        else:
            rows = s.gen_rows[::COVERAGE_GEN_STRIDE]
            pts, nml = np.take(gen_pts, rows, axis=0), np.take(gen_nml, rows, axis=0)
        cand = self._candidates(g, s, COVERAGE_CANDIDATES)
        # one thread (drape.coverage.nearest_within): the other core is decoding by now
        return cand[uncovered(self.tpl.points_on(posed, ids=cand), pts, nml)]

    def _candidates(self, g: Garment, s: ServedSet, limit: int | None = None) -> np.ndarray:
        """(M,) int64 region-2 body points tested by the coverage rule for a served set (cached):
        every k-th, k so that their density matches the served set's, and (``limit``) at most that many."""
        key = ("candidates", g.key, len(s), limit)
        c = self._served.get(key)
        if c is None:
            region2 = np.flatnonzero(np.asarray(g.cut_map) == 2).astype(np.int64)
            total = merged_count(g.cut_map, g.num_generated, self.variant)
            stride = max(1, int(round(total / max(len(s), 1))))
            if limit:
                stride = max(stride, -(-len(region2) // int(limit)))
            c = region2[::stride]
            c.setflags(write=False)
            self._served[key] = c
        return c

    def _rest_points(self, g: Garment, cano: np.ndarray | None) -> np.ndarray:
        """Merged rest-pose points (normalised frame) of a garment on a body (stable selection)."""
        c = self._canon_default if cano is None else cano
        fr = body_frame(c, self.tpl, self.undo_yaw)
        posed = fr.to_local(c)[None]
        vt = fr.frames_to_local(np.asarray(self._eye))[None]
        every = served_set(g.cut_map, g.num_generated, self.variant)
        return self._forward(posed, c[None], vt, [g], [every], {}, coverage=False)[0].points

    def body_key(self, cano: np.ndarray | None) -> str:
        if cano is None:
            return "default"
        return hashlib.sha1(np.ascontiguousarray(cano, np.float32).tobytes()).hexdigest()[:16]

    def run(self, frames: list[PreparedFrame], coverage: bool = True) -> list[FrameOutput]:
        """Clothe validated frames (:meth:`validate_frame`) in one batched inference.

        ``coverage``: False serves them without the engine's coverage rule (the OIP route's batches,
        whose outputs must be one rectangular tensor)."""
        if not frames:
            return []
        with self._runs_lock:
            self._running += 1
        try:
            return self._run(frames, coverage)
        finally:
            with self._runs_lock:  # the last frame through a retired engine ends its pool's threads
                self._running -= 1
                pool = self._take_pool() if self._retired and not self._running else None
            if pool is not None:
                pool.shutdown(wait=False)

    def retire(self) -> None:
        """Another engine serves from now on (``DRAPE_CONCURRENT=auto`` chose one, service.state):
        this one's pool threads end once the frames running on it are through.  A frame that still
        comes (a request that took this engine before the swap) runs its graphs one after the other
        on its own thread, with the same answers (tests/test_service_concurrent.py)."""
        with self._runs_lock:
            self._retired = True
            pool = self._take_pool() if not self._running else None
        if pool is not None:
            pool.shutdown(wait=False)

    def _take_pool(self) -> ThreadPoolExecutor | None:
        """Detach the pool (under ``_runs_lock``, with no frame running: a frame reads ``_pool``
        throughout, so it sees the pool or None, never one that was shut down under it)."""
        pool, self._pool = self._pool, None
        return pool

    def _run(self, frames: list[PreparedFrame], coverage: bool) -> list[FrameOutput]:
        """:meth:`run`, counted in ``_running``."""
        t_all = time.perf_counter()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        fr = [body_frame(f.vertices, self.tpl, self.undo_yaw) for f in frames]
        if len(frames) == 1:  # a view, not a stacked copy (the graphs only read their inputs)
            posed = fr[0].to_local(frames[0].vertices)[None]
            cano = (self._canon_default if frames[0].canonical is None else frames[0].canonical)[None]
        else:
            posed = np.stack([r.to_local(f.vertices) for r, f in zip(fr, frames)])
            cano = np.stack([self._canon_default if f.canonical is None else f.canonical for f in frames])
        vel = None
        if self.motion:  # the body's vertex velocity (m/s, normalised frame); zeros for a still pose
            vel = np.stack([np.zeros_like(p) if f.previous is None else body_velocity(p, f.previous, r, f.dt)
                            for p, r, f in zip(posed, fr, frames)])
        timings["normalise"] = (time.perf_counter() - t0) * 1e3

        def vtransf() -> np.ndarray:  # called by _forward once the generator / pose encoder run
            t0 = time.perf_counter()
            vts = []
            for i, (r, f) in enumerate(zip(fr, frames)):
                if f.vtransf is not None:
                    vts.append(r.frames_to_local(f.vtransf))
                else:
                    # the default body (no canonical sent): its rest moments are precomputed (RestMoments)
                    rest = None if f.canonical is None and self._vt_fit is not None else cano[i]
                    vts.append(estimate_vtransf(posed[i], rest, self.tpl, rows=self._vt_fit))
            vt = np.ascontiguousarray(np.stack(vts), np.float32)
            dt = time.perf_counter() - t0
            timings["vtransf"] = dt * 1e3
            self.observe("vtransf", dt)
            return vt

        t0 = time.perf_counter()
        served = [self.served(f) for f in frames]  # stable subsets: cached after the first frame
        t_sel = time.perf_counter() - t0
        fps_any = any(f.num_points is not None and f.selection == "fps" for f in frames)  # selects normalised points
        merged = self._forward(posed, cano, vtransf, [f.garment for f in frames], served, timings, coverage=coverage,
                               vel=vel, world=None if fps_any else fr)
        stable_tail = self._coverage_mode(coverage) == "stable"  # the served set, then its coverage points
        outs = []
        t_rest = 0.0
        for r, f, m, s in zip(fr, frames, merged, served):
            t0 = time.perf_counter()
            n_merged = self.merged_count(f.garment)
            tail = len(m) - len(s) if stable_tail else 0
            if f.num_points is not None and f.selection == "fps":
                m = m.take(select_fps(m.points, f.num_points))  # from every point, the coverage ones too
                tail = 0
            t1 = time.perf_counter()
            if isinstance(m, WorldBlock) and m.complete:  # the answer itself (_world_answer)
                pts, nml, lab = m.points, m.normals, m.labels
            elif isinstance(m, WorldBlock):  # restored already but for the coverage points
                k = len(m.points)
                pts, nml, lab = answer_block(len(m))
                pts[:k], nml[:k], lab[:k] = m.points, m.normals, m.labels
                if m.extra is not None:
                    r.to_world(m.extra[0], out=pts[k:])
                    r.dirs_to_world(m.extra[1], out=nml[k:])
                    lab[k:] = LABEL_DEFORMED
            else:
                pts, nml, lab = answer_block(len(m.points))  # the octet answer's own buffer (octet_body)
                r.to_world(m.points, out=pts)
                r.dirs_to_world(m.normals, out=nml)
                lab[...] = m.labels
            t2 = time.perf_counter()
            t_sel += t1 - t0
            t_rest += t2 - t1
            outs.append(FrameOutput(pts, nml, lab, n_merged, r, {}, f.garment.label, f.selection, tail))
        timings["select"] = t_sel * 1e3
        timings["restore"] = t_rest * 1e3
        self.observe("select", t_sel)
        timings["total"] = (time.perf_counter() - t_all) * 1e3
        for o in outs:
            o.timings_ms = {k: round(v, 3) for k, v in timings.items()}
        return outs

    def warm_up(self) -> float:
        """One inference per garment on the default body (fills the stable cache); seconds.

        On a backend that compiles each input shape (OpenVINO), also each of the bundle's posed
        example bodies per garment: their rough faces and coverage points bring the per-frame row
        sizes a stream will ask for, so its first frames do not stop for ~120 ms compiles (the
        default bundle: 3.9 s instead of 1.5, and none of the 3 compiles the four garments' walks
        met after the plain warm-up; docs/PERFORMANCE.md, round 16)."""
        t0 = time.perf_counter()
        bodies = [self._canon_default]
        if getattr(self.backend, "static_shapes", False):
            bodies += [np.asarray(v, np.float32) for v in examples_of(self.data).values()]
        for i in range(max(1, len(self.names))):
            g = self.garment(i) if self.names else None
            if g is None:
                break
            for body in bodies:
                f = self.validate_frame(PreparedFrame(body.copy(), g, num_points=-1, selection="stable"))
                self.run([f])
        if getattr(self.backend, "static_shapes", False) and self.gathers and self.names:
            self._warm_per_frame_rows()
        self.ready.set()
        return time.perf_counter() - t0

    def _warm_per_frame_rows(self, upto: int = WARM_PER_FRAME_ROWS) -> None:
        """Compile the decoder at every per-frame row bucket (:data:`PER_FRAME_ROW_STEPS`) from
        :data:`MIN_ROWS` to ``upto``: the coverage points and the rough faces' points of a frame are
        tens to hundreds of rows, whichever the pose brings (the posed examples bring some of them;
        a walk of the default bundle asked for 4 more), so a stream does not stop for a compile in
        its first frames.  The values do not matter: the rest body, identity frames."""
        posed = body_frame(self._canon_default, self.tpl, self.undo_yaw).to_local(self._canon_default)[None]
        feeds = self._graph_feeds(np.ascontiguousarray(posed, np.float32), self._canon_default[None], [self.garment(0)])
        feeds["vtransf"] = np.ascontiguousarray(np.broadcast_to(np.eye(3, dtype=np.float32), (1, self.V, 3, 3)))
        feeds["pose_code"] = self._encode(feeds)
        ids = np.flatnonzero(~self._fixed).astype(np.int64)
        for m in sorted({row_bucket(n, PER_FRAME_ROW_STEPS) for n in range(MIN_ROWS, min(upto, len(ids)) + 1)}):
            self._decode_graph(feeds, ids[:m], {}, split=False, steps=PER_FRAME_ROW_STEPS)

    def describe(self) -> dict:
        return {"graphs": {n: {"file": str(p.relative_to(self.data.path)) if p.is_relative_to(self.data.path) else str(p),
                               "inputs": s.input_names, "outputs": s.output_names, "providers": s.providers,
                               "load_ms": round(s.load_seconds * 1e3, 1)}
                           for (n, s), p in zip(self.sessions.items(), self.graph_files.values())},
                "variant": self.variant, "precision": self.precision, "graph_set": self.graph_set,
                "undo_yaw": self.undo_yaw, "concurrent": self.concurrent, "coverage": self.coverage,
                "fixed_points": self.fixed_points, "patches": self.K, "motion": self.motion,
                "motion_lag_s": round(self.motion_lag, 6) if self.motion else None,
                "vtransf_thread": (self.vtransf_thread if self.vtransf_thread != "auto" or not self.concurrent
                                   else f"auto: {'pool' if self._vtransf_beside() else 'caller'}"),
                "surface_thread": (self.surface_thread if self.surface_thread != "auto" or not self.concurrent
                                   else f"auto: {'pool' if self._surface_beside() else 'caller'}"),
                "vertex_decode": None if self.vertex_rule is None else {"spread_m": self.vertex_rule.spread,
                                                                        "normal_cos": self.vertex_rule.normal_cos}}
