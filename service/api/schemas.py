"""Request and response models of the v1 API, built from the library's types.

Requests embed `planner.Scenario` as-is. FastAPI validates typed bodies without a pydantic validation
context, so every request model re-enters validation with the context made current for the request
(`VALIDATION_CONTEXT`, set by the request guard from the settings): the service's `Limits` and job timeout
then apply inside the nested scenario, and errors keep their field paths. Answers are documented here and
encoded by the handlers directly (orjson) for speed; their metrics are `planner.Metrics` itself.
"""

from __future__ import annotations

from contextvars import ContextVar
from typing import Annotated, Any

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from planner import Metrics, RefinerSettings, Scenario, SolverStatus
from planner.scenario import STATE_SIZES
from service.api.examples import EXAMPLE_CONTROLS, EXAMPLE_SCENARIO, EXAMPLE_STATES
from service.core.status import JobStatus

FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]  # strict: a JSON number, never "1" or true


def _array3(steps: int, sizes: tuple[int, int]) -> Any:
    """A plan array [agent][step][component] whose schema declares at least one agent, at least `steps` steps and
    between sizes[0] and sizes[1] components; the request checks the exact shape against the scenario's (its
    error names the array and both shapes)."""
    row = Annotated[list[FiniteFloat], Field(json_schema_extra={"minItems": sizes[0], "maxItems": sizes[1]})]
    agent = Annotated[list[row], Field(json_schema_extra={"minItems": steps})]
    return Annotated[list[agent], Field(json_schema_extra={"minItems": 1})]


States = _array3(2, STATE_SIZES)  # t = 0..T with T >= 1; position then velocity
Controls = _array3(1, (STATE_SIZES[0] // 2, STATE_SIZES[1] // 2))  # t = 0..T-1; one per axis
DEFAULT_MAX_ITERATIONS = RefinerSettings().max_iterations
MAX_ITERATIONS_LIMIT = 1000  # a bound on one request's worker time beyond the job timeout
MIN_TIMEOUT_S = 1.0  # shortest timeout_s: a stop costs a worker restart, so a client may not ask for one per plan

VALIDATION_CONTEXT: ContextVar[dict[str, Any] | None] = ContextVar("planner_validation_context", default=None)


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Body(_Request):
    """A request body: validated with the service's context (see the module docstring). Nested models (the
    scenario, the options) receive the context from it."""

    @model_validator(mode="wrap")
    @classmethod
    def _with_service_context(cls, value: Any, handler: Any, info: ValidationInfo) -> Any:
        context = VALIDATION_CONTEXT.get()
        if info.context is None and context is not None:
            return cls.model_validate(value, context=context)
        return handler(value)


class PlanOptions(_Request):
    """How to refine. Defaults are resolved in the answer."""

    warm_start: Annotated[bool, Strict()] = Field(
        True, description="refine from the network's guess (when no model covers the scenario, the refiner's own "
        "cold start is used, and the answer's warm_started is false); false: the cold start, for comparison")
    max_iterations: Annotated[int, Strict()] = Field(DEFAULT_MAX_ITERATIONS, ge=1, le=MAX_ITERATIONS_LIMIT,
                                                    description="SCP iterations")
    timeout_s: FiniteFloat | None = Field(
        None, ge=MIN_TIMEOUT_S,
        description=f"wall-clock limit of the refinement, at least {MIN_TIMEOUT_S:g} s (default and maximum: the "
        "server's job_timeout_s); "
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


class GuessRequest(_Body):
    """A scenario; the answer is the network's trajectory alone."""

    scenario: Scenario

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"scenario": EXAMPLE_SCENARIO}]})


class PlanRequest(GuessRequest):
    """A scenario to plan for, and how to refine it."""

    options: PlanOptions = Field(default_factory=PlanOptions)

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"scenario": EXAMPLE_SCENARIO, "options": {"warm_start": True, "max_iterations": 40}}]
        },
    )


