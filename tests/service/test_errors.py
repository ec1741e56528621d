"""Bad input gets a precise 4xx, never a 500: malformed bodies, content types, sizes, the API key."""

from __future__ import annotations

import numpy as np
import pytest

from planner import SolverStatus
from service import jsonio
from service.core.config import Settings
from service.worker import refine_job
from tests.cases import small
from tests.service.conftest import Running, make_settings
from tests.service.slow import slow

pytestmark = pytest.mark.anyio

GOOD = {"scenario": small()}
BODY_ROUTES = ("/v1/plans", "/v1/guess", "/v1/solve", "/v1/evaluate")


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
        (b"   ", 400, None),
        (b"[1, 2]", 422, ["body"]),
        (b'{"options": {}}', 422, ["body", "scenario"]),
        (jsonio.dumps({**GOOD, "extra": 1}), 422, ["body", "extra"]),
        (jsonio.dumps(_with(("scenario", "horizon"), "ten")), 422, ["body", "scenario", "horizon"]),
        (jsonio.dumps(_with(("scenario", "horizon"), 1001)), 422, ["body", "scenario", "horizon"]),
        (jsonio.dumps(_with(("scenario", "dt"), -1)), 422, ["body", "scenario", "dt"]),
        (jsonio.dumps(_with(("scenario", "agents"), [{"start": [0, 0, 0], "goal": [1, 1, 0, 0]}])), 422,
         ["body", "scenario", "agents", 0, "start"]),
        (jsonio.dumps(_with(("scenario", "agents"), [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}] * 1001)), 422,
         ["body", "scenario", "agents"]),
        (jsonio.dumps({**GOOD, "options": {"max_iterations": 0}}), 422, ["body", "options", "max_iterations"]),
        (jsonio.dumps({**GOOD, "options": {"timeout_s": 1e6}}), 422, ["body", "options", "timeout_s"]),
        (jsonio.dumps({**GOOD, "options": {"warm": True}}), 422, ["body", "options", "warm"]),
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
        assert set(detail[0]) == {"loc", "msg", "type"}  # no echo of the input


async def test_an_empty_body_names_the_expected_object(client):
    r = await client.post("/v1/solve", content=b"", headers={"content-type": "application/json"})
    assert r.status_code == 400 and "empty" in r.json()["detail"] and "SolveRequest" in r.json()["detail"]


async def test_invalid_json_says_why(client):
    r = await client.post("/v1/guess", content=b'{"scenario": ', headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["detail"].startswith("request body is not valid JSON")


async def test_the_service_limits_apply_inside_the_scenario(tmp_path):
    async with Running(make_settings(tmp_path, max_horizon=8, max_agents=1, job_timeout_s=5)) as c:
        r = await c.post("/v1/guess", json={"scenario": small()})  # horizon 10
        assert r.status_code == 422
        assert r.json()["detail"][0]["loc"] == ["body", "scenario", "horizon"]
        assert "limit of 8" in r.json()["detail"][0]["msg"]
        r = await c.post("/v1/plans", json={"scenario": {**small(), "horizon": 8}, "options": {"timeout_s": 6}})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "options", "timeout_s"]
        assert "limit of 5 s" in r.json()["detail"][0]["msg"]
        assert (await c.post("/v1/guess", json={"scenario": {**small(), "horizon": 8}})).status_code == 200


async def test_raised_limits_admit_larger_scenarios_everywhere(tmp_path):
    big = {**small(), "horizon": 1010}  # past the library's default limit of 1000 steps
    async with Running(make_settings(tmp_path, max_horizon=1020)) as c:
        r = await c.post("/v1/guess", json={"scenario": big})
        assert r.status_code == 200 and len(r.json()["guess"]["states"][0]) == 1011
        plan_id = (await c.post("/v1/plans", json={"scenario": {**slow(), "horizon": 1010}})).json()["id"]
        assert (await c.get(f"/v1/plans/{plan_id}/plot.png")).status_code == 200
        await c.delete(f"/v1/plans/{plan_id}")
    out = refine_job(big, None, None, 1, 0.5)  # what a worker runs: no second check against default limits
    assert np.shape(out["states"]) == (1, 1011, 4) and out["solver"]["status"] in set(SolverStatus)


async def test_form_encoded_body_answers_415(client):
    r = await client.post("/v1/guess", content=b"a=1", headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 415
    assert "application/json" in r.json()["detail"]


async def test_oversized_bodies_answer_413_declared_or_streamed(client):
    limit = Settings().max_body_bytes
    r = await client.post("/v1/guess", content=b" " * (limit + 1), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert f"limit of {limit} bytes" in r.json()["detail"]

    async def chunks():
        for _ in range(limit // 65536 + 2):
            yield b" " * 65536

    r = await client.post("/v1/guess", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


async def test_bad_input_leaves_no_server_errors_and_the_service_keeps_serving(client):
    for body in (b"\xff\xfe", b"null", b'{"scenario": null}', b'{"scenario": {"agents": []}}', b"1e999", b'"x"'):
        for path in BODY_ROUTES:
            r = await client.post(path, content=body)
            assert 400 <= r.status_code < 500, (path, body, r.text)
    assert (await client.get("/v1/plans/x", params={"wait": -1})).status_code == 422
    assert (await client.get("/v1/plans/x", params={"wait": "soon"})).status_code == 422
    assert (await client.post("/v1/guess", json={"scenario": small()})).status_code == 200
    assert 'status="500"' not in (await client.get("/metrics")).text


async def test_api_key_is_required_on_v1_routes_when_set(tmp_path):
    async with Running(make_settings(tmp_path, api_key="s3cret")) as c:
        body = {"scenario": small()}
        assert (await c.post("/v1/guess", json=body)).status_code == 401
        r = await c.post("/v1/guess", json=body, headers={"X-API-Key": "wrong"})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert (await c.get("/v1/models")).status_code == 401
        assert (await c.get(f"/v1/plans/{'0' * 32}")).status_code == 401  # before the store is asked
        assert (await c.post("/v1/guess", json=body, headers={"X-API-Key": "s3cret"})).status_code == 200
        assert (await c.post("/v1/guess", json=body, headers={"Authorization": "Bearer s3cret"})).status_code == 200
        assert (await c.post("/v1/guess", json=body, headers={"Authorization": "Basic s3cret"})).status_code == 401
        assert (await c.get("/healthz")).status_code == 200
        assert (await c.get("/metrics")).status_code == 200
        assert (await c.get("/openapi.json")).status_code == 200


async def test_the_api_key_is_checked_before_the_body_is_read(tmp_path):
    async with Running(make_settings(tmp_path, api_key="s3cret")) as c:
        limit = Settings().max_body_bytes
        for body in (b" " * (limit + 1), b"{not json", b""):  # would be 413, 400, 400 with the key
            r = await c.post("/v1/plans", content=body, headers={"content-type": "application/json"})
            assert r.status_code == 401, body[:10]
        text = (await c.get("/metrics")).text
        assert 'planner_http_requests_total{method="POST",route="/v1/plans",status="401"} 3.0' in text


@pytest.mark.parametrize(("method", "path", "allow"), [("OPTIONS", f"/v1/plans/{'0' * 32}", "GET, DELETE"),
                                                        ("PUT", "/v1/guess", "POST"), ("POST", "/healthz", "GET")])
async def test_a_405_names_every_method_of_the_path(client, method, path, allow):
    r = await client.request(method, path)
    assert r.status_code == 405 and r.headers["allow"] == allow
