"""Answer bodies, encoded with orjson (`service.jsonio`): JSON responses, the plan resource, SSE frames."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from fastapi.responses import Response

from service import jsonio

JSON = "application/json"
TIME_PRECISION = "milliseconds"


def json_response(doc: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(jsonio.dumps(doc), status_code=status, media_type=JSON, headers=headers)


def iso(t: float) -> str:
    """A UNIX time as ISO 8601 UTC with a Z."""
    return datetime.fromtimestamp(t, UTC).isoformat(timespec=TIME_PRECISION).replace("+00:00", "Z")


def fragment(text: str | None) -> Any:
    """Stored JSON text embedded as-is (None for a missing section)."""
    return jsonio.fragment(text) if text else None


def resource(row: dict[str, Any], first_feasible: bytes | None = None) -> bytes:
    """The plan resource from a store row, embedding the stored JSON as-is; first_feasible: the encoded first
    feasible plan of a running job (`service.jobs.Job.running_feasible`)."""
    return jsonio.dumps({
        "id": row["id"],
        "status": row["status"],
        "created": iso(row["created"]),
        "updated": iso(row["updated"]),
        "scenario": fragment(row["scenario"]),
        "options": fragment(row["options"]),
        "guess": fragment(row["guess"]),
        "first_feasible": fragment(first_feasible),
        "refined": fragment(row["refined"]),
        "timings": fragment(row["timings"]),
        "error": row["error"],
    })


def sse(event: str, data: bytes | str) -> bytes:
    """One Server-Sent Events frame."""
    if isinstance(data, str):
        data = data.encode()
    return b"event: " + event.encode() + b"\ndata: " + data + b"\n\n"
