"""What the client raises: every failure is a `PlannerError`; an answer of 4xx or 5xx is a `ServiceError`
that carries the service's JSON error (`detail`, and for a 422 each `loc` and `msg`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import httpx


class PlannerError(Exception):
    """Anything the client could not do."""


class ConnectionFailed(PlannerError):
    """The service could not be reached, or the connection broke (the cause is chained)."""


class ScenarioInputError(PlannerError, ValueError):
    """A scenario argument the client cannot send (an unreadable file, not JSON, not an object)."""


class WaitTimeout(PlannerError, TimeoutError):
    """`wait(timeout)` passed before the plan ended; the plan goes on in the service."""


@dataclass(frozen=True)
class FieldError:
    """One entry of a 422: where (`loc`, e.g. ("body", "scenario", "dt")) and why."""

    loc: tuple[str | int, ...]
    msg: str
    type: str = ""

    def __str__(self) -> str:
        return f"{'.'.join(map(str, self.loc))}: {self.msg}"


class ServiceError(PlannerError):
    """The service answered with an error status; `detail` is its JSON `detail` as sent."""

    def __init__(self, status_code: int, detail: Any, method: str = "", url: str = ""):
        self.status_code = status_code
        self.detail = detail
        self.method = method
        self.url = url
        self.errors = [FieldError(tuple(e.get("loc", ())), str(e.get("msg", "")), str(e.get("type", "")))
                       for e in detail if isinstance(e, dict)] if isinstance(detail, list) else []
        reason = "; ".join(map(str, self.errors)) if self.errors else str(detail)
        super().__init__(f"{status_code} from {method} {url}: {reason}".replace("  ", " "))


class Unauthorized(ServiceError):
    """401: the service needs an API key and the client sent none, or a wrong one."""


class NotFound(ServiceError):
    """404: an unknown or expired plan id."""


class Conflict(ServiceError):
    """409: e.g. cancelling a plan that has already ended."""


class InvalidInput(ServiceError):
    """422 (each field in `errors`), 400, 413 or 415: the request itself was refused."""


class QueueFull(ServiceError):
    """429 on every attempt: the service's queue stayed full; `retry_after` is its last estimate (seconds)."""

    def __init__(self, status_code: int, detail: Any, method: str = "", url: str = "", retry_after: float | None = None,
                 attempts: int = 1):
        super().__init__(status_code, detail, method, url)
        self.retry_after = retry_after
        self.attempts = attempts
        self.args = (f"{self.args[0]} (gave up after {attempts} attempts)",)


BY_STATUS: dict[int, type[ServiceError]] = {400: InvalidInput, 401: Unauthorized, 404: NotFound, 409: Conflict,
                                            413: InvalidInput, 415: InvalidInput, 422: InvalidInput, 429: QueueFull}


def error_detail(response: httpx.Response) -> Any:
    """The `detail` of a JSON error answer; the body text for anything else (a proxy's HTML page, say)."""
    try:
        doc = response.json()
    except ValueError:
        return response.text.strip() or response.reason_phrase
    return doc.get("detail", doc) if isinstance(doc, dict) else doc


def service_error(response: httpx.Response, **extra: Any) -> ServiceError:
    """The exception for an error answer, of the class its status calls for."""
    cls = BY_STATUS.get(response.status_code, ServiceError)
    request = response.request
    return cls(response.status_code, error_detail(response), request.method, str(request.url), **extra)
