"""Plans: POST /v1/plans (202 with the guess), GET (long-poll), events (SSE), plot, DELETE (cancel).

A running plan's first feasible plan, once its worker has reported one, is shown by GET (`first_feasible`)
and sent on the event stream as its own event, between the guess and the final plan."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Body, Depends, HTTPException, Query, Request
from fastapi.responses import Response, StreamingResponse

from service import jsonio
from service.api import examples, schemas
from service.api.admission import admit, check_capacity
from service.api.deps import PlanId, PlanRow, State, find_row
from service.api.encoding import JSON, fragment, resource, sse
from service.api.errors import BODY_ERRORS
from service.api.guard import guarded_router
from service.api.offload import sized
from service.core.shutdown import Shutdown, Stopping
from service.core.status import JobStatus
from service.jobs import Job
from service.plot import PlotRenderer, PlotsBusy

SSE_KEEPALIVE_S = 15.0  # below common proxy idle timeouts, so a long refinement keeps its stream open
EXPIRED = "expired"
RESTART_RETRY_AFTER_S = 10  # Retry-After of a long-poll cut by a shutdown: a restart takes seconds
INTERRUPTED = "the service is shutting down; the plan is kept and resumes when the service restarts"

router = guarded_router("/plans", tags=["plans"])

Wait = Annotated[float | None, Query(ge=0, allow_inf_nan=False,
                                     description="seconds to wait for the plan to end (capped at 30)")]


@router.post(
    "",
    status_code=202,
    summary="Plan a scenario: the guess now, the refined plan later",
    response_model=schemas.PlanResource,
    responses={202: {"description": "accepted; `Location` names the plan",
                     "headers": {"Location": {"schema": {"type": "string"}}}},
               429: {"model": schemas.ErrorAnswer, "description": "queue full; see Retry-After"}, **BODY_ERRORS},
)
async def create_plan(
    svc: State,
    req: Annotated[schemas.PlanRequest, Body(openapi_examples=examples.scenario_examples(
        {"warm_start": True, "max_iterations": 40}))],
) -> Response:
    job, guess = await sized(req.scenario, admit, svc, req, persist=True)
    check_capacity(svc)  # again: a large guess ran in a thread, while other plans may have been admitted
    row = svc.jobs.submit(job, jsonio.dumps(guess), jsonio.dumps(job.scenario))
    return Response(resource(row), status_code=202, media_type=JSON, headers={"Location": f"/v1/plans/{job.id}"})


@router.get("/{plan_id}", summary="A plan; optionally long-poll until it ends", response_model=schemas.PlanResource,
            responses={404: {"model": schemas.ErrorAnswer},
                       503: {"model": schemas.ErrorAnswer, "description": "the service began to shut down during "
                             "the long-poll; see Retry-After"}})
async def get_plan(svc: State, plan_id: PlanId, shutdown: Stopping, wait: Wait = None) -> Response:
    job = svc.jobs.live(plan_id)
    if job is not None and wait:
        await shutdown.wait_for(job.done, min(wait, svc.settings.max_wait_s))
        if shutdown.begun and not job.done.is_set():
            raise HTTPException(503, INTERRUPTED, headers={"Retry-After": str(RESTART_RETRY_AFTER_S)})
    row = find_row(svc, plan_id)
    return Response(resource(row, job.running_feasible() if job is not None else None), media_type=JSON)


async def _keep_alive_until(event: asyncio.Event, shutdown: Shutdown) -> AsyncIterator[bytes]:
    """Keep-alive comments every SSE_KEEPALIVE_S until `event` is set or the shutdown begins."""
    while not event.is_set() and not shutdown.begun:
        await shutdown.wait_for(event, SSE_KEEPALIVE_S)
        if not event.is_set() and not shutdown.begun:
            yield b": keep-alive\n\n"


async def _live_events(job: Job, shutdown: Shutdown) -> AsyncIterator[bytes]:
    """A live job's frames until it ends or the shutdown begins: keep-alives, and its first feasible plan when it
    has one (`feasible`)."""
    async for frame in _keep_alive_until(job.settled, shutdown):
        yield frame
    if job.first_feasible is not None:  # also when the job ended meanwhile: the stream keeps its order of events
        yield sse("feasible", jsonio.dumps({"id": job.id, "first_feasible": fragment(job.first_feasible)}))
    async for frame in _keep_alive_until(job.done, shutdown):
        yield frame


@router.get(
    "/{plan_id}/events",
    summary="Server-Sent Events: `guess`, `feasible` (the first feasible plan, while the plan runs), then `refined` "
            "or `failed` (or `shutdown`), then the stream ends",
    description=("`guess`: the guess section (null when the plan has none). `feasible`: `{\"id\", \"first_feasible\": "
                 "{\"states\", \"controls\", \"metrics\", \"first_feasible_ms\"}}`, the refiner's first feasible plan "
                 "(its fuel in `metrics.fuel`), sent once, as soon as the worker reports it, to a stream open then. "
                 "`refined`: `{\"id\", \"status\", \"refined\", \"timings\"}`. `failed`: `{\"id\", \"status\", "
                 "\"error\", \"timings\"}`. `shutdown`: `{\"id\", \"status\", \"error\"}`. A comment line keeps the "
                 "connection alive while the plan runs."),
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, 404: {"model": schemas.ErrorAnswer}},
)
async def plan_events(svc: State, plan_id: PlanId, first: PlanRow, shutdown: Stopping) -> StreamingResponse:
    async def stream() -> AsyncIterator[bytes]:
        yield sse("guess", first["guess"] or "null")
        job = svc.jobs.live(plan_id)
        if job is not None:
            async for frame in _live_events(job, shutdown):
                yield frame
            if not job.done.is_set():  # the shutdown came first
                yield sse("shutdown", jsonio.dumps({"id": plan_id, "status": job.status, "error": INTERRUPTED}))
                return
        row = svc.store.get(plan_id)
        if row is not None and row["status"] == JobStatus.SUCCEEDED:
            yield sse("refined", jsonio.dumps({"id": plan_id, "status": JobStatus.SUCCEEDED,
                                               "refined": fragment(row["refined"]), "timings": fragment(row["timings"])}))
        else:
            status = row["status"] if row is not None else EXPIRED
            error = row["error"] if row is not None else "the plan expired"
            yield sse("failed", jsonio.dumps({"id": plan_id, "status": status, "error": error,
                                              "timings": fragment(row["timings"]) if row else None}))

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


def get_plots(request: Request) -> PlotRenderer:
    return request.app.state.plots


@router.get(
    "/{plan_id}/plot.png",
    summary="PNG: guess dashed, refined solid, safety circles",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, 404: {"model": schemas.ErrorAnswer},
               429: {"model": schemas.ErrorAnswer, "description": "every plot slot is drawing; see Retry-After"}},
)
async def plan_plot(row: PlanRow, plots: Annotated[PlotRenderer, Depends(get_plots)]) -> Response:
    try:
        png = await plots.png(row)
    except PlotsBusy as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": str(exc.retry_after)}) from None
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-cache"})


@router.delete(
    "/{plan_id}",
    summary="Cancel a queued or running plan",
    response_model=schemas.PlanResource,
    responses={404: {"model": schemas.ErrorAnswer},
               409: {"model": schemas.ErrorAnswer, "description": "the plan has already ended"}},
)
async def cancel_plan(svc: State, plan_id: PlanId) -> Response:
    job = svc.jobs.live(plan_id)
    if job is None:
        row = find_row(svc, plan_id)
        raise HTTPException(409, f"plan {plan_id} has already {row['status']}; only queued or running plans "
                                 f"can be cancelled")
    svc.jobs.cancel(job)
    return Response(resource(find_row(svc, plan_id)), media_type=JSON)
