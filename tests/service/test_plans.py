"""POST /v1/plans and the plan resource: 202 with the guess, long-poll, cancel, timeout, SSE, plot, 404."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from planner import SolverStatus
from service import jsonio
from service.core.status import JobStatus
from tests.cases import small
from tests.service.conftest import finished, running, wait_status
from tests.service.slow import slow

pytestmark = pytest.mark.anyio


async def test_post_plan_answers_202_with_guess_then_long_poll_gives_feasible_refined_plan(client):
    r = await client.post("/v1/plans", json={"scenario": small(), "options": {"max_iterations": 30}})
    assert r.status_code == 202
    doc = r.json()
    assert r.headers["location"] == f"/v1/plans/{doc['id']}"
    assert doc["status"] in (JobStatus.QUEUED, JobStatus.RUNNING)
    assert doc["refined"] is None and doc["error"] is None
    assert doc["scenario"]["dynamics"] == {"model": "double_integrator", "dim": 2}  # defaults resolved
    assert doc["options"] == {"warm_start": True, "max_iterations": 30, "timeout_s": 60}
    guess = doc["guess"]
    assert {"source", "states", "controls", "metrics", "latency_ms"} <= set(guess)
    assert np.shape(guess["states"]) == (1, 11, 4) and np.shape(guess["controls"]) == (1, 10, 2)

    done = (await client.get(r.headers["location"], params={"wait": 30})).json()
    assert done["status"] == JobStatus.SUCCEEDED, done["error"]
    refined = done["refined"]
    assert set(refined["solver"]) >= {"status", "iterations", "osqp_iterations", "solve_ms", "warm_started"}
    assert refined["solver"]["status"] in set(SolverStatus)
    assert refined["solver"]["warm_started"] is (guess["source"] == "mlp")
    assert refined["metrics"]["feasible"] is True
    if guess["metrics"]["feasible"]:
        assert refined["metrics"]["fuel"] <= guess["metrics"]["fuel"] * (1 + 1e-9)
    assert set(done["timings"]) == {"guess_ms", "queue_ms", "refine_ms", "total_ms", "first_feasible_ms"}
    assert all(v is not None and v >= 0 for v in done["timings"].values())
    assert done["timings"]["first_feasible_ms"] <= done["timings"]["refine_ms"]
    assert done["first_feasible"] is None  # shown while the plan runs; `refined` holds the final plan
    assert done["created"].endswith("Z") and done["updated"] >= done["created"]


async def test_the_shipped_di2d_1_model_guesses_and_its_guess_is_the_warm_start(client):
    r = await client.post("/v1/plans", json={"scenario": small(2), "options": {"warm_start": True}})
    assert r.json()["guess"]["source"] == "mlp" and r.json()["guess"]["family"] == "di2d-1"
    done = await finished(client, r.json()["id"])
    assert done["refined"]["solver"]["warm_started"] is True


async def test_warm_start_false_refines_from_the_refiners_cold_start(client):
    r = await client.post("/v1/plans", json={"scenario": small(2), "options": {"warm_start": False}})
    done = await finished(client, r.json()["id"])
    assert done["status"] == JobStatus.SUCCEEDED
    assert done["refined"]["solver"]["warm_started"] is False


async def test_a_scenario_no_model_covers_is_refined_from_the_refiners_own_cold_start(client, unserved):
    uncovered = unserved(small(2))  # more obstacles than any shipped model takes
    r = await client.post("/v1/plans", json={"scenario": uncovered, "options": {"warm_start": True}})
    assert r.json()["guess"]["source"] == "interpolation"
    assert r.json()["guess"]["model"] is None and "no model covers" in r.json()["guess"]["message"]
    done = await finished(client, r.json()["id"])
    assert done["status"] == JobStatus.SUCCEEDED and done["refined"]["metrics"]["feasible"] is True
    assert done["refined"]["solver"]["warm_started"] is False  # the straight line is no warm start


async def test_long_poll_returns_when_the_wait_runs_out_and_cancel_stops_a_running_plan(client):
    r = await client.post("/v1/plans", json={"scenario": slow(), "options": {"timeout_s": 60}})
    plan_id = r.json()["id"]
    await running(client, plan_id)
    t0 = time.monotonic()
    polled = (await client.get(f"/v1/plans/{plan_id}", params={"wait": 0.3})).json()
    assert polled["status"] == JobStatus.RUNNING and time.monotonic() - t0 < 10

    r = await client.delete(f"/v1/plans/{plan_id}")
    assert r.status_code == 200
    assert r.json()["status"] == JobStatus.CANCELLED and r.json()["error"] == "cancelled by client"
    assert (await client.get(f"/v1/plans/{plan_id}")).json()["status"] == JobStatus.CANCELLED
    again = await client.delete(f"/v1/plans/{plan_id}")
    assert again.status_code == 409 and "already cancelled" in again.json()["detail"]

    # the killed worker is replaced: the next plan still succeeds
    r = await client.post("/v1/plans", json={"scenario": small(3)})
    assert (await finished(client, r.json()["id"]))["status"] == JobStatus.SUCCEEDED


async def test_a_queued_plan_can_be_cancelled_before_it_runs(tmp_path):
    from tests.service.conftest import Running, make_settings

    async with Running(make_settings(tmp_path, workers=1)) as c:
        first = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        await running(c, first)
        second = (await c.post("/v1/plans", json={"scenario": small()})).json()["id"]
        assert (await c.get(f"/v1/plans/{second}")).json()["status"] == JobStatus.QUEUED
        assert (await c.delete(f"/v1/plans/{second}")).json()["status"] == JobStatus.CANCELLED
        await c.delete(f"/v1/plans/{first}")
        third = (await c.post("/v1/plans", json={"scenario": small(2)})).json()["id"]
        assert (await finished(c, third))["status"] == JobStatus.SUCCEEDED
        assert (await c.get(f"/v1/plans/{second}")).json()["refined"] is None  # it never ran


async def test_a_plan_past_its_timeout_fails_with_the_reason_and_solve_answers_504(client):
    r = await client.post("/v1/plans", json={"scenario": slow(), "options": {"timeout_s": 1}})
    done = await finished(client, r.json()["id"])
    assert done["status"] == JobStatus.FAILED
    assert "timeout of 1 s" in done["error"]
    r = await client.post("/v1/solve", json={"scenario": slow(), "options": {"timeout_s": 1}})
    assert r.status_code == 504
    assert "timeout" in r.json()["detail"]


def _events(text: str) -> tuple[list[str], list]:
    lines = text.splitlines()
    events = [line.split(": ", 1)[1] for line in lines if line.startswith("event: ")]
    data = [jsonio.loads(line[6:]) for line in lines if line.startswith("data: ")]
    return events, data


async def test_sse_sends_guess_then_refined_then_ends(client):
    r = await client.post("/v1/plans", json={"scenario": small(4)})
    plan_id = r.json()["id"]
    r = await client.get(f"/v1/plans/{plan_id}/events")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/event-stream")
    events, data = _events(r.text)
    assert events in (["guess", "refined"], ["guess", "feasible", "refined"])  # `feasible` if the stream opened in time
    assert data[0]["source"] and np.shape(data[0]["states"]) == (1, 11, 4)
    assert data[-1]["id"] == plan_id and data[-1]["status"] == JobStatus.SUCCEEDED
    assert data[-1]["refined"]["metrics"]["feasible"] is True


async def test_sse_sends_failed_for_a_cancelled_plan(client):
    r = await client.post("/v1/plans", json={"scenario": slow()})
    plan_id = r.json()["id"]
    stream = asyncio.create_task(client.get(f"/v1/plans/{plan_id}/events"))
    await running(client, plan_id)
    await client.delete(f"/v1/plans/{plan_id}")
    text = (await asyncio.wait_for(stream, 30)).text
    events, data = _events(text)
    assert events == ["guess", "failed"]
    assert '"status":"cancelled"' in text
    assert data[1] == {"id": plan_id, "status": JobStatus.CANCELLED, "error": "cancelled by client",
                       "timings": data[1]["timings"]}


async def test_plot_is_a_png_of_the_plan_before_and_after_refinement(client):
    r = await client.post("/v1/plans", json={"scenario": slow(5)})
    plan_id = r.json()["id"]
    before = await client.get(f"/v1/plans/{plan_id}/plot.png")  # the guess alone
    assert before.status_code == 200 and before.content.startswith(b"\x89PNG\r\n\x1a\n")
    await client.delete(f"/v1/plans/{plan_id}")
    r = await client.post("/v1/plans", json={"scenario": small(5)})
    plan_id = r.json()["id"]
    await finished(client, plan_id)
    r = await client.get(f"/v1/plans/{plan_id}/plot.png")
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/png"
    assert r.content.startswith(b"\x89PNG\r\n\x1a\n")


@pytest.mark.parametrize("method,suffix", [("GET", ""), ("DELETE", ""), ("GET", "/events"), ("GET", "/plot.png")])
async def test_unknown_plan_id_answers_404(client, method, suffix):
    r = await client.request(method, f"/v1/plans/{'0' * 32}{suffix}")
    assert r.status_code == 404
    assert "no plan" in r.json()["detail"]


async def test_a_plan_id_longer_than_any_id_answers_422(client):
    r = await client.get(f"/v1/plans/{'0' * 65}")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["path", "plan_id"]


async def test_long_poll_is_capped_by_max_wait(tmp_path):
    from tests.service.conftest import Running, make_settings

    async with Running(make_settings(tmp_path, max_wait_s=0.2)) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        await wait_status(c, plan_id, {JobStatus.RUNNING})
        t0 = time.monotonic()
        doc = (await c.get(f"/v1/plans/{plan_id}", params={"wait": 30})).json()
        assert doc["status"] in (JobStatus.QUEUED, JobStatus.RUNNING)
        assert time.monotonic() - t0 < 10  # the plan never ends: only the cap can have ended the wait
        await c.delete(f"/v1/plans/{plan_id}")
