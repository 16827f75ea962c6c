"""``drape serve``: run the HTTP service with uvicorn.

    drape serve --bundle models/bundles/default --host 127.0.0.1 --port 8000

Flags override the ``DRAPE_*`` environment (service/settings.py); the settings are checked before
the server starts and a setting that cannot work stops it with a message naming the variable.
``--write-openapi FILE`` writes the OpenAPI document the app serves (openapi.yaml) and exits.

One worker (the default) runs in this process; on SIGTERM/SIGINT the service reports not-ready
for ``--drain-s`` seconds (so a load balancer stops sending), then uvicorn finishes the requests in
flight and exits.  With ``--workers N`` uvicorn starts N processes, each loading the bundle (the
thread settings are divided between them).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading

from .settings import Settings, SettingsError

#: flag -> environment variable
FLAGS = {"bundle": "DRAPE_BUNDLE", "backend": "DRAPE_BACKEND", "precision": "DRAPE_PRECISION",
         "threads": "DRAPE_THREADS", "workers": "DRAPE_WORKERS", "lanes": "DRAPE_LANES",
         "max_in_flight": "DRAPE_MAX_IN_FLIGHT", "max_body_bytes": "DRAPE_MAX_BODY_BYTES",
         "log_level": "DRAPE_LOG_LEVEL", "log_format": "DRAPE_LOG_FORMAT", "warmup": "DRAPE_WARMUP",
         "drain_s": "DRAPE_DRAIN_S", "cors_origins": "DRAPE_CORS_ORIGINS", "tcp_port": "DRAPE_TCP_PORT"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", help="model bundle folder (DRAPE_BUNDLE; default models/bundles/default)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--backend", choices=["auto", "cpu", "openvino", "cuda", "tensorrt"], help="DRAPE_BACKEND")
    p.add_argument("--precision", choices=["fp32", "int8", "fp16", "bf16"], help="DRAPE_PRECISION")
    p.add_argument("--threads", type=int, help="intra-op threads per lane (DRAPE_THREADS; 0 = share the CPUs)")
    p.add_argument("--workers", type=int, help="uvicorn worker processes (DRAPE_WORKERS)")
    p.add_argument("--lanes", type=int, help="concurrent inferences per process (DRAPE_LANES)")
    p.add_argument("--max-in-flight", type=int, help="admitted requests per process (DRAPE_MAX_IN_FLIGHT)")
    p.add_argument("--max-body-bytes", type=int, help="DRAPE_MAX_BODY_BYTES")
    p.add_argument("--cors-origins", help="comma-separated CORS origins (DRAPE_CORS_ORIGINS)")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"], help="DRAPE_LOG_LEVEL")
    p.add_argument("--log-format", choices=["json", "text"], help="DRAPE_LOG_FORMAT")
    p.add_argument("--warmup", choices=["background", "blocking", "off"], help="DRAPE_WARMUP")
    p.add_argument("--drain-s", type=float, help="seconds of not-ready before shutting down (DRAPE_DRAIN_S)")
    p.add_argument("--tcp-port", type=int, help="also serve the stream over plain TCP on this port (DRAPE_TCP_PORT; "
                   "its interface is --host unless DRAPE_TCP_HOST is set)")
    p.add_argument("--write-openapi", metavar="FILE", help="write the OpenAPI document (YAML) and exit")


def _apply_flags(args) -> None:
    for flag, env in FLAGS.items():
        v = getattr(args, flag, None)
        if v is not None:
            os.environ[env] = str(v)
    if getattr(args, "host", None) and "DRAPE_TCP_HOST" not in os.environ:  # the TCP stream beside HTTP
        os.environ["DRAPE_TCP_HOST"] = args.host


def run(args) -> int:
    if args.write_openapi:
        from .app import write_openapi

        print(write_openapi(args.write_openapi))
        return 0
    _apply_flags(args)
    try:
        settings = Settings().check()
    except SettingsError as e:
        print(f"drape serve: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # pydantic ValidationError: names the DRAPE_ variable's field
        print(f"drape serve: invalid settings: {e}", file=sys.stderr)
        return 2
    import uvicorn

    common = dict(host=args.host, port=args.port, log_level=settings.log_level, access_log=False,
                  timeout_graceful_shutdown=30, ws_max_size=settings.max_body_bytes,
                  ws_per_message_deflate=False)  # deflate of float32 clouds costs ~100 ms a frame, saves little
    if settings.log_format == "json":  # uvicorn's own lines in the same JSON shape as the service's
        common["log_config"] = {
            "version": 1, "disable_existing_loggers": False,
            "formatters": {"json": {"()": "service.logs.JsonFormatter"}},
            "handlers": {"stderr": {"class": "logging.StreamHandler", "formatter": "json", "stream": "ext://sys.stderr"}},
            "loggers": {"uvicorn": {"handlers": ["stderr"], "level": settings.log_level.upper(), "propagate": False},
                        "uvicorn.error": {"level": settings.log_level.upper()}}}
    if settings.workers > 1:
        uvicorn.run("service.app:create_app", factory=True, workers=settings.workers, **common)
        return 0
    from .app import create_app

    app = create_app(settings)
    state = app.state.drape

    class DrainingServer(uvicorn.Server):
        def handle_exit(self, sig, frame):
            if state.draining or settings.drain_s <= 0:
                state.draining = True
                return super().handle_exit(sig, frame)
            state.draining = True  # /readyz -> 503 while the load balancer notices
            threading.Timer(settings.drain_s, super().handle_exit, (sig, frame)).start()

    server = DrainingServer(uvicorn.Config(app, **common))
    server.run()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="drape serve", description="run the HTTP service")
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
