"""In-process tests of the planning service: httpx with ASGITransport, runtime started by `app_context`."""

from __future__ import annotations

import asyncio
import math
import time

import httpx
import numpy as np
import pytest
from tests.cases import heavy, small

from planner.families import sample
from planner.guess import interpolation
from planner.scenario import load_scenario
from service import jsonio
from service.app import app_context, create_app
from service.pool import RefinePool, WorkerError
from service.settings import Settings
from service.store import JobStore

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
def anyio_backend():
    return "asyncio"


def settings(tmp_path, **kw) -> Settings:
    base = {"store_path": str(tmp_path / "jobs.sqlite"), "workers": 1, "queue_size": 8, "job_timeout_s": 60}
    return Settings(**{**base, **kw})


class Running:
    """An app with its runtime started, and a client on it."""

    def __init__(self, s: Settings):
        self.app = create_app(s)
        self._ctx = app_context(self.app)

    async def __aenter__(self) -> httpx.AsyncClient:
        await self._ctx.__aenter__()
        self.client = httpx.AsyncClient(transport=httpx.ASGITransport(app=self.app), base_url="http://test",
                                        timeout=60)
        return self.client

    async def __aexit__(self, *exc) -> None:
        await self.client.aclose()
        await self._ctx.__aexit__(*exc)


@pytest.fixture(scope="module")
async def client(tmp_path_factory):
    async with Running(settings(tmp_path_factory.mktemp("svc"), workers=2)) as c:
        yield c


async def wait_status(client: httpx.AsyncClient, plan_id: str, want: set[str], limit_s: float = 30) -> dict:
    deadline = time.monotonic() + limit_s
    while True:
        doc = (await client.get(f"/v1/plans/{plan_id}", params={"wait": 0.2})).json()
        if doc["status"] in want or time.monotonic() > deadline:
            return doc
        await asyncio.sleep(0.05)


async def finished(client: httpx.AsyncClient, plan_id: str, limit_s: float = 60) -> dict:
    return await wait_status(client, plan_id, {"succeeded", "failed", "cancelled"}, limit_s)


# ---------- plans ----------


async def test_post_plan_answers_202_with_guess_then_long_poll_gives_feasible_refined_plan(client):
    r = await client.post("/v1/plans", json={"scenario": small(), "options": {"max_iterations": 30}})
    assert r.status_code == 202
    doc = r.json()
    assert r.headers["location"] == f"/v1/plans/{doc['id']}"
    assert doc["status"] in ("queued", "running")
    assert doc["refined"] is None
    assert doc["scenario"]["dynamics"] == {"model": "double_integrator", "dim": 2}  # defaults resolved
    assert doc["options"] == {"warm_start": True, "max_iterations": 30, "timeout_s": 60}
    guess = doc["guess"]
    assert {"source", "states", "controls", "metrics", "latency_ms"} <= set(guess)
    assert np.shape(guess["states"]) == (1, 11, 4) and np.shape(guess["controls"]) == (1, 10, 2)

    done = (await client.get(r.headers["location"], params={"wait": 30})).json()
    assert done["status"] == "succeeded", done["error"]
    refined = done["refined"]
    assert set(refined["solver"]) >= {"status", "iterations", "osqp_iterations", "solve_ms", "warm_started"}
    assert refined["solver"]["warm_started"] is True
    assert refined["metrics"]["feasible"] is True
    if guess["metrics"]["feasible"]:
        assert refined["metrics"]["fuel"] <= guess["metrics"]["fuel"] * (1 + 1e-9)
    assert set(done["timings"]) == {"guess_ms", "queue_ms", "refine_ms", "total_ms"}
    assert all(v is not None and v >= 0 for v in done["timings"].values())


async def test_warm_start_false_refines_from_the_straight_line(client):
    r = await client.post("/v1/plans", json={"scenario": small(2), "options": {"warm_start": False}})
    done = await finished(client, r.json()["id"])
    assert done["status"] == "succeeded"
    assert done["refined"]["solver"]["warm_started"] is False


