"""Checks every /v1 request passes before FastAPI reads its body: the API key, the body size, the body type.

A JSON body must be declared `application/json` (415 otherwise): a browser sends a cross-site POST
without asking the service first (a CORS "simple" request) only as text/plain, a form or with no type at
all, so refusing those keeps web pages from driving a service that has no API key.

FastAPI reads and parses a typed body before any dependency runs, so an `Annotated` dependency could
neither refuse a client without the key before its body is read nor stop a body past `max_body_bytes`
while it streams in. `GuardedRoute` (FastAPI's custom-route hook, which runs after routing, so metrics
still see the route template) does both first, hands the endpoint a request that replays the body it read,
and makes the service's validation context current while FastAPI validates the typed body.
"""

from __future__ import annotations

import email.message
import secrets
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.routing import APIRoute
from pydantic import SecretStr
from starlette.datastructures import Headers
from starlette.types import Message

from service.api.deps import API_KEY_SCHEMES
from service.api.encoding import JSON
from service.api.errors import UNAUTHORIZED_DOC
from service.api.schemas import VALIDATION_CONTEXT

V1_PREFIX = "/v1"
BEARER = "bearer "
UNAUTHORIZED = "missing or invalid API key: send it as X-API-Key or Authorization: Bearer"


def api_key_given(headers: Headers) -> str | None:
    """The key a request carries: X-API-Key, else an `Authorization: Bearer` token."""
    key = headers.get("x-api-key")
    if key is not None:
        return key
    auth = headers.get("authorization", "")
    return auth[len(BEARER):] if auth.lower().startswith(BEARER) else None


def check_api_key(expected: SecretStr | None, headers: Headers) -> None:
    """401 unless no key is configured or the request carries it (compared in constant time)."""
    if expected is None:
        return
    given = api_key_given(headers)
    if given is None or not secrets.compare_digest(given.encode(), expected.get_secret_value().encode()):
        raise HTTPException(401, UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"})


async def read_limited(request: Request, limit: int) -> bytes:
    """The raw body, refused with 413 past `limit` bytes (declared Content-Length or streamed bytes)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"request body of {int(declared)} bytes exceeds the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"request body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _is_json_type(content_type: str) -> bool:
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (subtype == "json" or subtype.endswith("+json"))


def _replaying(request: Request, body: bytes) -> Request:
    """A request on the same scope whose receive hands out `body` once, then the client's next messages
    (a disconnect, which streaming answers listen for)."""
    sent = False

    async def receive() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await request.receive()

    return Request(request.scope, receive)


class GuardedRoute(APIRoute):
    """An APIRoute that checks the API key (401), reads the body within the limit (413), refuses an empty
    body (400) and one not declared JSON (415), then runs the endpoint."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        endpoint = super().get_route_handler()
        body_model = self.body_field.field_info.annotation if self.body_field is not None else None

        async def guarded(request: Request) -> Response:
            settings = request.app.state.svc.settings
            check_api_key(settings.api_key, request.headers)
            body = await read_limited(request, settings.max_body_bytes)
            if body_model is not None:
                if not body.strip():
                    raise HTTPException(400, f"request body is empty: expected a JSON object ({body_model.__name__})")
                content_type = request.headers.get("content-type")
                if not content_type or not _is_json_type(content_type):
                    raise HTTPException(415, f"request body must be sent as Content-Type: {JSON} "
                                             f"(got {content_type or 'none'})")
            token = VALIDATION_CONTEXT.set(settings.validation_context)
            try:
                return await endpoint(_replaying(request, body))
            finally:
                VALIDATION_CONTEXT.reset(token)

        return guarded


def guarded_router(resource: str = "", **kwargs: Any) -> APIRouter:
    """The APIRouter of a /v1 resource: every route a GuardedRoute, the API-key schemes and their 401
    documented. The full prefix is the router's own, so route templates (metrics labels) are whole paths."""
    return APIRouter(prefix=V1_PREFIX + resource, route_class=GuardedRoute, dependencies=API_KEY_SCHEMES,
                     responses=UNAUTHORIZED_DOC, **kwargs)
