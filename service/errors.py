"""Refused requests and how they are answered.

:class:`ApiError` is the one exception a request may end with: an HTTP ``status``, a short
``error`` and a ``detail`` that says what was expected.  :func:`install_error_handlers` makes
every refusal -- ours, FastAPI's validation, Starlette's 404/405 -- a JSON body
``{"error": ..., "detail": ...}``; anything else is a bug and answers 500 with the request id.
"""

from __future__ import annotations

import json
import logging
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from .logs import request_id_var

log = logging.getLogger("drape.service")


class ApiError(Exception):
    """A request the service refuses: HTTP ``status``, a short ``error`` and a ``detail`` that says
    what was expected."""

    def __init__(self, status: int, error: str, detail: str = "", headers: dict | None = None):
        super().__init__(f"{error}: {detail}" if detail else error)
        self.status, self.error, self.detail, self.headers = status, error, detail, headers or {}

    def body(self) -> dict:
        return {"error": self.error, "detail": self.detail}


def bad(detail: str, error: str = "invalid request", status: int = 422) -> ApiError:
    """A 422 (by default) ApiError."""
    return ApiError(status, error, detail)


def error_response(e: ApiError) -> JSONResponse:
    return JSONResponse(e.body(), status_code=e.status, headers=e.headers)


async def _api_error(request: Request, e: ApiError):
    return error_response(e)


async def _validation(request: Request, e: RequestValidationError):
    parts = []
    for err in e.errors()[:5]:
        loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query", "path"))
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    return JSONResponse({"error": "invalid request", "detail": "; ".join(parts)}, status_code=422)


async def _http_error(request: Request, e: StarletteHTTPException):
    phrase = HTTPStatus(e.status_code).phrase.lower() if e.status_code in HTTPStatus._value2member_map_ else "error"
    detail = e.detail if isinstance(e.detail, str) else json.dumps(e.detail)
    if e.status_code == 404:
        detail = f"no route {request.method} {request.url.path}; see /openapi.json"
    elif e.status_code == 405:
        detail = f"{request.method} is not allowed on {request.url.path}"
    return JSONResponse({"error": phrase, "detail": detail}, status_code=e.status_code,
                        headers=getattr(e, "headers", None))


async def _internal(request: Request, e: Exception):
    log.exception("unhandled error")
    return JSONResponse({"error": "internal error", "detail": f"request id {request_id_var.get()}"}, status_code=500)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _internal)
