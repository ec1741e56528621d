"""The front of the refining routes (POST /v1/plans, /v1/solve): queue capacity, options, guess, job."""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException

from planner import Guess, Scenario, refine_start
from service.api.errors import unprocessable
from service.api.schemas import PlanRequest
from service.core.state import ServiceState
from service.guess_adapter import guess_document, make_guess
from service.jobs import Job, QueueFull, new_id


def check_capacity(svc: ServiceState) -> None:
    """429 with Retry-After when the queue is full."""
    try:
        svc.jobs.check_capacity()
    except QueueFull as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": str(exc.retry_after)}) from None


def guess_for(svc: ServiceState, scenario: Scenario) -> Guess:
    """The instant guess (its latency observed); 422 when the library refuses the scenario."""
    try:
        g = make_guess(scenario, svc.models)
    except ValueError as exc:  # the library refuses this scenario: the client's input, not a server fault
        raise unprocessable(["body", "scenario"], str(exc)) from None
    svc.metrics.guess_latency.observe(g.latency_ms / 1e3)
    return g


def admit(svc: ServiceState, req: PlanRequest, persist: bool) -> tuple[Job, dict[str, Any]]:
    """Check capacity, resolve the options and guess; the job (refined from where `refine_start` says)
    and the guess section of the answer."""
    check_capacity(svc)
    options = req.options.model_dump()
    if options["timeout_s"] is None:
        options["timeout_s"] = svc.settings.job_timeout_s
    g = guess_for(svc, req.scenario)
    job = Job(id=new_id(), scenario=req.scenario.model_dump(mode="json"), options=options,
              start=refine_start(g, options["warm_start"]), guess_ms=g.latency_ms, persist=persist)
    return job, guess_document(g)
