"""A deliberately slow refinement for the service tests: plans whose scenario carries the marker time step
sleep in their worker until the service asks them to stop (cancel, timeout: they then raise, with no plan)
or kills the worker (a test's SIGKILL); every other plan is refined for real. So no test depends on how long
a real refinement takes."""

from __future__ import annotations

import time
from typing import Any

from service.worker import refine_job, stop_requested
from tests.cases import small

SLOW_DT = 0.777  # the marker: no sampled family uses this time step
NAP_S = 0.02  # how often a sleeping plan looks at its stop flag


class Stopped(RuntimeError):
    """A sleeping plan was asked to stop: it has no plan to return."""


def slow(seed: int = 1) -> dict:
    """A valid scenario whose plan never finishes by itself."""
    return {**small(seed), "dt": SLOW_DT}


def refine_or_sleep(scenario: dict[str, Any], *args: Any) -> dict[str, Any]:
    """`service.worker.refine_job`, except for marked scenarios, which sleep until asked to stop (then raise)."""
    while scenario["dt"] == SLOW_DT:
        if stop_requested():
            raise Stopped("the slow test plan was asked to stop")
        time.sleep(NAP_S)
    return refine_job(scenario, *args)
