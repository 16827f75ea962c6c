"""The HTTP floor under a binary frame (docs/PERFORMANCE.md, round 9): a bare FastAPI app on uvicorn
(the service's stack, none of its code) answering a 164,616-byte POST (Anny's vertices) with the
default answer's 1,197,775 bytes (47,911 points x 25) or 479,110 (x 10, what a compact layout would
send), from a keep-alive bare-socket client; the two alternate, 600 requests.

    .venv/bin/python scripts/transport_floor.py
"""
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

APP = '''
from fastapi import FastAPI, Request
from fastapi.responses import Response
app = FastAPI()
BIG = bytes(47911 * 25)
SMALL = bytes(47911 * 10)
@app.post("/big")
async def big(request: Request):
    await request.body()
    return Response(BIG, media_type="application/octet-stream")
@app.post("/small")
async def small(request: Request):
    await request.body()
    return Response(SMALL, media_type="application/octet-stream")
'''


def post(s: socket.socket, path: str, body: bytes) -> int:
    s.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
              f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += s.recv(65536)
    head, _, rest = buf.partition(b"\r\n\r\n")
    n = int([h for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")][0].split(b":")[1])
    out = bytearray(n)
    mv, got = memoryview(out), len(rest)
    mv[:got] = rest
    while got < n:
        got += s.recv_into(mv[got:])
    return n


def main() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "floor_app.py").write_text(APP)
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "floor_app:app", "--port", str(port),
                                 "--log-level", "warning"], cwd=d)
        try:
            deadline = time.monotonic() + 30
            while True:
                try:
                    s = socket.create_connection(("127.0.0.1", port))
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            body = np.zeros((13718, 3), "<f4").tobytes()
            for _ in range(20):
                post(s, "/big", body), post(s, "/small", body)
            res = {"/big": [], "/small": []}
            for i in range(600):
                p = "/big" if i % 2 == 0 else "/small"
                t0 = time.perf_counter()
                n = post(s, p, body)
                res[p].append((time.perf_counter() - t0) * 1e3)
            for p, v in res.items():
                print(f"{p}: {n if p == '/small' else 47911 * 25} bytes answered, round trip median "
                      f"{np.median(v):.3f} ms, p10 {np.percentile(v, 10):.3f} ms")
            s.close()
        finally:
            proc.terminate()
            proc.wait(10)


if __name__ == "__main__":
    main()
