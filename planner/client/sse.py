"""A Server-Sent Events parser (the WHATWG "event stream" interpretation), fed one decoded line at a time:
`event:` names the event, `data:` lines join with newlines, `id:` and `retry:` are kept, lines starting with
`:` are comments (the service's keep-alives), a blank line dispatches. No I/O: the clients feed it lines."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_EVENT = "message"  # the type of an event without an `event:` field


@dataclass(frozen=True)
class ServerSentEvent:
    event: str
    data: str
    id: str = ""
    retry_ms: int | None = None


class SSEDecoder:
    """`feed(line)` returns the event a blank line completes, else None."""

    def __init__(self) -> None:
        self._event = ""
        self._data: list[str] = []
        self._last_id = ""
        self._retry: int | None = None

    def feed(self, line: str) -> ServerSentEvent | None:
        line = line.rstrip("\r\n")
        if not line:
            return self._dispatch()
        if line.startswith(":"):
            return None
        field, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if field == "event":
            self._event = value
        elif field == "data":
            self._data.append(value)
        elif field == "id" and "\0" not in value:
            self._last_id = value
        elif field == "retry" and value.isdigit():
            self._retry = int(value)
        return None

    def _dispatch(self) -> ServerSentEvent | None:
        event, data = self._event or DEFAULT_EVENT, self._data
        self._event, self._data = "", []
        if not data:
            return None
        return ServerSentEvent(event, "\n".join(data), self._last_id, self._retry)
