"""Schemathesis against the service in-process (its ASGI integration; no network): every operation of the
OpenAPI document with every built-in check, in positive and negative generation, on a service without an API
key (the default) and on one with a key (so the authentication checks apply), then the stateful phase
(call sequences chained by the links schemathesis infers from the document: a created plan's id feeds its
GET, DELETE, events and plot). The number of examples is bounded so that the suite stays within CI's budget;
`make fuzz` runs the same tests with more examples (PLANNER_FUZZ_EXAMPLES).

A check is switched off only on the operations listed in OFF, each with its reason. Requests the fuzzer once
failed on are in FOUND: test_requests_the_fuzzer_found_now_conform replays each with the check that failed."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import CHECKS, load_all_checks
from schemathesis.config import SchemathesisConfig
from schemathesis.python import asgi

from service.app import app_context, create_app
from service.core.config import Settings

EXAMPLES = int(os.environ.get("PLANNER_FUZZ_EXAMPLES", "10"))  # per operation and phase: a smoke run for CI
STATEFUL_STEPS = 6  # calls per stateful scenario: room for create -> read -> events/plot -> cancel -> read
BASE_URL = "http://127.0.0.1"  # the Host a local client sends (the service may refuse other hosts)
READY_WITHIN_S = 60.0  # bound on the service's start (models, worker processes); never an expected duration
POLL_S = 0.1
JOB_TIMEOUT_S = 10.0  # the fuzzed service's largest timeout_s: a blocking solve answers within twice that ...
MAX_WAIT_S = 2.0  # ... and a long-poll within this, so no call outlasts schemathesis' request timeout
REQUEST_TIMEOUT_S = 60.0  # bound on one call (a solve queued behind others included); never an expected duration
FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,  # refinements run in worker processes; their duration is not the property under test
    derandomize=True,  # the same cases on every run of the same code, so CI is reproducible ...
    database=None,  # ... without an example database in the working directory
    suppress_health_check=list(HealthCheck),  # scenario bodies are large and slow to generate by design
)



PLAN_READS = ("GET /v1/plans/{plan_id}", "GET /v1/plans/{plan_id}/events", "GET /v1/plans/{plan_id}/plot.png")
SCENARIO_BODIES = ("POST /v1/plans", "POST /v1/guess", "POST /v1/solve", "POST /v1/evaluate")


@dataclass(frozen=True)
class Off:
    """A check and the operations it concerns: in OFF, switched off there because the API does not share its
    premise (`why` says which); in FOUND, a defect the fuzzer found (`defect`) and the request (`example`)
    that showed it, replayed with that check."""

    check: str
    operations: tuple[str, ...]
    why: str
    defect: str | None = None
    example: dict[str, Any] = field(default_factory=dict)  # keyword arguments of APIOperation.Case


OFF: tuple[Off, ...] = (
    Off("use_after_free", PLAN_READS, "DELETE cancels a plan, it does not delete it: the cancelled plan stays "
        "readable (status cancelled) until its result TTL, as the API documents"),
    Off("positive_data_acceptance", SCENARIO_BODIES, "a scenario has cross-field rules JSON Schema cannot state "
        "(vector lengths set by the dynamics, starts and goals clear of obstacles, arrays shaped by the horizon); "
        "the 422 names the field, and negative_data_rejection still runs"),
    Off("positive_data_acceptance", ("GET /v1/scenarios/sample",), "`agents` is required by the scalable families "
        "and refused by the paper's fixed-size ones, a rule between two query parameters that JSON Schema cannot "
        "state; the 422 names `agents`"),
)
# Requests the fuzzer once failed on, replayed with the check that failed: each must pass now.
FOUND: tuple[Off, ...] = (
    Off("allow_header_conformance", ("GET /v1/plans/{plan_id}", "DELETE /v1/plans/{plan_id}"),
        "a 405's Allow header named the methods of one route of the path (GET), not every route's (GET, DELETE)",
        defect="405 Allow header", example={"method": "OPTIONS", "path_parameters": {"plan_id": "0" * 32}}),
)


def _config() -> SchemathesisConfig:
    """Schemathesis' configuration, given here rather than discovered (so nothing depends on the working
    directory): every check on, except each entry of OFF on its operations."""
    blocks = [f"request-timeout = {REQUEST_TIMEOUT_S}\n"]
    blocks += [f"[[operations]]\ninclude-name = {list(off.operations)!r}\nchecks.{off.check}.enabled = false\n"
               for off in OFF]
    return SchemathesisConfig.from_str("\n".join(blocks).replace("'", '"'))


class KeepRunning:
    """The app behind a lifespan that starts its runtime (store, models, workers) once and stops it only once
    `final` is set. Schemathesis' pytest plugin ends an ASGI app's lifespan after every test and starts it
    again on the next call; this keeps one service with its plans for the whole module instead."""

    def __init__(self, app: FastAPI):
        self.app, self.final, self._running = app, False, None

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "lifespan":
            return await self.app(scope, receive, send)
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                if self._running is None:
                    self._running = app_context(self.app)
                    await self._running.__aenter__()
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                if self.final and self._running is not None:
                    await self._running.__aexit__(None, None, None)
                    self._running = None
                await send({"type": "lifespan.shutdown.complete"})
                return


FUZZ_MAX_AGENTS, FUZZ_MAX_HORIZON, FUZZ_MAX_OBSTACLES = 12, 100, 10  # size caps under fuzzing (100 steps: the PRO samples)


def _service(**settings: Any) -> tuple[KeepRunning, Any]:
    """A service and its document's schemathesis schema. Built at import, which is cheap: nothing starts until
    the first call. The store is in memory: nothing outlives the module."""
    # Small size caps keep every generated scenario cheap to guess, sample and refine (the document states the
    # caps, so the fuzzer stays within them); the contract checked is the same at any cap.
    caps = {"max_agents": FUZZ_MAX_AGENTS, "max_horizon": FUZZ_MAX_HORIZON, "max_obstacles": FUZZ_MAX_OBSTACLES}
    svc = KeepRunning(create_app(Settings(store_path=":memory:", workers=2, queue_size=8, job_timeout_s=JOB_TIMEOUT_S,
                                          max_wait_s=MAX_WAIT_S, **caps, **settings)))
    loaded = schemathesis.openapi.from_dict(svc.app.openapi(), config=_config())
    loaded.app = svc  # what from_asgi sets; from_asgi itself would start the service at import to read the document
    return svc, loaded


API_KEY = "fuzz-key"
SERVICE, schema = _service()  # the default: no API key, so the document declares no security
KEYED, keyed_schema = _service(api_key=API_KEY)  # every /v1 operation declares the key: the auth checks apply


@pytest.fixture(scope="module", autouse=True)
def service():
    """The services started and ready before the first case, stopped after the last."""
    for svc in (SERVICE, KEYED):
        with asgi.get_client(svc) as client:
            deadline = time.monotonic() + READY_WITHIN_S
            while client.get(f"{BASE_URL}/readyz").status_code != 200 and time.monotonic() < deadline:
                time.sleep(POLL_S)
    yield
    for svc in (SERVICE, KEYED):
        svc.final = True
        with asgi.get_client(svc):  # a lifespan to end (the plugin ended the last test's)
            pass
    asgi.shutdown_lifespans()


@schemathesis.pytest.parametrize(open=schema, keyed=keyed_schema)
@FUZZ_SETTINGS
def test_every_operation_conforms_to_its_document(case):
    headers = {"X-API-Key": API_KEY} if case.operation.schema.app is KEYED else None
    case.call_and_validate(base_url=BASE_URL, headers=headers)


class CallSequences(schema.as_state_machine()):
    def get_call_kwargs(self, case):
        return {"base_url": BASE_URL}


def test_call_sequences_conform_to_the_document():
    # Generation only, as schemathesis' own default for state machines: a sequence replayed against a live
    # service need not take the same turns (a plan may have ended meanwhile), so a failure is reported as
    # found rather than shrunk by replays that diverge.
    CallSequences.run(settings=settings(FUZZ_SETTINGS, stateful_step_count=STATEFUL_STEPS, phases=[Phase.generate]))


def _found_cases():
    for found in FOUND:
        for label in found.operations:
            yield pytest.param(found, label, id=f"{found.check}-{label}")


@pytest.mark.parametrize(("found", "label"), list(_found_cases()))
def test_requests_the_fuzzer_found_now_conform(found: Off, label: str):
    """The request the fuzzer found, checked by the check that failed on it."""
    load_all_checks()
    method, path = label.split(" ", 1)
    case = schema[path][method].Case(**found.example)
    case.call_and_validate(base_url=BASE_URL, checks=CHECKS.get_by_names([found.check]))
