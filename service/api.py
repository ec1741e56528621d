"""HTTP routes: translate requests to library calls and answers back. No planning logic here."""

from __future__ import annotations

import asyncio
import contextlib
import secrets
from collections.abc import AsyncIterator
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Security
from fastapi.responses import Response, StreamingResponse
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, ValidationError

from planner.families import FAMILIES, sample
from planner.metrics import evaluate
from planner.plan import Plan
from planner.scenario import Scenario
from service import jsonio, schemas
from service.guess_adapter import INTERPOLATION_CARD, make_guess
from service.jobs import Job, QueueFull, new_id
from service.plot import render_png

if TYPE_CHECKING:
    from service.app import ServiceState

JSON = "application/json"
M = TypeVar("M", bound=BaseModel)
SSE_KEEPALIVE_S = 15.0

# ---------- helpers ----------


def state(request: Request) -> ServiceState:
    return request.app.state.svc


def json_response(doc: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(jsonio.dumps(doc), status_code=status, media_type=JSON, headers=headers)


def validation_detail(err: ValidationError, prefix: tuple = ("body",)) -> list[dict[str, Any]]:
    return [
        {"loc": [*prefix, *e["loc"]], "msg": e["msg"], "type": e["type"]}
        for e in err.errors(include_url=False, include_context=False, include_input=False)
    ]


async def read_body(request: Request) -> bytes:
    """The raw body, refused with 413 past max_body_bytes (declared Content-Length or streamed bytes)."""
    limit = state(request).settings.max_body_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"request body of {int(declared)} bytes exceeds the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"request body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def parse_body(request: Request, model: type[M]) -> M:
    """Validate a JSON body against `model` with the service's limits; 400/415/422 with field paths."""
    body = await read_body(request)
    if not body.strip():
        raise HTTPException(400, f"request body is empty: expected a JSON object ({model.__name__})")
    svc = state(request)
    try:
        return model.model_validate_json(body, context=svc.validation_context)
    except ValidationError as err:
        errors = err.errors(include_url=False, include_context=False, include_input=False)
        if any(e["type"] == "json_invalid" for e in errors):
            msg = next(e["msg"] for e in errors if e["type"] == "json_invalid")
            ctype = request.headers.get("content-type", "")
            if ctype and "json" not in ctype.lower():
                raise HTTPException(415, f"request body is not JSON (Content-Type: {ctype}); "
                                         f"send application/json") from None
            raise HTTPException(400, f"request body is not valid JSON: {msg}") from None
        raise HTTPException(422, validation_detail(err)) from None


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _frag(text: str | None) -> Any:
    return jsonio.fragment(text) if text else None


def resource(row: dict[str, Any]) -> bytes:
    """The plan resource from a store row, embedding the stored JSON as-is."""
    return jsonio.dumps({
        "id": row["id"],
        "status": row["status"],
        "created": _iso(row["created"]),
        "updated": _iso(row["updated"]),
        "scenario": _frag(row["scenario"]),
        "options": _frag(row["options"]),
        "guess": _frag(row["guess"]),
        "refined": _frag(row["refined"]),
        "timings": _frag(row["timings"]),
        "error": row["error"],
    })


def resolve_options(request: Request, options: schemas.PlanOptions) -> dict[str, Any]:
    out = options.model_dump()
    if out["timeout_s"] is None:
        out["timeout_s"] = state(request).settings.job_timeout_s
    return out


def guess_for(request: Request, scenario: Scenario) -> dict[str, Any]:
    svc = state(request)
    try:
        g = make_guess(scenario, svc.models)
    except ValueError as exc:  # the library refuses this scenario: the client's input, not a server fault
        raise HTTPException(422, [{"loc": ["body", "scenario"], "msg": str(exc), "type": "value_error"}]) from None
    svc.metrics.guess_latency.observe(g["latency_ms"] / 1e3)
    return g


def get_row(request: Request, plan_id: str) -> dict[str, Any]:
    svc = state(request)
    row = svc.store.get(plan_id, ttl_s=svc.settings.result_ttl_s)
    if row is None:
        raise HTTPException(404, f"no plan with id {plan_id!r} (unknown, or expired after "
                                 f"{svc.settings.result_ttl_s:g} s)")
    return row


def queue_full(exc: QueueFull) -> HTTPException:
    return HTTPException(429, str(exc), headers={"Retry-After": str(exc.retry_after)})


# ---------- security ----------

_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="the service's API key")
_bearer = HTTPBearer(auto_error=False, description="the service's API key as a bearer token")


