"""`planner.client` and `planner submit` against a real service: uvicorn on 127.0.0.1 (the shipped app with
the deliberately slow test job, `tests.service.slow_server`), with an API key and room for one plan in
flight, so that a second plan meets a full queue for as long as a slow plan holds the slot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from planner import Metrics, SolverStatus, evaluate, guess, load_scenario, sample, sample_swarm
from planner.cli import main
from planner.client import (
    AsyncClient,
    Client,
    Conflict,
    ConnectionFailed,
    FailedEvent,
    FeasibleEvent,
    GuessEvent,
    InvalidInput,
    JobStatus,
    NotFound,
    PlannerError,
    QueueFull,
    RefinedEvent,
    ScenarioInputError,
    Unauthorized,
    WaitTimeout,
)
from planner.client.sse import ServerSentEvent, SSEDecoder
from planner.plan import Plan
from service.core.status import JobStatus as ServiceJobStatus
from tests.cases import small
from tests.service.slow import feasible_then_waiting, slow
from tests.service.test_e2e import SLOW, Server, free_port

pytestmark = pytest.mark.e2e
KEY = "mission-key"
STILL_RUNNING_S = 0.5  # a wait bound for a plan that never ends by itself; no test waits for it to pass
DONE_WITHIN_S = 60  # a bound for a small real plan, never an expected duration
SUCCEEDED_EVENTS = [GuessEvent, RefinedEvent]  # the stream of a plan that ended before it opened ...
SUCCEEDED_EVENTS_SEEN_EARLY = [GuessEvent, FeasibleEvent, RefinedEvent]  # ... or that still ran then


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with pytest.MonkeyPatch.context() as env:
        env.setenv("PLANNER_API_KEY", KEY)
        env.setenv("PLANNER_QUEUE_SIZE", "1")
        srv = Server(tmp_path_factory.mktemp("client") / "jobs.sqlite", module=SLOW, workers=1).start()
    yield srv
    srv.stop()


@pytest.fixture
def url(server) -> str:
    return f"http://127.0.0.1:{server.port}"


@pytest.fixture
def client(url):
    with Client(url, api_key=KEY) as c:
        yield c


@pytest.fixture
def held(client):
    """A plan that holds the only slot of the queue until the test ends (cancelled then, if still running)."""
    handle = client.submit(slow())
    yield handle
    if not handle.refresh().status.terminal:
        handle.cancel()


@pytest.fixture
def anyio_backend():
    return "asyncio"


class Recording(httpx.HTTPTransport):
    """Records each answer's status; `on_429` runs when the first 429 arrives."""

    def __init__(self, on_429=None):
        super().__init__()
        self.statuses: list[int] = []
        self.on_429 = on_429

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = super().handle_request(request)
        if response.status_code == 429 and self.on_429 and 429 not in self.statuses:
            self.on_429()
        self.statuses.append(response.status_code)
        return response


def test_submit_gives_the_typed_guess_at_once_and_wait_the_feasible_refined_plan(client):
    scenario = sample("di2d-1", 3)
    handle = client.submit(scenario)
    n, t, nx, nu = scenario.n_agents, scenario.horizon, scenario.nx, scenario.nu
    assert handle.status in (JobStatus.QUEUED, JobStatus.RUNNING) and handle.plan.refined is None
    assert handle.guess.states.shape == (n, t + 1, nx) and handle.guess.controls.shape == (n, t, nu)
    plan = handle.wait(DONE_WITHIN_S)
    assert plan.status is JobStatus.SUCCEEDED and plan.id == handle.id and plan.scenario == scenario
    refined = plan.refined
    assert isinstance(refined.states, np.ndarray) and refined.states.shape == (n, t + 1, nx)
    assert isinstance(refined.solver.status, SolverStatus) and isinstance(refined.metrics, Metrics)
    assert refined.metrics.feasible is True
    # The metrics the service reports are those of the plan it sent, here and on the server.
    assert evaluate(scenario, refined.states, refined.controls) == refined.metrics
    assert client.evaluate(scenario, refined.states, refined.controls) == refined.metrics
    assert plan.timings.total_ms >= plan.timings.refine_ms > 0


