"""Execution backends: one small interface over the bundle's ONNX graphs.

* ``cpu`` -- ONNX Runtime, CPU execution provider (the default; always available).
* ``openvino`` -- OpenVINO: the ``openvino`` runtime reading the same ONNX files (``bf16``
  precision hint on CPUs with AMX; compiled once per input shape), or ONNX Runtime's OpenVINO
  execution provider when the ``onnxruntime-openvino`` build is the installed ``onnxruntime``.
  Neither is in the base install (``pip install -e '.[openvino]'``).
* ``cuda`` / ``tensorrt`` -- ONNX Runtime's CUDA / TensorRT execution providers (the
  ``onnxruntime-gpu`` build), with the CPU provider as the fallback for unsupported nodes.
* ``auto`` -- TensorRT is never picked implicitly (engine builds take minutes); CUDA when the
  installed ONNX Runtime offers it, else OpenVINO when it is installed on an x86 CPU and the
  precision is fp32 or bf16 (the fast path there: docs/PERFORMANCE.md; ``DRAPE_AUTO_OPENVINO=0``
  opts out), else ONNX Runtime CPU (the portable default).

A backend turns a graph (its verified bytes, or a file) into a :class:`Session` with
``input_names``, ``output_names`` and ``run(feeds) -> {output name: array}``; every session is created once per process (the app's
lifespan) and shared by all requests (ONNX Runtime's ``run`` is thread-safe and releases the GIL).
``describe()`` is what ``GET /v1/model`` reports as the backend that actually runs.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import tempfile
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run here (the message says what to install)."""


