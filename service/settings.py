"""Service settings: environment variables with the prefix ``DRAPE_`` (pydantic-settings).

Every setting has a default, so ``drape serve`` needs none; ``drape serve`` flags override the
environment.  :meth:`Settings.check` runs at start (the app factory calls it) and refuses a
setting that cannot work, naming the variable and what it expects -- e.g. a bundle folder without
``manifest.json``, or thread counts that oversubscribe the CPUs this process may use.

=========================== ======================== ==================================================
variable                    default                  meaning
=========================== ======================== ==================================================
DRAPE_BUNDLE                models/bundles/default   the model bundle folder (docs/BUNDLE.md)
DRAPE_ADAPTERS              (the bundle's adapters/) folder of body-template adapters (docs/ADAPTERS.md)
DRAPE_BACKEND               auto                     auto | cpu | openvino | cuda | tensorrt
DRAPE_PRECISION             auto                     auto (bf16 on OpenVINO where the CPU has AMX-BF16
                                                     or AVX512-BF16, fp32 elsewhere) | fp32 | int8 (the
                                                     bundle's int8 variant) | fp16 (its GPU variant;
                                                     cuda/tensorrt) | bf16 (OpenVINO only: bf16
                                                     inference hint on AMX CPUs)
DRAPE_THREADS               0                        intra-op threads per inference lane; 0: the CPUs
                                                     this process may use // (workers x lanes)
DRAPE_WORKERS               1                        uvicorn worker processes (each loads the bundle)
DRAPE_LANES                 1                        inferences that run at the same time per process
DRAPE_CONCURRENT            auto                     auto | on | off: within one inference, run the
                                                     generator beside the vtransf estimate, the pose
                                                     encoder and the shape decoder (whose chunks it
                                                     joins when done), each graph on half the lane's
                                                     threads; auto: on with 2+ threads, then after the
                                                     warm-up off where its two threads are unbalanced
                                                     and one graph after the other on all the threads
                                                     is timed faster (/v1/model: concurrency)
DRAPE_MAX_IN_FLIGHT         4                        requests admitted at once per process (running +
                                                     waiting for a lane); more get 503 + Retry-After
DRAPE_RETRY_AFTER_S         1                        the Retry-After value of those 503s (seconds)
DRAPE_MAX_BODY_BYTES        33554432                 larger request bodies (and WebSocket messages)
                                                     get 413
DRAPE_MAX_BATCH             8                        frames per /v1/clothe/batch or OIP request
DRAPE_MAX_GENERATED         65536                    largest num_generated a raw garment code may ask for
DRAPE_DEFAULT_SELECTION     stable                   stable | fps, when a request names none
DRAPE_COVERAGE_REACH        0.02                     metres a coverage point (a bare leg's) may move
                                                     from the naked body; 0: as decoded
DRAPE_FIXED_POINTS          surface                  surface | decoder: the head, hands and feet (never
                                                     moved by the model) as the posed body's own points
                                                     and face normals, or decoded too
DRAPE_VERTEX_DECODE         default                  default | off | SPREAD,COS: decode the body at the
                                                     mesh's vertices and blend the smooth faces, the
                                                     rough ones decoded exactly (drape/vertex_decode.py;
                                                     default: its DEFAULT_RULE; off: every point)
DRAPE_API_KEY               (none)                   if set, every route except the health probes and
                                                     the viewer's page and static files needs
                                                     ``Authorization: Bearer <key>`` (SECURITY.md)
DRAPE_CORS_ORIGINS          (none)                   comma-separated origins allowed by CORS ("*": any)
DRAPE_LOG_LEVEL             info                     debug | info | warning | error
DRAPE_LOG_FORMAT            json                     json (one object a line) | text
DRAPE_WARMUP                background               background | blocking | off: the warm-up inference
                                                     that /readyz waits for
DRAPE_DRAIN_S               0                        on SIGTERM, report not-ready this long before
                                                     closing (lets a load balancer drain the replica)
DRAPE_STABLE_CACHE          64                       stable point subsets kept (garment x body x N)
DRAPE_TCP_PORT              (none)                   also serve the stream over plain TCP on this port
                                                     (service/tcp.py, docs/SERVICE.md): the WebSocket's
                                                     messages, length-prefixed, no HTTP framework
DRAPE_TCP_HOST              127.0.0.1                the TCP stream's interface (``drape serve`` sets
                                                     it from ``--host`` unless given)
DRAPE_TCP_MAX_CONNECTIONS   16                       TCP stream connections at once per process (one
                                                     thread each); more are refused with a message
DRAPE_TCP_IDLE_S            300                      a TCP stream with no message this long is closed
DRAPE_TCP_READ_S            10                       a started TCP message must arrive within this
=========================== ======================== ==================================================
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = ROOT / "models" / "bundles" / "default"

Backend = Literal["auto", "cpu", "openvino", "cuda", "tensorrt"]


def available_cpus() -> int:
    """CPUs this process may use: the affinity mask, capped by a cgroup v2 ``cpu.max`` quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            n = min(n, max(1, int(int(quota) // int(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


class SettingsError(ValueError):
    """A setting that cannot work (the message names the variable)."""


class Settings(BaseSettings):
    """See the module docstring for the table of variables."""

    model_config = SettingsConfigDict(env_prefix="DRAPE_", extra="ignore", validate_default=True)

    bundle: Path = DEFAULT_BUNDLE
    adapters: Path | None = None
    backend: Backend = "auto"
    #: "auto": bf16 where the OpenVINO runtime serves on a bf16 CPU (what `drape bench` measures as the
    #: fast path, CD change 0.15 %), fp32 elsewhere (service.backends.resolve_precision)
    precision: Literal["auto", "fp32", "int8", "fp16", "bf16"] = "auto"
    threads: int = Field(0, ge=0, le=1024)
    workers: int = Field(1, ge=1, le=256)
    lanes: int = Field(1, ge=1, le=64)
    concurrent: Literal["auto", "on", "off"] = "auto"
    #: threads of numpy's BLAS (threadpoolctl, set once at load): the service's numpy work is small
    #: matrices (the adapters' skinning fit, the frame estimates), where a second BLAS thread only
    #: contends with the graphs' threads (the SOMA mapping: 3.4 ms on one thread, 5.0 ms on two, idle)
    numpy_threads: int = Field(1, ge=1, le=1024)
    max_in_flight: int = Field(4, ge=1, le=10_000)
    retry_after_s: int = Field(1, ge=0, le=3600)
    max_body_bytes: int = Field(32 * 1024 * 1024, ge=1024)
    max_batch: int = Field(8, ge=1, le=1024)
    max_generated: int = Field(65536, ge=1)
    default_selection: Literal["stable", "fps"] = "stable"
    #: per-frame coverage (drape/coverage.py): "stable" (default) serves the points of the selection
    #: first, indices unchanged, then the loose-region body points the garment does not cover (a
    #: count that varies per frame); "on" is the rule as trained (those points in the middle, the
    #: generated points inside the body dropped: indices shift); "off" serves the selection only.
    #: 1/true and 0/false read as "on" and "off".
    coverage: Literal["off", "on", "stable"] = "stable"
    #: metres a coverage point (a bare leg's) may move from the naked body (drape.coverage.limit_reach);
    #: 0 serves them as decoded, however far the decoder pulled them towards the garment
    coverage_reach: float = Field(0.02, ge=0.0, le=1.0)
    #: the head, hands and feet (the parts the model never moves): "surface" serves the posed body's
    #: own points and face normals there and decodes only the rest; "decoder" decodes them too
    fixed_points: Literal["surface", "decoder"] = "surface"
    #: decode at the mesh's vertices where the faces are smooth (drape.vertex_decode): "default" (its
    #: DEFAULT_RULE), "off" (every served point decoded) or "SPREAD,COS" (metres, cosine)
    vertex_decode: str = "default"
    api_key: SecretStr | None = None
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["json", "text"] = "json"
    warmup: Literal["background", "blocking", "off"] = "background"
    drain_s: float = Field(0.0, ge=0.0, le=600.0)
    stable_cache: int = Field(64, ge=1, le=100_000)
    tcp_port: int | None = Field(None, ge=0, le=65535)  # 0: any free port (logged; tests)
    tcp_host: str = "127.0.0.1"
    tcp_max_connections: int = Field(16, ge=1, le=10_000)
    tcp_idle_s: float = Field(300.0, gt=0.0, le=86_400.0)
    tcp_read_s: float = Field(10.0, gt=0.0, le=600.0)

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, v):
        if isinstance(v, str):
            return [o.strip() for o in v.split(",") if o.strip()]
        return v

    @field_validator("coverage", mode="before")
    @classmethod
    def _coverage_bool(cls, v):
        if isinstance(v, bool):
            return "on" if v else "off"
        if isinstance(v, str) and v.strip().lower() in ("1", "true", "yes", "0", "false", "no"):
            return "on" if v.strip().lower() in ("1", "true", "yes") else "off"
        return v.strip().lower() if isinstance(v, str) else v

    @field_validator("vertex_decode", mode="before")
    @classmethod
    def _vertex_rule(cls, v):
        from drape.vertex_decode import parse_rule

        t = str(v).strip().lower()
        if t != "default":
            try:
                parse_rule(t)
            except ValueError as e:
                raise ValueError(f"DRAPE_VERTEX_DECODE must be default, off or SPREAD,COS: {e}") from None
        return t

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, v):
        return v.lower() if isinstance(v, str) else v

    @field_validator("tcp_port", mode="before")
    @classmethod
    def _no_port(cls, v):
        return None if v in ("", None) else v

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key(cls, v):
        return None if v in ("", None) else v

    # ------------------------------------------------------------------ derived
    @property
    def intra_op_threads(self) -> int:
        """Threads per inference lane (DRAPE_THREADS, or the available CPUs shared out)."""
        if self.threads:
            return self.threads
        return max(1, available_cpus() // (self.workers * self.lanes))

    @property
    def vertex_rule(self):
        """DRAPE_VERTEX_DECODE as a :class:`drape.vertex_decode.VertexRule` (None: off)."""
        from drape.vertex_decode import parse_rule

        return parse_rule(None if self.vertex_decode == "default" else self.vertex_decode)

    @property
    def concurrent_graphs(self) -> bool:
        """Whether one inference runs its graphs side by side (DRAPE_CONCURRENT)."""
        if self.concurrent == "auto":
            return self.intra_op_threads >= 2
        return self.concurrent == "on"

    @property
    def graph_threads(self) -> int:
        """Threads each graph runs on: the lane's, halved when the graphs run side by side."""
        return self.threads_per_graph(self.concurrent_graphs)

    def threads_per_graph(self, concurrent: bool) -> int:
        """Threads each graph runs on with its graphs side by side (``concurrent``: half the lane's)
        or one after the other (all of them)."""
        t = self.intra_op_threads
        return max(1, t // 2) if concurrent else t

    def check(self) -> "Settings":
        """Refuse settings that cannot work; returns self.  Raises :class:`SettingsError`."""
        b = Path(self.bundle)
        if not (b / "manifest.json").is_file():
            raise SettingsError(f"DRAPE_BUNDLE must be a bundle folder with a manifest.json (docs/BUNDLE.md); "
                                f"{b} has none")
        if self.adapters is not None and not (Path(self.adapters) / "adapters.json").is_file():
            raise SettingsError(f"DRAPE_ADAPTERS must be a folder with adapters.json (written by drape adapt; "
                                f"docs/ADAPTERS.md); {self.adapters} has none")
        cpus = available_cpus()
        used = self.workers * self.lanes * self.intra_op_threads
        if used > cpus:
            raise SettingsError(
                f"DRAPE_WORKERS x DRAPE_LANES x DRAPE_THREADS = {self.workers} x {self.lanes} x "
                f"{self.intra_op_threads} = {used} threads exceed the {cpus} CPUs this process may use; "
                f"lower one of them (DRAPE_THREADS=0 shares the CPUs out)")
        if self.max_in_flight < self.lanes:
            raise SettingsError(f"DRAPE_MAX_IN_FLIGHT ({self.max_in_flight}) must be at least DRAPE_LANES "
                                f"({self.lanes})")
        if self.precision == "bf16" and self.backend != "openvino":
            raise SettingsError("DRAPE_PRECISION=bf16 needs DRAPE_BACKEND=openvino")
        if self.precision == "fp16" and self.backend not in ("cuda", "tensorrt"):
            raise SettingsError("DRAPE_PRECISION=fp16 needs DRAPE_BACKEND=cuda or tensorrt (fp16 is slower on CPUs)")
        return self

    def public(self) -> dict:
        """The settings as shown by /v1/model (no secrets)."""
        d = self.model_dump(exclude={"api_key"})
        d["bundle"] = str(d["bundle"])
        d["adapters"] = None if d["adapters"] is None else str(d["adapters"])
        d["auth"] = self.api_key is not None
        d["intra_op_threads"] = self.intra_op_threads
        d["cpus"] = available_cpus()
        return d