def require_api_key(
    request: Request,
    key: Annotated[str | None, Security(_key_header)] = None,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None,
) -> None:
    expected = state(request).settings.api_key
    if expected is None:
        return
    given = key if key is not None else (bearer.credentials if bearer is not None else None)
    if given is None or not secrets.compare_digest(given.encode(), expected.get_secret_value().encode()):
        raise HTTPException(
            401,
            "missing or invalid API key: send it as X-API-Key or Authorization: Bearer",
            headers={"WWW-Authenticate": "Bearer"},
        )


# ---------- OpenAPI request bodies ----------

REQUEST_MODELS: list[type[BaseModel]] = [
    schemas.PlanRequest, schemas.SolveRequest, schemas.GuessRequest, schemas.EvaluateRequest,
]


def body_doc(model: type[BaseModel], examples: dict[str, Any]) -> dict[str, Any]:
    """openapi_extra for a handler that validates its own body (schema added to components by the app)."""
    content = {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}, "examples": examples}
    return {"requestBody": {"required": True, "content": {JSON: content}}}


def _plan_examples(options: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for family in FAMILIES:
        scenario = sample(family, 0).model_dump(mode="json")
        out[family] = {"summary": f"sampled {family} scenario (seed 0)", "value": {"scenario": scenario,
                                                                                  "options": options}}
    return out


ERRORS = {
    400: {"model": schemas.ErrorAnswer, "description": "body is not JSON"},
    401: {"model": schemas.ErrorAnswer, "description": "API key missing or wrong (when one is set)"},
    413: {"model": schemas.ErrorAnswer, "description": "body too large"},
    422: {"model": schemas.ValidationErrorAnswer, "description": "invalid input; `loc` is the field path"},
}

# ---------- routes ----------

async def _admit(request: Request, model):
    """Shared front of the refining routes: parse the body, check queue capacity (429), resolve the options
    and compute the guess. Returns (service state, request, options, guess)."""
    svc = state(request)
    req = await parse_body(request, model)
    try:
        svc.jobs.check_capacity()
    except QueueFull as exc:
        raise queue_full(exc) from None
    return svc, req, resolve_options(request, req.options), guess_for(request, req.scenario)


v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_api_key)], responses={401: ERRORS[401]})
ops = APIRouter()


def _start(options: dict, guess: dict) -> tuple:
    """(states, controls) to refine from: the guess only when it is the network's, since the straight-line
    fallback is a worse start than the refiner's own cold start; else (None, None), the cold start."""
    if options["warm_start"] and guess.get("source") == "mlp":
        return guess["states"], guess["controls"]
    return None, None


@v1.post(
    "/plans",
    status_code=202,
    tags=["plans"],
    summary="Plan a scenario: the guess now, the refined plan later",
    responses={202: {"model": schemas.PlanResource, "description": "accepted; `Location` names the plan",
                     "headers": {"Location": {"schema": {"type": "string"}}}},
               429: {"model": schemas.ErrorAnswer, "description": "queue full; see Retry-After"},
               **{k: ERRORS[k] for k in (400, 413, 422)}},
    openapi_extra=body_doc(schemas.PlanRequest, _plan_examples({"warm_start": True, "max_iterations": 40})),
)
async def create_plan(request: Request) -> Response:
    svc, req, options, guess = await _admit(request, schemas.PlanRequest)
    init_states, init_controls = _start(options, guess)
    scenario_doc = req.scenario.model_dump(mode="json")
    job = Job(
        id=new_id(),
        scenario=scenario_doc,
        options=options,
        init_states=init_states,
        init_controls=init_controls,
        guess_ms=guess["latency_ms"],
    )
    row = svc.jobs.submit(job, jsonio.dumps(guess), jsonio.dumps(scenario_doc))
    return Response(resource(row), status_code=202, media_type=JSON, headers={"Location": f"/v1/plans/{job.id}"})


PlanId = Annotated[str, Path(description="the id answered by POST /v1/plans", max_length=64)]


@v1.get(
    "/plans/{plan_id}",
    tags=["plans"],
    summary="A plan; optionally long-poll until it ends",
    responses={200: {"model": schemas.PlanResource}, 404: {"model": schemas.ErrorAnswer}},
)
async def get_plan(
    request: Request,
    plan_id: PlanId,
    wait: Annotated[float | None, Query(ge=0, allow_inf_nan=False,
                                        description="seconds to wait for the plan to end (capped at 30)")] = None,
) -> Response:
    svc = state(request)
    job = svc.jobs.live(plan_id)
    if job is not None and wait:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(job.done.wait(), min(wait, svc.settings.max_wait_s))
    return Response(resource(get_row(request, plan_id)), media_type=JSON)


