"""A Python client of the planner service for mission tools (httpx, numpy and planner's types; no torch,
no service code).

    from planner.client import Client

    with Client("http://127.0.0.1:8000", api_key=None) as planner:
        handle = planner.submit("scenario.json")      # a planner.Scenario, a dict or a JSON file
        print(handle.guess.metrics.fuel)              # the network's guess, at once
        plan = handle.wait()                          # long-polls until the plan ends
        plan.status, plan.refined.solver.status, plan.refined.metrics.feasible, plan.refined.states.shape

`AsyncClient` has the same calls as coroutines. Every failure is a `PlannerError`; an error answer is a
`ServiceError` with the service's JSON `detail` (for a 422, `errors` with each `loc` and `msg`).
"""

from planner.client.aio import AsyncClient, AsyncPlanHandle
from planner.client.errors import (
    Conflict,
    ConnectionFailed,
    FieldError,
    InvalidInput,
    NotFound,
    PlannerError,
    QueueFull,
    ScenarioInputError,
    ServiceError,
    Unauthorized,
    WaitTimeout,
)
from planner.client.results import (
    FailedEvent,
    FeasibleEvent,
    FirstFeasible,
    GuessEvent,
    JobStatus,
    ModelCatalog,
    PlanEvent,
    PlanResource,
    RefinedEvent,
    RefinedPlan,
    Solved,
    SolverReport,
    Timings,
)
from planner.client.sync import Client, PlanHandle

__all__ = [
    "AsyncClient",
    "AsyncPlanHandle",
    "Client",
    "Conflict",
    "ConnectionFailed",
    "FailedEvent",
    "FeasibleEvent",
    "FieldError",
    "FirstFeasible",
    "GuessEvent",
    "InvalidInput",
    "JobStatus",
    "ModelCatalog",
    "NotFound",
    "PlanEvent",
    "PlanHandle",
    "PlanResource",
    "PlannerError",
    "QueueFull",
    "RefinedEvent",
    "RefinedPlan",
    "ScenarioInputError",
    "ServiceError",
    "Solved",
    "SolverReport",
    "Timings",
    "Unauthorized",
    "WaitTimeout",
]
