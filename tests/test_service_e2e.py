"""End-to-end tests against a real uvicorn process (`python -m service`) on 127.0.0.1, bounded in time."""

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
from tests.cases import heavy, small

from planner.families import sample

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]
TERMINAL = {"succeeded", "failed", "cancelled"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`python -m service` on a free loopback port, with its own store; stopped by the test."""

    def __init__(self, store: Path, workers: int = 2):
        self.store = store
        self.workers = workers
        self.proc: subprocess.Popen | None = None

    def start(self) -> Server:
        self.port = free_port()
        env = {**os.environ, "PLANNER_HOST": "127.0.0.1", "PLANNER_PORT": str(self.port),
               "PLANNER_STORE_PATH": str(self.store), "PLANNER_WORKERS": str(self.workers),
               "PLANNER_LOG_LEVEL": "warning", "PLANNER_JOB_TIMEOUT_S": "150"}
        self.proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=env)
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=40)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, "the server exited during startup"
            try:
                if self.client.get("/readyz").status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise AssertionError("the server did not become ready within 90 s")

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is None:
            return
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.proc = None


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("e2e") / "jobs.sqlite").start()
    yield srv
    srv.stop()


def poll(client: httpx.Client, plan_id: str, want: set[str], limit_s: float) -> dict:
    deadline = time.monotonic() + limit_s
    while True:
        doc = client.get(f"/v1/plans/{plan_id}", params={"wait": min(5.0, limit_s)}).json()
        if doc["status"] in want or time.monotonic() > deadline:
            return doc
        time.sleep(0.05)


# family -> (seed, options). pro-10 is left out here: its refinement takes tens of seconds to minutes on
# two shared cores (a measured shortfall of the refiner, issue "Planner core"); `make container-test`
# posts pro-10 end to end instead.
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
    assert doc["status"] in ("queued", "running") and doc["refined"] is None
    n, t, nx = scenario.n_agents, scenario.horizon, scenario.nx
    assert np.shape(doc["guess"]["states"]) == (n, t + 1, nx)
    assert np.shape(doc["guess"]["controls"]) == (n, t, scenario.nu)
    return doc


def check_refined(server: Server, family: str, doc: dict, limit_s: float) -> None:
    """The plan ends succeeded, feasible, and with no more fuel than a feasible guess."""
    done = poll(server.client, doc["id"], TERMINAL, limit_s=limit_s)
    assert done["status"] == "succeeded", (family, done["status"], done["error"])
    metrics = done["refined"]["metrics"]
    assert metrics["feasible"] is True, (family, metrics["relative_violations"])
    guess = doc["guess"]["metrics"]
    if guess["feasible"]:
        assert metrics["fuel"] <= guess["fuel"] * (1 + 1e-9), family
    assert done["timings"]["total_ms"] >= done["timings"]["refine_ms"] > 0


def test_each_family_gets_the_guess_at_once_then_a_feasible_refined_plan(server):
    posted = {family: post_family(server, family, seed, options) for family, (seed, options) in FAMILY_CASES.items()}
    for family, doc in posted.items():
        check_refined(server, family, doc, limit_s=150)


def test_pro_10_warm_started_from_a_shipped_model_gets_a_feasible_refined_plan(server):
    """pro-10 end to end when a pro-10 model ships: warm-started, its refinement takes seconds, not minutes."""
    doc = post_family(server, "pro-10", 0, {"timeout_s": 140})
    if doc["guess"]["source"] != "mlp":
        server.client.delete(f"/v1/plans/{doc['id']}")
        pytest.skip("no pro-10 model in models/: a straight-line start refines for minutes on two shared cores")
    check_refined(server, "pro-10", doc, limit_s=150)


def test_sse_streams_the_guess_before_the_plan_ends(server):
    plan_id = server.client.post("/v1/plans", json={"scenario": heavy(), "options": {"timeout_s": 60}}).json()["id"]
    events = []
    with server.client.stream("GET", f"/v1/plans/{plan_id}/events") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event: "):
                events.append(line[7:])
                if events == ["guess"]:  # the plan is still being refined: stop it
                    assert server.client.delete(f"/v1/plans/{plan_id}").status_code == 200
    assert events == ["guess", "failed"]


def test_killing_a_worker_fails_its_plan_with_a_reason_and_the_pool_recovers(server):
    plan_id = server.client.post("/v1/plans", json={"scenario": heavy(), "options": {"timeout_s": 60}}).json()["id"]
    assert poll(server.client, plan_id, {"running"}, limit_s=30)["status"] == "running"
    slots = server.client.get("/readyz").json()["workers"]["slots"]
    busy = [s["pid"] for s in slots if s["busy"]]
    assert len(busy) == 1
    os.kill(busy[0], signal.SIGKILL)
    done = poll(server.client, plan_id, TERMINAL, limit_s=30)
    assert done["status"] == "failed"
    assert "died" in done["error"]
    follow = server.client.post("/v1/plans", json={"scenario": small(7)}).json()["id"]
    assert poll(server.client, follow, TERMINAL, limit_s=60)["status"] == "succeeded"
    deadline = time.monotonic() + 30
    while server.client.get("/readyz").json()["workers"]["alive"] < server.workers and time.monotonic() < deadline:
        time.sleep(0.2)
    assert server.client.get("/readyz").json()["workers"]["alive"] == server.workers


def test_a_plan_queued_when_the_server_dies_is_run_after_restart(tmp_path):
    srv = Server(tmp_path / "jobs.sqlite", workers=1).start()
    try:
        running = srv.client.post("/v1/plans", json={"scenario": heavy(), "options": {"timeout_s": 60}}).json()["id"]
        assert poll(srv.client, running, {"running"}, limit_s=30)["status"] == "running"
        queued = srv.client.post("/v1/plans", json={"scenario": small(8)}).json()["id"]
        assert srv.client.get(f"/v1/plans/{queued}").json()["status"] == "queued"
    finally:
        srv.stop(signal.SIGKILL)  # no graceful shutdown: the store is all that is left
    srv.start()
    try:
        assert poll(srv.client, queued, TERMINAL, limit_s=60)["status"] == "succeeded"
        left = srv.client.get(f"/v1/plans/{running}").json()
        assert left["status"] == "failed" and "interrupted by restart" in left["error"]
    finally:
        srv.stop()