async def test_a_scenario_no_model_covers_is_refined_from_the_refiners_own_cold_start(client):
    uncovered = {**small(2), "horizon": 12}  # the shipped di2d-1 model plans 10 steps
    r = await client.post("/v1/plans", json={"scenario": uncovered, "options": {"warm_start": True}})
    assert r.json()["guess"]["source"] == "interpolation"
    done = await finished(client, r.json()["id"])
    assert done["status"] == "succeeded" and done["refined"]["metrics"]["feasible"] is True
    assert done["refined"]["solver"]["warm_started"] is False  # the straight line is no warm start


async def test_long_poll_returns_when_the_wait_runs_out_and_cancel_stops_a_running_plan(client):
    r = await client.post("/v1/plans", json={"scenario": heavy(), "options": {"timeout_s": 60}})
    plan_id = r.json()["id"]
    running = await wait_status(client, plan_id, {"running"})
    assert running["status"] == "running"
    t0 = time.monotonic()
    polled = (await client.get(f"/v1/plans/{plan_id}", params={"wait": 0.3})).json()
    assert polled["status"] == "running" and time.monotonic() - t0 < 10

    r = await client.delete(f"/v1/plans/{plan_id}")
    assert r.status_code == 200
    assert r.json()["status"] == "cancelled"
    assert (await client.get(f"/v1/plans/{plan_id}")).json()["status"] == "cancelled"
    assert (await client.delete(f"/v1/plans/{plan_id}")).status_code == 409

    # the killed worker is replaced: the next plan still succeeds
    r = await client.post("/v1/plans", json={"scenario": small(3)})
    assert (await finished(client, r.json()["id"]))["status"] == "succeeded"


async def test_a_plan_past_its_timeout_fails_with_the_reason_and_solve_answers_504(client):
    r = await client.post("/v1/plans", json={"scenario": heavy(), "options": {"timeout_s": 1}})
    done = await finished(client, r.json()["id"])
    assert done["status"] == "failed"
    assert "timeout of 1 s" in done["error"]
    r = await client.post("/v1/solve", json={"scenario": heavy(), "options": {"timeout_s": 1}})
    assert r.status_code == 504
    assert "timeout" in r.json()["detail"]


async def test_sse_sends_guess_then_refined_then_ends(client):
    r = await client.post("/v1/plans", json={"scenario": small(4)})
    plan_id = r.json()["id"]
    r = await client.get(f"/v1/plans/{plan_id}/events")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/event-stream")
    events = [line.split(": ", 1)[1] for line in r.text.splitlines() if line.startswith("event: ")]
    assert events == ["guess", "refined"]
    data = [jsonio.loads(line[6:]) for line in r.text.splitlines() if line.startswith("data: ")]
    assert data[0]["source"] and np.shape(data[0]["states"]) == (1, 11, 4)
    assert data[1]["status"] == "succeeded" and data[1]["refined"]["metrics"]["feasible"] is True


async def test_sse_sends_failed_for_a_cancelled_plan(client):
    r = await client.post("/v1/plans", json={"scenario": heavy()})
    plan_id = r.json()["id"]
    stream = asyncio.create_task(client.get(f"/v1/plans/{plan_id}/events"))
    await asyncio.sleep(0.2)
    await client.delete(f"/v1/plans/{plan_id}")
    text = (await asyncio.wait_for(stream, 30)).text
    events = [line.split(": ", 1)[1] for line in text.splitlines() if line.startswith("event: ")]
    assert events == ["guess", "failed"]
    assert '"status":"cancelled"' in text


async def test_plot_is_a_png_of_the_plan(client):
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


# ---------- synchronous ----------


