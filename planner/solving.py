"""One scenario refined into a plan document: the code path of `planner solve`, and of `planner batch` for each
of its scenarios, so that both write the same document for the same scenario."""

from __future__ import annotations

from typing import Any

import numpy as np

from planner.plan import Plan
from planner.refiner import RefineResult, RefinerSettings, refine
from planner.scenario import DEFAULT_LIMITS, Limits, Scenario, load_scenario

INITS = ("interpolation", "mlp")  # named starts; `planner solve --init` also takes a plan file


def scenario_of(data: Any, limits: Limits = DEFAULT_LIMITS) -> Scenario:
    """The scenario of a scenario document, or of a plan document that holds one (as `planner solve` writes).
    Raises ValueError (or pydantic's ValidationError) naming the field and the reason."""
    if isinstance(data, dict) and "scenario" in data and "agents" not in data:
        data = data["scenario"]
    if not isinstance(data, dict):
        raise ValueError("scenario: expected a JSON object")
    return load_scenario(data, limits)


def solve_plan(
    scenario: Scenario,
    init: str = "interpolation",
    *,
    start: tuple[np.ndarray, np.ndarray, str] | None = None,
    models: str | None = None,
    max_iterations: int = RefinerSettings.max_iterations,
    time_limit_s: float | None = None,
) -> tuple[dict, RefineResult]:
    """Refine `scenario` and return its plan document (scenario, states, controls, metrics, solver report with
    the start's source under `init`) and the refiner's result.

    init: "interpolation" (the refiner's cold start) or "mlp" (the shipped network's guess where one covers the
    scenario, else the cold start); start: (states (N, T+1, nx), controls (N, T, nu), source) overrides it."""
    states = controls = None
    source = "interpolation"
    if start is not None:
        states, controls, source = start
    elif init == "mlp":
        from planner.guesses import guess, refine_start

        g = guess(scenario, model_dir=models)
        source = g.source
        states, controls = refine_start(g) or (None, None)
    elif init != "interpolation":
        raise ValueError(f"init: expected one of {', '.join(INITS)}, got {init!r}")
    settings = RefinerSettings(max_iterations=max_iterations, time_limit_s=time_limit_s)
    result = refine(scenario, states, controls, settings)
    report = result.solver_report() | {"init": source}
    return Plan(scenario, result.states, result.controls, solver=report).to_dict(), result


def summary_line(result: RefineResult) -> str:
    """One line on a refinement: status, fuel, feasibility, iterations and time."""
    m = result.metrics
    return (
        f"{result.status.value}: fuel {m.fuel:.6g}, feasible {m.feasible}, {result.iterations} SCP iterations, "
        f"{result.osqp_iterations} OSQP iterations, {result.timings['total_s'] * 1e3:.1f} ms"
    )
