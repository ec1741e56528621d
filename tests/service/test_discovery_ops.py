"""Discovery (models, sampled scenarios) and operations (health, readiness, Prometheus metrics)."""

from __future__ import annotations

import asyncio

import pytest

from planner import FAMILIES, SWARM_FAMILIES, sample, sample_swarm
from planner.guesses import model_infos
from service.app import create_app
from service.core.config import Settings
from tests.cases import small
from tests.service.conftest import Running, make_settings

pytestmark = pytest.mark.anyio


async def test_sample_scenario_is_the_family_sampler_output(client):
    r = await client.get("/v1/scenarios/sample", params={"family": "pro-10", "seed": 3})
    assert r.status_code == 200
    assert r.json() == sample("pro-10", 3).model_dump(mode="json")


@pytest.mark.parametrize("family", sorted(FAMILIES))
async def test_every_family_can_be_sampled(client, family):
    r = await client.get("/v1/scenarios/sample", params={"family": family})
    assert r.json() == sample(family, 0).model_dump(mode="json")


@pytest.mark.parametrize("params,loc", [({"family": "nope"}, ["query", "family"]), ({"seed": -1}, ["query", "seed"]),
                                        ({"seed": 2**32}, ["query", "seed"]),
                                        ({"family": "swarm-2d", "agents": 0}, ["query", "agents"])])
async def test_sample_scenario_with_a_bad_query_answers_422(client, params, loc):
    r = await client.get("/v1/scenarios/sample", params=params)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == loc


@pytest.mark.parametrize("family", sorted(SWARM_FAMILIES))
async def test_a_scalable_family_is_sampled_at_the_requested_size(client, family):
    r = await client.get("/v1/scenarios/sample", params={"family": family, "agents": 12, "seed": 4})
    assert r.status_code == 200
    assert r.json() == sample_swarm(family, 12, 4).model_dump(mode="json")
    assert len(r.json()["agents"]) == 12


@pytest.mark.parametrize("params,reason", [
    ({"family": "swarm-2d"}, "swarm-2d is sized by agents"),
    ({"family": "di2d-10", "agents": 10}, "di2d-10 is one of the paper's fixed-size families"),
    ({"family": "pro", "agents": Settings().max_agents + 1}, f"exceed the limit of {Settings().max_agents}"),
])
async def test_agents_is_required_for_scalable_families_only_and_bounded(client, params, reason):
    r = await client.get("/v1/scenarios/sample", params=params)
    assert r.status_code == 422
    (item,) = r.json()["detail"]
    assert item["loc"] == ["query", "agents"] and reason in item["msg"]


async def test_a_sample_at_the_configured_agent_limit_is_accepted_and_one_past_it_refused(tmp_path):
    async with Running(make_settings(tmp_path, max_agents=12)) as c:
        at_cap = await c.get("/v1/scenarios/sample", params={"family": "swarm-2d", "agents": 12})
        past_cap = await c.get("/v1/scenarios/sample", params={"family": "swarm-2d", "agents": 13})
        guessed = await c.post("/v1/guess", json={"scenario": at_cap.json()})
    assert at_cap.status_code == 200 and guessed.status_code == 200
    assert past_cap.status_code == 422 and "13 agents exceed the limit of 12" in past_cap.json()["detail"][0]["msg"]


async def test_a_family_whose_scenarios_exceed_the_configured_horizon_or_obstacles_is_refused_by_name(tmp_path):
    # pro-1 has 100 steps and di2d-1 one obstacle: a service capped below them must not hand them out
    async with Running(make_settings(tmp_path, max_horizon=50, max_obstacles=0)) as c:
        pro = await c.get("/v1/scenarios/sample", params={"family": "pro-1"})
        swarm = await c.get("/v1/scenarios/sample", params={"family": "pro", "agents": 3})
        obstacle = await c.get("/v1/scenarios/sample", params={"family": "di2d-1"})
        fits = await c.get("/v1/scenarios/sample", params={"family": "di2d-10"})
        planned = await c.post("/v1/guess", json={"scenario": fits.json()})
    for r, what in ((pro, "100 steps, above this service's limit of 50 (PLANNER_MAX_HORIZON)"),
                    (swarm, "100 steps, above this service's limit of 50 (PLANNER_MAX_HORIZON)"),
                    (obstacle, "1 obstacle, above this service's limit of 0 (PLANNER_MAX_OBSTACLES)")):
        (item,) = r.json()["detail"]
        assert r.status_code == 422 and item["loc"] == ["query", "family"] and what in item["msg"]
    assert fits.status_code == 200 and planned.status_code == 200


def test_the_openapi_document_bounds_the_sampled_agents_by_the_configured_limit(tmp_path):
    op = create_app(make_settings(tmp_path, max_agents=7)).openapi()["paths"]["/v1/scenarios/sample"]["get"]
    agents = next(p for p in op["parameters"] if p["name"] == "agents")
    bound = next(b for b in agents["schema"]["anyOf"] if b.get("type") == "integer")
    assert (bound["minimum"], bound["maximum"]) == (1, 7) and not agents["required"]
    assert set(SWARM_FAMILIES) <= set(next(p for p in op["parameters"] if p["name"] == "family")["schema"]["enum"])


async def test_models_lists_the_loaded_models_and_the_fallback(client):
    doc = (await client.get("/v1/models")).json()
    assert doc["source"] == "mlp" and doc["error"] is None
    assert doc["model_dir"] == Settings().model_dir
    names = {m["name"] for m in doc["models"]}
    assert names == {m.name for m in model_infos(Settings().model_dir)} and "di2d-1" in names
    assert all({"name", "family", "role", "path", "signature", "card"} <= set(m) for m in doc["models"])
    assert doc["fallback"]["name"] == "interpolation"


async def test_health_ready_and_metrics(client):
    assert (await client.get("/healthz")).json() == {"status": "ok"}
    await client.post("/v1/guess", json={"scenario": small()})
    r = await client.get(f"/v1/plans/{'1' * 32}")
    assert r.status_code == 404
    plan = (await client.post("/v1/solve", json={"scenario": small()})).json()
    assert plan["refined"]["metrics"]["feasible"] is True
    ready = await client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["workers"]["alive"] >= 1
    for _ in range(300):  # the second worker may still be starting: wait for it (bounded), then compare
        if (ready := await client.get("/readyz")).json()["workers"]["alive"] == 2:
            break
        await asyncio.sleep(0.1)
    doc = ready.json()
    assert doc["workers"]["alive"] == 2
    assert doc["ready"] is True and doc["models"]["loaded"] is True and doc["models"]["count"] >= 1
    assert doc["queue"]["capacity"] == 8 and len(doc["workers"]["slots"]) == doc["workers"]["total"] == 2
    text = (await client.get("/metrics")).text
    assert 'planner_http_requests_total{method="POST",route="/v1/guess",status="200"}' in text
    assert 'route="/v1/plans/{plan_id}"' in text and "/v1/plans/1111" not in text  # templates, not raw paths
    for name in ("planner_http_request_duration_seconds_bucket", "planner_guess_latency_seconds_bucket",
                 'le="0.0005"', "planner_refine_latency_seconds", "planner_refine_iterations",
                 "planner_queue_depth", 'planner_jobs_total{status="succeeded"}', "planner_queue_capacity 8.0",
                 "planner_workers_alive 2.0"):
        assert name in text, name


async def test_unknown_routes_are_counted_as_unmatched(client):
    assert (await client.get("/nowhere")).status_code == 404
    assert 'route="unmatched"' in (await client.get("/metrics")).text