async def test_guess_answers_the_trajectory_with_metrics_and_latency(client):
    r = await client.post("/v1/guess", json={"scenario": sample("di2d-10", 0).model_dump(mode="json")})
    assert r.status_code == 200
    g = r.json()["guess"]
    assert g["source"] in ("mlp", "interpolation")
    assert np.shape(g["states"]) == (10, 11, 4) and np.shape(g["controls"]) == (10, 10, 2)
    assert g["latency_ms"] >= 0
    assert set(g["metrics"]) >= {"fuel", "violations", "relative_violations", "feasible"}


async def test_solve_blocks_until_the_refined_plan(client):
    r = await client.post("/v1/solve", json={"scenario": small(6), "options": {"max_iterations": 30}})
    assert r.status_code == 200
    doc = r.json()
    assert set(doc) == {"guess", "refined", "timings"}
    assert doc["refined"]["metrics"]["feasible"] is True


async def test_evaluate_returns_the_metrics_of_a_given_plan(client):
    scenario = small()
    states, controls = interpolation(load_scenario(scenario))
    r = await client.post("/v1/evaluate", json={"scenario": scenario, "states": states.tolist(),
                                                "controls": controls.tolist()})
    assert r.status_code == 200
    m = r.json()["metrics"]
    assert m["fuel"] == pytest.approx(np.abs(controls).sum() * scenario["dt"])


@pytest.mark.parametrize(
    "states,controls,field",
    [
        (np.zeros((1, 10, 4)), np.zeros((1, 10, 2)), "states"),  # one step short
        (np.zeros((1, 11, 4)), np.zeros((2, 10, 2)), "controls"),  # one agent too many
    ],
)
async def test_evaluate_names_the_array_with_the_wrong_shape(client, states, controls, field):
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": states.tolist(),
                                                "controls": controls.tolist()})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", field]
    assert "expected shape" in r.json()["detail"][0]["msg"]


async def test_evaluate_rejects_ragged_arrays(client):
    states = np.zeros((1, 11, 4)).tolist()
    states[0][3] = [0.0, 0.0]
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": states,
                                                "controls": np.zeros((1, 10, 2)).tolist()})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "states"]


# ---------- discovery and operations ----------


async def test_sample_scenario_is_the_family_sampler_output(client):
    r = await client.get("/v1/scenarios/sample", params={"family": "pro-10", "seed": 3})
    assert r.status_code == 200
    assert r.json() == sample("pro-10", 3).model_dump(mode="json")


