"""Refined plans: exactly feasible, unit-free, stable under warm starts, and reported as they are."""

import json
from dataclasses import replace

import numpy as np
import pytest

from planner import RefinerSettings, SolverStatus, evaluate, load_scenario, refine, sample, sample_swarm
from planner.reference import cvxpy_subproblem
from planner.refiner import LoopSettings, OsqpSettings


@pytest.mark.parametrize("family,seed", [("di2d-1", 0), ("di2d-1", 4), ("di2d-10", 0), ("pro-1", 1)])
def test_refined_plans_are_exactly_feasible(family, seed):
    s = sample(family, seed)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED
    rel = r.metrics.relative_violations
    assert rel.max() <= 1e-6, rel
    # boundary states are pinned and the reported metrics are the plan's own
    np.testing.assert_allclose(r.states[:, 0], s.starts, atol=1e-9)
    assert evaluate(s, r.states, r.controls).fuel == pytest.approx(r.metrics.fuel)
    assert r.iterations == len(r.history) and r.osqp_iterations > 0
    # Every recorded solve counts (the collision-free first solve of a cold start is counted, not recorded).
    assert r.osqp_iterations >= sum(h.osqp_iterations for h in r.history)


def test_a_three_dimensional_swarm_around_an_obstacle_is_feasible():
    rng = np.random.default_rng(7)
    agents = [{"start": [*rng.uniform(0, 1, 3), 0, 0, 0], "goal": [*rng.uniform(0, 1, 3), 0, 0, 0]} for _ in range(4)]
    s = load_scenario({"dynamics": {"model": "double_integrator", "dim": 3}, "dt": 1.0, "horizon": 12, "u_max": 0.2,
                       "agent_radius": 0.05, "clearance": 0.05, "agents": agents,
                       "obstacles": [{"center": [0.5, 0.5, 0.5], "radius": 0.15}]})
    r = refine(s)
    assert r.metrics.feasible and r.metrics.relative_violations.max() <= 1e-6


def test_scale_invariance_same_plan_in_other_units():
    s = sample("di2d-1", 2)
    k = 1000.0  # kilometres -> metres
    d = s.model_dump()
    d["u_max"] *= k
    d["agent_radius"] *= k
    d["clearance"] *= k
    for a in d["agents"]:
        a["start"] = [v * k for v in a["start"]]
        a["goal"] = [v * k for v in a["goal"]]
    for o in d["obstacles"]:
        o["center"] = [v * k for v in o["center"]]
        o["radius"] *= k
    big = load_scenario(d)
    r1, r2 = refine(s), refine(big)
    assert r1.metrics.feasible and r2.metrics.feasible
    assert r2.metrics.fuel / k == pytest.approx(r1.metrics.fuel, rel=1e-3)


def test_warm_start_from_refined_plan_converges_to_same_fuel():
    s = sample("di2d-10", 3)
    cold = refine(s)
    warm = refine(s, cold.states, cold.controls)
    assert warm.warm_started and not cold.warm_started and warm.metrics.feasible
    assert warm.metrics.fuel <= cold.metrics.fuel * 1.005
    assert warm.status == SolverStatus.CONVERGED


def test_a_start_given_by_its_states_alone_gets_controls_from_them():
    s = sample("di2d-10", 3)
    cold = refine(s)
    r = refine(s, cold.states)
    assert r.warm_started and r.metrics.feasible
    assert r.metrics.fuel <= cold.metrics.fuel * 1.005


def test_a_start_at_a_kkt_point_with_the_obstacle_binding_is_certified_without_a_qp():
    s = sample("di2d-1", 0)
    cold = refine(s)
    assert cold.metrics.min_obstacle_distance < s.obstacle_separation[0] * 1.01  # the obstacle binds
    warm = refine(s, cold.states, cold.controls)
    assert warm.message.startswith("the initial iterate's vertex is a certified KKT point")
    assert warm.osqp_iterations == 0 and warm.setups == 0 and warm.metrics.feasible
    assert warm.metrics.fuel == pytest.approx(cold.metrics.fuel, rel=1e-6)
    # A KKT point of the LP linearized at itself is that convex LP's optimum: check against cvxpy/Clarabel.
    rows = np.array([(0, 0, t) for t in range(1, s.horizon)])
    ref_fuel, *_ = cvxpy_subproblem(s, warm.states, np.zeros((0, 3)), rows, prox=0.0)
    assert warm.metrics.fuel == pytest.approx(ref_fuel, rel=1e-6)


def test_a_clear_start_goes_straight_to_the_final_phase():
    # Ten agents' converged plan: clear, but with pairs near each other, so no vertex of it is certifiable (a
    # pair that may bind couples two agents' LPs). It goes to the final phase, never to the trust-region loop.
    s = sample("di2d-10", 3)
    cold = refine(s)
    warm = refine(s, cold.states, cold.controls)
    assert warm.message == "the start was clear: final phase only"
    assert warm.history and all("final" in h.osqp_status or h.osqp_status.startswith("exact LP rounds")
                                for h in warm.history)
    assert warm.metrics.feasible and warm.metrics.fuel <= cold.metrics.fuel * (1 + 1e-9)


def test_a_loop_whose_fuel_settles_with_slacks_left_hands_over_to_the_lp_rounds():
    s = sample_swarm("swarm-2d", 50, 1)  # with ADMM's rho at 0.1 its loop jitters at slacks of about 0.008
    jitter = OsqpSettings(rho=0.1)
    settled = refine(s, settings=RefinerSettings(osqp=jitter))
    assert settled.message.startswith("SCP loop's fuel settled at slack")
    assert settled.status == SolverStatus.CONVERGED and evaluate(s, settled.states, settled.controls).feasible
    kept_going = refine(s, settings=RefinerSettings(loop=replace(LoopSettings(), settle_iterations=10**6), osqp=jitter))
    assert kept_going.iterations > settled.iterations  # without the rule the loop runs on
    assert settled.metrics.fuel <= kept_going.metrics.fuel * 1.005


def test_the_head_on_swap_steps_aside_and_is_feasible():
    # The straight lines meet head-on: the deep-crossing normals send the agents to one side each.
    s = load_scenario({"dt": 1.0, "horizon": 10, "u_max": 0.2, "agent_radius": 0.05, "clearance": 0.05,
                       "agents": [{"start": [0, 0, 0, 0], "goal": [1, 0, 0, 0]},
                                  {"start": [1, 0, 0, 0], "goal": [0, 0, 0, 0]}]})
    r = refine(s)
    assert r.metrics.feasible
    assert r.metrics.min_agent_distance >= s.agent_separation * (1 - 1e-6)


def test_solver_report_is_json_ready_and_matches_the_result():
    s = sample("di2d-10", 0)
    r = refine(s)
    report = json.loads(json.dumps(r.solver_report()))
    assert report["status"] == r.status.value == "converged"
    assert report["iterations"] == r.iterations == len(report["history"])
    assert report["osqp_iterations"] == r.osqp_iterations and report["setups"] == r.setups >= 1
    assert report["solve_ms"] == pytest.approx(r.timings["total_s"] * 1e3)
    assert set(report["history"][0]) == {"iteration", "fuel", "max_violation", "step", "osqp_iterations", "osqp_status"}
    t = r.timings
    assert t["setup_s"] + t["solve_s"] + t["finish_s"] == pytest.approx(t["total_s"])
