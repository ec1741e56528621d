"""The OpenAPI document is FastAPI's own, generated from the typed bodies; statuses are enums in it."""

from __future__ import annotations

import pytest

from planner import FAMILIES, SolverStatus
from service.app import create_app
from service.core.config import Settings
from service.core.status import TERMINAL, JobStatus

pytestmark = pytest.mark.anyio

BODIES = {"/v1/plans": "PlanRequest", "/v1/guess": "GuessRequest", "/v1/solve": "SolveRequest",
          "/v1/evaluate": "EvaluateRequest"}


@pytest.fixture(scope="module")
def doc() -> dict:
    return create_app().openapi()  # no runtime needed: the document is built from the routes alone


def _ref(schema: dict) -> str:
    return schema["$ref"].rsplit("/", 1)[1]


def test_every_request_body_is_its_typed_model_with_an_example_per_family(doc):
    bodies = {path: op["requestBody"] for path, item in doc["paths"].items() for op in item.values()
              if "requestBody" in op}
    assert set(bodies) == set(BODIES)
    for path, body in bodies.items():
        content = body["content"]["application/json"]
        assert body["required"] is True
        assert _ref(content["schema"]) == BODIES[path]
        assert content["examples"], path
        if path != "/v1/evaluate":
            assert set(content["examples"]) == set(FAMILIES)
            assert all(e["value"]["scenario"]["agents"] for e in content["examples"].values())
        assert doc["components"]["schemas"][BODIES[path]]["examples"], path


def test_the_schemas_are_the_librarys_types_by_name(doc):
    schemas = doc["components"]["schemas"]
    assert {"Scenario", "Agent", "Obstacle", "DoubleIntegrator", "CWH", "Metrics", "Violations", "PlanOptions",
            "PlanResource", "GuessOut", "RefinedOut", "SolverOut", "JobStatus", "SolverStatus"} <= set(schemas)
    assert not [name for name in schemas if name.endswith(("-Input", "-Output"))]
    assert _ref(schemas["PlanRequest"]["properties"]["scenario"]) == "Scenario"
    assert _ref(schemas["GuessOut"]["properties"]["metrics"]) == "Metrics"
    assert set(schemas["Metrics"]["properties"]) == {"fuel", "fuel_per_agent", "violations", "relative_violations",
                                                     "feasible", "min_agent_distance", "min_obstacle_distance"}


def test_statuses_are_enums_with_the_values_the_answers_carry(doc):
    schemas = doc["components"]["schemas"]
    assert schemas["JobStatus"]["enum"] == [s.value for s in JobStatus]
    assert schemas["SolverStatus"]["enum"] == [s.value for s in SolverStatus]
    assert _ref(schemas["PlanResource"]["properties"]["status"]) == "JobStatus"
    assert _ref(schemas["SolverOut"]["properties"]["status"]) == "SolverStatus"
    assert [s.value for s in JobStatus] == ["queued", "running", "succeeded", "failed", "cancelled"]
    assert {s for s in JobStatus if s.terminal} == TERMINAL == {"succeeded", "failed", "cancelled"}


def test_v1_operations_declare_both_api_key_schemes_and_ops_none():
    doc = create_app(Settings(api_key="key")).openapi()  # without a key none is declared (test_validation)
    assert set(doc["components"]["securitySchemes"]) == {"APIKeyHeader", "HTTPBearer"}
    for path, item in doc["paths"].items():
        for op in item.values():
            if path.startswith("/v1/"):
                assert {next(iter(s)) for s in op["security"]} == {"APIKeyHeader", "HTTPBearer"}, path
                assert "401" in op["responses"], path
            else:
                assert "security" not in op, path


def test_answers_and_errors_are_documented(doc):
    plans = doc["paths"]["/v1/plans"]["post"]["responses"]
    assert _ref(plans["202"]["content"]["application/json"]["schema"]) == "PlanResource"
    assert "Location" in plans["202"]["headers"]
    assert {"400", "401", "413", "422", "429"} <= set(plans)
    assert _ref(plans["422"]["content"]["application/json"]["schema"]) == "ValidationErrorAnswer"
    solve = doc["paths"]["/v1/solve"]["post"]["responses"]
    assert {"200", "503", "504"} <= set(solve)
    assert _ref(solve["200"]["content"]["application/json"]["schema"]) == "SolveAnswer"
    assert "text/event-stream" in doc["paths"]["/v1/plans/{plan_id}/events"]["get"]["responses"]["200"]["content"]
    assert "image/png" in doc["paths"]["/v1/plans/{plan_id}/plot.png"]["get"]["responses"]["200"]["content"]


async def test_the_served_document_and_the_docs_page(client):
    doc = (await client.get("/openapi.json")).json()
    assert set(BODIES) <= set(doc["paths"])
    assert (await client.get("/docs")).status_code == 200
