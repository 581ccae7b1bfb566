"""HTTP problems: every error leaves as ``{"error": {"code", "message", "field"}}``.

``field`` names the offending input the way the backend does: ``factors[3].pose.q_wxyz`` for a body field,
the parameter name (``robot``, ``format``) for a query or path parameter, None when no one input is to blame.
"""

from __future__ import annotations

import logging

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from backend import errors
from backend.manager import HostUnavailableError
from backend.validation import as_posegraph_error

log = logging.getLogger(__name__)

# First match wins, so subclasses come before their parents.
STATUS_BY_ERROR: tuple[tuple[type[errors.PosegraphError], int], ...] = (
    (HostUnavailableError, 503),
    (errors.StorageError, 503),
    (errors.DatasetUnavailableError, 404),
    (errors.NotFoundError, 404),
    (errors.ConflictError, 409),
    (errors.OptimizationError, 422),
    (errors.InputError, 422),  # FormatError, UnknownKeyError, NotAnchoredError too
)


class RequestTooLarge(errors.PosegraphError):
    code = "request_too_large"


class Unauthorized(errors.PosegraphError):
    code = "unauthorized"


class Forbidden(errors.PosegraphError):
    code = "forbidden"


def error_body(code: str, message: str, field: str | None = None) -> bytes:
    return orjson.dumps({"error": {"code": code, "message": message, "field": field}})


def error_response(status: int, code: str, message: str, field: str | None = None,
                   headers: dict[str, str] | None = None) -> Response:
    return Response(error_body(code, message, field), status_code=status, media_type="application/json",
                    headers=headers)


def status_of(exc: errors.PosegraphError) -> int:
    if isinstance(exc, Unauthorized):
        return 401
    if isinstance(exc, Forbidden):
        return 403
    if isinstance(exc, RequestTooLarge):
        return 413
    for cls, status in STATUS_BY_ERROR:
        if isinstance(exc, cls):
            return status
    return 422


def _validation_problem(exc: RequestValidationError) -> tuple[str, str, str | None]:
    problems = exc.errors()
    if problems and problems[0].get("type") == "json_invalid":
        reason = (problems[0].get("ctx") or {}).get("error", problems[0].get("msg"))
        return "invalid_json", f"the body is not valid JSON ({reason})", None
    error = as_posegraph_error(problems)
    return error.code, error.message, error.field


async def _posegraph_error(request: Request, exc: errors.PosegraphError) -> Response:
    status = status_of(exc)
    headers = {"Retry-After": "1"} if status == 503 else None
    if isinstance(exc, Unauthorized):
        headers = {"WWW-Authenticate": "Bearer"}
    return error_response(status, exc.code, exc.message, exc.field, headers)


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    code, message, field = _validation_problem(exc)
    return error_response(422, code, message, field)


_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 406: "not_acceptable", 413: "request_too_large",
               415: "unsupported_media_type", 422: "invalid_input"}


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    code = _HTTP_CODES.get(exc.status_code, "http_error")
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 404 and message == "Not Found":
        message = f"no resource at {request.url.path}"
    return error_response(exc.status_code, code, message, None, dict(exc.headers or {}) or None)


async def _unexpected(request: Request, exc: Exception) -> Response:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(500, "internal_error", "internal server error (logged); please report it")


def install(app: FastAPI) -> None:
    app.add_exception_handler(errors.PosegraphError, _posegraph_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