def test_a_fallback_guess_says_why_through_the_client(client, unserved):
    scenario = load_scenario(unserved(sample_swarm("swarm-2d", 12, 0).model_dump(mode="json")))
    g = client.guess(scenario)
    assert g.source == "interpolation" and g.reason == guess(scenario).reason != ""  # the library's reason


def test_a_scenario_may_be_a_scenario_a_dict_a_json_file_or_a_plan_document(client, tmp_path):
    scenario = sample("di2d-10", 1)
    path = tmp_path / "s.json"
    path.write_text(scenario.model_dump_json())
    plan_doc = tmp_path / "plan.json"
    plan_doc.write_text(json.dumps({"scenario": scenario.model_dump(mode="json")}))
    as_numpy = {**scenario.model_dump(mode="json"), "dt": np.float64(scenario.dt), "horizon": np.int64(scenario.horizon),
                "agents": [{"start": np.array(a.start), "goal": np.array(a.goal)} for a in scenario.agents]}
    kinds = (scenario, scenario.model_dump(mode="json"), as_numpy, str(path), path, plan_doc)
    guesses = [client.guess(s) for s in kinds]
    for g in guesses[1:]:
        np.testing.assert_array_equal(g.states, guesses[0].states)
    assert guesses[0].source == "mlp" and guesses[0].family == "di2d-10"


@pytest.mark.parametrize("bad, reason", [
    ("missing.json", "No such file"),
    (42, "expected a planner.Scenario"),
    ({**small(1), "dt": float("nan")}, "JSON compliant"),
    ({**small(1), "dt": object()}, "not a JSON value"),
])
def test_a_scenario_argument_the_client_cannot_send_is_refused_before_any_request(url, bad, reason, tmp_path):
    transport = Recording()
    with Client(url, api_key=KEY, transport=transport) as c, pytest.raises(ScenarioInputError, match=reason):
        c.guess(str(tmp_path / bad) if isinstance(bad, str) else bad)
    assert transport.statuses == []


def test_solve_sample_and_models_answer_typed_results(client):
    assert client.sample("pro-1", 2) == sample("pro-1", 2)
    solved = client.solve(small(4), max_iterations=40)
    assert solved.refined.solver.status is SolverStatus.CONVERGED and solved.refined.metrics.feasible
    assert solved.guess.states.shape == solved.refined.states.shape
    catalog = client.models()
    assert catalog.error is None and {card["family"] for card in catalog.models} >= {"di2d-1", "pro-10"}


def test_events_of_a_plan_that_succeeds_are_the_guess_then_the_refined_plan(client):
    handle = client.submit(small(5))
    events = list(handle.events())
    assert [type(e) for e in events] in (SUCCEEDED_EVENTS, SUCCEEDED_EVENTS_SEEN_EARLY)
    np.testing.assert_array_equal(events[0].guess.states, handle.guess.states)
    done = events[-1]
    assert done.id == handle.id and done.status is JobStatus.SUCCEEDED
    np.testing.assert_array_equal(done.refined.states, handle.wait(DONE_WITHIN_S).refined.states)


def test_events_of_a_cancelled_plan_end_with_a_failed_event_and_the_reason(client, held):
    events = []
    for event in held.events():
        events.append(event)
        if isinstance(event, GuessEvent):  # the plan is still being refined: stop it
            assert held.cancel().status is JobStatus.CANCELLED
    assert [type(e) for e in events] == [GuessEvent, FailedEvent]
    assert events[1].status is JobStatus.CANCELLED and "cancel" in events[1].error


def test_a_running_plans_first_feasible_plan_comes_typed_in_its_events_and_its_resource(client):
    scenario = feasible_then_waiting(4)  # reports a first feasible plan, then runs until it is stopped
    handle = client.submit(scenario)
    events = []
    for event in handle.events():
        events.append(event)
        if isinstance(event, FeasibleEvent):
            plan = handle.refresh()
            assert plan.status is JobStatus.RUNNING and plan.first_feasible is not None
            assert plan.timings.first_feasible_ms == plan.first_feasible.first_feasible_ms
            handle.cancel()
    assert [type(e) for e in events] == [GuessEvent, FeasibleEvent, FailedEvent]
    first = events[1].first_feasible
    assert events[1].id == handle.id and isinstance(first.states, np.ndarray) and isinstance(first.metrics, Metrics)
    assert first.metrics.feasible and evaluate(load_scenario(scenario), first.states, first.controls).feasible
    assert events[2].timings.first_feasible_ms == first.first_feasible_ms > 0


