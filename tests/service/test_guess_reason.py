"""The guess's `reason` through the service: the better of the network and the straight line, and why."""

from __future__ import annotations

import numpy as np
import pytest

from planner import guess, load_scenario, sample
from planner.guesses import interpolation
from planner.learning.setdomain import class_violation
from service.guess_adapter import guess_document, guess_from_document, make_guess
from tests.service.conftest import Running, make_settings

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
async def family_client(tmp_path_factory, family_model_dir):
    """A service whose model folder holds the shipped family models only: what they alone answer."""
    async with Running(make_settings(tmp_path_factory.mktemp("svc"), model_dir=str(family_model_dir))) as c:
        yield c


def _translated(shift: float) -> dict:
    doc = sample("di2d-10", 1).model_dump(mode="json")
    for agent in doc["agents"]:
        for end in ("start", "goal"):
            agent[end] = [agent[end][0] + shift, agent[end][1] + shift, *agent[end][2:]]
    return doc


async def test_a_translated_swarm_gets_the_straight_line_with_the_family_models_reason(family_client):
    r = await family_client.post("/v1/guess", json={"scenario": _translated(5.0)})
    assert r.status_code == 200
    g = r.json()["guess"]
    assert (g["source"], g["model"]) == ("interpolation", None)
    assert g["reason"].startswith("starts outside the model's domain: x in [") and g["reason"].endswith("(di2d-10-100k)")
    states, _ = interpolation(load_scenario(_translated(5.0)))
    np.testing.assert_allclose(g["states"], states, rtol=0, atol=1e-12)


async def test_a_translated_swarm_gets_the_di2d_general_model_or_the_better_line(client, shipped_general):
    m = shipped_general("di2d")
    s = load_scenario(_translated(5.0))
    assert class_violation(m.domain, s) is None  # the general model's domain is dimensionless: anywhere is inside
    r = await client.post("/v1/guess", json={"scenario": _translated(5.0)})
    assert r.status_code == 200
    g = r.json()["guess"]
    want = guess(s)
    assert (g["source"], g["family"], g["model"], g["reason"]) == (want.source, want.family, want.model, want.reason)
    np.testing.assert_allclose(g["states"], want.states, rtol=0, atol=1e-12)
    if g["source"] == "mlp":
        assert (g["family"], g["model"], g["reason"]) == ("di2d", m.name, "")
    else:
        assert g["reason"].startswith("the straight line beats the network's guess") and g["reason"].endswith(
            f" ({m.name})")


async def test_an_in_domain_swarm_gets_the_network_with_an_empty_reason(client):
    r = await client.post("/v1/guess", json={"scenario": _translated(0.0)})
    g = r.json()["guess"]
    assert (g["source"], g["model"], g["reason"]) == ("mlp", "di2d-10-100k", "")


async def test_a_plan_resource_carries_the_guess_reason(family_client):
    body = {"scenario": _translated(5.0), "options": {"max_iterations": 1}}
    doc = (await family_client.post("/v1/plans", json=body)).json()
    assert doc["guess"]["source"] == "interpolation" and doc["guess"]["reason"].startswith("starts outside")
    stored = (await family_client.get(f"/v1/plans/{doc['id']}")).json()
    assert stored["guess"]["reason"] == doc["guess"]["reason"]


async def test_a_plan_resource_carries_the_di2d_general_models_guess_and_its_reason(client, shipped_general):
    m = shipped_general("di2d")
    want = guess(load_scenario(_translated(5.0)))
    assert want.model == m.name if want.source == "mlp" else want.reason.endswith(f" ({m.name})")
    body = {"scenario": _translated(5.0), "options": {"max_iterations": 1}}
    doc = (await client.post("/v1/plans", json=body)).json()
    got = doc["guess"]
    assert (got["source"], got["model"], got["reason"]) == (want.source, want.model, want.reason)
    stored = (await client.get(f"/v1/plans/{doc['id']}")).json()
    assert (stored["guess"]["source"], stored["guess"]["reason"]) == (want.source, want.reason)


def test_a_stored_guess_document_keeps_its_reason(family_model_dir):
    scenario = load_scenario(_translated(5.0))
    g = guess(scenario, family_model_dir)
    doc = guess_document(g)
    assert doc["reason"] == g.reason != ""
    assert guess_from_document(scenario, doc).reason == g.reason


def test_the_guess_without_models_says_they_did_not_load():
    g = make_guess(sample("di2d-1", 0), None)
    assert (g.source, g.reason) == ("interpolation", "the guess models did not load")


async def test_the_openapi_schema_documents_the_reason(client):
    schema = (await client.get("/openapi.json")).json()["components"]["schemas"]["GuessOut"]["properties"]["reason"]
    assert schema["type"] == "string" and "outside the model's domain" in schema["description"]
