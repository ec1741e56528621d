"""Anytime answers: a running plan's first feasible plan reaches the client as soon as the refiner has it (the
plan resource's `first_feasible`, the event stream's `feasible` event, `timings.first_feasible_ms`), and a plan
stopped at its timeout after that ends `succeeded` with solver status `time_limit` and its plan, its worker
asked to stop rather than killed.

The plans that must still run when the test looks are the injected `tests.service.slow` jobs (a first feasible
plan, then running until asked to stop), so no test depends on how long a real refinement takes.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from planner import SolverStatus, evaluate, load_scenario, sample
from service import jsonio, worker
from service.core.status import UNFINISHED, JobStatus
from tests.cases import at_rest, scenario_dict
from tests.service.conftest import CLIENT_TIMEOUT_S, Running, finished, make_settings
from tests.service.slow import feasible_then_waiting

pytestmark = pytest.mark.anyio

TIMEOUT_S = 1.0  # the shortest timeout a plan may ask for: the injected job then answers when asked to stop
POLL_S = 0.05


async def first_feasible(c, plan_id: str) -> dict:
    """Poll (without long-polling, which would count as a waiting route) until the running plan shows its first
    feasible plan, or the bound passes; the caller asserts."""
    deadline = time.monotonic() + CLIENT_TIMEOUT_S
    while True:
        doc = (await c.get(f"/v1/plans/{plan_id}")).json()
        if doc["first_feasible"] is not None or doc["status"] not in UNFINISHED or time.monotonic() > deadline:
            return doc
        await asyncio.sleep(POLL_S)


def events_of(text: str) -> list[tuple[str, object]]:
    lines = text.splitlines()
    names = [line.split(": ", 1)[1] for line in lines if line.startswith("event: ")]
    data = [jsonio.loads(line[6:]) for line in lines if line.startswith("data: ")]
    return list(zip(names, data, strict=True))


def assert_feasible_plan_of(scenario: dict, section: dict) -> None:
    """A first feasible section: a plan of the scenario's shape that `evaluate` finds feasible, and its time."""
    sc = load_scenario(scenario)
    states, controls = np.asarray(section["states"]), np.asarray(section["controls"])
    assert states.shape == (sc.n_agents, sc.horizon + 1, sc.nx) and controls.shape == (sc.n_agents, sc.horizon, sc.nu)
    metrics = evaluate(sc, states, controls)
    assert section["metrics"]["feasible"] and metrics.feasible
    assert section["metrics"]["fuel"] == pytest.approx(metrics.fuel)
    assert section["first_feasible_ms"] > 0


async def test_a_running_plan_shows_its_first_feasible_plan_and_its_time_until_it_ends(tmp_path):
    scenario = feasible_then_waiting(1)
    async with Running(make_settings(tmp_path)) as c:
        created = (await c.post("/v1/plans", json={"scenario": scenario})).json()
        assert created["first_feasible"] is None and created["timings"]["first_feasible_ms"] is None
        doc = await first_feasible(c, created["id"])
        assert doc["status"] == JobStatus.RUNNING and doc["refined"] is None
        assert_feasible_plan_of(doc["scenario"], doc["first_feasible"])
        assert doc["timings"]["first_feasible_ms"] == doc["first_feasible"]["first_feasible_ms"]
        cancelled = (await c.delete(f"/v1/plans/{created['id']}")).json()
        assert cancelled["status"] == JobStatus.CANCELLED and cancelled["first_feasible"] is None
        assert cancelled["timings"]["first_feasible_ms"] == doc["timings"]["first_feasible_ms"]


