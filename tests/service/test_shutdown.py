"""Shutdown with clients waiting: an open event stream gets a last `shutdown` event and a long-poll a JSON 503 as
soon as the server begins to stop, so a SIGTERM is not held up by them until the graceful timeout cuts them off."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from service import jsonio
from service.app import begin_shutdown
from service.core.status import JobStatus
from service.core.timeouts import within
from tests.service.conftest import Running, make_settings, running
from tests.service.slow import slow
from tests.service.test_e2e import READY_WITHIN_S, ROOT, STOP_WITHIN_S, free_port

pytestmark = pytest.mark.anyio
ANSWER_WITHIN_S = 20  # a bound, never an expected duration: far below the long-poll's own wait
LONG_POLL_S = 30


async def _until_waiting(app, n: int = 1) -> None:
    """Until `n` routes wait on the plan (bounded: without them, the assertions that follow fail)."""
    deadline = time.monotonic() + ANSWER_WITHIN_S
    while app.state.shutdown.waiting < n and time.monotonic() < deadline:
        await asyncio.sleep(0.01)


def _events(body: str) -> list[tuple[str, str]]:
    """(event, data) of each Server-Sent Events frame; comment lines skipped."""
    frames = []
    for block in body.split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.splitlines() if line and not line.startswith(":"))
        if "event" in fields:
            frames.append((fields["event"], fields.get("data", "")))
    return frames


async def test_a_long_poll_answers_a_json_503_when_the_service_begins_to_stop(tmp_path):
    runner = Running(make_settings(tmp_path))
    async with runner as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        await running(c, plan_id)
        poll = asyncio.create_task(c.get(f"/v1/plans/{plan_id}", params={"wait": LONG_POLL_S}))
        await _until_waiting(runner.app)
        begin_shutdown(runner.app)
        r = await asyncio.wait_for(poll, ANSWER_WITHIN_S)
    assert r.status_code == 503
    assert "shutting down" in r.json()["detail"] and int(r.headers["retry-after"]) >= 1


async def test_an_open_event_stream_ends_with_a_shutdown_event(tmp_path):
    runner = Running(make_settings(tmp_path))
    async with runner as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        await running(c, plan_id)
        stream = asyncio.create_task(c.get(f"/v1/plans/{plan_id}/events"))
        await _until_waiting(runner.app)
        begin_shutdown(runner.app)
        r = await asyncio.wait_for(stream, ANSWER_WITHIN_S)
    events = _events(r.text)
    assert [e for e, _ in events] == ["guess", "shutdown"]
    last = jsonio.loads(events[-1][1])
    assert last["id"] == plan_id and last["status"] == JobStatus.RUNNING and "resumes" in last["error"]


async def test_a_blocking_solve_answers_a_json_503_when_the_service_begins_to_stop(tmp_path):
    runner = Running(make_settings(tmp_path))
    async with runner as c:
        solve = asyncio.create_task(c.post("/v1/solve", json={"scenario": slow()}))
        await _until_waiting(runner.app)
        begin_shutdown(runner.app)
        r = await asyncio.wait_for(solve, ANSWER_WITHIN_S)
        assert (await c.get("/readyz")).json()["queue"]["in_flight"] == 0  # its plan was cancelled
    assert r.status_code == 503 and "shutting down" in r.json()["detail"]


async def test_requests_that_do_not_wait_are_answered_as_usual_during_shutdown(tmp_path):
    runner = Running(make_settings(tmp_path))
    async with runner as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": slow()})).json()["id"]
        begin_shutdown(runner.app)
        assert (await c.get(f"/v1/plans/{plan_id}")).status_code == 200
        assert (await c.get("/healthz")).status_code == 200


@pytest.mark.e2e
def test_sigterm_ends_an_open_stream_with_its_last_event_without_the_graceful_timeout(tmp_path):
    """A real server (the slow test job) with an open stream on a running plan is sent SIGTERM."""
    port = free_port()
    env = {**os.environ, "PLANNER_HOST": "127.0.0.1", "PLANNER_PORT": str(port), "PLANNER_WORKERS": "1",
           "PLANNER_STORE_PATH": str(tmp_path / "jobs.sqlite"), "PLANNER_LOG_LEVEL": "info"}
    log = tmp_path / "server.log"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "tests.service.slow_server"], cwd=ROOT, env=env,
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=READY_WITHIN_S) as c:
            deadline = time.monotonic() + READY_WITHIN_S
            while time.monotonic() < deadline:
                try:
                    if c.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            plan_id = c.post("/v1/plans", json={"scenario": slow()}).json()["id"]
            with c.stream("GET", f"/v1/plans/{plan_id}/events") as r:
                lines = r.iter_lines()
                assert next(lines) == "event: guess"  # the stream is open and waiting for the plan
                proc.send_signal(signal.SIGTERM)
                rest = "\n".join(lines)
        assert proc.wait(STOP_WITHIN_S) in (0, -signal.SIGTERM)  # uvicorn ends by re-raising the signal it handled
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    events = _events(rest)
    assert events and events[-1][0] == "shutdown", rest[-500:]
    text = log.read_text()
    assert "graceful shutdown exceeded" not in text and "CancelledError" not in text, text[-2000:]


async def test_a_wait_cancelled_as_its_answer_arrives_is_still_cancelled():
    """The race that once hung the service's stop on Python 3.11 (asyncio.wait_for swallowed the cancellation
    and the slot's task went back to the queue): the answer is set and the task cancelled before it runs again."""
    answer = asyncio.get_running_loop().create_future()
    waiting = asyncio.create_task(within(asyncio.shield(answer), LONG_POLL_S))
    await asyncio.sleep(0)  # the task now waits for the answer
    answer.set_result("the job's answer")
    waiting.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiting


async def test_a_bounded_wait_gives_the_answer_in_time_and_a_timeout_after_it():
    done = asyncio.get_running_loop().create_future()
    done.set_result(1)
    assert await within(done, 0) == 1
    with pytest.raises(TimeoutError):
        await within(asyncio.sleep(LONG_POLL_S), 0.01)
