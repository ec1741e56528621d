"""The client's requests without I/O: what each call sends and how its answer is read, the scenario
argument, the API-key header, the 429 retry policy and the long-poll steps. `Client` and `AsyncClient`
only carry these over httpx."""

from __future__ import annotations

import email.utils
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

import planner.client.results as results
from planner.client.errors import ConnectionFailed, PlannerError, ScenarioInputError, WaitTimeout, service_error
from planner.client.sse import ServerSentEvent
from planner.scenario import Scenario

API_KEY_HEADER = "X-API-Key"  # the service also takes `Authorization: Bearer KEY`
JSON_TYPE = "application/json"  # the service refuses a JSON body sent as another type (415)
DEFAULT_TIMEOUT_S = 30.0  # connect, read and write timeout of one request beyond any time the server may hold it
DEFAULT_RETRIES = 3  # retries of a request answered 429 (queue full), each after the service's Retry-After
MAX_RETRY_WAIT_S = 60.0  # the longest single wait between retries (the service never asks for more)
FALLBACK_RETRY_WAIT_S = 1.0  # the wait when a 429 carries no usable Retry-After
LONG_POLL_S = 30.0  # one long-poll's wait; the service caps it at its PLANNER_MAX_WAIT_S
STREAM_READ_S = 60.0  # an event stream's read timeout at least: the service sends a keep-alive every 15 s
SOLVE_WAIT_FACTOR, SOLVE_WAIT_SLACK_S = 2.0, 10.0  # how long /v1/solve may hold its answer for a given timeout_s

ScenarioLike = Scenario | Mapping[str, Any] | str | os.PathLike


@dataclass(frozen=True)
class Call:
    """One request: `hold_s` is how long the server may hold its answer (None: as long as it likes)."""

    method: str
    path: str
    read: Callable[[Any], Any]
    json: Any = None
    params: dict[str, Any] | None = None
    hold_s: float | None = 0.0

    def timeout(self, base_s: float | None) -> httpx.Timeout:
        read = None if base_s is None or self.hold_s is None else base_s + self.hold_s
        return httpx.Timeout(base_s, read=read)


def scenario_json(scenario: ScenarioLike) -> dict[str, Any]:
    """The scenario as JSON: a `planner.Scenario`, a dict, or the path of a JSON file (a scenario, or a plan
    document with a `scenario`). Dicts go as they are: the service validates them against its own limits."""
    if isinstance(scenario, Scenario):
        return scenario.model_dump(mode="json")
    if isinstance(scenario, str | os.PathLike):
        try:
            data = json.loads(Path(scenario).read_text())
        except OSError as exc:
            raise ScenarioInputError(f"{scenario}: {exc.strerror}") from exc
        except ValueError as exc:
            raise ScenarioInputError(f"{scenario}: not valid JSON ({exc})") from exc
    elif isinstance(scenario, Mapping):
        data = dict(scenario)
    else:
        raise ScenarioInputError(f"scenario: expected a planner.Scenario, a dict or a path to a JSON file, "
                                 f"got {type(scenario).__name__}")
    if isinstance(data, dict) and "scenario" in data and "agents" not in data:
        data = data["scenario"]
    if not isinstance(data, dict):
        where = "" if isinstance(scenario, Mapping) else f" in {scenario}"
        raise ScenarioInputError(f"scenario{where}: expected a JSON object")
    return data