def test_wait_with_a_timeout_raises_wait_timeout_while_the_plan_runs_on(held):
    with pytest.raises(WaitTimeout, match=held.id):
        held.wait(STILL_RUNNING_S)
    assert not held.refresh().status.terminal


def test_a_full_queue_is_retried_after_retry_after_and_the_plan_is_accepted(url, client, held):
    transport = Recording(on_429=held.cancel)  # the slot frees while the client waits out Retry-After
    with Client(url, api_key=KEY, retries=3, transport=transport) as retrying:
        handle = retrying.submit(small(6))
        assert transport.statuses == [429, 202]
        assert held.plan.status is JobStatus.CANCELLED
        assert handle.wait(DONE_WITHIN_S).status is JobStatus.SUCCEEDED


def test_a_queue_that_stays_full_raises_queue_full_after_bounded_attempts(url, held, monkeypatch):
    slept: list[float] = []
    monkeypatch.setattr("planner.client.sync.time.sleep", slept.append)
    transport = Recording()
    with Client(url, api_key=KEY, retries=2, transport=transport) as retrying, pytest.raises(QueueFull) as caught:
        retrying.submit(small(6))
    assert transport.statuses == [429, 429, 429]
    err = caught.value
    assert err.status_code == 429 and err.attempts == 3 and "queue full" in str(err)
    assert err.retry_after is not None and slept == [err.retry_after] * 2  # each wait is the service's Retry-After


def test_without_the_api_key_calls_raise_unauthorized_with_the_services_reason(url):
    for key in (None, "wrong"):
        with Client(url, api_key=key) as c, pytest.raises(Unauthorized, match="API key") as caught:
            c.models()
        assert caught.value.status_code == 401


def test_invalid_input_raises_invalid_input_naming_each_field(client):
    with pytest.raises(InvalidInput) as caught:
        client.submit({**small(1), "horizon": 0})
    err = caught.value
    assert err.status_code == 422
    assert [e.loc for e in err.errors] == [("body", "scenario", "horizon")] and err.errors[0].msg
    assert "body.scenario.horizon" in str(err)


def test_unknown_plans_and_cancelling_an_ended_plan_raise_the_services_error(client):
    with pytest.raises(NotFound, match="no plan with id"):
        client.plan("0" * 32)
    handle = client.submit(small(2))
    handle.wait(DONE_WITHIN_S)
    with pytest.raises(Conflict, match="already succeeded"):
        handle.cancel()


def test_an_unreachable_service_raises_connection_failed():
    with Client(f"http://127.0.0.1:{free_port()}") as c, pytest.raises(ConnectionFailed, match="cannot reach"):
        c.models()
    with pytest.raises(PlannerError, match="expected http"):
        Client("localhost:8000")


@pytest.mark.anyio
async def test_the_async_client_submits_streams_waits_and_cancels(url):
    async with AsyncClient(url, api_key=KEY) as c:
        assert await c.sample("di2d-1", 0) == sample("di2d-1", 0)
        handle = await c.submit(small(8))
        events = [e async for e in handle.events()]
        assert [type(e) for e in events] in (SUCCEEDED_EVENTS, SUCCEEDED_EVENTS_SEEN_EARLY)
        plan = await handle.wait(DONE_WITHIN_S)
        assert plan.status is JobStatus.SUCCEEDED and plan.refined.metrics == events[-1].refined.metrics
        held = await c.submit(slow())
        with pytest.raises(WaitTimeout):
            await held.wait(STILL_RUNNING_S)
        assert (await held.cancel()).status is JobStatus.CANCELLED
        with pytest.raises(InvalidInput):
            await c.guess({**small(1), "horizon": 0})
    async with AsyncClient(url) as c:
        with pytest.raises(Unauthorized):
            await c.models()


