"""Request and response models of the v1 API, with OpenAPI examples.

Request bodies are validated with a context carrying the service's `Limits` and job timeout, so size
limits apply inside the nested `Scenario` and errors keep their field paths. Response models document
the answers; the handlers encode them directly (orjson) for speed.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from planner.families import sample
from planner.guess import interpolation
from planner import RefinerSettings
from planner.scenario import Scenario

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PlanStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
DEFAULT_MAX_ITERATIONS = RefinerSettings().max_iterations
MAX_ITERATIONS_LIMIT = 1000


def _example_scenario(family: str = "di2d-1", seed: int = 0) -> dict[str, Any]:
    data = sample(family, seed).model_dump(mode="json")
    for obs in data.get("obstacles", []):
        obs["center"] = [round(c, 3) for c in obs["center"]]
    return data


EXAMPLE_SCENARIO = _example_scenario()
_EX_STATES, _EX_CONTROLS = interpolation(Scenario.model_validate(EXAMPLE_SCENARIO))
EXAMPLE_STATES = [[[round(v, 4) for v in x] for x in agent] for agent in _EX_STATES.tolist()]
EXAMPLE_CONTROLS = [[[round(v, 4) for v in u] for u in agent] for agent in _EX_CONTROLS.tolist()]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PlanOptions(_Request):
    """How to refine. Defaults are resolved in the answer."""

    warm_start: bool = Field(True, description="refine from the network's guess (when no model covers the scenario, the "
                             "refiner's own cold start is used, and the answer's warm_started is false); false: "
                             "the cold start, for comparison")
    max_iterations: int = Field(DEFAULT_MAX_ITERATIONS, ge=1, le=MAX_ITERATIONS_LIMIT, description="SCP iterations")
    timeout_s: float | None = Field(
        None, gt=0, allow_inf_nan=False,
        description="wall-clock limit of the refinement (default and maximum: the server's job_timeout_s); "
        "the refiner stops itself at 75% of it with its best iterate, the worker is stopped at 100%",
    )

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"warm_start": True, "max_iterations": 40, "timeout_s": 30}]},
    )

    @field_validator("timeout_s")
    @classmethod
    def _timeout_limit(cls, v: float | None, info: ValidationInfo) -> float | None:
        limit = (info.context or {}).get("job_timeout_s")
        if v is not None and limit is not None and v > limit:
            raise ValueError(f"timeout_s {v:g} exceeds the server's limit of {limit:g} s")
        return v


class PlanRequest(_Request):
    """A scenario to plan for, and how to refine it."""

    scenario: Scenario
    options: PlanOptions = Field(default_factory=PlanOptions)

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"scenario": EXAMPLE_SCENARIO, "options": {"warm_start": True, "max_iterations": 40}}]
        },
    )


class GuessRequest(_Request):
    """A scenario; the answer is the network's trajectory alone."""

    scenario: Scenario

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"scenario": EXAMPLE_SCENARIO}]})


class SolveRequest(PlanRequest):
    """As for POST /v1/plans, but the answer waits for the refined plan (bounded by timeout_s)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"scenario": EXAMPLE_SCENARIO, "options": {"max_iterations": 40,
                                                                                     "timeout_s": 20}}]},
    )


class EvaluateRequest(_Request):
    """Any plan for a scenario: states (N, T+1, nx) and controls (N, T, nu)."""

    scenario: Scenario
    states: list[list[list[FiniteFloat]]] = Field(description="[agent][t = 0..T][position then velocity]")
    controls: list[list[list[FiniteFloat]]] = Field(description="[agent][t = 0..T-1][axis]")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"scenario": EXAMPLE_SCENARIO, "states": EXAMPLE_STATES, "controls": EXAMPLE_CONTROLS}]
        },
    )


# ---------- answers (documentation) ----------


class ViolationsOut(BaseModel):
    dynamics: float
    control: float
    boundary: float
    collision: float
    obstacle: float


class MetricsOut(BaseModel):
    """Fuel (sum |u| dt) and constraint violations, raw and relative; see planner.metrics."""

    fuel: float
    fuel_per_agent: list[float]
    violations: ViolationsOut
    relative_violations: ViolationsOut
    feasible: bool
    min_agent_distance: float | None
    min_obstacle_distance: float | None


class GuessOut(BaseModel):
    source: str = Field(description='"mlp" (the network) or "interpolation" (straight-line fallback)')
    states: list[list[list[float]]]
    controls: list[list[list[float]]]
    metrics: MetricsOut
    latency_ms: float = Field(description="time to compute the guess (features, network, controls)")
    family: str | None = Field(None, description="family of the model used (null on fallback)")
    model: str | None = Field(None, description="name of the model used (null on fallback)")
    message: str | None = Field(None, description="why the fallback was used, if it was")


class SolverOut(BaseModel):
    status: Literal["converged", "max_iterations", "time_limit", "infeasible", "error"]
    iterations: int
    osqp_iterations: int
    solve_ms: float
    warm_started: bool
    message: str = ""


class RefinedOut(BaseModel):
    states: list[list[list[float]]]
    controls: list[list[list[float]]]
    metrics: MetricsOut
    solver: SolverOut


class TimingsOut(BaseModel):
    guess_ms: float
    queue_ms: float | None
    refine_ms: float | None
    total_ms: float | None


class PlanResource(BaseModel):
    id: str
    status: PlanStatus
    created: str
    updated: str
    scenario: dict[str, Any] = Field(description="the scenario with defaults resolved")
    options: PlanOptions
    guess: GuessOut | None
    refined: RefinedOut | None = Field(description="null until the plan has succeeded")
    timings: TimingsOut
    error: str | None = Field(description="why the plan failed or was cancelled")


class GuessAnswer(BaseModel):
    guess: GuessOut


class SolveAnswer(BaseModel):
    guess: GuessOut
    refined: RefinedOut
    timings: TimingsOut


class EvaluateAnswer(BaseModel):
    metrics: MetricsOut


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorAnswer(BaseModel):
    detail: list[ErrorItem]


class ErrorAnswer(BaseModel):
    detail: str