def _sse(event: str, data: bytes | str) -> bytes:
    if isinstance(data, str):
        data = data.encode()
    return b"event: " + event.encode() + b"\ndata: " + data + b"\n\n"


@v1.get(
    "/plans/{plan_id}/events",
    tags=["plans"],
    summary="Server-Sent Events: `guess`, then `refined` or `failed`, then the stream ends",
    responses={200: {"content": {"text/event-stream": {}}}, 404: {"model": schemas.ErrorAnswer}},
)
async def plan_events(request: Request, plan_id: PlanId) -> StreamingResponse:
    svc = state(request)
    first = get_row(request, plan_id)

    async def stream() -> AsyncIterator[bytes]:
        yield _sse("guess", first["guess"] or "null")
        job = svc.jobs.live(plan_id)
        while job is not None and not job.done.is_set():
            try:
                await asyncio.wait_for(job.done.wait(), SSE_KEEPALIVE_S)
            except TimeoutError:
                yield b": keep-alive\n\n"
        row = svc.store.get(plan_id)
        if row is not None and row["status"] == "succeeded":
            yield _sse("refined", jsonio.dumps({"id": plan_id, "status": "succeeded", "refined": _frag(row["refined"]),
                                                "timings": _frag(row["timings"])}))
        else:
            status = row["status"] if row is not None else "expired"
            error = row["error"] if row is not None else "the plan expired"
            yield _sse("failed", jsonio.dumps({"id": plan_id, "status": status, "error": error,
                                               "timings": _frag(row["timings"]) if row else None}))

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@v1.get(
    "/plans/{plan_id}/plot.png",
    tags=["plans"],
    summary="PNG: guess dashed, refined solid, safety circles",
    responses={200: {"content": {"image/png": {}}}, 404: {"model": schemas.ErrorAnswer}},
    response_class=Response,
)
async def plan_plot(request: Request, plan_id: PlanId) -> Response:
    row = get_row(request, plan_id)
    scenario = Scenario.model_validate(jsonio.loads(row["scenario"]))
    guess = np.asarray(jsonio.loads(row["guess"])["states"], dtype=float) if row["guess"] else None
    refined = np.asarray(jsonio.loads(row["refined"])["states"], dtype=float) if row["refined"] else None
    png = await asyncio.to_thread(render_png, scenario, refined, guess)
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-cache"})


@v1.delete(
    "/plans/{plan_id}",
    tags=["plans"],
    summary="Cancel a queued or running plan",
    responses={200: {"model": schemas.PlanResource}, 404: {"model": schemas.ErrorAnswer},
               409: {"model": schemas.ErrorAnswer, "description": "the plan has already ended"}},
)
async def cancel_plan(request: Request, plan_id: PlanId) -> Response:
    svc = state(request)
    job = svc.jobs.live(plan_id)
    if job is None:
        row = get_row(request, plan_id)
        raise HTTPException(409, f"plan {plan_id} has already {row['status']}; only queued or running plans "
                                 f"can be cancelled")
    svc.jobs.cancel(job)
    return Response(resource(get_row(request, plan_id)), media_type=JSON)


@v1.post(
    "/guess",
    tags=["synchronous"],
    summary="The network's trajectory alone",
    responses={200: {"model": schemas.GuessAnswer}, **{k: ERRORS[k] for k in (400, 413, 422)}},
    openapi_extra=body_doc(schemas.GuessRequest, {
        f: {"summary": f"sampled {f} scenario", "value": {"scenario": sample(f, 0).model_dump(mode="json")}}
        for f in FAMILIES
    }),
)
async def post_guess(request: Request) -> Response:
    req = await parse_body(request, schemas.GuessRequest)
    return Response(jsonio.dumps({"guess": guess_for(request, req.scenario)}), media_type=JSON)


@v1.post(
    "/solve",
    tags=["synchronous"],
    summary="Guess and refined plan in one blocking call (bounded by timeout_s)",
    responses={200: {"model": schemas.SolveAnswer}, 429: {"model": schemas.ErrorAnswer},
               503: {"model": schemas.ErrorAnswer, "description": "the worker process died"},
               504: {"model": schemas.ErrorAnswer, "description": "no result within the timeout"},
               **{k: ERRORS[k] for k in (400, 413, 422)}},
    openapi_extra=body_doc(schemas.SolveRequest, _plan_examples({"max_iterations": 40, "timeout_s": 20})),
)
async def post_solve(request: Request) -> Response:
    svc, req, options, guess = await _admit(request, schemas.SolveRequest)
    init_states, init_controls = _start(options, guess)
    job = Job(
        id=new_id(),
        scenario=req.scenario.model_dump(mode="json"),
        options=options,
        init_states=init_states,
        init_controls=init_controls,
        guess_ms=guess["latency_ms"],
        persist=False,
    )
    svc.jobs.submit(job, None, b"")
    deadline = max(2 * options["timeout_s"], options["timeout_s"] + 10.0)
    try:
        await asyncio.wait_for(job.done.wait(), deadline)
    except TimeoutError:
        svc.jobs.cancel(job, "no result within the deadline")
        raise HTTPException(504, f"no refined plan within {deadline:g} s (queued or running too long)") from None
    except asyncio.CancelledError:  # the client went away
        svc.jobs.cancel(job, "the client disconnected")
        raise
    if job.status != "succeeded":
        code = {"timeout": 504, "worker": 503, "shutdown": 503}.get(job.failure or "", 500)
        raise HTTPException(code, job.error or job.status)
    body = jsonio.dumps({"guess": guess, "refined": jsonio.fragment(job.refined), "timings": job.timings()})
    return Response(body, media_type=JSON)


