"""Container health check: GET /readyz on this container's server; exit 0 when it answers 200.

Standard library only (slim images have no curl).  The port is the last ``--port`` on PID 1's
command line (the image's ENTRYPOINT says 8000; ``docker run IMAGE --port 9000`` overrides it), or
the URL given as the first argument.
"""

import sys
import urllib.request


def port_of_pid1(default: int = 8000) -> int:
    try:
        argv = open("/proc/1/cmdline", "rb").read().split(b"\0")
    except OSError:
        return default
    ports = [argv[i + 1] for i in range(len(argv) - 1) if argv[i] == b"--port"]
    ports += [a.split(b"=", 1)[1] for a in argv if a.startswith(b"--port=")]
    return int(ports[-1]) if ports else default


def main() -> int:
    url = sys.argv[1] if len(sys.argv) > 1 else f"http://127.0.0.1:{port_of_pid1()}/readyz"
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return 0 if r.status == 200 else 1
    except Exception as e:  # 503 while warming up or draining, refused while starting
        print(f"not ready: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
