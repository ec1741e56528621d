"""The asyncio client: `AsyncClient(url)` and the `AsyncPlanHandle` of a submitted plan; the same calls,
answers and errors as `Client`."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import httpx

import planner.client.protocol as protocol
import planner.client.results as results
from planner.client.errors import service_error
from planner.client.protocol import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S, MAX_RETRY_WAIT_S, Call, ScenarioLike
from planner.client.sse import SSEDecoder
from planner.client.sync import PlanView
from planner.guesses import Guess
from planner.metrics import Metrics
from planner.scenario import Scenario


class AsyncClient:
    """As `planner.client.Client`, with coroutines; use `async with AsyncClient(url) as c:`."""

    def __init__(self, url: str, api_key: str | None = None, timeout: float | None = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES, max_retry_wait_s: float = MAX_RETRY_WAIT_S,
                 transport: httpx.AsyncBaseTransport | None = None):
        self.timeout = timeout
        self.policy = protocol.RetryPolicy(retries, max_retry_wait_s)
        self._http = httpx.AsyncClient(base_url=protocol.base_url(url), headers=protocol.headers(api_key),
                                       timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def send(self, call: Call) -> Any:
        """One call, retried while the service answers 429."""
        exchange = protocol.Exchange(call, self.policy)
        while (delay := exchange.after(await self._request(call))) is not None:
            await asyncio.sleep(delay)
        return exchange.answer()

    async def _request(self, call: Call) -> httpx.Response:
        try:
            return await self._http.request(call.method, call.path, params=call.params, **protocol.encode(call.json),
                                            timeout=call.timeout(self.timeout))
        except httpx.TransportError as exc:
            raise protocol.unreachable(exc, self._http.base_url) from exc

    async def submit(self, scenario: ScenarioLike, *, warm_start: bool | None = None, max_iterations: int | None = None,
                     timeout_s: float | None = None) -> AsyncPlanHandle:
        options = protocol.plan_options(warm_start, max_iterations, timeout_s)
        return AsyncPlanHandle(self, await self.send(protocol.submit(scenario, options)))

    async def plan(self, plan_id: str) -> AsyncPlanHandle:
        return AsyncPlanHandle(self, await self.send(protocol.get_plan(plan_id)))

    async def solve(self, scenario: ScenarioLike, *, warm_start: bool | None = None, max_iterations: int | None = None,
                    timeout_s: float | None = None) -> results.Solved:
        return await self.send(protocol.solve(scenario, protocol.plan_options(warm_start, max_iterations, timeout_s)))

    async def guess(self, scenario: ScenarioLike) -> Guess:
        return await self.send(protocol.guess(scenario))

    async def evaluate(self, scenario: ScenarioLike, states: Any, controls: Any) -> Metrics:
        return await self.send(protocol.evaluate(scenario, states, controls))

    async def models(self) -> results.ModelCatalog:
        return await self.send(protocol.models())

    async def sample(self, family: str = "di2d-1", seed: int = 0) -> Scenario:
        return await self.send(protocol.sample(family, seed))

    async def stream(self, plan_id: str) -> AsyncIterator[results.PlanEvent]:
        try:
            async with self._http.stream("GET", protocol.events_path(plan_id),
                                         timeout=protocol.stream_timeout(self.timeout)) as r:
                if r.is_error:
                    await r.aread()
                    raise service_error(r)
                decoder = SSEDecoder()
                async for line in r.aiter_lines():
                    event = protocol.read_event(decoder.feed(line))
                    if event is not None:
                        yield event
        except httpx.TransportError as exc:
            raise protocol.unreachable(exc, self._http.base_url) from exc


class AsyncPlanHandle(PlanView):
    """As `planner.client.PlanHandle`, with coroutines; `events()` is an async iterator."""

    def __init__(self, client: AsyncClient, plan: results.PlanResource):
        self.client = client
        self.plan = plan

    async def refresh(self) -> results.PlanResource:
        self.plan = await self.client.send(protocol.get_plan(self.id))
        return self.plan

    async def wait(self, timeout: float | None = None) -> results.PlanResource:
        deadline = protocol.wait_deadline(timeout)
        while not self.plan.status.terminal:
            self.plan = await self.client.send(protocol.get_plan(self.id, protocol.next_wait(deadline, self.plan)))
        return self.plan

    def events(self) -> AsyncIterator[results.PlanEvent]:
        return self.client.stream(self.id)

    async def cancel(self) -> results.PlanResource:
        self.plan = await self.client.send(protocol.cancel(self.id))
        return self.plan
