"""Typed answers of the service, parsed from its JSON: arrays as numpy arrays, metrics as `planner.Metrics`,
guesses as `planner.Guess`, statuses as `JobStatus` and `planner.SolverStatus`."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.client.sse import ServerSentEvent
from planner.guesses import Guess
from planner.metrics import Metrics, Violations
from planner.refiner.result import SolverStatus
from planner.scenario import Limits, Scenario, load_scenario
from planner.status import JobStatus

# The service has validated every scenario it answers with, against its own (configurable) size limits.
ANSWERED_LIMITS = Limits.unlimited()


@dataclass(frozen=True)
class SolverReport:
    """The refiner's outcome; a plan can succeed with a status other than `converged` (e.g. `time_limit`)."""

    status: SolverStatus
    iterations: int
    osqp_iterations: int
    solve_ms: float
    warm_started: bool
    message: str = ""


@dataclass
class RefinedPlan:
    """states: (N, T+1, nx); controls: (N, T, nu). Check `metrics.feasible` before flying it."""

    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    solver: SolverReport


@dataclass(frozen=True)
class Timings:
    """Milliseconds; the later ones are None until the plan has got that far."""

    guess_ms: float
    queue_ms: float | None = None
    refine_ms: float | None = None
    total_ms: float | None = None
    first_feasible_ms: float | None = None  # when the refiner's first feasible plan came (None: it had none)


@dataclass
class FirstFeasible:
    """A running plan's first feasible plan: states (N, T+1, nx), controls (N, T, nu), its metrics (`fuel`), and
    when it came (milliseconds from the start of the refinement)."""

    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    first_feasible_ms: float


@dataclass
class PlanResource:
    """A plan as the service stores it; `refined` is None until it has succeeded, `error` says why it failed or
    was cancelled; `first_feasible` is the refiner's first feasible plan while the plan runs (None before and
    after). `created`/`updated` are ISO 8601 UTC."""

    id: str
    status: JobStatus
    created: str
    updated: str
    scenario: Scenario
    options: dict[str, Any]
    guess: Guess | None
    refined: RefinedPlan | None
    timings: Timings
    error: str | None
    first_feasible: FirstFeasible | None = None


@dataclass
class Solved:
    """The answer of one blocking solve."""

    guess: Guess
    refined: RefinedPlan
    timings: Timings


@dataclass(frozen=True)
class ModelCatalog:
    """The loaded models' cards, their folder, and the straight-line fallback's description."""

    source: str | None
    model_dir: str | None
    models: list[dict[str, Any]]
    fallback: dict[str, Any]
    error: str | None = None


@dataclass
class GuessEvent:
    """The first event of a plan's stream: its guess (None if the service has none for it)."""

    guess: Guess | None


@dataclass
class FeasibleEvent:
    """The running plan's first feasible plan, as soon as the refiner has one (at most once, before the end)."""

    id: str
    first_feasible: FirstFeasible


@dataclass
class RefinedEvent:
    """The plan succeeded: its refined plan; the stream ends after it."""

    id: str
    status: JobStatus
    refined: RefinedPlan
    timings: Timings


@dataclass
class FailedEvent:
    """The plan failed, was cancelled or expired (`status` "expired"); the stream ends after it."""

    id: str
    status: JobStatus | str
    error: str | None
    timings: Timings | None


PlanEvent = GuessEvent | FeasibleEvent | RefinedEvent | FailedEvent


def _known(cls: type, doc: dict[str, Any], **parsed: Any) -> Any:
    """`cls` from the fields of `doc` it declares (a newer service may send more), `parsed` replacing some."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in doc.items() if k in names}, **parsed)


def _array(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=float)


def metrics(doc: dict[str, Any]) -> Metrics:
    return _known(Metrics, {k: v for k, v in doc.items() if not k.endswith("violations")},
                  violations=_known(Violations, doc["violations"]),
                  relative_violations=_known(Violations, doc["relative_violations"]))


def guess(doc: dict[str, Any]) -> Guess:
    return Guess(doc["source"], doc.get("family"), doc.get("model"), _array(doc["states"]), _array(doc["controls"]),
                 metrics(doc["metrics"]), float(doc.get("latency_ms") or 0.0), doc.get("message") or "",
                 doc.get("reason") or "")


def refined(doc: dict[str, Any]) -> RefinedPlan:
    solver = _known(SolverReport, {k: v for k, v in doc["solver"].items() if k != "status"},
                    status=SolverStatus(doc["solver"]["status"]))
    return RefinedPlan(_array(doc["states"]), _array(doc["controls"]), metrics(doc["metrics"]), solver)


def first_feasible(doc: dict[str, Any]) -> FirstFeasible:
    return FirstFeasible(_array(doc["states"]), _array(doc["controls"]), metrics(doc["metrics"]),
                         float(doc["first_feasible_ms"]))


def timings(doc: dict[str, Any] | None) -> Timings | None:
    return _known(Timings, doc) if doc is not None else None


def scenario(doc: dict[str, Any]) -> Scenario:
    return load_scenario(doc, ANSWERED_LIMITS)


def plan(doc: dict[str, Any]) -> PlanResource:
    return PlanResource(
        id=doc["id"], status=JobStatus(doc["status"]), created=doc["created"], updated=doc["updated"],
        scenario=scenario(doc["scenario"]), options=dict(doc.get("options") or {}),
        guess=guess(doc["guess"]) if doc.get("guess") else None,
        refined=refined(doc["refined"]) if doc.get("refined") else None,
        timings=timings(doc["timings"]), error=doc.get("error"),
        first_feasible=first_feasible(doc["first_feasible"]) if doc.get("first_feasible") else None,
    )


def solved(doc: dict[str, Any]) -> Solved:
    return Solved(guess(doc["guess"]), refined(doc["refined"]), timings(doc["timings"]))


def guess_answer(doc: dict[str, Any]) -> Guess:
    return guess(doc["guess"])


def metrics_answer(doc: dict[str, Any]) -> Metrics:
    return metrics(doc["metrics"])


def catalog(doc: dict[str, Any]) -> ModelCatalog:
    return _known(ModelCatalog, doc)


def _status(value: str) -> JobStatus | str:
    return JobStatus(value) if value in JobStatus.__members__.values() else value


def event(sse: ServerSentEvent) -> PlanEvent | None:
    """The typed event of one SSE frame; None for an event type this client does not know."""
    doc = json.loads(sse.data)
    if sse.event == "guess":
        return GuessEvent(guess(doc) if doc else None)
    if sse.event == "feasible":
        return FeasibleEvent(doc["id"], first_feasible(doc["first_feasible"]))
    if sse.event == "refined":
        return RefinedEvent(doc["id"], JobStatus(doc["status"]), refined(doc["refined"]), timings(doc["timings"]))
    if sse.event == "failed":
        return FailedEvent(doc["id"], _status(doc["status"]), doc.get("error"), timings(doc.get("timings")))
    return None
