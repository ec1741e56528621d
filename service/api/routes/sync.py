"""Synchronous calls: POST /v1/guess (the network alone), /v1/solve (blocks for the refined plan),
/v1/evaluate (metrics of any plan)."""

from __future__ import annotations

import asyncio
from typing import Annotated

import numpy as np
from fastapi import Body, HTTPException
from fastapi.responses import Response

from planner import evaluate
from service import jsonio
from service.api import examples, schemas
from service.api.admission import admit, check_capacity, guess_for
from service.api.deps import State
from service.api.encoding import JSON, json_response
from service.api.errors import BODY_ERRORS, unprocessable
from service.api.guard import guarded_router
from service.api.offload import sized
from service.core.shutdown import SHUTTING_DOWN, Stopping
from service.core.status import JobStatus
from service.core.timeouts import within
from service.guess_adapter import guess_document
from service.jobs import Failure, Job

DEADLINE_FACTOR = 2.0  # a blocking solve waits this multiple of its timeout for queueing and the worker ...
DEADLINE_SLACK_S = 10.0  # ... and at least this much beyond it
UNAVAILABLE = 503
FAILURE_STATUS = {Failure.TIMEOUT: 504, Failure.WORKER: UNAVAILABLE, Failure.SHUTDOWN: UNAVAILABLE}

router = guarded_router(tags=["synchronous"])


@router.post("/guess", summary="The network's trajectory alone", response_model=schemas.GuessAnswer,
             responses=BODY_ERRORS)
async def post_guess(
    svc: State,
    req: Annotated[schemas.GuessRequest, Body(openapi_examples=examples.scenario_examples())],
) -> Response:
    g = await sized(req.scenario, guess_for, svc, req.scenario)  # a large guess runs in a thread, off the loop
    return Response(await sized(req.scenario, jsonio.dumps, {"guess": guess_document(g)}), media_type=JSON)


@router.post(
    "/solve",
    summary="Guess and refined plan in one blocking call (bounded by timeout_s)",
    response_model=schemas.SolveAnswer,
    responses={429: {"model": schemas.ErrorAnswer},
               503: {"model": schemas.ErrorAnswer, "description": "the worker process died"},
               504: {"model": schemas.ErrorAnswer, "description": "no result within the timeout"},
               **BODY_ERRORS, 422: {"model": schemas.ValidationErrorAnswer, "description": "invalid input (`loc` is "
                                    "the field path), or the refiner failed on this scenario (the reason)"}},
)
async def post_solve(
    svc: State,
    req: Annotated[schemas.SolveRequest, Body(openapi_examples=examples.scenario_examples(
        {"max_iterations": 40, "timeout_s": 20}))],
    shutdown: Stopping,
) -> Response:
    job, guess = await sized(req.scenario, admit, svc, req, persist=False)
    check_capacity(svc)  # again: a large guess ran in a thread, while other plans may have been admitted
    svc.jobs.submit(job, None, b"")
    timeout = job.options["timeout_s"]
    deadline = max(DEADLINE_FACTOR * timeout, timeout + DEADLINE_SLACK_S)
    try:
        await within(shutdown.wait_for(job.done, None), deadline)
    except TimeoutError:
        svc.jobs.cancel(job, "no result within the deadline")
        raise HTTPException(504, f"no refined plan within {deadline:g} s (queued or running too long)") from None
    except asyncio.CancelledError:  # the client went away
        svc.jobs.cancel(job, "the client disconnected")
        raise
    if not job.done.is_set():  # the service began to shut down first
        svc.jobs.cancel(job, SHUTTING_DOWN)
        raise HTTPException(503, SHUTTING_DOWN)
    if job.status != JobStatus.SUCCEEDED:
        raise _failed(job)
    body = jsonio.dumps({"guess": guess, "refined": jsonio.fragment(job.refined), "timings": job.timings()})
    return Response(body, media_type=JSON)


def _failed(job: Job) -> HTTPException:
    """The answer to a solve that did not succeed, with the reason: the refiner failing on this scenario (a job
    `failed` on POST /v1/plans) is 422, a timeout 504, a dead worker or a shutdown 503; never a 500."""
    reason = job.error or str(job.status)
    if job.failure == Failure.ERROR:
        return unprocessable(["body", "scenario"], f"the refiner failed on this scenario: {reason}")
    return HTTPException(FAILURE_STATUS.get(job.failure, UNAVAILABLE), reason)


@router.post("/evaluate", summary="Fuel and constraint violations of any plan", response_model=schemas.EvaluateAnswer,
             responses=BODY_ERRORS)
async def post_evaluate(
    req: Annotated[schemas.EvaluateRequest, Body(openapi_examples=examples.evaluate_examples())],
) -> Response:
    metrics = await sized(req.scenario, evaluate, req.scenario, np.asarray(req.states, dtype=float),
                          np.asarray(req.controls, dtype=float))
    return json_response({"metrics": metrics.to_dict()})
