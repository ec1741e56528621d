"""The synchronous calls: POST /v1/guess, /v1/solve, /v1/evaluate (metrics, and field errors from pydantic)."""

from __future__ import annotations

import numpy as np
import pytest

from planner import SolverStatus, evaluate, load_scenario, sample
from planner.guesses import interpolation
from service.core.config import Settings
from service.guess_adapter import guess_document, load_models, make_guess
from tests.cases import small

pytestmark = pytest.mark.anyio


async def test_guess_answers_the_trajectory_with_metrics_and_latency(client):
    r = await client.post("/v1/guess", json={"scenario": sample("di2d-10", 0).model_dump(mode="json")})
    assert r.status_code == 200
    g = r.json()["guess"]
    assert g["source"] in ("mlp", "interpolation")
    assert np.shape(g["states"]) == (10, 11, 4) and np.shape(g["controls"]) == (10, 10, 2)
    assert g["latency_ms"] >= 0
    assert set(g["metrics"]) >= {"fuel", "violations", "relative_violations", "feasible"}


async def test_guess_is_the_librarys_guess_with_its_own_metrics(client):
    scenario = load_scenario(small(3))
    r = await client.post("/v1/guess", json={"scenario": small(3)})
    g = r.json()["guess"]
    ref = guess_document(make_guess(scenario, load_models(Settings().model_dir)))
    assert g["source"] == ref["source"] == "mlp" and g["model"] == ref["model"]
    np.testing.assert_allclose(g["states"], ref["states"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(g["controls"], ref["controls"], rtol=0, atol=1e-12)
    expected = evaluate(scenario, np.asarray(g["states"]), np.asarray(g["controls"]))
    assert g["metrics"]["fuel"] == pytest.approx(expected.fuel, rel=1e-12)
    assert g["metrics"]["feasible"] is expected.feasible


async def test_solve_blocks_until_the_refined_plan(client):
    r = await client.post("/v1/solve", json={"scenario": small(6), "options": {"max_iterations": 30}})
    assert r.status_code == 200
    doc = r.json()
    assert set(doc) == {"guess", "refined", "timings"}
    assert doc["refined"]["metrics"]["feasible"] is True
    assert doc["refined"]["solver"]["status"] == SolverStatus.CONVERGED
    assert doc["refined"]["solver"]["warm_started"] is (doc["guess"]["source"] == "mlp")
    assert doc["timings"]["total_ms"] >= doc["timings"]["refine_ms"] > 0


async def test_solve_without_warm_start_refines_from_the_cold_start(client):
    r = await client.post("/v1/solve", json={"scenario": small(6), "options": {"warm_start": False}})
    assert r.status_code == 200 and r.json()["refined"]["solver"]["warm_started"] is False


async def test_evaluate_returns_the_metrics_of_a_given_plan(client):
    scenario = small()
    states, controls = interpolation(load_scenario(scenario))
    r = await client.post("/v1/evaluate", json={"scenario": scenario, "states": states.tolist(),
                                                "controls": controls.tolist()})
    assert r.status_code == 200
    m = r.json()["metrics"]
    assert m["fuel"] == pytest.approx(np.abs(controls).sum() * scenario["dt"])
    assert m == evaluate(load_scenario(scenario), states, controls).to_dict()  # JSON round-trips floats exactly


@pytest.mark.parametrize(
    "states,controls,field",
    [
        (np.zeros((1, 10, 4)), np.zeros((1, 10, 2)), "states"),  # one step short
        (np.zeros((1, 11, 4)), np.zeros((2, 10, 2)), "controls"),  # one agent too many
        (np.zeros((1, 11, 3)), np.zeros((1, 10, 2)), "states"),  # a state component short
    ],
)
async def test_evaluate_names_the_array_with_the_wrong_shape(client, states, controls, field):
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": states.tolist(),
                                                "controls": controls.tolist()})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert [d["loc"] for d in detail] == [["body", field]]
    assert "expected shape" in detail[0]["msg"] and str(tuple(np.shape(states if field == "states" else controls))) \
        in detail[0]["msg"]
    assert detail[0]["type"] == "value_error"


async def test_evaluate_names_both_arrays_when_both_are_wrong(client):
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": np.zeros((2, 11, 4)).tolist(),
                                                "controls": np.zeros((1, 9, 2)).tolist()})
    assert r.status_code == 422
    assert [d["loc"] for d in r.json()["detail"]] == [["body", "states"], ["body", "controls"]]


async def test_evaluate_rejects_ragged_arrays(client):
    states = np.zeros((1, 11, 4)).tolist()
    states[0][3] = [0.0, 0.0]
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": states,
                                                "controls": np.zeros((1, 10, 2)).tolist()})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "states"]
    assert "rectangular" in r.json()["detail"][0]["msg"]


async def test_evaluate_names_a_non_number_inside_an_array(client):
    states = np.zeros((1, 11, 4)).tolist()
    states[0][2][1] = "x"
    r = await client.post("/v1/evaluate", json={"scenario": small(), "states": states,
                                                "controls": np.zeros((1, 10, 2)).tolist()})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "states", 0, 2, 1]


async def test_evaluate_of_an_invalid_scenario_names_the_scenario_field(client):
    bad = {**small(), "u_max": -1}
    r = await client.post("/v1/evaluate", json={"scenario": bad, "states": [], "controls": []})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "scenario", "u_max"]
