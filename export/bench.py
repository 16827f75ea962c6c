"""``drape bench``: per-frame speed of the model and the service, measured against PyTorch in one run.

    drape bench [--bundle models/bundles/default] [--json docs/results/bench.json] [--smoke]

Everything in one process run on the same machine state, so ratios are comparable even where the
CPUs are shared (absolute times are not):

* **machine**: CPU model, cores given to this process, bf16 support, load average before and after;
  a **GEMM peak** measured now (numpy fp32 and PyTorch bf16 autocast at the decoder's shape).
* **model level** for the bundle (``default``) and for the ``paper`` preset (random weights): per
  graph (pose encoder, shape decoder on the served points, generator) and the whole frame
  (``Engine.run``, vtransf estimate, merge and selection included) for PyTorch eager fp32,
  PyTorch bf16 autocast, ONNX Runtime fp32 / int8 and OpenVINO fp32 / bf16; median and
  inter-quartile range; FLOPs per graph and achieved GFLOPS (roofline line).  PyTorch runs a model
  of the bundle's preset with random weights (the bundle's checkpoint is not committed): same
  shapes, same points, same FLOPs.
* **accuracy** of every fast path against ONNX Runtime fp32 on held-out frames (the bundle's
  example bodies and a walk of its rig): mean / max displacement of same-index points and the
  chamfer distance between the clouds, relative to the model's own test CD.
* **service level**: a real server on loopback, JSON / binary / WebSocket / TCP, p50 / p95 and frames
  per second at concurrency 1, 2, 4; the share of the frame spent outside the model.  ``binary`` is
  the project's client (``DrapeClient.clothe``, its frames over ``http.client``); ``binary_httpx``
  the same frames through httpx, ``binary_raw_client`` through a bare socket.
* **temporal coherence** on a walk measured in the body's own frame (root and yaw removed), stable
  vs fps selection.

``--smoke`` (``make test`` runs it on the smoke bundle): one repeat of everything, no paper preset,
concurrency 1 only; no timing is asserted anywhere.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from drape.metrics import chamfer

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = ROOT / "models" / "bundles" / "default"

#: model-level paths: name -> (backend kind, precision) for the service Engine; torch ones are separate
ENGINE_PATHS = {"ort_fp32": ("cpu", "fp32"), "ort_int8": ("cpu", "int8"),
                "openvino_fp32": ("openvino", "fp32"), "openvino_bf16": ("openvino", "bf16")}
#: the same paths decoding at the mesh's vertices (the service's default, drape.vertex_decode), where
#: the bundle's decoder has the vertex rows; PyTorch gets the same rows as ``torch_vertex``
VERTEX_PATHS = {f"{name}_vertex": kp for name, kp in ENGINE_PATHS.items() if kp[1] != "int8"}
STAGES = ("pose_encoder", "shape_decoder", "generator")
#: the engine's merge and selection stages (the concurrent stable engine merges while it restores:
#: beside the coverage test, restore_overlap, or at the end into the answer's buffer, restore_direct;
#: a frame has one or the other, so both are read as their per-frame sum, restore_answer)
MERGE_SELECT = ("merge", "select", "restore_answer")
RESTORE_STAGES = ("restore_overlap", "restore_direct")


def with_restore_answer(stages: dict) -> dict:
    """One frame's stage timings {stage: ms} with ``restore_answer``, the restore of its answer
    wherever the engine placed it (the sum of :data:`RESTORE_STAGES`, 0 when it has neither): the
    median of each placement over the frames that had it would count the restore twice."""
    return {**stages, "restore_answer": sum(stages.get(k, 0.0) for k in RESTORE_STAGES)}


def _clients(worker, conc: int, lat: list[float]) -> dict:
    """Run ``worker(ready)`` in ``conc`` threads at once: p50, p95, FPS, count.

    Each worker connects and warms its connection, calls ``ready()`` (a barrier), then appends the
    latencies (ms) of its timed frames to ``lat``.  FPS counts those frames over the time from the
    barrier to the last worker's end: steady state, without connecting or the warm-up frame."""
    gate = threading.Barrier(conc + 1, timeout=600)

    def run():
        try:
            worker(gate.wait)
        except BaseException:
            gate.abort()  # a worker that fails before the barrier must not leave the others waiting
            raise

    ts = [threading.Thread(target=run) for _ in range(conc)]
    for t in ts:
        t.start()
    try:
        gate.wait()
    except threading.BrokenBarrierError:
        for t in ts:
            t.join()
        raise RuntimeError("a benchmark client failed before its timed frames (see its traceback above)") from None
    t0 = time.perf_counter()
    for t in ts:
        t.join()
    wall = time.perf_counter() - t0
    s = _stats(lat)
    return {"p50_ms": s["median"], "p95_ms": s["p95"], "fps": round(len(lat) / wall, 2), "n": len(lat)}


