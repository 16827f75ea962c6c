"""A small async load generator (httpx) for the reliability tests and ``make soak``: N clients,
each with its own keep-alive connection, posting a raw float32 body back to back for a while.

    stats = run_load(url, body, clients=8, seconds=60)
    stats["sent"], stats["failures"], stats["status"], stats["p50_ms"], stats["p95_ms"]

A failure is a transport error (reset, timeout) or a status other than 200 (503 is counted apart
as ``busy`` when ``busy_ok``: the admission limit answering, as designed).
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter

import httpx
import numpy as np

BINARY = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}


def _pct(xs: list[float], q: float) -> float | None:
    return round(float(np.percentile(xs, q)) * 1e3, 1) if xs else None


async def _client(url, body, until, headers, lat, status, errors, busy_ok, retry_after):
    async with httpx.AsyncClient(timeout=120) as c:
        while time.monotonic() < until:
            t0 = time.perf_counter()
            try:
                r = await c.post(url, content=body, headers=headers)
            except httpx.HTTPError as e:
                errors.append(f"{type(e).__name__}: {e}")
                continue
            dt = time.perf_counter() - t0
            status[r.status_code] += 1
            if r.status_code == 200:
                lat.append(dt)
            elif r.status_code == 503 and busy_ok:
                retry_after.append(r.headers.get("retry-after"))
                await asyncio.sleep(0.05)


async def load(url: str, body: bytes, clients: int = 8, seconds: float = 60.0, headers: dict | None = None,
               busy_ok: bool = False) -> dict:
    lat: list[float] = []
    status: Counter = Counter()
    errors: list[str] = []
    retry_after: list = []
    until = time.monotonic() + seconds
    t0 = time.perf_counter()
    await asyncio.gather(*[_client(url, body, until, {**BINARY, **(headers or {})}, lat, status, errors, busy_ok,
                                   retry_after) for _ in range(clients)])
    wall = time.perf_counter() - t0
    sent = sum(status.values()) + len(errors)
    failures = len(errors) + sum(n for s, n in status.items() if s != 200 and not (busy_ok and s == 503))
    return {"clients": clients, "seconds": round(wall, 1), "sent": sent, "ok": status[200], "failures": failures,
            "busy_503": status[503], "server_errors_5xx": sum(n for s, n in status.items() if s >= 500 and s != 503),
            "status": {str(k): v for k, v in sorted(status.items())}, "errors": errors[:5],
            "retry_after": sorted({str(x) for x in retry_after}),
            "p50_ms": _pct(lat, 50), "p95_ms": _pct(lat, 95), "rps": round(status[200] / wall, 2) if wall else None}


def run_load(*args, **kw) -> dict:
    return asyncio.run(load(*args, **kw))


async def burst(url: str, body: bytes, n: int, headers: dict | None = None) -> list[tuple[int, dict, float]]:
    """``n`` requests at the same moment, each on its own connection: (status, headers, seconds)."""
    async def one():
        async with httpx.AsyncClient(timeout=120) as c:
            t0 = time.perf_counter()
            r = await c.post(url, content=body, headers={**BINARY, **(headers or {})})
            return r.status_code, dict(r.headers), time.perf_counter() - t0
    return await asyncio.gather(*[one() for _ in range(n)])
