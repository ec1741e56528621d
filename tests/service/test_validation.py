"""Input that passed validation never becomes a 500: the scenario's bounds and strict types answer 422 naming
the field on every route, a refinement that still fails is a plan `failed` with the reason (422 on /v1/solve),
and the OpenAPI document says what the server accepts."""

from __future__ import annotations

from typing import Any

import pytest

from planner.scenario import MAX_MAGNITUDE, STATE_SIZES
from service.api.schemas import MIN_TIMEOUT_S
from service.app import create_app
from service.core.status import JobStatus
from service.worker import refine_job
from tests.cases import small
from tests.service.conftest import Running, finished, make_settings

pytestmark = pytest.mark.anyio

SCENARIO_ROUTES = ["/v1/guess", "/v1/plans", "/v1/solve"]
FAILING_DT = 0.625  # the marker of `refine_or_fail`: no sampled family uses this time step
REFINER_FAILURE = "OSQPException: 4"


def refine_or_fail(scenario: dict[str, Any], *args: Any) -> dict[str, Any]:
    """`service.worker.refine_job`, except that marked scenarios fail inside the refiner, as a solver that
    breaks on a scenario inside the bounds would."""
    if scenario["dt"] == FAILING_DT:
        raise RuntimeError(REFINER_FAILURE)
    return refine_job(scenario, *args)


def _cwh(mean_motion: float) -> dict:
    return {**small(), "dynamics": {"model": "cwh", "mean_motion": mean_motion},
            "agents": [{"start": [0.0] * 6, "goal": [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]}], "obstacles": []}


def _locs(r) -> list[list]:
    assert r.status_code == 422, (r.status_code, r.text)
    return [e["loc"] for e in r.json()["detail"]]


@pytest.mark.parametrize("route", SCENARIO_ROUTES)
@pytest.mark.parametrize("scenario,loc", [
    (_cwh(2e154), ["dynamics", "cwh", "mean_motion"]),
    ({**small(), "dt": 1e308}, ["dt"]),
    ({**small(), "dt": 5e-324}, ["dt"]),
    ({**small(), "agent_radius": 1e308}, ["agent_radius"]),
    ({**small(), "agents": [{"start": [1e308, 0, 0, 0], "goal": [1, 1, 0, 0]}]}, ["agents", 0, "start", 0]),
], ids=["mean_motion", "dt-huge", "dt-subnormal", "agent_radius", "start"])
async def test_input_beyond_the_physical_bounds_is_a_422_naming_the_field(client, route, scenario, loc):
    r = await client.post(route, json={"scenario": scenario})
    assert ["body", "scenario", *loc] in _locs(r)


async def test_the_connection_survives_an_overflowing_scenario(client):
    assert (await client.post("/v1/guess", json={"scenario": _cwh(2e154)})).status_code == 422
    assert (await client.post("/v1/guess", json={"scenario": small()})).status_code == 200


@pytest.mark.parametrize("body,locs", [
    ({"scenario": {**small(), "dt": True, "horizon": "10"}}, [["body", "scenario", "dt"], ["body", "scenario", "horizon"]]),
    ({"scenario": small(), "options": {"warm_start": "yes"}}, [["body", "options", "warm_start"]]),
    ({"scenario": small(), "options": {"max_iterations": 10.0}}, [["body", "options", "max_iterations"]]),
    ({"scenario": small(), "options": {"timeout_s": "30"}}, [["body", "options", "timeout_s"]]),
], ids=["dt-horizon", "warm_start", "max_iterations", "timeout_s"])
async def test_strings_and_booleans_are_not_coerced(client, body, locs):
    assert sorted(_locs(await client.post("/v1/plans", json=body))) == sorted(locs)


async def test_json_integers_are_accepted_for_numbers(client):
    r = await client.post("/v1/guess", json={"scenario": {**small(), "dt": 1, "u_max": 1}})
    assert r.status_code == 200, r.text


async def test_timeout_s_below_its_minimum_is_refused(client):
    r = await client.post("/v1/plans", json={"scenario": small(), "options": {"timeout_s": 0.001}})
    assert _locs(r) == [["body", "options", "timeout_s"]]
    assert str(MIN_TIMEOUT_S).rstrip("0").rstrip(".") in r.json()["detail"][0]["msg"]


async def test_empty_arrays_are_refused_as_the_schema_says(client):
    for agent in ({"start": [], "goal": [1, 1, 0, 0]}, {"start": [0, 0, 0, 0], "goal": []}):
        r = await client.post("/v1/guess", json={"scenario": {**small(), "agents": [agent]}})
        assert r.status_code == 422
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": [], "controls": []})
    assert {tuple(loc) for loc in _locs(r)} == {("body", "states"), ("body", "controls")}


async def test_a_refinement_that_fails_is_a_failed_plan_and_a_422_on_solve(tmp_path):
    failing = {**small(), "dt": FAILING_DT}
    async with Running(make_settings(tmp_path), refine_job=refine_or_fail) as c:
        r = await c.post("/v1/solve", json={"scenario": failing})
        assert _locs(r) == [["body", "scenario"]]
        assert REFINER_FAILURE in r.json()["detail"][0]["msg"]
        plan = (await c.post("/v1/plans", json={"scenario": failing})).json()
        done = await finished(c, plan["id"])
        assert done["status"] == JobStatus.FAILED and REFINER_FAILURE in done["error"]
        assert (await c.post("/v1/solve", json={"scenario": small()})).status_code == 200  # the worker still serves


def _operations(doc: dict) -> dict[str, dict]:
    return {path: op for path, item in doc["paths"].items() for op in item.values() if path.startswith("/v1/")}


def test_the_openapi_document_declares_the_api_key_only_when_one_is_set(tmp_path):
    open_doc = create_app(make_settings(tmp_path)).openapi()
    assert "securitySchemes" not in open_doc["components"]
    assert all("security" not in op for op in _operations(open_doc).values())
    keyed = create_app(make_settings(tmp_path, api_key="k")).openapi()
    assert set(keyed["components"]["securitySchemes"]) == {"APIKeyHeader", "HTTPBearer"}
    for path, op in _operations(keyed).items():
        assert {next(iter(s)) for s in op["security"]} == {"APIKeyHeader", "HTTPBearer"}, path
        assert "401" in op["responses"], path


def test_the_openapi_document_states_the_bounds_the_server_enforces(tmp_path):
    s = make_settings(tmp_path, max_horizon=77, max_agents=7, max_obstacles=3, job_timeout_s=42)
    schemas = create_app(s).openapi()["components"]["schemas"]
    scenario = schemas["Scenario"]["properties"]
    assert (scenario["horizon"]["maximum"], scenario["agents"]["maxItems"], scenario["obstacles"]["maxItems"]) == (77, 7, 3)
    assert scenario["dt"]["maximum"] == MAX_MAGNITUDE
    start = schemas["Agent"]["properties"]["start"]
    assert (start["minItems"], start["maxItems"]) == STATE_SIZES
    timeout = next(b for b in schemas["PlanOptions"]["properties"]["timeout_s"]["anyOf"] if b.get("type") == "number")
    assert (timeout["minimum"], timeout["maximum"]) == (MIN_TIMEOUT_S, 42)
    states = schemas["EvaluateRequest"]["properties"]["states"]
    assert states["minItems"] == 1 and states["items"]["minItems"] == 2
    assert states["items"]["items"]["minItems"] == STATE_SIZES[0]
