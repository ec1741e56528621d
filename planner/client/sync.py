"""The blocking client: `Client(url)` and the `PlanHandle` of a submitted plan."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx

import planner.client.protocol as protocol
import planner.client.results as results
from planner.client.errors import service_error
from planner.client.protocol import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S, MAX_RETRY_WAIT_S, Call, ScenarioLike
from planner.client.sse import SSEDecoder
from planner.guesses import Guess
from planner.metrics import Metrics
from planner.scenario import Scenario


class Client:
    """A planner service at `url`. `api_key` is sent as X-API-Key; a request answered 429 (queue full) is
    retried up to `retries` times after the service's Retry-After (at most `max_retry_wait_s` each), then
    raises `QueueFull`. Errors are `PlannerError`s; answers are typed (see `planner.client.results`)."""

    def __init__(self, url: str, api_key: str | None = None, timeout: float | None = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES, max_retry_wait_s: float = MAX_RETRY_WAIT_S,
                 transport: httpx.BaseTransport | None = None):
        self.timeout = timeout
        self.policy = protocol.RetryPolicy(retries, max_retry_wait_s)
        self._http = httpx.Client(base_url=protocol.base_url(url), headers=protocol.headers(api_key), timeout=timeout,
                                  transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def send(self, call: Call) -> Any:
        """One call, retried while the service answers 429."""
        exchange = protocol.Exchange(call, self.policy)
        while (delay := exchange.after(self._request(call))) is not None:
            time.sleep(delay)
        return exchange.answer()

    def _request(self, call: Call) -> httpx.Response:
        try:
            return self._http.request(call.method, call.path, params=call.params, **protocol.encode(call.json),
                                      timeout=call.timeout(self.timeout))
        except httpx.TransportError as exc:
            raise protocol.unreachable(exc, self._http.base_url) from exc

    def submit(self, scenario: ScenarioLike, *, warm_start: bool | None = None, max_iterations: int | None = None,
               timeout_s: float | None = None) -> PlanHandle:
        """Plan a scenario: the guess at once (`handle.guess`), the refined plan later (`handle.wait()`)."""
        options = protocol.plan_options(warm_start, max_iterations, timeout_s)
        return PlanHandle(self, self.send(protocol.submit(scenario, options)))

    def plan(self, plan_id: str) -> PlanHandle:
        """The handle of a plan submitted earlier."""
        return PlanHandle(self, self.send(protocol.get_plan(plan_id)))

    def solve(self, scenario: ScenarioLike, *, warm_start: bool | None = None, max_iterations: int | None = None,
              timeout_s: float | None = None) -> results.Solved:
        """Guess and refined plan in one blocking call."""
        return self.send(protocol.solve(scenario, protocol.plan_options(warm_start, max_iterations, timeout_s)))

    def guess(self, scenario: ScenarioLike) -> Guess:
        return self.send(protocol.guess(scenario))

    def evaluate(self, scenario: ScenarioLike, states: Any, controls: Any) -> Metrics:
        """Metrics of any plan: states (N, T+1, nx), controls (N, T, nu)."""
        return self.send(protocol.evaluate(scenario, states, controls))

    def models(self) -> results.ModelCatalog:
        return self.send(protocol.models())

    def sample(self, family: str = "di2d-1", seed: int = 0) -> Scenario:
        return self.send(protocol.sample(family, seed))

    def stream(self, plan_id: str) -> Iterator[results.PlanEvent]:
        """The plan's events: a `GuessEvent`, a `FeasibleEvent` when the refiner has its first feasible plan while
        the stream is open, then a `RefinedEvent` or a `FailedEvent`; then the stream ends."""
        try:
            with self._http.stream("GET", protocol.events_path(plan_id), timeout=protocol.stream_timeout(self.timeout)) as r:
                if r.is_error:
                    r.read()
                    raise service_error(r)
                decoder = SSEDecoder()
                for line in r.iter_lines():
                    event = protocol.read_event(decoder.feed(line))
                    if event is not None:
                        yield event
        except httpx.TransportError as exc:
            raise protocol.unreachable(exc, self._http.base_url) from exc


class PlanView:
    """What a handle knows without asking: the latest plan resource it has seen, its id, guess and status."""

    plan: results.PlanResource

    @property
    def id(self) -> str:
        return self.plan.id

    @property
    def guess(self) -> Guess | None:
        return self.plan.guess

    @property
    def status(self) -> results.JobStatus:
        return self.plan.status

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.id} {self.status}>"


class PlanHandle(PlanView):
    """A submitted plan: `id`, `guess` (at once), `plan` (the latest resource), `wait()`, `events()`, `cancel()`."""

    def __init__(self, client: Client, plan: results.PlanResource):
        self.client = client
        self.plan = plan

    def refresh(self) -> results.PlanResource:
        self.plan = self.client.send(protocol.get_plan(self.id))
        return self.plan

    def wait(self, timeout: float | None = None) -> results.PlanResource:
        """Long-poll until the plan ends (succeeded, failed or cancelled); `WaitTimeout` after `timeout` s."""
        deadline = protocol.wait_deadline(timeout)
        while not self.plan.status.terminal:
            self.plan = self.client.send(protocol.get_plan(self.id, protocol.next_wait(deadline, self.plan)))
        return self.plan

    def events(self) -> Iterator[results.PlanEvent]:
        return self.client.stream(self.id)

    def cancel(self) -> results.PlanResource:
        """Cancel the plan if queued or running (`Conflict` if it has already ended)."""
        self.plan = self.client.send(protocol.cancel(self.id))
        return self.plan
