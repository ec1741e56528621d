"""End-to-end tests against real uvicorn processes on 127.0.0.1, bounded in time: `python -m service` as
shipped, and the same server with the deliberately slow test job (`tests.service.slow_server`)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from planner import sample
from service.core.status import TERMINAL, JobStatus
from tests.cases import small
from tests.service.slow import slow

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[2]
READY_WITHIN_S = 90  # bounds, never expected durations
STOP_WITHIN_S = 20
SHIPPED = ("service",)
SLOW = ("tests.service.slow_server",)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`python -m MODULE` on a free loopback port, with its own store; stopped by the test."""

    def __init__(self, store: Path, module: tuple[str, ...] = SHIPPED, workers: int = 2):
        self.store = store
        self.module = module
        self.workers = workers
        self.proc: subprocess.Popen | None = None

    def start(self) -> Server:
        self.port = free_port()
        env = {**os.environ, "PLANNER_HOST": "127.0.0.1", "PLANNER_PORT": str(self.port),
               "PLANNER_STORE_PATH": str(self.store), "PLANNER_WORKERS": str(self.workers),
               "PLANNER_LOG_LEVEL": "warning", "PLANNER_JOB_TIMEOUT_S": "150"}
        self.proc = subprocess.Popen([sys.executable, "-m", *self.module], cwd=ROOT, env=env)
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=40)
        deadline = time.monotonic() + READY_WITHIN_S
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, "the server exited during startup"
            try:
                if self.client.get("/readyz").status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"the server did not become ready within {READY_WITHIN_S} s")

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is None:
            return
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(STOP_WITHIN_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.proc = None


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("e2e") / "jobs.sqlite").start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def slow_server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("e2e-slow") / "jobs.sqlite", module=SLOW).start()
    yield srv
    srv.stop()


def poll(client: httpx.Client, plan_id: str, want: set[str], limit_s: float) -> dict:
    deadline = time.monotonic() + limit_s
    while True:
        doc = client.get(f"/v1/plans/{plan_id}", params={"wait": min(5.0, limit_s)}).json()
        if doc["status"] in want or time.monotonic() > deadline:
            return doc
        time.sleep(0.05)


# family -> (seed, options); pro-10 has its own test below.
FAMILY_CASES = {
    "di2d-1": (1, {}),
    "di2d-10": (0, {}),
    "pro-1": (0, {}),
}


def post_family(server: Server, family: str, seed: int, options: dict) -> dict:
    """Post a sampled scenario; the answer carries the guess at once."""
    scenario = sample(family, seed)
    r = server.client.post("/v1/plans", json={"scenario": scenario.model_dump(mode="json"), "options": options})
    assert r.status_code == 202, r.text
    doc = r.json()
    assert doc["status"] in (JobStatus.QUEUED, JobStatus.RUNNING) and doc["refined"] is None
    n, t, nx = scenario.n_agents, scenario.horizon, scenario.nx
    assert np.shape(doc["guess"]["states"]) == (n, t + 1, nx)
    assert np.shape(doc["guess"]["controls"]) == (n, t, scenario.nu)
    return doc


def check_refined(server: Server, family: str, doc: dict, limit_s: float) -> None:
    """The plan ends succeeded, feasible, warm-started from a network's guess, with no more fuel than a
    feasible guess."""
    done = poll(server.client, doc["id"], set(TERMINAL), limit_s=limit_s)
    assert done["status"] == JobStatus.SUCCEEDED, (family, done["status"], done["error"])
    metrics = done["refined"]["metrics"]
    assert metrics["feasible"] is True, (family, metrics["relative_violations"])
    assert done["refined"]["solver"]["warm_started"] is (doc["guess"]["source"] == "mlp")
    guess = doc["guess"]["metrics"]
    if guess["feasible"]:
        assert metrics["fuel"] <= guess["fuel"] * (1 + 1e-9), family
    assert done["timings"]["total_ms"] >= done["timings"]["refine_ms"] > 0


