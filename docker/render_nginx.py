"""Render docker/nginx.conf for another host: only the lines marked ``# @name`` change.

docker/compose.yaml uses nginx.conf as it is (Docker DNS, service name ``drape``).  The load-balancer
test (tests/test_deploy.py) and the compose test override (docker/compose.test.yaml, host network)
run the same file with replicas on loopback ports:

    python3 docker/render_nginx.py --listen 127.0.0.1:18080 --upstream 127.0.0.1:18081 \
        --upstream 127.0.0.1:18082 --prefix /tmp/nginx-test > /tmp/nginx-test/nginx.conf

Everything else -- keepalive, WebSocket upgrade, body limit, timeouts, retries -- is the file itself.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

CONF = Path(__file__).with_name("nginx.conf")
MARK = re.compile(r"^(\s*)(.*?);\s*#\s*@(\w+)\s*$")


def render(text: str, listen: str, upstreams: list[str], prefix: str | None = None,
           user: str | None = None, resolver: str | None = None, access_log: str | None = None) -> str:
    """The config with its marked lines replaced.

    Args:
        listen: ``host:port`` nginx listens on.
        upstreams: ``host:port`` of each replica (static servers: no DNS needed).
        prefix: a writable folder for the pid file and temp files (a non-root or test nginx).
        user: the worker user line (None: dropped, nginx's default).
        resolver: a resolver address (None: dropped; static upstreams need none).
        access_log: where the access log goes (default: unchanged).
    """
    seen, out = set(), []
    for line in text.splitlines():
        m = MARK.match(line)
        if not m:
            out.append(line)
            continue
        ind, name = m.group(1), m.group(3)
        seen.add(name)
        if name == "user":
            if user:
                out.append(f"{ind}user {user};")
        elif name == "pid":
            out.append(f"{ind}pid {prefix}/nginx.pid;" if prefix else line)
        elif name == "resolver":
            if resolver:
                out.append(f"{ind}resolver {resolver} valid=5s ipv6=off;")
            if prefix:  # temp files in the http context, next to the resolver line
                for t in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"):
                    out.append(f"{ind}{t}_temp_path {prefix}/{t}_temp;")
        elif name == "upstream":
            out += [f"{ind}server {u} max_fails=1 fail_timeout=5s;" for u in upstreams]
        elif name == "listen":
            out.append(f"{ind}listen {listen};")
        elif name == "access_log":
            out.append(f"{ind}access_log {access_log} drape;" if access_log else line)
        else:
            raise ValueError(f"unknown marker @{name} in nginx.conf")
    missing = {"user", "pid", "resolver", "upstream", "listen", "access_log"} - seen
    if missing:
        raise ValueError(f"nginx.conf lost its markers {sorted(missing)}")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True)
    p.add_argument("--upstream", action="append", required=True)
    p.add_argument("--prefix")
    p.add_argument("--user")
    p.add_argument("--resolver")
    p.add_argument("--access-log")
    p.add_argument("--conf", type=Path, default=CONF)
    a = p.parse_args(argv)
    sys.stdout.write(render(a.conf.read_text(), a.listen, a.upstream, a.prefix, a.user, a.resolver, a.access_log))
    return 0


if __name__ == "__main__":
    sys.exit(main())
