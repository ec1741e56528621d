"""Heavy request work off the event loop: a large scenario's guess and metrics run in a worker thread
(Starlette's thread pool), so that one large request never holds up the instant answers of the others."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from starlette.concurrency import run_in_threadpool

from planner import Scenario

# Agent time steps (agents x horizon) from which a request's guess and metrics go to a thread: below it
# they take about as long as the hand-off itself, so small scenarios keep being answered on the loop.
OFFLOAD_MIN_AGENT_STEPS = 1000

T = TypeVar("T")


def is_heavy(scenario: Scenario) -> bool:
    return scenario.n_agents * scenario.horizon >= OFFLOAD_MIN_AGENT_STEPS


async def sized(scenario: Scenario, fn: Callable[..., T], *args, **kwargs) -> T:
    """`fn(*args, **kwargs)`: in a worker thread for a heavy scenario, else right here on the loop."""
    if is_heavy(scenario):
        return await run_in_threadpool(fn, *args, **kwargs)
    return fn(*args, **kwargs)