@dataclass
class Session:
    """A loaded graph."""

    name: str
    input_names: list[str]
    output_names: list[str]
    _run: object = field(repr=False)
    providers: list[str] = field(default_factory=list)
    load_seconds: float = 0.0

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run with the inputs the graph declares (extra feeds are ignored)."""
        return self._run({k: feeds[k] for k in self.input_names})


def ort_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_has_bf16() -> bool:
    """Whether this CPU runs bf16 GEMMs natively (AMX-BF16 or AVX512-BF16)."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def allowed_cpus() -> list[int]:
    """The logical CPUs this process may run on (its affinity mask)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return list(range(os.cpu_count() or 1))


def openvino_installed() -> bool:
    return importlib.util.find_spec("openvino") is not None


def available() -> dict[str, bool]:
    """Which backends could run in this process."""
    prov = ort_providers()
    return {
        "cpu": True,
        "openvino": openvino_installed() or "OpenVINOExecutionProvider" in prov,
        "cuda": "CUDAExecutionProvider" in prov,
        "tensorrt": "TensorrtExecutionProvider" in prov,
    }


def _session_name(model, name: str | None) -> str:
    if name:
        return name
    return "graph" if isinstance(model, (bytes, bytearray, memoryview)) else Path(model).stem


class Backend:
    """Base class: ``load(model, name)`` -> :class:`Session`; ``describe()`` -> dict.

    ``model`` is the graph's bytes (what the service passes: the bytes whose sha256 the bundle
    loader checked, so nothing is reopened by path after the check) or a path (tools, tests).
    """

    name = "base"
    #: whether the backend compiles each new input shape (the engine then pads the decoder's row count
    #: to a few sizes, :func:`service.inference.row_bucket`, so a stream of varying counts reuses them)
    static_shapes = False

    def load(self, model: bytes | Path, name: str | None = None) -> Session:  # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> dict:  # pragma: no cover - interface
        raise NotImplementedError


class OrtBackend(Backend):
    """ONNX Runtime with an ordered provider list.

    Args:
        providers: e.g. ``["CPUExecutionProvider"]`` or ``["CUDAExecutionProvider", "CPUExecutionProvider"]``.
        threads: intra-op threads (inter-op is 1 and execution sequential: the graphs are chains).
        spin: let idle intra-op threads spin (lower latency, burns CPU between requests).
        provider_options: per-provider option dicts, same order as ``providers``.
        io_binding: run through ONNX Runtime's IO binding (inputs bound once per call, outputs
            allocated by the runtime on ``device`` and copied back once), what the CUDA / TensorRT
            backends use; on the CPU provider it is the same computation (tested equal).
        device: the IO-binding output device (``cuda`` for the GPU providers, else ``cpu``).
    """

    def __init__(self, providers: list[str], threads: int = 1, spin: bool = False,
                 provider_options: list[dict] | None = None, name: str = "onnxruntime-cpu",
                 precision: str = "fp32", io_binding: bool = False, device: str = "cpu"):
        import onnxruntime as ort

        missing = [p for p in providers if p not in ort.get_available_providers()]
        if missing:
            raise BackendUnavailable(f"ONNX Runtime {ort.__version__} here has no {', '.join(missing)} "
                                     f"(available: {', '.join(ort.get_available_providers())})")
        self.name = name
        self.providers = providers
        self.provider_options = provider_options
        self.threads = int(threads)
        self.spin = spin
        self.precision = precision
        self.io_binding = bool(io_binding)
        self.device = device
        self._active: list[str] = []

    def _options(self):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.spin else "0")
        so.log_severity_level = 3
        return so

    def load(self, model: bytes | Path, name: str | None = None) -> Session:
        import onnxruntime as ort

        t0 = time.perf_counter()
        kw = {"providers": self.providers}
        if self.provider_options is not None:
            kw["provider_options"] = self.provider_options
        src = bytes(model) if isinstance(model, (bytes, bytearray, memoryview)) else str(model)
        sess = ort.InferenceSession(src, sess_options=self._options(), **kw)
        self._active = sess.get_providers()
        outs = [o.name for o in sess.get_outputs()]

        if self.io_binding:
            device = self.device

            def run(feeds):
                b = sess.io_binding()
                for k, v in feeds.items():
                    b.bind_cpu_input(k, np.ascontiguousarray(v))
                for o in outs:
                    b.bind_output(o, device)
                sess.run_with_iobinding(b)
                return dict(zip(outs, b.copy_outputs_to_cpu()))
        else:
            def run(feeds):
                return dict(zip(outs, sess.run(outs, feeds)))

        return Session(_session_name(model, name), [i.name for i in sess.get_inputs()], outs, run,
                       sess.get_providers(), time.perf_counter() - t0)

    def describe(self) -> dict:
        import onnxruntime as ort

        return {"name": self.name, "runtime": f"onnxruntime {ort.__version__}", "providers": self._active or self.providers,
                "precision": self.precision, "intra_op_threads": self.threads, "spinning": self.spin,
                "io_binding": self.io_binding}


class OpenVinoBackend(Backend):
    """The ``openvino`` runtime compiling the ONNX graphs for the CPU.

    * precision ``bf16``: the bf16 inference hint where the CPU has AMX-BF16 or AVX512-BF16
      (:func:`cpu_has_bf16`), f32 otherwise (``describe()`` says which ran), except for the graphs
      in ``f32_graphs`` (default: the generator), which keep f32: in bf16 the generator's
      instance norms over the patch grid moved its points by 5 mm on average (21 mm max) on the
      default bundle's examples, the pose encoder + shape decoder by 0.1 mm (about what ONNX
      Runtime int8 moves them), and bf16 made the generator no faster; only its per-patch MLP
      MatMuls run bf16 (``bf16_mlp``, :func:`drape.graph_rewrite.bf16_matmuls`: casts around those
      ops, the norms f32; 0.65 mm mean, 5 ms faster); every other precision runs f32 (the int8
      graph set is ONNX Runtime's contrib ops and is not used here).
    * the softplus chains of the exported decoder are fused into ``Softplus`` nodes before
      compiling (:func:`drape.graph_rewrite.fuse_softplus`, when ``onnx`` is installed: the
      ``openvino`` extra brings it), which OpenVINO fuses into the MatMuls, and every ``Tanh`` (the
      generator's output) becomes ``1 - 2 / (exp(2x) + 1)`` (:func:`drape.graph_rewrite.tanh_by_exp`),
      which OpenVINO runs ~5x faster than its own Tanh (about 2e-7 per value);
    * compiled per set of static input shapes and cached: OpenVINO's CPU plugin cannot compile the
      generator with a dynamic batch ("Can't create dummy inputs if argument shapes ranks are not
      equal"), and static shapes compile to faster kernels; a stream reuses one shape, so only the
      first frame of a new (batch, grid, point count) pays a compile;
    * ``threads`` inference threads (the settings derive them from the CPUs this process may use:
      affinity mask and cgroup quota); ``pin`` pins them to cores (``ENABLE_CPU_PINNING``), off by
      default: on this shared 2-core machine pinned threads ran the generator 23% slower (317 vs 391
      ms), since a pinned thread cannot move off a core another job holds; one infer request per
      compiled shape and thread (reused, not re-created).
    """

    name = "openvino"
    static_shapes = True
    #: compiled shapes kept per graph (least recently used out): a client asking for a new point count
    #: every request must cost compiles, not memory (~7 MB a compiled shape of the default decoder,
    #: which a stream alternating its four garments needs ~13 of: docs/PERFORMANCE.md, round 16)
    max_shapes = 24

    def __init__(self, threads: int = 1, precision: str = "fp32", device: str = "CPU", fuse: bool = True,
                 pin: bool = False, f32_graphs: tuple[str, ...] = ("generator",), bf16_mlp: bool = True):
        try:
            import openvino as ov
        except ImportError as e:  # pragma: no cover - depends on the install
            raise BackendUnavailable("the openvino backend needs `pip install openvino`") from e
        self._ov = ov
        self.core = ov.Core()
        self.threads = int(threads)
        self.precision = precision
        self.device = device
        self.fuse = fuse
        self.pin = bool(pin)
        self.hint = "bf16" if precision == "bf16" and cpu_has_bf16() else "f32"
        self.f32_graphs = tuple(f32_graphs)
        self.bf16_mlp = bool(bf16_mlp)
        self.hints: dict[str, str] = {}
        self.fused: dict[str, int] = {}
        self.tanh: dict[str, int] = {}  # Tanh nodes run as the Exp chain, per graph

    def _read(self, model, bf16_mlp: bool = False):
        data = bytes(model) if isinstance(model, (bytes, bytearray, memoryview)) else Path(model).read_bytes()
        fused = cast = tanh = 0
        if self.fuse or bf16_mlp:
            try:
                import onnx

                from drape.graph_rewrite import bf16_matmuls, fuse_softplus, tanh_by_exp
            except ImportError:
                onnx = None
            if onnx is not None:
                proto = onnx.load_from_string(data)
                if self.fuse:
                    proto, fused = fuse_softplus(proto)
                    proto, tanh = tanh_by_exp(proto)
                if bf16_mlp:
                    proto, cast = bf16_matmuls(proto)
                if fused or cast or tanh:
                    data = proto.SerializeToString()
        with tempfile.TemporaryDirectory(prefix="drape-ov-") as d:  # the ONNX frontend reads files
            p = Path(d) / "graph.onnx"
            p.write_bytes(data)
            return self.core.read_model(str(p)), fused, tanh, cast

    def load(self, model: bytes | Path, name: str | None = None) -> Session:
        import threading

        t0 = time.perf_counter()
        src = model
        sname = _session_name(src, name)
        keep_f32 = sname in self.f32_graphs
        model, fused, tanh, cast = self._read(src, bf16_mlp=keep_f32 and self.hint == "bf16" and self.bf16_mlp)
        self.fused[sname] = fused
        self.tanh[sname] = tanh
        ins = [i.get_any_name() for i in model.inputs]
        outs = [o.get_any_name() for o in model.outputs]
        hint = "f32" if keep_f32 else self.hint
        self.hints[sname] = f"f32, {cast} MLP MatMuls bf16" if cast else hint
        config = {"INFERENCE_NUM_THREADS": self.threads, "INFERENCE_PRECISION_HINT": hint,
                  "ENABLE_CPU_PINNING": self.pin, "PERFORMANCE_HINT": "LATENCY"}
        compiled: OrderedDict = OrderedDict()  # shapes -> (compiled model, {thread id: infer request})
        lock = threading.Lock()
        cap = self.max_shapes

        def get(shapes):
            with lock:
                hit = compiled.get(shapes)
                if hit is None:
                    m = model.clone()
                    m.reshape({n: list(s) for n, s in zip(ins, shapes)})
                    hit = compiled[shapes] = (self.core.compile_model(m, self.device, config), {})
                    while len(compiled) > cap:  # a request running elsewhere keeps its own references
                        compiled.popitem(last=False)
                compiled.move_to_end(shapes)
                return hit

        def run(feeds):
            shapes = tuple(tuple(feeds[n].shape) for n in ins)
            c, reqs = get(shapes)
            tid = threading.get_ident()
            r = reqs.get(tid)
            if r is None:  # one request per thread and shape: thread-safe, no per-call allocation
                r = reqs[tid] = c.create_infer_request()
            # zero-copy inputs (C-contiguous float32 arrays that live through this synchronous call);
            # the outputs come back as fresh numpy copies (share_outputs=False), not copied again
            res = r.infer({n: np.ascontiguousarray(feeds[n]) for n in ins}, share_inputs=True)
            return {o.get_any_name(): np.asarray(res[o]) for o in c.outputs}

        return Session(sname, ins, outs, run, [f"openvino:{self.device}"], time.perf_counter() - t0)

    def describe(self) -> dict:
        return {"name": self.name, "runtime": f"openvino {self._ov.__version__}", "providers": [f"openvino:{self.device}"],
                "precision": self.precision, "inference_precision": self.hint,
                "graph_inference_precision": dict(self.hints), "intra_op_threads": self.threads,
                "cpu_pinning": self.pin, "softplus_fused": dict(self.fused), "tanh_by_exp": dict(self.tanh)}


def resolve_precision(precision: str, kind: str) -> str:
    """``DRAPE_PRECISION=auto`` (the default) for a resolved backend ``kind``: ``bf16`` on the
    ``openvino`` runtime where the CPU runs bf16 natively (:func:`cpu_has_bf16`: the fast path, CD
    change 0.15 % against fp32 on 20 held-out frames, docs/PERFORMANCE.md), ``fp32`` everywhere else.
    Any other value is returned unchanged."""
    if precision != "auto":
        return precision
    if kind == "openvino" and openvino_installed() and cpu_has_bf16():
        return "bf16"
    return "fp32"


def auto_openvino(precision: str = "fp32") -> bool:
    """Whether ``auto`` picks OpenVINO: installed, an x86 CPU, auto/fp32/bf16 (the int8 graph set is
    ONNX Runtime's and measured there), and not opted out with ``DRAPE_AUTO_OPENVINO=0``.

    Every graph output matches ONNX Runtime's to ~2e-7 on the fake test bundle and 1 um on the
    default bundle (docs/PERFORMANCE.md); the 0.3 m golden difference seen earlier was the stable
    subset's FPS breaking exact ties the other way (now tie-tolerant: drape.merge.FPS_TIE_TOL).
    """
    return (openvino_installed() and platform.machine().lower() in ("x86_64", "amd64")
            and precision in ("auto", "fp32", "bf16") and os.environ.get("DRAPE_AUTO_OPENVINO", "1") != "0")


def create_backend(kind: str = "auto", threads: int = 1, precision: str = "fp32") -> Backend:
    """The backend for a setting (``DRAPE_BACKEND``, ``DRAPE_PRECISION``: ``auto`` resolves by
    :func:`resolve_precision` once the backend is chosen; ``describe()["precision"]`` is the one
    that runs).  Raises :class:`BackendUnavailable`."""
    prov = ort_providers()
    if kind == "auto":
        if "CUDAExecutionProvider" in prov:
            kind = "cuda"
        elif auto_openvino(precision):
            kind = "openvino"
        else:
            kind = "cpu"
    precision = resolve_precision(precision, kind)
    if kind == "cpu":
        return OrtBackend(["CPUExecutionProvider"], threads, name="onnxruntime-cpu", precision=precision)
    if kind == "openvino":
        if openvino_installed():
            return OpenVinoBackend(threads, precision)
        if "OpenVINOExecutionProvider" in prov:
            opts = [{"device_type": "CPU", "precision": "BF16" if precision == "bf16" else "FP32",
                     "num_of_threads": str(threads)}, {}]
            return OrtBackend(["OpenVINOExecutionProvider", "CPUExecutionProvider"], threads, provider_options=opts,
                              name="onnxruntime-openvino", precision=precision)
        raise BackendUnavailable("DRAPE_BACKEND=openvino needs `pip install openvino` (or the onnxruntime-openvino "
                                 "build of ONNX Runtime)")
    if kind == "cuda":
        return OrtBackend(["CUDAExecutionProvider", "CPUExecutionProvider"], threads, name="onnxruntime-cuda",
                          precision=precision, io_binding=True, device="cuda")
    if kind == "tensorrt":
        cache = str(Path.home() / ".cache" / "drape" / "trt")
        Path(cache).mkdir(parents=True, exist_ok=True)
        opts = [{"trt_engine_cache_enable": "True", "trt_engine_cache_path": cache, "trt_timing_cache_enable": "True",
                 "trt_fp16_enable": "False"}, {}, {}]
        return OrtBackend(["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"], threads,
                          provider_options=opts, name="onnxruntime-tensorrt", precision=precision, io_binding=True,
                          device="cuda")
    raise BackendUnavailable(f"unknown backend {kind!r}; choose auto, cpu, openvino, cuda or tensorrt")
