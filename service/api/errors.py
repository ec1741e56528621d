"""Error answers: validation errors as `{"detail": [{"loc", "msg", "type"}]}` (400 for a body that is not
JSON), and a plain 500 for anything unexpected (logged, never a traceback to the client)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler, request_validation_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.api.schemas import ErrorAnswer, ValidationErrorAnswer

log = logging.getLogger("service")

JSON_INVALID = "json_invalid"
BODY = "body"

UNAUTHORIZED_DOC = {401: {"model": ErrorAnswer, "description": "API key missing or wrong (when one is set)"}}
BODY_ERRORS = {  # the documented answers of every route with a body
    400: {"model": ErrorAnswer, "description": "body is not JSON"},
    413: {"model": ErrorAnswer, "description": "body too large"},
    422: {"model": ValidationErrorAnswer, "description": "invalid input; `loc` is the field path"},
}


def error_items(errors: Iterable[Mapping[str, Any]], prefix: tuple = ()) -> list[dict[str, Any]]:
    """pydantic's structured errors as the API's items: field path, reason, error type."""
    return [{"loc": [*prefix, *e["loc"]], "msg": e["msg"], "type": e["type"]} for e in errors]


def unprocessable(loc: list[str | int], msg: str) -> HTTPException:
    """422 naming the field at `loc` (e.g. ["body", "states"]) and the reason."""
    return HTTPException(422, [{"loc": loc, "msg": msg, "type": "value_error"}])


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    errors = exc.errors()
    invalid = next((e for e in errors if e["type"] == JSON_INVALID), None)
    if invalid is not None:
        reason = (invalid.get("ctx") or {}).get("error", invalid["msg"])
        return JSONResponse({"detail": f"request body is not valid JSON: {reason}"}, status_code=400)
    if errors and all(e["loc"][:1] == (BODY,) for e in errors):
        return JSONResponse({"detail": error_items(errors)}, status_code=422)
    return await request_validation_exception_handler(request, exc)  # query and path parameters: FastAPI's own


HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the request's path answers (Starlette's own 405 names only the first
    matching route's: GET of /v1/plans/{id}, without DELETE)."""
    routes = request.app.router.routes
    return [method for method in HTTP_METHODS
            if any(route.matches({**request.scope, "method": method})[0] == Match.FULL for route in routes)]


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    if exc.status_code == 405:
        exc = StarletteHTTPException(405, exc.detail, headers={**(exc.headers or {}),
                                                               "Allow": ", ".join(allowed_methods(request))})
    return await http_exception_handler(request, exc)


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal error; see the service log"}, status_code=500)


def install(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _internal_error)