class RawBinaryClient:
    """A keep-alive HTTP/1.1 client on a bare socket for the binary route, no HTTP library: what a
    native game client costs, next to the project's Python client (``binary``) and httpx.

    ``post(body)`` sends one frame (raw float32 vertices) and returns (headers lower-cased, the
    answer's bytes as a memoryview of the client's buffer, valid until the next call)."""

    def __init__(self, url: str, query: str = ""):
        import socket
        from urllib.parse import urlsplit

        u = urlsplit(url)
        self.sock = socket.create_connection((u.hostname, u.port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.head = (f"POST /v1/clothe{'?' + query if query else ''} HTTP/1.1\r\nHost: {u.netloc}\r\n"
                     f"Content-Type: application/octet-stream\r\nAccept: application/octet-stream\r\n")
        self.buf = bytearray(16 << 20)

    def post(self, body: bytes) -> tuple[dict, memoryview]:
        self.sock.sendall(self.head.encode() + f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        buf, mv, n = self.buf, memoryview(self.buf), 0
        while (i := buf.find(b"\r\n\r\n", 0, n)) < 0:
            got = self.sock.recv_into(mv[n:])
            if not got:
                raise ConnectionError("the server closed the connection")
            n += got
        lines = bytes(buf[:i]).decode("latin-1").split("\r\n")
        if not lines[0].startswith("HTTP/1.1 200"):
            raise RuntimeError(f"the server answered {lines[0]!r}")
        headers = dict(line.lower().split(": ", 1) for line in lines[1:])
        end = i + 4 + int(headers["content-length"])
        if end > len(buf):
            raise RuntimeError(f"answer of {end} bytes exceeds the client's buffer")
        while n < end:
            n += self.sock.recv_into(mv[n:])
        return headers, mv[i + 4:end]

    def close(self) -> None:
        self.sock.close()


def _stats(xs: list[float]) -> dict:
    xs = sorted(xs)
    q = lambda p: xs[min(len(xs) - 1, int(round(p * (len(xs) - 1))))]  # noqa: E731
    return {"median": round(statistics.median(xs), 2), "iqr": round(q(0.75) - q(0.25), 2),
            "p95": round(q(0.95), 2), "n": len(xs)}


def machine() -> dict:
    from service.backends import allowed_cpus, cpu_flags, cpu_has_bf16

    name = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    flags = cpu_flags()
    return {"cpu": name, "cpus_given": len(allowed_cpus()), "bf16": cpu_has_bf16(),
            "amx": "amx_bf16" in flags, "avx512": "avx512f" in flags, "load_avg": list(os.getloadavg()),
            "python": platform.python_version()}


# ------------------------------------------------------------------------------------ GEMM peak
def gemm_peak(threads: int, m: int = 20000, k: int = 128, n: int = 128, repeats: int = 5) -> dict:
    """GFLOPS of one (m, k) @ (k, n) GEMM now: numpy fp32, PyTorch fp32 and bf16 (the decoder's shape)."""
    import torch

    torch.set_num_threads(threads)
    a = np.random.default_rng(0).standard_normal((m, k), np.float32)
    b = np.random.default_rng(1).standard_normal((k, n), np.float32)
    flops = 2.0 * m * k * n
    out = {}

    def best(fn):
        fn()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return flops / min(ts) / 1e9

    out["numpy_fp32"] = round(best(lambda: a @ b), 1)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    out["torch_fp32"] = round(best(lambda: ta @ tb), 1)
    a16, b16 = ta.bfloat16(), tb.bfloat16()
    out["torch_bf16"] = round(best(lambda: a16 @ b16), 1)
    out["shape"] = [m, k, n]
    return out


# ------------------------------------------------------------------------------------ FLOPs
def counted_flops(model, frame: dict, rows: np.ndarray, vertices: np.ndarray | None, m_grid: int,
                  plan=None, stages: tuple[str, ...] = STAGES) -> dict[str, float]:
    """FLOPs of each of ``stages`` as PyTorch runs it in :func:`time_torch` (the same calls on the
    same rows), counted by ``torch.utils.flop_counter.FlopCounterMode``: every matrix product
    (Linear layers, batched products), 2 per multiply-add, elementwise work not counted.  The
    generator's part encoder (a PointNet++ over the leg parts) is counted with its patch decoders:
    on the default bundle it is most of the generator (0.29 of 0.45 GFLOPs)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    fns = _torch_stage_fns(model, frame, rows, vertices, m_grid, plan)
    run = set(stages) | ({"pose_encoder"} if "shape_decoder" in stages else set())  # the decoder reads the code
    out = {}
    with torch.inference_mode():
        for s in (s for s in STAGES if s in run):  # in order
            counter = FlopCounterMode(display=False)
            with counter:
                fns[s]()
            if s in stages:
                out[s] = float(counter.get_total_flops())
    return out


def linear_flops_reference(model, fn) -> float:
    """2 x rows x in x out of every ``nn.Linear`` that ``fn()`` calls in ``model`` (forward hooks):
    the reference :func:`counted_flops` is tested against (the models' matrix products are their
    Linear layers, give or take a 3 x 3 rotation per point)."""
    import torch
    from torch import nn

    total = [0.0]

    def hook(m, args, _out):
        total[0] += 2.0 * args[0].numel() * m.out_features  # rows x in = the input's values

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Linear)]
    try:
        with torch.inference_mode():
            fn()
    finally:
        for h in hs:
            h.remove()
    return total[0]


def decoder_flops(model, q: int) -> float:
    """Multiply-adds x 2 of the shape decoder's Linear layers on q points (the closed form of
    :func:`counted_flops`' decoder stage)."""
    from torch import nn

    return 2.0 * q * sum(m.in_features * m.out_features for m in model.decoder.modules() if isinstance(m, nn.Linear))


def encoder_flops(model, last_rows: int | None = None) -> float:
    """The pose encoder's shared MLPs on their grouped points (rows of each SA / FP level; the last
    propagation on ``last_rows`` vertices when given): the closed form of :func:`counted_flops`'
    encoder stage."""
    from torch import nn

    enc = model.pose_encoder
    total = 0.0
    for l, mlp in enumerate(enc.sa):
        rows = int(np.prod(getattr(enc, f"sa{l}_nbr").shape))
        total += rows * sum(m.in_features * m.out_features for m in mlp.modules() if isinstance(m, nn.Linear))
    for i, mlp in enumerate(enc.fp):
        l = enc.levels - 1 - i
        rows = int(getattr(enc, f"fp{l}_idx").shape[0]) if (l or last_rows is None) else int(last_rows)
        total += rows * sum(m.in_features * m.out_features for m in mlp.modules() if isinstance(m, nn.Linear))
    return 2.0 * total


# ------------------------------------------------------------------------------------ torch
def torch_model(preset: str, bundle, seed: int = 0, motion: bool | None = None):
    """A random-weight DrapeModel of ``preset`` on the bundle's template and cut maps (eval mode), with
    the bundle's own architecture where its manifest records one (``training.model``) for that preset;
    ``motion`` (default: the bundle's): it takes the velocity too (``model.motion``)."""
    import torch

    from drape.template import BodyTemplate  # noqa: F401
    from models.config import PRESETS
    from models.networks import DrapeModel
    from models.precompute import load_or_compute

    from models.config import ModelConfig, from_dict

    torch.manual_seed(seed)
    cfg = PRESETS[preset]()
    training = bundle.manifest.get("training") or {}
    if training.get("model") and training.get("preset") == preset:
        # the bundle's own architecture (the exporter records it): a distilled generator is narrower
        # than its preset's (drape distill), and the comparison is with the same model
        cfg.model = from_dict(training["model"], ModelConfig)
    cfg.model.motion = bool(getattr(bundle, "motion", False)) if motion is None else motion
    tpl = bundle.template
    cache = Path(tempfile.gettempdir()) / f"drape-bench-tables-{preset}-{tpl.num_verts}-{tpl.num_points}.npz"
    tables = load_or_compute(tpl, cfg.model, cache)
    model = DrapeModel(cfg.model, tables, tpl.num_verts, bundle.cut_maps,
                       [g.num_generated for g in bundle.garments], bundle.model_variant).eval()
    with torch.no_grad():  # random, but BatchNorm statistics that keep activations in range
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_var.fill_(1.0)
    return model, cfg


def _torch_stage_fns(model, frame: dict, rows: np.ndarray, vertices: np.ndarray | None, m_grid: int,
                     plan=None) -> dict:
    """The engine's work as three PyTorch calls, {stage: fn()}, run in :data:`STAGES` order (the
    decoder reads the code the encoder's call left): the decoder on the body points ``rows`` it
    decodes, the pose encoder's last stage at ``vertices`` (None: all; Engine.decoder_rows /
    encoder_rows), the generator on the regular grid of ``m_grid`` points per patch or, for a bundle
    on a sampling plan, ``plan`` ((FusedGenerator, {grid, query, query_patch}): the plan rows the
    engine decodes).  The caller holds ``torch.inference_mode`` (and autocast) around them."""
    import torch

    from models.networks import unit_grid

    x = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in frame.items()}
    idx = torch.from_numpy(np.array(rows, np.int64))[None]
    vidx = None if vertices is None else torch.from_numpy(np.asarray(vertices, np.int64))
    vel = x.get("velocity") if model.cfg.motion else None
    grid = unit_grid(m_grid)
    code = {}

    def encode():
        if vidx is None:
            code["pc"] = model.pose_encoder(x["cano_verts"], x["posed_verts"], velocity=vel)
        else:  # the engine's scatter of the coded rows
            c = model.pose_encoder(x["cano_verts"], x["posed_verts"], vidx, velocity=vel)
            pc = c.new_zeros(c.shape[0], x["cano_verts"].shape[1], c.shape[2])
            pc[:, vidx] = c
            code["pc"] = pc

    def decode():
        model.decoder.decode(code["pc"], x["cano_verts"], x["posed_verts"], x["vtransf"], x["code_global"],
                             x["code_local"], idx)

    def generate():
        if plan is not None:
            fg, pi = plan
            fg.forward_plan(x["cano_verts"], x["posed_verts"], x["code_global"], pi["grid"], pi["query"],
                            pi["query_patch"], vel)
        elif model.generator is not None:
            model.generator(x["cano_verts"], x["posed_verts"], x["code_global"], grid, vel)

    return {"pose_encoder": encode, "shape_decoder": decode, "generator": generate}


def time_torch(model, frame: dict, rows: np.ndarray, vertices: np.ndarray | None, m_grid: int, repeats: int,
               bf16: bool, threads: int, warmup: bool = True, raw: bool = False, plan=None) -> dict:
    """Per-graph and whole-model milliseconds of PyTorch eager (fp32, or bf16 autocast), doing the
    engine's work (:func:`_torch_stage_fns`: ``rows``, ``vertices``, ``m_grid``, ``plan``).
    ``warmup``: one untimed run first; ``raw``: the samples ({stage: [ms]}) instead of their
    statistics."""
    import torch

    torch.set_num_threads(threads)
    fns = _torch_stage_fns(model, frame, rows, vertices, m_grid, plan)
    enc, dec, gen = (fns[s] for s in STAGES)
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    res = {s: [] for s in (*STAGES, "model")}
    for r in range(0 if warmup else 1, repeats + 1):
        with torch.inference_mode(), ctx():
            t0 = time.perf_counter()
            enc()
            t1 = time.perf_counter()
            dec()
            t2 = time.perf_counter()
            gen()
            t3 = time.perf_counter()
        if r:  # the first run warms up
            for s, dt in zip((*STAGES, "model"), (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
                res[s].append(dt * 1e3)
    return res if raw else {s: _stats(v) for s, v in res.items()}


def _vertex_tables_into(model, tpl) -> None:
    """Give a PyTorch DrapeModel's decoder the vertex rows of the exported graph
    (:func:`drape.graph_rewrite.vertex_points`): rows P + v of its point tables (in place, once)."""
    import torch

    from drape.vertex_decode import vertex_tables

    dec = model.decoder
    if dec.point_tri.shape[0] != tpl.num_points:
        return
    tri, bary = vertex_tables(tpl.verts, tpl.faces)
    dec.point_tri = torch.cat([dec.point_tri, torch.from_numpy(tri).to(dec.point_tri.dtype)])
    dec.point_bary = torch.cat([dec.point_bary, torch.from_numpy(bary).to(dec.point_bary.dtype)])
    dec.point_free = torch.cat([dec.point_free, torch.ones(len(tri), dtype=dec.point_free.dtype)])


# ------------------------------------------------------------------------------------ engine paths
def make_engine(bundle, kind: str, precision: str, threads: int, concurrent: bool = False, vertex=None):
    """``vertex``: a :class:`drape.vertex_decode.VertexRule` (None: every served point decoded)."""
    from service.backends import create_backend
    from service.inference import Engine

    return Engine(bundle, create_backend(kind, threads, precision), precision, concurrent=concurrent,
                  vertex_decode=vertex)


def time_engine(engine, frames: list, garment, repeats: int, warmup: bool = True, raw: bool = False,
                start: int = 0) -> dict:
    """Per-stage and whole-frame milliseconds of Engine.run on one frame (stable selection, default N);
    ``warmup``, ``raw`` as :func:`time_torch`; ``start``: the first timed run's frame index."""
    from service.inference import PreparedFrame

    res: dict[str, list[float]] = {}
    for r in range(0 if warmup else 1, repeats + 1):
        v = frames[(start + r) % len(frames)]
        f = engine.validate_frame(PreparedFrame(v.copy(), garment, num_points=-1, selection="stable"))
        if getattr(engine, "motion", False) and r:  # a motion bundle's velocity from the frame before
            f.previous = frames[(start + r - 1) % len(frames)]
        t0 = time.perf_counter()
        o = engine.run([f])[0]
        wall = (time.perf_counter() - t0) * 1e3
        if r:
            for k, val in with_restore_answer(o.timings_ms).items():
                res.setdefault(k, []).append(val)
            res.setdefault("frame", []).append(wall)
            res.setdefault("model", []).append(sum(o.timings_ms.get(s, 0.0) for s in STAGES))
            res.setdefault("merge_select", []).append(sum(o.timings_ms.get(s, 0.0) for s in MERGE_SELECT))
    return res if raw else {k: _stats(v) for k, v in res.items()}


def clouds(engine, frames: list, garment, num_points=-1) -> list:
    """Engine outputs of frames (stable selection; ``num_points=None``: every merged point, so two
    engines give index-aligned clouds whatever subset each one's stable selection chose)."""
    from service.inference import PreparedFrame

    out = []
    for v in frames:
        f = engine.validate_frame(PreparedFrame(v.copy(), garment, num_points=num_points, selection="stable"))
        out.append(engine.run([f])[0])
    return out


def accuracy(ref: list, fast: list, model_cd_m2: float | None) -> dict:
    disp = [np.linalg.norm(a.points.astype(np.float64) - b.points, axis=1) for a, b in zip(ref, fast)]
    cds = [chamfer(a.points, b.points) for a, b in zip(ref, fast)]
    out = {"frames": len(ref), "mean_displacement_mm": round(1e3 * float(np.mean([d.mean() for d in disp])), 4),
           "max_displacement_mm": round(1e3 * float(max(d.max() for d in disp)), 3),
           "cd_to_fp32_1e4m2": round(1e4 * float(np.mean(cds)), 5)}
    if model_cd_m2:
        # |CD(fast, GT) - CD(fp32, GT)| is bounded by about CD(fast, fp32) for clouds this close;
        # the change relative to the model's own test CD
        out["cd_change_rel"] = round(float(np.mean(cds)) / model_cd_m2, 5)
    return out


# ------------------------------------------------------------------------------------ frames
def walk_frames(bundle, n: int) -> list[np.ndarray]:
    """A walk of the bundle's rig (world frame), or example interpolations when it has none."""
    from service.inference import examples_of

    ex = list(examples_of(bundle).values())
    try:
        from service.posing import Rig

        rig = Rig(bundle.template)
    except Exception:  # noqa: BLE001 - no rig in this template
        rig = None
    seq = []
    for k in range(n):
        if rig is not None:
            ph = 2 * np.pi * k / 30.0
            rot = {"upperleg01.L": [-0.45 * np.sin(ph), 0, 0], "upperleg01.R": [0.45 * np.sin(ph), 0, 0],
                   "lowerleg01.L": [0.5 * max(0.0, np.sin(ph + 1.2)), 0, 0],
                   "lowerleg01.R": [0.5 * max(0.0, -np.sin(ph + 1.2)), 0, 0]}
            seq.append(rig.pose({"rotations": rot, "translation": [0.0, -0.04 * k, 0.0]})[0].astype(np.float32))
        else:
            s = 0.5 - 0.5 * np.cos(np.pi * k / max(1, n - 1))
            seq.append(((1 - s) * ex[0] + s * ex[1 % len(ex)] + np.float32([0.01 * k, 0, 0])).astype(np.float32))
    return seq


def engine_frame_inputs(engine, v: np.ndarray, garment) -> dict:
    """The normalised graph inputs of one frame, as the engine builds them (for PyTorch)."""
    from drape.frames import estimate_vtransf
    from drape.normalise import body_frame

    fr = body_frame(v, engine.tpl, engine.undo_yaw)
    posed = fr.to_local(v).astype(np.float32)
    cano = engine._canon_default
    vt = estimate_vtransf(posed, cano, engine.tpl).astype(np.float32)
    out = {"cano_verts": cano[None], "posed_verts": posed[None], "vtransf": vt[None],
           "code_global": garment.code_global[None].astype(np.float32),
           "code_local": garment.code_local[None].astype(np.float32)}
    if getattr(engine, "motion", False):
        out["velocity"] = np.zeros_like(posed)[None]
    return out


# ------------------------------------------------------------------------------------ model level
def model_level(bundle, label: str, threads: int, repeats: int, frames: list, acc_frames: list | None,
                preset: str, log) -> dict:
    from service.backends import available

    have = available()
    engines = {}
    for name, (kind, prec) in ENGINE_PATHS.items():
        if kind == "openvino" and not have["openvino"]:
            continue
        if prec not in ("fp32", "bf16") and prec not in bundle.variants:
            continue
        engines[name] = make_engine(bundle, kind, prec, threads)
    from drape.vertex_decode import DEFAULT_RULE, VertexRule

    rule = DEFAULT_RULE or VertexRule()
    for name, (kind, prec) in VERTEX_PATHS.items():
        if name.removesuffix("_vertex") in engines:
            e = make_engine(bundle, kind, prec, threads, vertex=rule)
            if e.vertex_rule is None:  # no vertex rows in this bundle's decoder
                break
            engines[name] = e
    g = engines["ort_fp32"].garment(0)
    served = engines["ort_fp32"].served(
        engines["ort_fp32"].validate_frame(__import__("service.inference", fromlist=["PreparedFrame"]).PreparedFrame(
            frames[0].copy(), g, num_points=-1)))
    out: dict = {"garment": g.label, "decoded_points": int(len(served.body_idx)),
                 "generated_points": int(g.num_generated), "served_points": len(served), "preset": preset}
    # torch (random weights of the preset: same shapes and FLOPs)
    tm, _cfg = torch_model(preset, bundle)
    x = engine_frame_inputs(engines["ort_fp32"], frames[0], g)
    # the work the engine does, given to PyTorch too: the decoder on the points it moves (the head,
    # hands and feet are the posed surface), the encoder's last stage at the vertices under them
    rows, vrows = engines["ort_fp32"].decoder_rows(served), engines["ort_fp32"].encoder_rows
    out["decoded_points"] = int(len(rows))
    out["encoded_vertices"] = int(bundle.template.num_verts if vrows is None else len(vrows))
    m_grid = g.num_generated // max(1, engines["ort_fp32"].K)
    plan = None
    if getattr(bundle, "generator_plan", False) and tm.generator is not None:
        import torch

        from export.graphs import FusedGenerator

        pin, _keep = engines["ort_fp32"].generator_inputs(g)
        plan = (FusedGenerator(tm.generator).eval(), {k: torch.from_numpy(np.array(v)) for k, v in pin.items()})
    # the roofline's FLOPs: what PyTorch's calls below multiply (the generator's part encoder too)
    fl = counted_flops(tm, x, rows, vrows, m_grid, plan)
    fl["model"] = sum(fl.values())
    fl_v = fl
    out["gflops"] = {k: round(v / 1e9, 3) for k, v in fl.items()}
    for name, e in engines.items():
        log(f"{label}: {name}: compiling")
        clouds(e, frames[:1], g)  # compile / warm every shape first
    vrows_torch = None
    if "ort_fp32_vertex" in engines and not engines["ort_fp32_vertex"].vertex_stats:
        # the engine decoded every point (more vertices under them than vertex_max_share of the points)
        for name in VERTEX_PATHS:
            engines.pop(name, None)
        out["vertex_decode"] = {"skipped": "fewer decoded points than vertices under them: every point decoded"}
    if "ort_fp32_vertex" in engines:
        # the rows the vertex path decoded on the first frame (its vertices, then its rough faces'
        # points), for PyTorch to decode as many: same FLOPs (tm's tables get the vertex rows)
        e = engines["ort_fp32_vertex"]
        n_verts, n_exact, _n = e.vertex_stats[-1]
        plan_v = e.vertex_plan(rows)
        vrows_torch = np.concatenate([bundle.template.num_points + plan_v.verts, rows[:n_exact]])
        _vertex_tables_into(tm, bundle.template)
        out["vertex_decode"] = {"rule": {"spread_m": e.vertex_rule.spread, "normal_cos": e.vertex_rule.normal_cos},
                                "decoded_vertices": int(n_verts), "exact_points": int(n_exact),
                                "points": int(len(rows)), "decoder_rows": int(n_verts + n_exact)}
        fl_v = dict(fl, **counted_flops(tm, x, vrows_torch, vrows, m_grid, plan, stages=("shape_decoder",)))
        fl_v["model"] = sum(v for k, v in fl_v.items() if k != "model")
        out["gflops_vertex"] = {k: round(v / 1e9, 3) for k, v in fl_v.items()}
    # the paths take turns, one timed frame each per round (the order rotating from round to round):
    # a neighbour's burst on a shared machine then slows every path a little, not one path a lot
    runners = {"torch": lambda w, i: time_torch(tm, x, rows, vrows, m_grid, 1, False, threads, warmup=w, raw=True,
                                                plan=plan),
               "torch_bf16": lambda w, i: time_torch(tm, x, rows, vrows, m_grid, 1, True, threads, warmup=w, raw=True,
                                                     plan=plan),
               **({"torch_vertex": lambda w, i: time_torch(tm, x, vrows_torch, vrows, m_grid, 1, False, threads,
                                                          warmup=w, raw=True, plan=plan),
                   "torch_bf16_vertex": lambda w, i: time_torch(tm, x, vrows_torch, vrows, m_grid, 1, True, threads,
                                                               warmup=w, raw=True, plan=plan)}
                  if vrows_torch is not None else {}),
               **{name: (lambda e: lambda w, i: time_engine(e, frames, g, 1, warmup=w, raw=True, start=i))(e)
                  for name, e in engines.items()}}
    log(f"{label}: {', '.join(runners)}: {repeats} rounds, interleaved")
    samples: dict = {name: {} for name in runners}
    names = list(runners)
    for rnd in range(repeats):
        k = rnd % len(names)
        for name in names[k:] + names[:k]:
            for stage, xs in runners[name](rnd == 0, rnd).items():
                samples[name].setdefault(stage, []).extend(xs)
    per: dict = {name: {stage: _stats(xs) for stage, xs in sm.items()} for name, sm in samples.items()}
    # the service's default on 2+ threads (DRAPE_CONCURRENT=auto): the same graphs side by side,
    # each on half the threads; only its whole frame is comparable (its per-graph times overlap)
    fastest = "openvino_bf16" if "openvino_bf16" in engines else "ort_fp32"
    if threads >= 2:
        kind, prec = ENGINE_PATHS[fastest]
        tpg = max(1, threads // 2)
        # as the service runs it (its vertex rule where the bundle has the rows), and every point decoded
        conc = {"service": make_engine(bundle, kind, prec, tpg, concurrent=True, vertex=DEFAULT_RULE),
                "exact": make_engine(bundle, kind, prec, tpg, concurrent=True)}
        log(f"{label}: {fastest} concurrent, {' and '.join(conc)}, interleaved")
        raw_c: dict = {k: {} for k in conc}
        for k, e in conc.items():
            clouds(e, frames[:1], g)
            time_engine(e, frames, g, 1)  # warm
        for r in range(repeats):
            for k, e in (list(conc.items()) if r % 2 == 0 else list(conc.items())[::-1]):
                for stage, xs in time_engine(e, frames, g, 1, warmup=False, raw=True, start=r).items():
                    raw_c[k].setdefault(stage, []).extend(xs)
        c, cx = ({s: _stats(v) for s, v in raw_c[k].items()} for k in ("service", "exact"))
        out["concurrent"] = {"path": fastest, "threads_per_graph": tpg,
                             "vertex_decode": conc["service"].vertex_rule is not None,
                             "frame_ms": c["frame"]["median"], "frame_iqr_ms": c["frame"]["iqr"],
                             "exact_frame_ms": cx["frame"]["median"],
                             "sequential_frame_ms": per[fastest]["frame"]["median"],
                             "speedup": round(per[fastest]["frame"]["median"] / c["frame"]["median"], 2),
                             "stages_ms": {k: v["median"] for k, v in c.items()},
                             "exact_stages_ms": {k: v["median"] for k, v in cx.items()}}
        for e in conc.values():
            e._pool.shutdown()
    for name, r in per.items():
        out[f"{name}_ms"] = r["model"]["median"]
        if "frame" in r:
            out[f"{name}_frame_ms"] = r["frame"]["median"]
    out["per_graph_ms"] = {name: {s: r[s]["median"] for s in (*STAGES, "model") if s in r} for name, r in per.items()}
    out["spread_ms"] = {name: {s: r[s]["iqr"] for s in (*STAGES, "model") if s in r} for name, r in per.items()}
    out["frame_stages_ms"] = {name: {k: v["median"] for k, v in r.items()} for name, r in per.items() if "frame" in r}
    # each path against its own work: the vertex paths decode the vertex rows (fl_v), not every point
    out["achieved_gflops"] = {name: {s: round((fl_v if name.endswith("_vertex") else fl)[s]
                                              / (r[s]["median"] / 1e3) / 1e9, 1) for s in (*STAGES, "model")
                                     if s in r and r[s]["median"] > 0} for name, r in per.items()}
    # the same work on both sides: every served point decoded, or (vertex) the vertex path's rows
    exact = [n for n in per if not n.startswith("torch") and not n.endswith("_vertex")]
    best = min(exact, key=lambda n: per[n]["model"]["median"])
    out["best"] = best
    out["speedup_vs_torch"] = round(per["torch"]["model"]["median"] / per[best]["model"]["median"], 2)
    out["speedup_vs_torch_bf16"] = round(per["torch_bf16"]["model"]["median"] / per[best]["model"]["median"], 2)
    vert = [n for n in per if not n.startswith("torch") and n.endswith("_vertex")]
    if vert and "torch_vertex" in per:
        bv = min(vert, key=lambda n: per[n]["model"]["median"])
        out["best_vertex"] = bv
        out["speedup_vs_torch_vertex"] = round(per["torch_vertex"]["model"]["median"] / per[bv]["model"]["median"], 2)
        out["speedup_vs_torch_bf16_vertex"] = round(per["torch_bf16_vertex"]["model"]["median"]
                                                    / per[bv]["model"]["median"], 2)
        # the service's frame against PyTorch doing all of its rows (every served point decoded)
        out["speedup_vertex_vs_torch_exact"] = round(per["torch"]["model"]["median"] / per[bv]["model"]["median"], 2)
    if acc_frames:
        log(f"{label}: accuracy on {len(acc_frames)} frames")
        model_cd = ((bundle.manifest.get("training") or {}).get("metrics") or {}).get("overall", {}).get("cd")
        ref = clouds(engines["ort_fp32"], acc_frames, g, None)
        out["accuracy_vs_ort_fp32"] = {
            name: accuracy(ref, clouds(e, acc_frames, g, None), model_cd * 1e-4 if model_cd else None)
            for name, e in engines.items() if name != "ort_fp32"}
    for e in engines.values():
        if e._pool is not None:
            e._pool.shutdown()
    return out


def gpu_level(bundle, frames: list, repeats: int, log, kinds=("cuda", "tensorrt")) -> dict:
    """CUDA / TensorRT providers (IO binding) at batch 1 and 8: frames per second of Engine.run.
    Runs only where the installed ONNX Runtime has the provider (``{"skipped": why}`` otherwise)."""
    from service.backends import available
    from service.inference import PreparedFrame

    have = available()
    out = {}
    for kind in kinds:
        if not have.get(kind):
            out[kind] = {"skipped": f"no {kind} provider in this ONNX Runtime"}
            continue
        log(f"gpu: {kind}")
        e = make_engine(bundle, kind, "fp32", 1)
        g = e.garment(0)
        res = {}
        for B in (1, 8):
            fs = [e.validate_frame(PreparedFrame(frames[i % len(frames)].copy(), g, num_points=-1)) for i in range(B)]
            e.run(fs)
            ts = []
            for _ in range(repeats):
                t = time.perf_counter()
                e.run(fs)
                ts.append((time.perf_counter() - t) * 1e3)
            s = _stats(ts)
            res[f"batch{B}"] = {"ms": s["median"], "fps": round(1e3 * B / s["median"], 1)}
        out[kind] = res
    return out


def paper_bundle(tmp: Path, bundle, log) -> Path:
    """A bundle of the ``paper`` preset with random weights on the default template (graphs exported
    now, then rewritten by ``export.rewrite`` as the default bundle is), for model-level timing only."""
    import shutil

    from drape.bundle_format import sha256_file
    from export.graphs import export_modules, graph_specs
    from export.onnx_export import to_onnx
    from export.rewrite import rewrite_bundle

    import torch

    model, cfg = torch_model("paper", bundle, motion=False)  # the paper's model reads the pose alone
    dst = tmp / "paper"
    shutil.copytree(bundle.path, dst, ignore=shutil.ignore_patterns("int8", "*.onnx"))
    man = json.loads((dst / "manifest.json").read_text())
    specs = graph_specs(model)
    mods = export_modules(model)
    V = bundle.template.num_verts
    gz = np.load(dst / "garments.npz")
    cg, cl = gz["code_global"], gz["code_local"]
    # the paper preset's code sizes differ: random codes of its sizes in a garments file of its own
    Cg, Cl = cfg.model.codes.global_dim, cfg.model.codes.local_dim
    rng = np.random.default_rng(0)
    cg = (0.01 * rng.standard_normal((len(cg), Cg))).astype(np.float32)
    cl = (0.01 * rng.standard_normal((len(cl), V, Cl))).astype(np.float32)
    np.savez(dst / "garments.npz", code_global=cg, code_local=cl, cut_maps=gz["cut_maps"])
    ex = np.load(dst / "examples.npz")
    cano = torch.from_numpy(ex["rest_verts"][:2].astype(np.float32))
    posed = torch.from_numpy(ex["vertices"][:2].astype(np.float32))
    vt = torch.from_numpy(ex["vtransf"][:2].astype(np.float32))
    with torch.no_grad():
        pc = mods["pose_encoder"](cano, posed)
    from drape.bundle_format import unit_grid

    args = {"pose_encoder": (cano, posed),
            "shape_decoder": (pc, cano, posed, vt, torch.from_numpy(cg[:2]), torch.from_numpy(cl[:2])),
            "generator": (cano, posed, torch.from_numpy(cg[:2]), torch.from_numpy(unit_grid(64)))}
    for g in mods:
        log(f"paper: exporting {g}")
        to_onnx(mods[g], args[g], specs[g], dst / f"{g}.onnx", "dynamo", 18, g)
        e = man["graphs"][g]
        e["sha256"], e["bytes"] = sha256_file(dst / f"{g}.onnx"), (dst / f"{g}.onnx").stat().st_size
        e["inputs"] = [t.to_json() for t in specs[g]["inputs"]]
        e["outputs"] = [t.to_json() for t in specs[g]["outputs"]]
    man.pop("rewrites", None)  # the default bundle's record; export.rewrite writes this bundle's
    man.pop("stable", None)  # the default weights' subsets; this bundle's engine chooses its own
    (dst / "stable.npz").unlink(missing_ok=True)
    man["variants"] = {}
    man["codes"]["sha256"] = sha256_file(dst / "garments.npz")
    man["codes"]["global_dim"], man["codes"]["local_dim"] = Cg, Cl
    man["name"] = "paper-random"
    (dst / "manifest.json").write_text(json.dumps(man, indent=1))
    rewrite_bundle(dst, log=lambda m: None)  # the rewrites the default bundle has (export.rewrite)
    return dst


# ------------------------------------------------------------------------------------ service level
#: rounds of the interleaved concurrency-1 phase (each transport ``fast / C1_BLOCKS`` frames a round)
C1_BLOCKS = 5


def c1_transports(url: str, tcp_port: int, v: np.ndarray, answer_bytes: dict) -> dict:
    """The service's transports at concurrency 1, as {name: opener}: an opener connects and returns
    (one frame -> (latency ms, the server's stage ms or {}), close).  ``binary`` is the project's
    client (``DrapeClient.clothe``), ``binary_httpx`` the same frame through httpx,
    ``binary_raw_client`` through a bare socket; ``websocket``, ``tcp`` and ``tcp_compact`` are the
    streams (the TCP answers' sizes go to ``answer_bytes``); ``websocket_pipelined`` submits each frame
    before reading the previous one's answer (its "latency" is the time between two answers)."""
    import httpx

    from service import formats as fm
    from service.client import RECV_BUFSIZE, DrapeClient, TcpStream
    from service.formats import decode_octet, parse_server_timing, ws_decode_response, ws_encode_request

    raw = np.ascontiguousarray(v, "<f4").tobytes()
    octet = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}

    def timed(fn):
        t = time.perf_counter()
        st = fn()
        return (time.perf_counter() - t) * 1e3, st

    def binary():
        c = DrapeClient(url, timeout=300)
        return (lambda: timed(lambda: parse_server_timing(c.clothe(v).info["server_timing"])), c.close)

    def binary_httpx():
        c = httpx.Client(base_url=url, timeout=300)

        def one():
            r = c.post("/v1/clothe", content=raw, headers=octet)
            r.raise_for_status()
            decode_octet(r.content, int(r.headers["x-drape-points"]))
            return parse_server_timing(r.headers.get("server-timing"))
        return (lambda: timed(one)), c.close

    def raw_client():
        rc = RawBinaryClient(url)

        def one():
            h, b = rc.post(raw)
            decode_octet(b, int(h["x-drape-points"]))
            return parse_server_timing(h.get("server-timing"))
        return (lambda: timed(one)), rc.close

    def websocket():
        from websockets.sync.client import connect

        cm = connect(url.replace("http", "ws") + "/v1/stream", max_size=None, compression=None)
        ws = cm.__enter__()
        ws.recv_bufsize = RECV_BUFSIZE  # as the project's client reads (service.client.Stream)
        ids = iter(range(1 << 30))

        def one():
            ws.send(ws_encode_request(next(ids), v))
            while not isinstance(msg := ws.recv(), bytes):
                pass
            ws_decode_response(msg)
            return {}
        return (lambda: timed(one)), (lambda: cm.__exit__(None, None, None))

    def websocket_pipelined():  # the project's stream client one frame ahead (Stream.submit / receive)
        c = DrapeClient(url, timeout=300)
        st = c.stream().__enter__()
        st.submit(v)

        def one():
            st.submit(v)
            st.receive()
            return {}

        def close():
            while st.inflight:
                st.receive()
            st.__exit__(None, None, None)
            c.close()
        return (lambda: timed(one)), close

    def tcp(layout):
        def opener():
            s = TcpStream("127.0.0.1", tcp_port, timings=True, layout=layout).__enter__()
            ids = iter(range(1 << 30))

            def one():
                t = time.perf_counter()
                s.send_message(fm.TCP_BINARY, ws_encode_request(next(ids), v))
                while (m := s.recv())[0] != fm.TCP_BINARY:
                    pass
                ws_decode_response(m[1])
                dt = (time.perf_counter() - t) * 1e3
                answer_bytes[layout] = len(m[1])
                return dt, json.loads(bytes(s.recv()[1]))["ms"]  # the frame's timings, after the answer
            return one, s.close
        return opener

    out = {"binary": binary, "binary_httpx": binary_httpx, "binary_raw_client": raw_client}
    try:
        import websockets  # noqa: F401

        out["websocket"] = websocket
        out["websocket_pipelined"] = websocket_pipelined
    except ImportError:
        pass
    out["tcp"], out["tcp_compact"] = tcp("float32"), tcp("compact")
    return out


def interleaved_c1(transports: dict, frames: int, blocks: int = C1_BLOCKS) -> tuple[dict, dict]:
    """Each transport of :func:`c1_transports` opened and warmed by one frame, then ``blocks`` rounds in
    which each in turn sends ``frames / blocks`` frames, one at a time -> ({name: p50 / p95 ms, FPS,
    frames}, {name: the server's median stage ms}).  FPS: a transport's frames over its rounds' time."""
    blocks = max(1, min(blocks, frames))
    per = max(1, -(-frames // blocks))
    opened = {}
    try:
        for name, opener in transports.items():
            opened[name] = opener()
            opened[name][0]()  # the first frame warms the connection, untimed
        lat = {n: [] for n in opened}
        wall = dict.fromkeys(opened, 0.0)
        st: dict = {n: {} for n in opened}
        for _ in range(blocks):
            for name, (one, _close) in opened.items():
                t0 = time.perf_counter()
                for _ in range(per):
                    ms, stages = one()
                    lat[name].append(ms)
                    for k, x in (with_restore_answer(stages) if stages else {}).items():
                        st[name].setdefault(k, []).append(x)
                wall[name] += time.perf_counter() - t0
    finally:
        for _one, close in opened.values():
            close()
    res = {}
    for name, x in lat.items():
        s = _stats(x)
        res[name] = {"p50_ms": s["median"], "p95_ms": s["p95"], "fps": round(len(x) / wall[name], 2), "n": len(x)}
    return res, {n: {k: round(statistics.median(x), 2) for k, x in d.items()} for n, d in st.items()}


def service_level(bundle_path: str, backend: str, precision: str, threads: int, repeats: int,
                  concurrency: tuple, frames: list, log, fast_repeats: int | None = None) -> dict:
    """Service-level latency and throughput from real clients on loopback: ``repeats`` frames per
    client of JSON, ``fast_repeats`` (default ``repeats``) of the others -- a second of frames or
    more at concurrency 1, so that a neighbour's burst on a shared machine is a part of the median,
    not all of it.  At concurrency 1 the binary clients (the project's, httpx, a bare socket), the
    WebSocket and the TCP stream take turns (:func:`interleaved_c1`), so their ratios compare the
    same machine state; concurrency 2 and 4 run one transport after another."""
    fast = fast_repeats or repeats
    import httpx

    from drape.merge import frame_jitter
    from drape.normalise import body_frame
    from service.bench import _free_port, _server_total, start_server
    from service.formats import decode_octet, parse_server_timing

    tcp_port = _free_port()
    proc, url = start_server(bundle_path, threads, backend, precision, max_in_flight=16, tcp_port=tcp_port)
    out: dict = {"backend": backend, "precision": precision}
    # the client lives in the bench's process, whose heap holds the PyTorch models and every engine of
    # the model level: freeze those objects out of the garbage collector, so decoding a JSON answer
    # (~350,000 new floats) does not rescan them (a client process of its own has no such heap)
    import gc

    gc.collect()
    gc.freeze()
    try:
        c0 = httpx.Client(base_url=url, timeout=300)
        info = c0.get("/v1/model").json()
        out["model"] = info.get("backend")
        out["concurrent"] = (info.get("engine") or {}).get("concurrent")
        out["coverage"] = (info.get("engine") or {}).get("coverage")  # DRAPE_COVERAGE (default stable)
        v = frames[0]
        jbody = json.dumps({"vertices": v.tolist()}).encode()
        server_stage: dict[str, list] = {}

        def stages(headers):
            for name, ms in with_restore_answer(parse_server_timing(headers.get("server-timing"))).items():
                server_stage.setdefault(name, []).append(ms)

        def js(c):
            r = c.post("/v1/clothe", content=jbody, headers={"Content-Type": "application/json"})
            r.raise_for_status()
            d = r.json()
            np.asarray(d["points"], np.float32)
            stages(r.headers)

        def load(fn, conc, n):
            lat: list[float] = []
            lock = threading.Lock()

            def worker(ready):
                with httpx.Client(base_url=url, timeout=300) as c:
                    fn(c)  # warm the connection
                    ready()
                    for _ in range(n):
                        t = time.perf_counter()
                        fn(c)
                        with lock:
                            lat.append((time.perf_counter() - t) * 1e3)
            return _clients(worker, conc, lat)

        def load_transport(opener, conc, n):  # ``conc`` clients of one c1_transports transport at once
            lat: list[float] = []
            lock = threading.Lock()

            def worker(ready):
                one, close = opener()
                try:
                    one()  # the first frame warms the connection, untimed
                    ready()
                    for _ in range(n):
                        ms, _stages = one()
                        with lock:
                            lat.append(ms)
                finally:
                    close()
            return _clients(worker, conc, lat)

        # concurrency 1, every transport in turn (interleaved_c1): on a shared machine a busy minute
        # then weighs on all of them alike; before, one phase after the other, it fell on one only
        log(f"service {backend}/{precision}: every transport at concurrency 1, interleaved")
        answer_bytes: dict = {}
        transports = c1_transports(url, tcp_port, v, answer_bytes)
        one, one_stages = interleaved_c1(transports, fast, blocks=C1_BLOCKS)
        for name, res in one.items():
            out.setdefault(name, {})["1"] = res
            if one_stages.get(name):
                out[f"{name}_server_stages_ms"] = one_stages[name]
        out["interleaved_c1"] = {"blocks": C1_BLOCKS, "transports": list(one)}
        # the same transports with more clients at once, one transport after another
        for name in ("binary", "websocket", "tcp"):
            for conc in (c for c in concurrency if c > 1 and name in transports):
                log(f"service {backend}/{precision}: {name} x{conc}")
                res = load_transport(transports[name], conc, fast)
                if name != "binary":
                    del res["n"]
                out.setdefault(name, {})[str(conc)] = res
        if "websocket" not in transports:
            out["websocket"] = "websockets not installed"
        for conc in concurrency:
            log(f"service {backend}/{precision}: json x{conc}")
            server_stage.clear()
            out.setdefault("json", {})[str(conc)] = load(js, conc, repeats)
            if conc == 1:
                out["json_server_stages_ms"] = {k: round(statistics.median(x), 2) for k, x in server_stage.items()}
        out["tcp_answer_bytes"] = answer_bytes
        st = out.get("binary_server_stages_ms", {})

        def model_of(st: dict) -> float:
            if out.get("concurrent"):
                # the graphs overlap each other and the vtransf estimate: the model's wall time is the
                # server's total less the stages that run alone (normalise, merge, select, restore)
                # (restore_answer, the restore of the answer: beside the coverage test, restore_overlap,
                # counts as outside too, since when the calling thread is the longer one it is on the
                # frame's path; or at the end into the answer's buffer, restore_direct)
                return st.get("total", 0.0) - sum(st.get(s, 0.0) for s in ("normalise", "merge", "select", "restore",
                                                                           "restore_answer"))
            return sum(st.get(s, 0.0) for s in STAGES)

        model_ms = model_of(st)
        if out.get("concurrent"):
            out["model_ms_note"] = "concurrent: wall time of the graphs + the vtransf estimate they overlap"
        wall = out["binary"]["1"]["p50_ms"]
        out["binary_fps"] = out["binary"]["1"]["fps"]
        out["json_fps"] = out["json"]["1"]["fps"]
        out["ws_fps"] = out["websocket"]["1"]["fps"] if isinstance(out["websocket"], dict) else None
        out["ws_pipelined_fps"] = out["websocket_pipelined"]["1"]["fps"] if "websocket_pipelined" in out else None
        out["model_ms"] = round(model_ms, 2)
        out["outside_model_share"] = round(1 - model_ms / wall, 3) if wall else None
        hx_wall = out["binary_httpx"]["1"]["p50_ms"]
        out["binary_httpx_fps"] = out["binary_httpx"]["1"]["fps"]
        out["outside_model_share_httpx"] = round(1 - model_of(out["binary_httpx_server_stages_ms"]) / hx_wall, 3) \
            if hx_wall else None
        raw_wall = out["binary_raw_client"]["1"]["p50_ms"]
        out["binary_raw_client_fps"] = out["binary_raw_client"]["1"]["fps"]
        raw_model = model_of(out["binary_raw_client_server_stages_ms"])  # the same frames' server timings
        out["outside_model_share_raw_client"] = round(1 - raw_model / raw_wall, 3) if raw_wall else None
        out["tcp_fps"] = out["tcp"]["1"]["fps"]
        tcp_model = model_of(out["tcp_server_stages_ms"])
        out["outside_model_share_tcp"] = round(1 - tcp_model / out["tcp"]["1"]["p50_ms"], 3)
        out["tcp_compact_fps"] = out["tcp_compact"]["1"]["fps"]
        out["outside_model_share_tcp_compact"] = round(
            1 - model_of(out["tcp_compact_server_stages_ms"]) / out["tcp_compact"]["1"]["p50_ms"], 3)
        out["merge_select_ms"] = round(sum(st.get(s, 0.0) for s in MERGE_SELECT), 2)
        # temporal coherence: the walk, in the body's own frame
        log(f"service {backend}/{precision}: temporal coherence")
        tpl_b = __import__("service.bundle", fromlist=["Bundle"]).Bundle.load(bundle_path)
        coh = {}
        local_body = [body_frame(x, tpl_b.template).to_local(x) for x in frames]
        coh["body_vertex_motion_mm"] = round(1e3 * frame_jitter(local_body), 3)
        for sel in ("stable", "fps"):
            pts = []
            for x in frames:
                r = c0.post("/v1/clothe", params={"selection": sel}, content=np.ascontiguousarray(x, "<f4").tobytes(),
                            headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})
                r.raise_for_status()
                n = int(r.headers["x-drape-points"])
                p = decode_octet(r.content, n)[0][:n - int(r.headers.get("x-drape-coverage-points", 0))]
                pts.append(body_frame(x, tpl_b.template).to_local(p))  # the selection (the coverage points vary)
            coh[f"{sel}_mm"] = round(1e3 * frame_jitter(pts), 3)
        coh["frames"] = len(frames)
        coh["note"] = "mean frame-to-frame displacement of same-index points in the body frame (root and yaw removed)"
        out["temporal"] = coh
        c0.close()
        _ = _server_total
    finally:
        proc.terminate()
        proc.wait(30)
    return out


# ------------------------------------------------------------------------------------ the command
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", default=str(DEFAULT_BUNDLE), help="bundle to measure (default: the default bundle)")
    p.add_argument("--json", help="write the results here (docs/results/bench.json)")
    p.add_argument("--threads", type=int, default=0, help="threads (default: the CPUs this process may use)")
    p.add_argument("--repeats", type=int, default=7, help="timed runs per measurement")
    p.add_argument("--accuracy-frames", type=int, default=20, help="held-out frames for accuracy")
    p.add_argument("--no-paper", action="store_true", help="skip the paper preset")
    p.add_argument("--no-service", action="store_true", help="skip the service level")
    p.add_argument("--service-backend", default=None, help="service backend (default: auto)")
    p.add_argument("--service-precision", default=None, help="service precision (default: bf16 on OpenVINO where the CPU has it)")
    p.add_argument("--smoke", action="store_true", help="one repeat, no paper preset, concurrency 1 (make test)")


def run(args: argparse.Namespace) -> int:
    from service.backends import allowed_cpus, available, resolve_precision
    from service.bundle import Bundle

    log = lambda m: print(f"drape bench: {m}", flush=True)  # noqa: E731
    threads = args.threads or len(allowed_cpus())
    repeats = 1 if args.smoke else args.repeats
    n_acc = 2 if args.smoke else args.accuracy_frames
    bundle = Bundle.load(args.bundle)
    res: dict = {"machine": machine(), "threads": threads, "bundle": str(args.bundle), "smoke": bool(args.smoke)}
    log(f"machine: {res['machine']}")
    res["gemm_peak"] = gemm_peak(threads, repeats=2 if args.smoke else 5)
    res["gemm_peak_gflops"] = max(v for k, v in res["gemm_peak"].items() if k != "shape")
    walk = walk_frames(bundle, max(n_acc, 4))
    from service.inference import examples_of

    ex = list(examples_of(bundle).values())
    acc = (ex + walk)[:max(n_acc, 2)] if not args.smoke else ex[:1] + walk[:1]
    res["default"] = model_level(bundle, "default", threads, repeats, ex, acc, bundle.manifest.get("training", {}).get(
        "preset", "cpu") or "cpu", log)
    if not args.smoke and not args.no_paper:
        with tempfile.TemporaryDirectory(prefix="drape-bench-") as d:
            pb = Bundle.load(paper_bundle(Path(d), bundle, log))
            res["paper"] = model_level(pb, "paper", threads, max(3, repeats // 2), ex, None, "paper", log)
    if not args.no_service:
        have = available()
        be = args.service_backend or ("openvino" if have["openvino"] else "cpu")
        prec = resolve_precision(args.service_precision or "auto", be)  # the service's default: DRAPE_PRECISION=auto
        conc = (1,) if args.smoke else (1, 2, 4)
        svc = service_level(str(args.bundle), be, prec, threads, repeats if args.smoke else 15, conc,
                            walk[: (3 if args.smoke else 30)] if len(walk) >= 3 else walk, log,
                            fast_repeats=None if args.smoke else 45)
        res["default"]["service"] = svc
        if not args.smoke and be != "cpu":
            res["default"]["service_ort_fp32"] = service_level(str(args.bundle), "cpu", "fp32", threads, 8, (1,),
                                                               walk[:3], log)
    res["gpu"] = gpu_level(bundle, ex, repeats, log)
    res["machine"]["load_avg_after"] = list(os.getloadavg())
    text = json.dumps(res, indent=1)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0
