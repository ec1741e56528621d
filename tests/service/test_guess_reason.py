"""The guess's `reason` through the service: the better of the network and the straight line, and why."""

from __future__ import annotations

import numpy as np
import pytest

from planner import guess, load_scenario, sample
from planner.guesses import interpolation
from service.guess_adapter import guess_document, guess_from_document, make_guess

pytestmark = pytest.mark.anyio


def _translated(shift: float) -> dict:
    doc = sample("di2d-10", 1).model_dump(mode="json")
    for agent in doc["agents"]:
        for end in ("start", "goal"):
            agent[end] = [agent[end][0] + shift, agent[end][1] + shift, *agent[end][2:]]
    return doc


async def test_a_translated_swarm_gets_the_straight_line_with_the_reason(client):
    r = await client.post("/v1/guess", json={"scenario": _translated(5.0)})
    assert r.status_code == 200
    g = r.json()["guess"]
    assert (g["source"], g["model"]) == ("interpolation", None)
    assert g["reason"].startswith("starts outside the model's domain: x in [") and g["reason"].endswith("(di2d-10-100k)")
    states, _ = interpolation(load_scenario(_translated(5.0)))
    np.testing.assert_allclose(g["states"], states, rtol=0, atol=1e-12)


async def test_an_in_domain_swarm_gets_the_network_with_an_empty_reason(client):
    r = await client.post("/v1/guess", json={"scenario": _translated(0.0)})
    g = r.json()["guess"]
    assert (g["source"], g["model"], g["reason"]) == ("mlp", "di2d-10-100k", "")


async def test_a_plan_resource_carries_the_guess_reason(client):
    body = {"scenario": _translated(5.0), "options": {"max_iterations": 1}}
    doc = (await client.post("/v1/plans", json=body)).json()
    assert doc["guess"]["source"] == "interpolation" and doc["guess"]["reason"].startswith("starts outside")
    stored = (await client.get(f"/v1/plans/{doc['id']}")).json()
    assert stored["guess"]["reason"] == doc["guess"]["reason"]


def test_a_stored_guess_document_keeps_its_reason():
    scenario = load_scenario(_translated(5.0))
    g = guess(scenario)
    doc = guess_document(g)
    assert doc["reason"] == g.reason != ""
    assert guess_from_document(scenario, doc).reason == g.reason


def test_the_guess_without_models_says_they_did_not_load():
    g = make_guess(sample("di2d-1", 0), None)
    assert (g.source, g.reason) == ("interpolation", "the guess models did not load")


async def test_the_openapi_schema_documents_the_reason(client):
    schema = (await client.get("/openapi.json")).json()["components"]["schemas"]["GuessOut"]["properties"]["reason"]
    assert schema["type"] == "string" and "outside the model's domain" in schema["description"]
