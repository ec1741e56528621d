"""Timeouts and cancels stop a refinement cooperatively: the work done is kept (status time_limit and the best
plan), the worker process stays up for the next plan, and only a job that ignores the request is killed, a
grace period past its timeout.

The jobs here are injected and deliberately slow (sleeps, not solves), so no test depends on machine speed.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest

from planner import SolverStatus, load_scenario, refine
from service.core.status import JobStatus
from service.jobs import SOFT_LIMIT_SHARE, backstop_grace
from service.worker import refine_job, refined_answer
from tests.cases import at_rest, scenario_dict, small
from tests.service.conftest import Running, finished, make_settings, running
from tests.service.slow import refine_or_sleep, slow

pytestmark = pytest.mark.anyio

OVERRUN_S = 1.0  # the injected refinement's last "solve" ends this long after the job's timeout
TIMEOUT_S = 1.0
HANG_S = 3600.0
OVERRUN_DT = 1.25  # marker time steps of the injected job: it overruns with a feasible plan, ...
INFEASIBLE_DT = 0.555  # ... it overruns with no feasible plan to return, ...
IGNORING_DT = 0.333  # ... it ignores every request to stop; any other plan is refined for real


def overrun() -> dict:
    """A one-agent scenario with the feasible-overrun marker."""
    return {**small(2), "dt": OVERRUN_DT}


def swap(dt: float) -> dict:
    """Two agents trading places along one line: the straight-line plan collides halfway."""
    return scenario_dict(dt=dt, agents=at_rest(((0.0, 0.0), (1.0, 0.0)), ((1.0, 0.0), (0.0, 0.0))))


def overrunning(scenario: dict[str, Any], states: Any, controls: Any, max_iterations: int,
                time_limit_s: float) -> dict[str, Any]:
    """For the marked scenarios, a refinement whose last solve ends OVERRUN_S past the job's timeout, then stops
    at its time limit with its best plan: feasible (OVERRUN_DT) or the colliding start (INFEASIBLE_DT); one that
    never returns (IGNORING_DT). Other plans are refined for real."""
    t0 = time.monotonic()
    if scenario["dt"] == IGNORING_DT:
        time.sleep(HANG_S)
    if scenario["dt"] == INFEASIBLE_DT:
        out = refined_answer(refine(load_scenario(scenario), should_stop=lambda: True))
    else:
        out = refine_job(scenario, states, controls, max_iterations, None)
        if scenario["dt"] != OVERRUN_DT:
            return out
        out["solver"]["status"] = SolverStatus.TIME_LIMIT.value
    time.sleep(max(0.0, t0 + time_limit_s / SOFT_LIMIT_SHARE + OVERRUN_S - time.monotonic()))
    return out


async def test_a_plan_past_its_timeout_with_a_feasible_plan_succeeds_with_status_time_limit(tmp_path):
    async with Running(make_settings(tmp_path), refine_job=overrunning) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": overrun(), "options": {"timeout_s": TIMEOUT_S}})).json()["id"]
        done = await finished(c, plan_id)
        assert done["status"] == JobStatus.SUCCEEDED, done["error"]
        assert done["refined"]["solver"]["status"] == "time_limit" and done["refined"]["metrics"]["feasible"]
        assert done["timings"]["refine_ms"] >= (TIMEOUT_S + OVERRUN_S) * 1e3  # it answered after its timeout
        assert (await c.get("/readyz")).json()["workers"]["slots"][0]["restarts"] == 0
        r = await c.post("/v1/solve", json={"scenario": overrun(), "options": {"timeout_s": TIMEOUT_S}})
        assert r.status_code == 200, r.text
        assert r.json()["refined"]["solver"]["status"] == "time_limit"


async def test_a_plan_past_its_timeout_with_no_feasible_plan_fails_with_that_plan_and_its_violation(tmp_path):
    async with Running(make_settings(tmp_path), refine_job=overrunning) as c:
        r = await c.post("/v1/plans", json={"scenario": swap(INFEASIBLE_DT), "options": {"timeout_s": TIMEOUT_S}})
        done = await finished(c, r.json()["id"])
        assert done["status"] == JobStatus.FAILED
        assert "no feasible plan within the timeout of 1 s" in done["error"]
        assert "largest relative violation" in done["error"]
        refined = done["refined"]  # the best plan is kept, with its violations
        assert refined["solver"]["status"] == "time_limit" and not refined["metrics"]["feasible"]
        assert len(refined["states"]) == 2
        r = await c.post("/v1/solve", json={"scenario": swap(INFEASIBLE_DT), "options": {"timeout_s": TIMEOUT_S}})
        assert r.status_code == 504 and "no feasible plan" in r.json()["detail"]


async def test_a_job_that_ignores_its_timeout_is_killed_only_after_the_grace_period(tmp_path):
    async with Running(make_settings(tmp_path), refine_job=overrunning) as c:
        r = await c.post("/v1/plans", json={"scenario": swap(IGNORING_DT), "options": {"timeout_s": TIMEOUT_S}})
        done = await finished(c, r.json()["id"])
        assert done["status"] == JobStatus.FAILED and done["refined"] is None
        assert "timeout of 1 s and did not stop within" in done["error"]
        assert done["timings"]["refine_ms"] >= (TIMEOUT_S + backstop_grace(TIMEOUT_S)) * 1e3
        follow = (await c.post("/v1/plans", json={"scenario": small(3)})).json()["id"]
        assert (await finished(c, follow))["status"] == JobStatus.SUCCEEDED  # a fresh worker took over
        assert (await c.get("/readyz")).json()["workers"]["slots"][0]["restarts"] == 1


async def test_cancelling_a_running_plan_stops_it_and_the_same_worker_serves_the_next_plan(tmp_path):
    async with Running(make_settings(tmp_path), refine_job=refine_or_sleep) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        await running(c, plan_id)
        before = (await c.get("/readyz")).json()["workers"]["slots"][0]
        assert (await c.delete(f"/v1/plans/{plan_id}")).json()["status"] == JobStatus.CANCELLED
        follow = (await c.post("/v1/plans", json={"scenario": small(3)})).json()["id"]
        assert (await finished(c, follow))["status"] == JobStatus.SUCCEEDED
        after = (await c.get("/readyz")).json()["workers"]["slots"][0]
        assert after["pid"] == before["pid"] and after["restarts"] == 0


async def test_plans_timing_out_one_after_another_never_make_the_service_not_ready(tmp_path):
    async with Running(make_settings(tmp_path, workers=2), refine_job=refine_or_sleep) as c:
        deadline = time.monotonic() + 60
        while (await c.get("/readyz")).status_code != 200 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)  # the workers start
        ids = [(await c.post("/v1/plans", json={"scenario": slow(k), "options": {"timeout_s": TIMEOUT_S}})).json()["id"]
               for k in range(6)]
        statuses = []
        pending = set(ids)
        deadline = time.monotonic() + 60
        while pending and time.monotonic() < deadline:
            statuses.append((await c.get("/readyz")).status_code)
            for plan_id in list(pending):
                if (await c.get(f"/v1/plans/{plan_id}")).json()["status"] == JobStatus.FAILED:
                    pending.discard(plan_id)
            await asyncio.sleep(0.05)
        assert not pending
        for plan_id in ids:
            assert "timeout of 1 s" in (await c.get(f"/v1/plans/{plan_id}")).json()["error"]
        assert set(statuses) == {200}  # ready in every sample
        slots = (await c.get("/readyz")).json()["workers"]["slots"]
        assert [s["restarts"] for s in slots] == [0, 0]