async def test_sample_scenario_of_unknown_family_answers_422(client):
    r = await client.get("/v1/scenarios/sample", params={"family": "nope"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["query", "family"]


async def test_models_lists_the_loaded_models_and_the_fallback(client):
    doc = (await client.get("/v1/models")).json()
    assert doc["source"] in ("mlp", "interpolation")
    assert isinstance(doc["models"], list)
    assert doc["fallback"]["name"] == "interpolation"


async def test_health_ready_and_metrics(client):
    assert (await client.get("/healthz")).json() == {"status": "ok"}
    await client.post("/v1/guess", json={"scenario": small()})
    r = await client.get(f"/v1/plans/{'1' * 32}")
    assert r.status_code == 404
    ready = await client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["workers"]["alive"] >= 1
    text = (await client.get("/metrics")).text
    assert 'planner_http_requests_total{method="POST",route="/v1/guess",status="200"}' in text
    assert 'route="/v1/plans/{plan_id}"' in text and "/v1/plans/1111" not in text  # templates, not raw paths
    for name in ("planner_http_request_duration_seconds_bucket", "planner_guess_latency_seconds_bucket",
                 'le="0.0005"', "planner_refine_latency_seconds", "planner_refine_iterations",
                 "planner_queue_depth", 'planner_jobs_total{status="succeeded"}'):
        assert name in text, name


async def test_openapi_has_an_example_for_every_request_body(client):
    doc = (await client.get("/openapi.json")).json()
    bodies = [(path, op) for path, item in doc["paths"].items() for m, op in item.items() if "requestBody" in op]
    assert {p for p, _ in bodies} == {"/v1/plans", "/v1/guess", "/v1/solve", "/v1/evaluate"}
    for path, op in bodies:
        content = op["requestBody"]["content"]["application/json"]
        assert content["examples"], path
        name = content["schema"]["$ref"].rsplit("/", 1)[1]
        assert doc["components"]["schemas"][name]["examples"], name
    assert (await client.get("/docs")).status_code == 200


# ---------- malformed input ----------

GOOD = {"scenario": small()}


def _with(path: tuple, value) -> dict:
    doc = jsonio.loads(jsonio.dumps(GOOD))
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


@pytest.mark.parametrize(
    "body,status,loc",
    [
        (b"{not json", 400, None),
        (b"", 400, None),
        (b"[1, 2]", 422, ["body"]),
        (b'{"options": {}}', 422, ["body", "scenario"]),
        (jsonio.dumps({**GOOD, "extra": 1}), 422, ["body", "extra"]),
        (jsonio.dumps(_with(("scenario", "horizon"), "ten")), 422, ["body", "scenario", "horizon"]),
        (jsonio.dumps(_with(("scenario", "horizon"), 401)), 422, ["body", "scenario", "horizon"]),
        (jsonio.dumps(_with(("scenario", "dt"), -1)), 422, ["body", "scenario", "dt"]),
        (jsonio.dumps(_with(("scenario", "agents"), [{"start": [0, 0, 0], "goal": [1, 1, 0, 0]}])), 422,
         ["body", "scenario", "agents", 0, "start"]),
        (jsonio.dumps(_with(("scenario", "agents"), [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}] * 51)), 422,
         ["body", "scenario", "agents"]),
        (jsonio.dumps({**GOOD, "options": {"max_iterations": 0}}), 422, ["body", "options", "max_iterations"]),
        (jsonio.dumps({**GOOD, "options": {"timeout_s": 1e6}}), 422, ["body", "options", "timeout_s"]),
        (b'{"scenario": {"dt": NaN}}', 422, ["body", "scenario", "dt"]),
    ],
)
async def test_malformed_plan_bodies_get_a_precise_4xx(client, body, status, loc):
    r = await client.post("/v1/plans", content=body, headers={"content-type": "application/json"})
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    if loc is None:
        assert isinstance(detail, str) and detail
    else:
        assert detail[0]["loc"] == loc and detail[0]["msg"]


async def test_form_encoded_body_answers_415(client):
    r = await client.post("/v1/guess", content=b"a=1", headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 415


async def test_oversized_bodies_answer_413_declared_or_streamed(client):
    limit = Settings().max_body_bytes
    r = await client.post("/v1/guess", content=b" " * (limit + 1), headers={"content-type": "application/json"})
    assert r.status_code == 413

    async def chunks():
        for _ in range(limit // 65536 + 2):
            yield b" " * 65536

    r = await client.post("/v1/guess", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


async def test_bad_input_leaves_no_server_errors_and_the_service_keeps_serving(client):
    for body in (b"\xff\xfe", b"null", b'{"scenario": null}', b'{"scenario": {"agents": []}}', b"1e999"):
        for path in ("/v1/plans", "/v1/guess", "/v1/solve", "/v1/evaluate"):
            r = await client.post(path, content=body)
            assert 400 <= r.status_code < 500, (path, body, r.text)
    assert (await client.get("/v1/plans/x", params={"wait": -1})).status_code == 422
    assert (await client.post("/v1/guess", json={"scenario": small()})).status_code == 200
    assert 'status="500"' not in (await client.get("/metrics")).text


# ---------- separate apps: queue bound, API key, readiness, restart ----------


async def test_full_queue_answers_429_with_retry_after(tmp_path):
    async with Running(settings(tmp_path, queue_size=1)) as c:
        first = await c.post("/v1/plans", json={"scenario": heavy()})
        assert first.status_code == 202
        r = await c.post("/v1/plans", json={"scenario": small()})
        assert r.status_code == 429
        assert int(r.headers["retry-after"]) >= 1
        assert "queue full" in r.json()["detail"]
        assert (await c.post("/v1/solve", json={"scenario": small()})).status_code == 429
        assert (await c.delete(first.headers["location"])).status_code == 200
        assert (await c.post("/v1/plans", json={"scenario": small()})).status_code == 202
        assert 'planner_jobs_total{status="rejected"} 2.0' in (await c.get("/metrics")).text


async def test_api_key_is_required_on_v1_routes_when_set(tmp_path):
    async with Running(settings(tmp_path, api_key="s3cret")) as c:
        body = {"scenario": small()}
        assert (await c.post("/v1/guess", json=body)).status_code == 401
        r = await c.post("/v1/guess", json=body, headers={"X-API-Key": "wrong"})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert (await c.get("/v1/models")).status_code == 401
        assert (await c.post("/v1/guess", json=body, headers={"X-API-Key": "s3cret"})).status_code == 200
        assert (await c.post("/v1/guess", json=body, headers={"Authorization": "Bearer s3cret"})).status_code == 200
        assert (await c.get("/healthz")).status_code == 200
        assert (await c.get("/metrics")).status_code == 200


async def test_readyz_is_503_until_a_worker_is_up(tmp_path):
    async with Running(settings(tmp_path)) as c:
        r = await c.get("/readyz")
        assert r.status_code == 503 and r.json()["ready"] is False
        deadline = time.monotonic() + 60
        while (await c.get("/readyz")).status_code != 200 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        assert (await c.get("/readyz")).status_code == 200


def _row(job_id: str, status: str, scenario: dict) -> dict:
    sc = load_scenario(scenario)
    states, controls = interpolation(sc)
    now = time.time()
    return {"id": job_id, "status": status, "created": now, "updated": now,
            "scenario": jsonio.dumps(scenario).decode(),
            "options": jsonio.dumps({"warm_start": True, "max_iterations": 30, "timeout_s": 30}).decode(),
            "guess": jsonio.dumps({"source": "interpolation", "states": states, "controls": controls,
                                   "metrics": {}, "latency_ms": 0.1}).decode(),
            "timings": jsonio.dumps({"guess_ms": 0.1, "queue_ms": None, "refine_ms": None,
                                     "total_ms": None}).decode()}


async def test_restart_reruns_queued_plans_and_fails_plans_left_running(tmp_path):
    s = settings(tmp_path)
    store = JobStore(s.store_path)
    store.insert(_row("a" * 32, "queued", small()))
    store.insert(_row("b" * 32, "running", small()))
    store.close()
    async with Running(s) as c:
        rerun = await finished(c, "a" * 32)
        assert rerun["status"] == "succeeded" and rerun["refined"]["metrics"]["feasible"] is True
        left = (await c.get(f"/v1/plans/{'b' * 32}")).json()
        assert left["status"] == "failed" and "interrupted by restart" in left["error"]


async def test_graceful_shutdown_puts_running_plans_back_in_the_queue(tmp_path):
    s = settings(tmp_path)
    async with Running(s) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": heavy()})).json()["id"]
        assert (await wait_status(c, plan_id, {"running"}))["status"] == "running"
    store = JobStore(s.store_path)
    assert store.get(plan_id)["status"] == "queued"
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


def test_store_expires_finished_plans_after_the_ttl(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    done, queued = _row("c" * 32, "succeeded", small()), _row("d" * 32, "queued", small())
    store.insert(done)
    store.insert(queued)
    assert store.get(done["id"], ttl_s=3600) is not None
    assert store.get(done["id"], ttl_s=-1) is None  # past its TTL: not served even before the sweep
    assert store.expire(ttl_s=3600, now=time.time() + 7200) == 1  # queued plans never expire
    assert store.get(done["id"]) is None and store.get(queued["id"]) is not None
    store.close()