def test_each_family_gets_the_guess_at_once_then_a_feasible_refined_plan(server):
    posted = {family: post_family(server, family, seed, options) for family, (seed, options) in FAMILY_CASES.items()}
    for family, doc in posted.items():
        check_refined(server, family, doc, limit_s=150)


def test_pro_10_warm_started_from_a_shipped_model_gets_a_feasible_refined_plan(server):
    doc = post_family(server, "pro-10", 0, {"timeout_s": 140})
    assert doc["guess"]["source"] == "mlp" and doc["guess"]["family"] == "pro-10"
    check_refined(server, "pro-10", doc, limit_s=150)


def test_the_shipped_server_serves_its_openapi_document_and_metrics(server):
    doc = server.client.get("/openapi.json").json()
    assert doc["components"]["schemas"]["JobStatus"]["enum"] == [s.value for s in JobStatus]
    assert 'route="/v1/plans"' in server.client.get("/metrics").text


def test_sse_streams_the_guess_before_the_plan_ends(slow_server):
    client = slow_server.client
    plan_id = client.post("/v1/plans", json={"scenario": slow(), "options": {"timeout_s": 60}}).json()["id"]
    events = []
    with client.stream("GET", f"/v1/plans/{plan_id}/events") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event: "):
                events.append(line[7:])
                if events == ["guess"]:  # the plan is still being refined: stop it
                    assert client.delete(f"/v1/plans/{plan_id}").status_code == 200
    assert events == ["guess", "failed"]


def test_killing_a_worker_fails_its_plan_with_a_reason_and_the_pool_recovers(slow_server):
    client = slow_server.client
    plan_id = client.post("/v1/plans", json={"scenario": slow(), "options": {"timeout_s": 60}}).json()["id"]
    assert poll(client, plan_id, {JobStatus.RUNNING}, limit_s=30)["status"] == JobStatus.RUNNING
    slots = client.get("/readyz").json()["workers"]["slots"]
    busy = [s["pid"] for s in slots if s["busy"]]
    assert len(busy) == 1
    os.kill(busy[0], signal.SIGKILL)
    done = poll(client, plan_id, set(TERMINAL), limit_s=30)
    assert done["status"] == JobStatus.FAILED
    assert "died" in done["error"] and "killed by signal 9" in done["error"]
    follow = client.post("/v1/plans", json={"scenario": small(7)}).json()["id"]
    assert poll(client, follow, set(TERMINAL), limit_s=60)["status"] == JobStatus.SUCCEEDED
    deadline = time.monotonic() + 30
    while client.get("/readyz").json()["workers"]["alive"] < slow_server.workers and time.monotonic() < deadline:
        time.sleep(0.2)
    assert client.get("/readyz").json()["workers"]["alive"] == slow_server.workers


def test_a_plan_queued_when_the_server_dies_is_run_after_restart(tmp_path):
    srv = Server(tmp_path / "jobs.sqlite", module=SLOW, workers=1).start()
    try:
        running = srv.client.post("/v1/plans", json={"scenario": slow(), "options": {"timeout_s": 60}}).json()["id"]
        assert poll(srv.client, running, {JobStatus.RUNNING}, limit_s=30)["status"] == JobStatus.RUNNING
        queued = srv.client.post("/v1/plans", json={"scenario": small(8)}).json()["id"]
        assert srv.client.get(f"/v1/plans/{queued}").json()["status"] == JobStatus.QUEUED
    finally:
        srv.stop(signal.SIGKILL)  # no graceful shutdown: the store is all that is left
    srv.start()
    try:
        done = poll(srv.client, queued, set(TERMINAL), limit_s=60)
        assert done["status"] == JobStatus.SUCCEEDED
        assert done["refined"]["solver"]["warm_started"] is (done["guess"]["source"] == "mlp")
        left = srv.client.get(f"/v1/plans/{running}").json()
        assert left["status"] == JobStatus.FAILED and "interrupted by restart" in left["error"]
    finally:
        srv.stop()