class SolveRequest(PlanRequest):
    """As for POST /v1/plans, but the answer waits for the refined plan (bounded by timeout_s)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"scenario": EXAMPLE_SCENARIO, "options": {"max_iterations": 40,
                                                                                     "timeout_s": 20}}]},
    )


class EvaluateRequest(GuessRequest):
    """Any plan for a scenario: states (N, T+1, nx) and controls (N, T, nu)."""

    states: States = Field(description="[agent][t = 0..T][position then velocity]")
    controls: Controls = Field(description="[agent][t = 0..T-1][axis]")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"scenario": EXAMPLE_SCENARIO, "states": EXAMPLE_STATES, "controls": EXAMPLE_CONTROLS}]
        },
    )

    @model_validator(mode="after")
    def _shapes_fit_the_scenario(self) -> EvaluateRequest:
        """Each array's shape against the scenario's; a failing array is named by its field path."""
        s = self.scenario
        wanted = {"states": ((s.n_agents, s.horizon + 1, s.nx), "[agent][t=0..T][state]"),
                  "controls": ((s.n_agents, s.horizon, s.nu), "[agent][t=0..T-1][axis]")}
        errors = []
        for name, (shape, layout) in wanted.items():
            value = getattr(self, name)
            try:
                got = np.asarray(value, dtype=float).shape
            except ValueError:
                msg = f"{name}: not a rectangular array (every agent and step needs the same length)"
            else:
                if got == shape:
                    continue
                msg = f"{name}: expected shape {shape} {layout}, got {got}"
            errors.append(InitErrorDetails(type=PydanticCustomError("value_error", msg), loc=(name,), input=value))
        if errors:
            raise ValidationError.from_exception_data(type(self).__name__, errors)
        return self


# ---------- answers (documentation) ----------


class GuessOut(BaseModel):
    """`planner.Guess` as JSON."""

    source: str = Field(description='"mlp" (a network\'s plan, finished exactly: a family model\'s or a general '
                        'model\'s) or "interpolation" (the straight-line fallback): whichever is better by the exact '
                        'metrics (feasible first; among feasible plans the least fuel, among infeasible ones the least '
                        'largest relative violation)')
    states: list[list[list[float]]]
    controls: list[list[list[float]]]
    metrics: Metrics
    latency_ms: float = Field(description="time to compute the guess (model choice, network, finishing, both plans' "
                              "metrics and their comparison)")
    family: str | None = Field(None, description="family of the model used: a family model's family (di2d-10, ...), a "
                               "general model's dynamics class (di2d, di3d, cwh); null on fallback")
    model: str | None = Field(None, description="name of the model used (null on fallback)")
    message: str | None = Field(None, description="why the fallback was used, if it was, and what was given instead")
    reason: str = Field("", description='why the fallback was given, in one line; "" for a network\'s guess. No model '
                        'for the scenario ("no model for 12 agents ..."), the scenario outside the model\'s domain '
                        '("starts outside the model\'s domain: x in [5.12, 5.91] beyond [-0.0239, 1.02] (di2d-10-100k)", '
                        '"u_max 0.2 outside [0.1, 0.1] ...", "outside the di2d-general model\'s domain: n_agents 60 '
                        'outside [1, 50]"), or the network\'s plan worse than the straight line '
                        '("the straight line beats the network\'s guess by the exact metrics: ...")')


class SolverOut(BaseModel):
    """The solver section of `planner.RefineResult.solver_report()`."""

    status: SolverStatus
    iterations: int
    osqp_iterations: int
    solve_ms: float
    warm_started: bool
    message: str = ""


class RefinedOut(BaseModel):
    states: list[list[list[float]]]
    controls: list[list[list[float]]]
    metrics: Metrics
    solver: SolverOut


class FirstFeasibleOut(BaseModel):
    """The refiner's first feasible plan of a running plan, as soon as its worker reported it."""

    states: list[list[list[float]]]
    controls: list[list[list[float]]]
    metrics: Metrics = Field(description="its fuel (`fuel`) and violations, all within tolerance")
    first_feasible_ms: float = Field(description="from the start of the refinement to the plan's arrival")


class TimingsOut(BaseModel):
    """Milliseconds; null until the plan has got that far."""

    guess_ms: float
    queue_ms: float | None
    refine_ms: float | None
    total_ms: float | None
    first_feasible_ms: float | None = Field(
        None, description="from the start of the refinement (as `refine_ms`) to the refiner's first feasible plan "
        "reaching the service; null while it has none, and for a plan that never had one")


class PlanResource(BaseModel):
    id: str
    status: JobStatus
    created: str
    updated: str
    scenario: Scenario = Field(description="the scenario with defaults resolved")
    options: PlanOptions
    guess: GuessOut | None
    first_feasible: FirstFeasibleOut | None = Field(
        description="the refiner's first feasible plan while the plan runs; null before it has one and once the plan "
        "has ended (`refined` then holds the final plan, and `timings.first_feasible_ms` when the first came)")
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
    metrics: Metrics


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorAnswer(BaseModel):
    detail: list[ErrorItem]


class ErrorAnswer(BaseModel):
    detail: str


# ---------- the OpenAPI document of one service ----------


def for_service(doc: dict[str, Any], settings: Any) -> dict[str, Any]:
    """FastAPI's document, told this service's settings (`service.core.config.Settings`), in place: its size
    limits and largest timeout as the schema's bounds (the `agents` of a sampled scenario too), and the API-key
    security only when a key is set (without one, no call needs a key)."""
    schemas = doc.get("components", {}).get("schemas", {})
    scenario = schemas.get("Scenario", {}).get("properties", {})
    bounds = {("horizon", "maximum"): settings.max_horizon, ("agents", "maxItems"): settings.max_agents,
              ("obstacles", "maxItems"): settings.max_obstacles}
    for (name, key), value in bounds.items():
        if name in scenario:
            scenario[name][key] = value
    timeout = schemas.get("PlanOptions", {}).get("properties", {}).get("timeout_s", {})
    for branch in timeout.get("anyOf", []):
        if branch.get("type") == "number":
            branch["maximum"] = settings.job_timeout_s
    sample = doc.get("paths", {}).get("/v1/scenarios/sample", {}).get("get", {})
    for param in sample.get("parameters", []):
        for branch in param["schema"].get("anyOf", []) if param["name"] == "agents" else []:
            if branch.get("type") == "integer":
                branch["maximum"] = settings.max_agents
    if settings.api_key is None:
        doc.get("components", {}).pop("securitySchemes", None)
        for item in doc.get("paths", {}).values():
            for op in item.values():
                op.pop("security", None)
    return doc


def install_openapi(app: Any, settings: Any) -> None:
    """Make `app.openapi()` (a FastAPI app; what /openapi.json serves) FastAPI's document `for_service`."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            for_service(generate(), settings)  # FastAPI keeps the document it generated as app.openapi_schema
        return app.openapi_schema

    app.openapi = openapi