@v1.post(
    "/evaluate",
    tags=["synchronous"],
    summary="Fuel and constraint violations of any plan",
    responses={200: {"model": schemas.EvaluateAnswer}, **{k: ERRORS[k] for k in (400, 413, 422)}},
    openapi_extra=body_doc(schemas.EvaluateRequest, {
        "di2d-1": {"summary": "straight-line plan of a di2d-1 scenario",
                   "value": schemas.EvaluateRequest.model_config["json_schema_extra"]["examples"][0]}
    }),
)
async def post_evaluate(request: Request) -> Response:
    req = await parse_body(request, schemas.EvaluateRequest)
    arrays = {}
    for name in ("states", "controls"):
        try:
            arrays[name] = np.asarray(getattr(req, name), dtype=float)
        except ValueError:
            raise HTTPException(422, [{"loc": ["body", name], "msg": f"{name}: not a rectangular array "
                                       "(every agent and step needs the same length)", "type": "value_error"}]) from None
    try:
        plan = Plan(req.scenario, arrays["states"], arrays["controls"])
    except ValueError as exc:
        field = str(exc).split(":", 1)[0]
        loc = ["body", field] if field in ("states", "controls") else ["body"]
        raise HTTPException(422, [{"loc": loc, "msg": str(exc), "type": "value_error"}]) from None
    metrics = evaluate(plan.scenario, plan.states, plan.controls)
    return json_response({"metrics": metrics.to_dict()})


@v1.get("/models", tags=["discovery"], summary="The loaded guess models, with model-card metadata")
async def get_models(request: Request) -> Response:
    svc = state(request)
    models = svc.models
    return json_response({
        "source": models.source if models else None,
        "model_dir": svc.settings.model_dir,
        "models": models.cards if models and models.source == "mlp" else [],
        "fallback": INTERPOLATION_CARD,
        "error": svc.models_error,
    })


FamilyName = Literal[tuple(FAMILIES)]  # type: ignore[valid-type]


@v1.get("/scenarios/sample", tags=["discovery"], summary="A scenario sampled from one of the paper's families")
async def get_sample(
    family: Annotated[FamilyName, Query(description="scenario family")] = "di2d-1",  # type: ignore[valid-type]
    seed: Annotated[int, Query(ge=0, le=2**32 - 1)] = 0,
) -> Response:
    return json_response(sample(family, seed).model_dump(mode="json"))


@ops.get("/healthz", tags=["operations"], summary="The process is up")
async def healthz() -> Response:
    return json_response({"status": "ok"})


@ops.get("/readyz", tags=["operations"], summary="Models loaded and workers alive (503 otherwise)",
         responses={503: {"description": "not ready"}})
async def readyz(request: Request) -> Response:
    svc = state(request)
    models_ok = svc.models is not None and svc.models_error is None
    pool = svc.pool
    alive = pool.alive if pool is not None else 0
    ready = models_ok and alive > 0
    doc = {
        "ready": ready,
        "models": {"loaded": models_ok, "source": svc.models.source if svc.models else None,
                   "count": svc.models.count if svc.models and svc.models.source == "mlp" else 0,
                   "error": svc.models_error},
        "workers": {"alive": alive, "total": len(pool.slots) if pool else 0,
                    "slots": pool.describe() if pool else []},
        "queue": {"in_flight": svc.jobs.inflight if svc.jobs else 0, "capacity": svc.settings.queue_size},
    }
    return json_response(doc, status=200 if ready else 503)


@ops.get("/metrics", tags=["operations"], summary="Prometheus metrics (text format)",
         response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def metrics(request: Request) -> Response:
    svc = state(request)
    if svc.pool is not None:
        svc.metrics.workers_alive.set(svc.pool.alive)
    return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)
