"""Worker processes that die while idle are noticed and started again; a plan sent to a worker that was already
gone never started, so it runs on another worker instead of failing."""

from __future__ import annotations

import asyncio
import math
import os
import signal
import time
from pathlib import Path

import pytest

from service.core.status import JobStatus
from service.pool import RefinePool, WorkerLost
from tests.cases import small
from tests.service.conftest import Running, finished, make_settings

LIMIT_S = 60  # an upper bound for a worker to start or a state to be reached, never an expected duration
POLL_S = 0.05

pytestmark = pytest.mark.anyio


def kill_and_wait(pid: int) -> None:
    """SIGKILL pid and block until it has ended (gone, or a zombie nobody has reaped), without yielding to the
    event loop: the service can only learn of the death from the process itself."""
    os.kill(pid, signal.SIGKILL)
    stat = Path(f"/proc/{pid}/stat")
    deadline = time.monotonic() + LIMIT_S
    while time.monotonic() < deadline:
        try:
            if stat.read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                return
        except (FileNotFoundError, ProcessLookupError):
            return
        time.sleep(POLL_S)
    raise AssertionError(f"process {pid} did not end")


async def slot_doc(client, index: int = 0) -> dict:
    return (await client.get("/readyz")).json()["workers"]["slots"][index]


async def until(client, predicate, index: int = 0) -> dict:
    """Poll /readyz until predicate(slot document) holds (or the bound passes; the caller asserts)."""
    deadline = time.monotonic() + LIMIT_S
    doc = await slot_doc(client, index)
    while not predicate(doc) and time.monotonic() < deadline:
        await asyncio.sleep(POLL_S)
        doc = await slot_doc(client, index)
    return doc


async def test_an_idle_worker_that_dies_is_restarted_and_readyz_tells_the_truth(tmp_path):
    async with Running(make_settings(tmp_path, workers=1)) as c:
        first = await until(c, lambda s: s["alive"])
        kill_and_wait(first["pid"])
        doc = await until(c, lambda s: s["pid"] not in (None, first["pid"]) and s["alive"])
        assert doc["alive"] and doc["pid"] != first["pid"] and doc["restarts"] == 1
        assert "died while idle" in doc["last_error"] and "killed by signal 9" in doc["last_error"]


async def test_a_plan_submitted_after_its_only_worker_died_idle_succeeds_on_the_fresh_one(tmp_path):
    async with Running(make_settings(tmp_path, workers=1)) as c:
        first = await until(c, lambda s: s["alive"])
        kill_and_wait(first["pid"])
        plan_id = (await c.post("/v1/plans", json={"scenario": small(4)})).json()["id"]
        done = await finished(c, plan_id)
        assert done["status"] == JobStatus.SUCCEEDED, done["error"]
        assert (await slot_doc(c))["pid"] != first["pid"]


async def test_a_job_handed_to_a_process_that_is_already_gone_is_reported_as_never_started():
    pool = RefinePool(1)
    try:
        await asyncio.wait_for(asyncio.gather(*pool.start()), LIMIT_S)
        slot = pool.slots[0]
        kill_and_wait(slot.pid)  # the event loop has not run since: the slot still looks alive
        with pytest.raises(WorkerLost, match="before it started"):
            await slot.run(math.sqrt, 4.0, timeout=LIMIT_S)
        await asyncio.wait_for(slot.ready.wait(), LIMIT_S)  # ... and it starts a fresh process
        assert await slot.run(math.sqrt, 4.0, timeout=LIMIT_S) == 2.0 and slot.restarts == 1
    finally:
        await pool.close()
