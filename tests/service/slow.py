"""Deliberately slow refinements for the service tests, so that no test depends on how long a real refinement
takes. Plans whose scenario carries a marker time step:
- SLOW_DT sleep in their worker until the service asks them to stop (cancel, timeout: they then raise, with no
  plan) or kills the worker (a test's SIGKILL);
- FEASIBLE_DT are refined for real, report that plan to the service as their first feasible one (as the
  refiner's `on_feasible` does), then wait until asked to stop and answer with it, solver status time_limit
  (what a refinement stopped at its time limit answers).
Every other plan is refined for real."""

from __future__ import annotations

import time
from typing import Any

from planner import SolverStatus
from service.worker import refine_job, report_feasible, stop_requested
from tests.cases import small

SLOW_DT = 0.777  # the markers: no sampled family uses these time steps
FEASIBLE_DT = 0.888
NAP_S = 0.02  # how often a sleeping plan looks at its stop flag


class Stopped(RuntimeError):
    """A sleeping plan was asked to stop: it has no plan to return."""


def slow(seed: int = 1) -> dict:
    """A valid scenario whose plan never finishes by itself."""
    return {**small(seed), "dt": SLOW_DT}


def feasible_then_waiting(seed: int = 1) -> dict:
    """A valid scenario whose plan reports a first feasible plan, then runs until it is asked to stop."""
    return {**small(seed), "dt": FEASIBLE_DT}


def _wait_for_stop() -> None:
    while not stop_requested():
        time.sleep(NAP_S)


def refine_or_sleep(scenario: dict[str, Any], *args: Any) -> dict[str, Any]:
    """`service.worker.refine_job`, except for the marked scenarios (see the module docstring)."""
    if scenario["dt"] == FEASIBLE_DT:
        out = refine_job(scenario, *args)
        report_feasible({k: out[k] for k in ("states", "controls", "metrics")})  # sent unless the refiner did
        _wait_for_stop()
        out["solver"]["status"] = SolverStatus.TIME_LIMIT.value
        return out
    if scenario["dt"] == SLOW_DT:
        _wait_for_stop()
        raise Stopped("the slow test plan was asked to stop")
    return refine_job(scenario, *args)