def test_planner_submit_wait_writes_the_refined_plan_document(server, url, tmp_path, capsys):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(small(9)))
    out = tmp_path / "plan.json"
    assert main(["submit", str(path), "--url", url, "--api-key", KEY, "--wait", "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["status"] == "succeeded" and doc["solver"]["status"] == "converged"
    plan = Plan.from_dict(doc)  # what `planner evaluate` and `planner plot` read
    assert evaluate(plan.scenario, plan.states, plan.controls).feasible
    assert "succeeded" in capsys.readouterr().err


def test_planner_submit_without_wait_writes_the_guess(client, url, tmp_path, capsys):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(small(9)))
    assert main(["submit", str(path), "--url", url, "--api-key", KEY]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["source"] == "mlp" and doc["status"] in ("queued", "running") and doc["solver"] is None
    assert Plan.from_dict(doc).states.shape == (1, 11, 4)
    assert doc["id"] in captured.err
    assert client.plan(doc["id"]).wait(DONE_WITHIN_S).status is JobStatus.SUCCEEDED


@pytest.mark.parametrize("case, reason", [
    ("unreachable", "cannot reach the planner service"),
    ("no key", "401"),
    ("invalid", "body.scenario.horizon"),
    ("not json", "not valid JSON"),
])
def test_planner_submit_errors_are_one_line_and_exit_2(url, tmp_path, capsys, case, reason):
    path = tmp_path / "s.json"
    path.write_text("{" if case == "not json" else json.dumps({**small(1), "horizon": 0} if case == "invalid" else small(1)))
    target = f"http://127.0.0.1:{free_port()}" if case == "unreachable" else url
    key = [] if case == "no key" else ["--api-key", KEY]
    assert main(["submit", str(path), "--url", target, *key]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and reason in err and err.count("\n") == 1 and "Traceback" not in err


def test_the_clients_job_statuses_are_the_services():
    assert JobStatus is ServiceJobStatus  # one enum in the library (planner.status), not a copy per side
    assert {s for s in JobStatus if s.terminal} == {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED}


def test_the_client_imports_neither_torch_nor_the_service():
    code = "import sys, planner.client; print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'service'}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.strip() == "[]"


def feed(lines: list[str]) -> list[ServerSentEvent]:
    decoder = SSEDecoder()
    return [e for e in map(decoder.feed, lines) if e is not None]


def test_sse_frames_join_data_lines_skip_comments_and_keep_the_last_id():
    lines = [": keep-alive", "", "event: guess", "data: {\"a\":", "data:1}", "id: 7", "", "retry: 1500", "data: x", ""]
    assert feed(lines) == [ServerSentEvent("guess", '{"a":\n1}', "7"), ServerSentEvent("message", "x", "7", 1500)]


def test_sse_frames_without_data_dispatch_nothing_and_a_field_without_colon_is_empty():
    assert feed(["event: guess", "", "data", "", "event: x\r\n", "data:  two spaces", ""]) == [
        ServerSentEvent("message", ""), ServerSentEvent("x", " two spaces")]


def test_planner_submit_wait_for_a_plan_that_fails_writes_it_and_exits_1(client, url, tmp_path, capsys):
    path = tmp_path / "slow.json"
    path.write_text(json.dumps(slow()))
    with pytest.raises(SystemExit) as caught:
        main(["submit", str(path), "--url", url, "--api-key", KEY, "--wait", "--refine-timeout", "1"])
    assert caught.value.code == 1
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["status"] == "failed" and doc["error"] and doc["solver"] is None
    assert captured.err.startswith(f"error: plan {doc['id']} failed: ") and captured.err.count("\n") == 1


def test_planner_submit_wait_past_its_timeout_is_one_error_line(client, url, tmp_path, capsys):
    path = tmp_path / "slow.json"
    path.write_text(json.dumps(slow()))
    assert main(["submit", str(path), "--url", url, "--api-key", KEY, "--wait", "--timeout", str(STILL_RUNNING_S)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: plan ") and " is still " in err and err.count("\n") == 1
    plan_id = err.split()[2]
    assert client.plan(plan_id).cancel().status is JobStatus.CANCELLED
