"""A real ``drape serve`` on loopback, for the reliability tests and ``make soak``
(scripts/soak.py): a subprocess with its own settings, started on a free port and stopped with
SIGTERM, its stderr kept for the assertions.

    with LiveServer(bundle, max_in_flight=2) as srv:
        httpx.get(srv.url + "/readyz")
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """``python -m service.cli`` on 127.0.0.1 with ``DRAPE_*`` settings from keyword arguments.

    Args:
        bundle: the bundle folder.
        wait_ready: wait for /readyz 200 on enter (else only for the port to answer).
        timeout: seconds to wait for that.
        **settings: DRAPE_<NAME> values (e.g. ``max_in_flight=2``, ``api_key="k"``); coverage is
            off unless given (tests/service_fixtures.make_client says why).
    """

    def __init__(self, bundle, wait_ready: bool = True, timeout: float = 120.0, **settings):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.wait_ready, self.timeout = wait_ready, timeout
        env = {k: v for k, v in os.environ.items() if not k.startswith("DRAPE_")}
        env.update({"DRAPE_BUNDLE": str(bundle), "DRAPE_LOG_FORMAT": "text", "DRAPE_LOG_LEVEL": "warning",
                    "DRAPE_THREADS": "1", "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "DRAPE_COVERAGE": "off"})
        env.update({f"DRAPE_{k.upper()}": str(v) for k, v in settings.items()})
        self.env = env
        self.proc: subprocess.Popen | None = None
        self._log = tempfile.TemporaryFile()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "LiveServer":
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "--host", "127.0.0.1", "--port",
                                      str(self.port)], env=self.env, cwd=ROOT, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.timeout
        path = "/readyz" if self.wait_ready else "/healthz"
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return self
            try:
                if httpx.get(self.url + path, timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"drape serve did not answer {path} within {self.timeout} s:\n{self.log()}")

    def __enter__(self) -> "LiveServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def terminate(self) -> None:
        """SIGTERM (what a container runtime sends)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def stop(self, timeout: float = 30.0) -> int | None:
        if self.proc is None:
            return None
        self.terminate()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.proc.returncode

    def log(self) -> str:
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")

    # ------------------------------------------------------------------ readings
    def rss_bytes(self) -> int:
        """Resident memory of the server process (Linux /proc)."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError("no VmRSS")

    def metric(self, name: str, headers: dict | None = None) -> float:
        """Sum of a Prometheus metric's samples (all labels)."""
        total = 0.0
        for line in httpx.get(self.url + "/metrics", headers=headers or {}, timeout=5).text.splitlines():
            if line.startswith(name) and (line[len(name)] in " {"):
                total += float(line.rsplit(" ", 1)[1])
        return total