async def test_the_event_stream_sends_the_guess_then_the_first_feasible_plan_then_the_end(tmp_path):
    service = Running(make_settings(tmp_path))
    async with service as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": feasible_then_waiting(2)})).json()["id"]
        stream = asyncio.create_task(c.get(f"/v1/plans/{plan_id}/events"))
        shutdown = service.app.state.shutdown
        assert (await first_feasible(c, plan_id))["first_feasible"] is not None
        deadline = time.monotonic() + CLIENT_TIMEOUT_S
        while shutdown.waiting == 0 and time.monotonic() < deadline:  # the stream is open and waits for the end
            await asyncio.sleep(POLL_S)
        await c.delete(f"/v1/plans/{plan_id}")
        events = events_of((await asyncio.wait_for(stream, CLIENT_TIMEOUT_S)).text)
        assert [name for name, _ in events] == ["guess", "feasible", "failed"]
        (_, feasible), (_, failed) = events[1], events[2]
        assert feasible["id"] == plan_id
        assert_feasible_plan_of(feasible_then_waiting(2), feasible["first_feasible"])
        assert failed["status"] == JobStatus.CANCELLED
        assert failed["timings"]["first_feasible_ms"] == feasible["first_feasible"]["first_feasible_ms"]


async def test_a_plan_past_its_timeout_is_asked_to_stop_and_succeeds_with_status_time_limit_and_its_plan(tmp_path):
    async with Running(make_settings(tmp_path)) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": feasible_then_waiting(3),
                                                   "options": {"timeout_s": TIMEOUT_S}})).json()["id"]
        stream = asyncio.create_task(c.get(f"/v1/plans/{plan_id}/events"))
        done = await finished(c, plan_id)  # the job answers only once the service has asked it to stop
        assert done["status"] == JobStatus.SUCCEEDED, done["error"]
        assert done["refined"]["solver"]["status"] == SolverStatus.TIME_LIMIT and done["refined"]["metrics"]["feasible"]
        assert done["first_feasible"] is None  # the plan has ended: `refined` holds it
        timings = done["timings"]
        assert timings["first_feasible_ms"] is not None and timings["first_feasible_ms"] <= timings["refine_ms"]
        assert (await c.get("/readyz")).json()["workers"]["slots"][0]["restarts"] == 0  # stopped, not killed
        names = [name for name, _ in events_of((await asyncio.wait_for(stream, CLIENT_TIMEOUT_S)).text)]
        assert names[0] == "guess" and names[-1] == "refined" and set(names[1:-1]) <= {"feasible"}
        r = await c.post("/v1/solve", json={"scenario": feasible_then_waiting(3), "options": {"timeout_s": TIMEOUT_S}})
        assert r.status_code == 200, r.text
        solved = r.json()
        assert solved["refined"]["solver"]["status"] == SolverStatus.TIME_LIMIT
        assert solved["timings"]["first_feasible_ms"] <= solved["timings"]["refine_ms"]


async def test_a_solve_refined_for_real_reports_when_its_first_feasible_plan_came(tmp_path):
    async with Running(make_settings(tmp_path)) as c:
        r = await c.post("/v1/solve", json={"scenario": sample("di2d-10", 4).model_dump(mode="json"),
                                            "options": {"warm_start": False}})
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["refined"]["metrics"]["feasible"]
        assert 0 < doc["timings"]["first_feasible_ms"] <= doc["timings"]["refine_ms"]


def test_the_worker_job_reports_the_refiners_first_feasible_plan_once(monkeypatch):
    scenario = sample("di2d-10", 4).model_dump(mode="json")
    reported: list[dict] = []
    monkeypatch.setattr(worker, "report_feasible", reported.append)
    out = worker.refine_job(scenario, None, None, 40, None)
    assert len(reported) == 1
    assert_feasible_plan_of(scenario, {**reported[0], "first_feasible_ms": 1.0})
    assert reported[0]["metrics"]["fuel"] >= out["metrics"]["fuel"] * (1 - 1e-9)  # the final plan is no worse


def test_the_worker_job_stops_when_the_service_asks(monkeypatch):
    swap = scenario_dict(agents=at_rest(((0.0, 0.0), (1.0, 0.0)), ((1.0, 0.0), (0.0, 0.0))))
    monkeypatch.setattr(worker, "stop_requested", lambda: True)
    out = worker.refine_job(swap, None, None, 40, None)
    assert out["solver"]["status"] == SolverStatus.TIME_LIMIT and "stopped on request" in out["solver"]["message"]
