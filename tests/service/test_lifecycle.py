"""The runtime: the bounded queue (429), readiness, restart recovery, graceful shutdown, workers, the store."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from planner import load_scenario
from planner.guesses import interpolation
from service import jsonio
from service.core.status import JobStatus
from service.pool import RefinePool, WorkerError
from service.store import JobStore
from tests.cases import small
from tests.service.conftest import Running, finished, make_settings, running
from tests.service.slow import slow

pytestmark = pytest.mark.anyio


async def test_full_queue_answers_429_with_retry_after(tmp_path):
    async with Running(make_settings(tmp_path, queue_size=1)) as c:
        first = await c.post("/v1/plans", json={"scenario": slow()})
        assert first.status_code == 202
        r = await c.post("/v1/plans", json={"scenario": small()})
        assert r.status_code == 429
        assert 1 <= int(r.headers["retry-after"]) <= 60
        assert "queue full" in r.json()["detail"]
        assert (await c.post("/v1/solve", json={"scenario": small()})).status_code == 429
        assert (await c.get("/readyz")).json()["queue"] == {"in_flight": 1, "capacity": 1}
        assert (await c.delete(first.headers["location"])).status_code == 200
        assert (await c.post("/v1/plans", json={"scenario": small()})).status_code == 202
        text = (await c.get("/metrics")).text
        assert 'planner_jobs_total{status="rejected"} 2.0' in text
        assert 'planner_jobs_total{status="cancelled"} 1.0' in text


async def test_a_full_queue_still_answers_invalid_bodies_with_422(tmp_path):
    async with Running(make_settings(tmp_path, queue_size=1)) as c:
        await c.post("/v1/plans", json={"scenario": slow()})
        r = await c.post("/v1/plans", json={"scenario": {**small(), "dt": -1}})
        assert r.status_code == 422  # the body is judged first, as before the queue


async def test_readyz_is_503_until_a_worker_is_up(tmp_path):
    async with Running(make_settings(tmp_path)) as c:
        r = await c.get("/readyz")
        assert r.status_code == 503 and r.json()["ready"] is False
        assert r.json()["models"]["loaded"] is True  # models load before the workers start
        deadline = time.monotonic() + 60
        while (await c.get("/readyz")).status_code != 200 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        assert (await c.get("/readyz")).status_code == 200


async def test_readyz_is_503_when_the_models_do_not_load(tmp_path):
    bad = tmp_path / "models" / "broken"
    bad.mkdir(parents=True)
    (bad / "card.json").write_text("{not json")
    (bad / "model.safetensors").write_bytes(b"\0")
    async with Running(make_settings(tmp_path, model_dir=str(tmp_path / "models"))) as c:
        r = await c.get("/readyz")
        assert r.status_code == 503 and r.json()["models"]["loaded"] is False
        assert "could not load models" in r.json()["models"]["error"]
        g = (await c.post("/v1/guess", json={"scenario": small()})).json()["guess"]
        assert g["source"] == "interpolation" and "did not load" in g["message"]
        doc = (await c.get("/v1/models")).json()
        assert doc["source"] is None and doc["models"] == [] and doc["error"]


def _row(job_id: str, status: str, scenario: dict, source: str = "interpolation", warm_start: bool = True) -> dict:
    """A stored plan as the routes write it; its guess is the straight line, labelled `source`."""
    sc = load_scenario(scenario)
    states, controls = interpolation(sc)
    now = time.time()
    return {"id": job_id, "status": status, "created": now, "updated": now,
            "scenario": jsonio.dumps(scenario).decode(),
            "options": jsonio.dumps({"warm_start": warm_start, "max_iterations": 30, "timeout_s": 30}).decode(),
            "guess": jsonio.dumps({"source": source, "states": states, "controls": controls,
                                   "metrics": {}, "latency_ms": 0.1}).decode(),
            "timings": jsonio.dumps({"guess_ms": 0.1, "queue_ms": None, "refine_ms": None,
                                     "total_ms": None}).decode()}


def _store(path: str, *rows: dict) -> None:
    store = JobStore(path)
    for row in rows:
        store.insert(row)
    store.close()


async def test_restart_reruns_queued_plans_and_fails_plans_left_running(tmp_path):
    s = make_settings(tmp_path)
    _store(s.store_path, _row("a" * 32, JobStatus.QUEUED, small()), _row("b" * 32, JobStatus.RUNNING, small()))
    async with Running(s) as c:
        rerun = await finished(c, "a" * 32)
        assert rerun["status"] == JobStatus.SUCCEEDED and rerun["refined"]["metrics"]["feasible"] is True
        assert rerun["timings"]["guess_ms"] == 0.1  # the stored guess's time is kept
        left = (await c.get(f"/v1/plans/{'b' * 32}")).json()
        assert left["status"] == JobStatus.FAILED and "interrupted by restart" in left["error"]


@pytest.mark.parametrize(
    "source,warm_start,warm_started",
    [
        ("interpolation", True, False),  # the straight line is no warm start: the refiner's cold start
        ("mlp", True, True),  # a network's guess is
        ("mlp", False, False),  # unless the client asked for the cold start
    ],
)
async def test_restart_recovery_starts_from_where_a_new_plan_would(tmp_path, source, warm_start, warm_started):
    s = make_settings(tmp_path)
    _store(s.store_path, _row("c" * 32, JobStatus.QUEUED, small(), source=source, warm_start=warm_start))
    async with Running(s) as c:
        done = await finished(c, "c" * 32)
        assert done["status"] == JobStatus.SUCCEEDED, done["error"]
        assert done["refined"]["solver"]["warm_started"] is warm_started


async def test_a_stored_row_this_version_cannot_read_fails_with_the_reason(tmp_path):
    s = make_settings(tmp_path)
    row = {**_row("d" * 32, JobStatus.QUEUED, small()), "guess": '{"source": "mlp"}'}  # no arrays
    _store(s.store_path, row)
    async with Running(s) as c:
        doc = (await c.get(f"/v1/plans/{'d' * 32}")).json()
        assert doc["status"] == JobStatus.FAILED and "could not be re-queued after restart" in doc["error"]


async def test_graceful_shutdown_puts_running_plans_back_in_the_queue(tmp_path):
    s = make_settings(tmp_path)
    async with Running(s) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        await running(c, plan_id)
    store = JobStore(s.store_path)
    assert store.get(plan_id)["status"] == JobStatus.QUEUED
    store.close()


async def test_worker_answers_larger_than_the_pipe_buffer_arrive_whole_and_errors_carry_the_reason():
    pool = RefinePool(1)
    try:
        await asyncio.wait_for(asyncio.gather(*pool.start()), 60)
        big = await pool.slots[0].run(np.ones, (1000, 1000), timeout=30)  # 8 MB, many pipe buffers
        assert big.shape == (1000, 1000) and big.sum() == 1e6
        with pytest.raises(WorkerError, match="ValueError"):
            await pool.slots[0].run(math.sqrt, -1.0, timeout=30)
        assert pool.slots[0].alive  # a failing job does not cost the process
    finally:
        await pool.close()


async def test_a_job_that_raises_fails_its_plan_with_the_reason_and_the_slot_keeps_serving(tmp_path):
    async with Running(make_settings(tmp_path), refine_job=math.sqrt) as c:  # sqrt of a dict: TypeError
        plan_id = (await c.post("/v1/plans", json={"scenario": small()})).json()["id"]
        done = await finished(c, plan_id)
        assert done["status"] == JobStatus.FAILED and "refinement error: TypeError" in done["error"]
        r = await c.post("/v1/solve", json={"scenario": small()})
        assert r.status_code == 422 and "TypeError" in r.json()["detail"][0]["msg"]  # never a 500
        assert (await c.get("/readyz")).json()["workers"]["slots"][0]["restarts"] == 0


def test_store_expires_finished_plans_after_the_ttl(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    done, queued = _row("e" * 32, JobStatus.SUCCEEDED, small()), _row("f" * 32, JobStatus.QUEUED, small())
    store.insert(done)
    store.insert(queued)
    assert store.get(done["id"], ttl_s=3600) is not None
    assert store.get(done["id"], ttl_s=-1) is None  # past its TTL: not served even before the sweep
    assert store.expire(ttl_s=3600, now=time.time() + 7200) == 1  # queued plans never expire
    assert store.get(done["id"]) is None and store.get(queued["id"]) is not None
    assert [r["id"] for r in store.unfinished()] == [queued["id"]]
    assert store.count() == 1 and store.count(JobStatus.QUEUED) == 1
    store.close()