def encode(body: Any) -> dict[str, Any]:
    """The request's content and its type: JSON, with numpy arrays and scalars (a scenario built with numpy)
    as plain numbers; nothing for a request without a body."""
    if body is None:
        return {}
    try:
        content = json.dumps(body, default=_plain, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise ScenarioInputError(f"request body: {exc}") from exc
    return {"content": content, "headers": {"Content-Type": JSON_TYPE}}


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not a JSON value")


def plan_options(warm_start: bool | None, max_iterations: int | None, timeout_s: float | None) -> dict[str, Any]:
    """The options given; the service resolves the rest and shows them in its answer."""
    given = {"warm_start": warm_start, "max_iterations": max_iterations, "timeout_s": timeout_s}
    return {k: v for k, v in given.items() if v is not None}


def base_url(url: str | httpx.URL) -> httpx.URL:
    """The service's address, refused at once (PlannerError) unless it is an http(s) URL with a host."""
    try:
        parsed = httpx.URL(url)
    except (httpx.InvalidURL, TypeError) as exc:
        raise PlannerError(f"url {url!r}: {exc}") from exc
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise PlannerError(f"url {url!r}: expected http://HOST[:PORT] or https://HOST[:PORT]")
    return parsed


def headers(api_key: str | None) -> dict[str, str]:
    return {API_KEY_HEADER: api_key} if api_key else {}


def submit(scenario: ScenarioLike, options: dict[str, Any]) -> Call:
    return Call("POST", "/v1/plans", results.plan, {"scenario": scenario_json(scenario), "options": options})


def solve(scenario: ScenarioLike, options: dict[str, Any]) -> Call:
    timeout_s = options.get("timeout_s")
    hold = None if timeout_s is None else max(SOLVE_WAIT_FACTOR * timeout_s, timeout_s + SOLVE_WAIT_SLACK_S)
    return Call("POST", "/v1/solve", results.solved, {"scenario": scenario_json(scenario), "options": options},
                hold_s=hold)


def guess(scenario: ScenarioLike) -> Call:
    return Call("POST", "/v1/guess", results.guess_answer, {"scenario": scenario_json(scenario)})


def evaluate(scenario: ScenarioLike, states: Any, controls: Any) -> Call:
    """states: (N, T+1, nx); controls: (N, T, nu), numpy arrays or nested lists."""
    body = {"scenario": scenario_json(scenario), "states": np.asarray(states, dtype=float).tolist(),
            "controls": np.asarray(controls, dtype=float).tolist()}
    return Call("POST", "/v1/evaluate", results.metrics_answer, body)


def models() -> Call:
    return Call("GET", "/v1/models", results.catalog)


def sample(family: str, seed: int) -> Call:
    return Call("GET", "/v1/scenarios/sample", results.scenario, params={"family": family, "seed": seed})


def get_plan(plan_id: str, wait_s: float = 0.0) -> Call:
    params = {"wait": wait_s} if wait_s > 0 else None
    return Call("GET", f"/v1/plans/{plan_id}", results.plan, params=params, hold_s=wait_s)


def cancel(plan_id: str) -> Call:
    return Call("DELETE", f"/v1/plans/{plan_id}", results.plan)


def events_path(plan_id: str) -> str:
    return f"/v1/plans/{plan_id}/events"


def stream_timeout(base_s: float | None) -> httpx.Timeout:
    return httpx.Timeout(base_s, read=None if base_s is None else max(base_s, STREAM_READ_S))


def retry_after_s(response: httpx.Response) -> float | None:
    """Retry-After in seconds (delta-seconds or an HTTP date), None when absent or unreadable."""
    value = response.headers.get("retry-after", "").strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


@dataclass(frozen=True)
class RetryPolicy:
    retries: int = DEFAULT_RETRIES
    max_wait_s: float = MAX_RETRY_WAIT_S

    def delay(self, response: httpx.Response, attempt: int) -> float | None:
        """Seconds to wait before retrying after `attempt` (0-based), or None: answer now."""
        if response.status_code != httpx.codes.TOO_MANY_REQUESTS or attempt >= self.retries:
            return None
        given = retry_after_s(response)
        return min(self.max_wait_s, FALLBACK_RETRY_WAIT_S if given is None else given)


class Exchange:
    """One call's attempts: `after(response)` is the wait before the next attempt, or None once `answer()` is
    final (not a 429, or the retries are spent)."""

    def __init__(self, call: Call, policy: RetryPolicy):
        self.call, self.policy = call, policy
        self.attempts = 0
        self.response: httpx.Response | None = None

    def after(self, response: httpx.Response) -> float | None:
        self.attempts += 1
        self.response = response
        return self.policy.delay(response, self.attempts - 1)

    def answer(self) -> Any:
        assert self.response is not None, "answer() before any response"
        return answer(self.call, self.response, self.attempts)


def answer(call: Call, response: httpx.Response, attempts: int) -> Any:
    """The typed answer, or the service's error as an exception."""
    if response.is_error:
        extra = {"retry_after": retry_after_s(response), "attempts": attempts} if response.status_code == 429 else {}
        raise service_error(response, **extra)
    return read(call.read, response)


def read(parse: Callable[[Any], Any], response: httpx.Response) -> Any:
    """`parse` of the answer's JSON; an answer this client cannot read is a PlannerError that says so."""
    request = response.request
    return _parsed(lambda: parse(response.json()), f"the answer to {request.method} {request.url}")


def read_event(frame: ServerSentEvent | None) -> results.PlanEvent | None:
    """The typed event a completed frame carries (None: no frame yet, or an event this client does not know)."""
    return None if frame is None else _parsed(lambda: results.event(frame), f"the {frame.event!r} event")


def _parsed(parse: Callable[[], Any], what: str) -> Any:
    try:
        return parse()
    except (KeyError, TypeError, ValueError) as exc:
        raise PlannerError(f"unexpected content in {what}: {type(exc).__name__}: {exc}") from exc


def unreachable(exc: httpx.TransportError, base_url: httpx.URL) -> ConnectionFailed:
    return ConnectionFailed(f"cannot reach the planner service at {base_url}: {type(exc).__name__}: {exc}".rstrip(": "))


def next_wait(deadline: float | None, plan: results.PlanResource) -> float:
    """The next long-poll's wait until `deadline` (time.monotonic), or WaitTimeout once it has passed."""
    if deadline is None:
        return LONG_POLL_S
    left = deadline - time.monotonic()
    if left <= 0:
        raise WaitTimeout(f"plan {plan.id} is still {plan.status} after the wait")
    return min(LONG_POLL_S, left)


def wait_deadline(timeout: float | None) -> float | None:
    return None if timeout is None else time.monotonic() + timeout
