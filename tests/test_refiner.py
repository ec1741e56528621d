"""The SCP refiner against independent truth: HiGHS LP optima, a cvxpy/Clarabel subproblem, invariants."""

import numpy as np
import pytest

from planner.families import sample
from planner.guess import interpolation
from planner.metrics import evaluate
from planner.reference import cvxpy_subproblem, lp_optimum
from planner.refiner import Refiner, RefinerSettings, SolverStatus, refine
from planner.scenario import Scenario, load_scenario
from planner.vertex import primer_optimal


def single_agent(goal, dim=2, **kw):
    nx = 2 * dim
    return load_scenario(
        {
            "dynamics": {"model": "double_integrator", "dim": dim},
            "dt": 1.0,
            "horizon": 10,
            "u_max": 0.1,
            "agent_radius": 0.1,
            "clearance": 0.1,
            "agents": [{"start": [0.0] * nx, "goal": goal}],
            **kw,
        }
    )


@pytest.mark.parametrize("goal", [[1, 1, 0, 0], [0.7, 1.2, 0.05, 0], [-0.4, 0.3, 0, 0.02]])
def test_convex_double_integrator_reaches_lp_optimum(goal):
    s = single_agent(goal)
    lp_fuel, _ = lp_optimum(s)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-4)


@pytest.mark.parametrize("seed", [3, 4, 15, 36])  # 4, 15 and 36 missed 1e-4 before the vertex finish
def test_convex_cwh_transfer_reaches_lp_optimum(seed):
    s = sample("pro-1", seed)
    lp_fuel, _ = lp_optimum(s)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-4)
    assert r.metrics.fuel >= lp_fuel * (1 - 1e-9)  # never below the true optimum


def test_vertex_certificate_accepts_the_lp_optimum_and_rejects_a_costlier_plan():
    # Move 1 m from rest to rest: the HiGHS optimum burns, coasts and brakes. g maps controls to x(T).
    s = single_agent([1, 0, 0, 0])
    r = Refiner(s)
    g = r._g / r.scaling.state[:, None]
    u_opt = np.asarray(lp_optimum(s)[1], float).reshape(-1)
    assert primer_optimal(g, u_opt, s.u_max, 1e-9 * s.u_max)
    # Same x(T), more fuel: halfway to the minimum-norm plan, which spreads the burns over every step.
    u_bad = 0.5 * u_opt + 0.5 * np.linalg.pinv(g) @ (g @ u_opt)
    assert np.allclose(g @ u_bad, g @ u_opt)
    assert np.abs(u_bad).sum() > np.abs(u_opt).sum() * (1 + 1e-6)
    assert not primer_optimal(g, u_bad, s.u_max, 1e-9 * s.u_max)


def test_vertex_pivots_find_the_lp_optimum_when_the_iterate_misses_a_burn():
    # An iterate with the LP optimum's smallest burn nearly gone and seven large spurious burns: the largest
    # controls do not hold the optimal support, and the primer vector must lead the search back to it.
    s = sample("pro-1", 0)
    lp_fuel, u_opt = lp_optimum(s)
    u = np.asarray(u_opt, float).reshape(1, -1)
    burns = np.flatnonzero(np.abs(u[0]) > 1e-9)
    u[0, burns[np.argmin(np.abs(u[0, burns]))]] *= 1e-3
    coasts = np.flatnonzero((np.abs(u[0]) <= 1e-9) & (np.arange(u.size) % 3 != 2))  # in-plane axes
    u[0, np.random.default_rng(0).choice(coasts, 7, replace=False)] = 0.2 * s.u_max
    for pivots, expect_optimal in ((0, False), (8, True)):
        r = Refiner(s, RefinerSettings(vertex_pivots=pivots))
        plan, certified = r._vertex(r._to_z(*r._rollout(u)))
        fuel = evaluate(s, *plan).fuel
        assert certified == expect_optimal
        assert (fuel == pytest.approx(lp_fuel, rel=1e-9)) == expect_optimal


def test_vertex_search_stops_at_two_overlapping_agents():
    # Two agents swapping places head-on: each one's own optimum runs straight through the middle, where they
    # meet, so the vertex plan is infeasible and has no certificate. On parallel lanes far apart it has both.
    def swap(lane_gap):
        return Scenario.model_validate({
            "dynamics": {"model": "double_integrator", "dim": 2}, "dt": 1.0, "horizon": 10, "u_max": 0.1,
            "agent_radius": 0.05, "clearance": 0.05,
            "agents": [{"start": [0, 0.5, 0, 0], "goal": [0.5, 0.5, 0, 0]},
                       {"start": [0.5, 0.5 + lane_gap, 0, 0], "goal": [0, 0.5 + lane_gap, 0, 0]}]})

    for gap, expect in ((0.0, False), (0.5, True)):
        s = swap(gap)
        r = Refiner(s)
        u, certified, _ = r._vertices.search(*interpolation(s), r._margin)
        assert (u is not None) == expect and certified == expect
        if expect:
            assert evaluate(s, *r._rollout(u)).feasible


def test_a_start_at_the_lp_optimum_is_certified_and_returned_without_a_qp():
    s = sample("pro-1", 3)
    lp_fuel, u_opt = lp_optimum(s)
    r0 = Refiner(s)
    states, controls = r0._rollout(np.asarray(u_opt, float).reshape(1, -1))
    r = r0.refine(states, controls)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.iterations == 0 and r.osqp_iterations == 0 and r.setups == 0
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-9)
    # Half the optimal burns is the same vertex: re-solved exactly, it is certified too.
    assert Refiner(s).refine(states, 0.5 * controls).osqp_iterations == 0
    # The cold start's controls (the minimum-energy transfer) burn at every step: they go through the QPs, to
    # the same optimum.
    r = Refiner(s).refine()
    assert r.osqp_iterations > 0 and r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-9)


def test_repair_removes_a_small_overlap_and_keeps_the_boundary_states():
    s = sample("di2d-10", 3)
    r = Refiner(s)
    plan = r.refine()
    assert plan.metrics.feasible
    # Push agent i toward agent j at their closest step by 0.2 % of the required distance, keeping x(T).
    pos = plan.states[:, :, : s.dim]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(s.n_agents)[:, :, None] * 1e9
    dist[:, :, [0, -1]] = 1e9  # interior steps only: the boundary states are fixed
    i, j, t = np.unravel_index(np.argmin(dist), dist.shape)
    normal = (pos[i, t] - pos[j, t]) / dist[i, j, t]
    rows = np.vstack([normal @ r._gamma[t * s.nx : t * s.nx + s.dim], r._g])
    rows[:, np.abs(plan.controls[i].reshape(-1)) >= s.u_max * (1 - 1e-9)] = 0.0  # saturated burns stay
    delta = np.linalg.lstsq(rows, np.r_[-(dist[i, j, t] - s.agent_separation) - 2e-3 * s.agent_separation,
                                        np.zeros(s.nx)], rcond=None)[0]
    u = plan.controls.reshape(s.n_agents, -1).copy()
    u[i] += delta
    broken = evaluate(s, *r._rollout(u))
    assert 1e-3 < broken.relative_violations.collision < 1e-2 and broken.relative_violations.control == 0
    fixed = r._repair(*r._rollout(u))
    m = evaluate(s, *fixed)
    assert m.feasible and m.relative_violations.boundary <= 1e-9
    assert np.abs(fixed[1] - u.reshape(fixed[1].shape)).max() <= 0.05 * s.u_max  # a small change


def test_a_long_horizon_cold_start_begins_from_the_coarse_plan():
    full = sample("pro-10", 1).model_dump()
    s = Scenario.model_validate({**full, "agents": full["agents"][:4]})
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.history[0].osqp_status.startswith("coarse start from the straight line: T=20")
    assert r.osqp_iterations == sum(h.osqp_iterations for h in r.history)
    # Short horizons (T // coarse_factor below coarse_min_steps) start as before.
    assert not refine(sample("di2d-10", 1)).history[0].osqp_status.startswith("coarse")


def test_a_long_horizon_warm_start_is_refined_first_on_the_coarse_grid():
    full = sample("pro-10", 1).model_dump()
    s = Scenario.model_validate({**full, "agents": full["agents"][:4]})
    cold = refine(s)
    # (A clear start would go straight to the final phase; this checks the path of starts that are not.)
    r = refine(s, cold.states, cold.controls, settings=RefinerSettings(clear_start_final=False))
    assert r.warm_started and r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.history[0].osqp_status.startswith("coarse start from the start: T=20")
    assert r.metrics.fuel <= cold.metrics.fuel * 1.005


@pytest.mark.parametrize("start_of", ["min_energy", "network"])
def test_a_long_horizon_warm_start_keeps_the_better_of_its_own_and_the_cold_coarse_plan(start_of):
    from planner.guess import guess, min_energy
    from planner.learning.splits import load_test_split, split_scenarios

    if start_of == "min_energy":  # obeys the dynamics, but ignores the other agents: its coarse plan wins
        full = sample("pro-10", 1).model_dump()
        s = Scenario.model_validate({**full, "agents": full["agents"][:4]})
        start = min_energy(s)
    else:  # a pro-10 guess whose coarse plan loses to the cold one
        s = split_scenarios(load_test_split("pro-10"), 1)[0]
        g = guess(s)
        start = g.states, g.controls
    coarse = s.model_copy(update={"horizon": s.horizon // 5, "dt": s.dt * 5})
    own, cold = refine(coarse, start[0][:, ::5]), refine(coarse)  # the two coarse plans, solved apart
    r = refine(s, *start)
    kept = min(own, cold, key=lambda c: c.metrics.fuel)
    assert r.history[0].fuel == pytest.approx(kept.metrics.fuel, rel=1e-12)
    assert ("beat the start's" in r.history[0].osqp_status) == (kept is cold)
    assert (kept is cold) == (start_of == "network")  # both branches are taken
    # Both coarse solves count, whichever plan was kept.
    assert r.history[0].osqp_iterations == own.osqp_iterations + cold.osqp_iterations
    assert r.osqp_iterations == sum(h.osqp_iterations for h in r.history)
    off = refine(s, *start, settings=RefinerSettings(coarse_portfolio=False))
    assert off.history[0].fuel == pytest.approx(own.metrics.fuel, rel=1e-12)


def test_a_start_at_a_kkt_point_with_the_obstacle_binding_is_certified_without_a_qp():
    s = sample("di2d-1", 0)
    cold = refine(s)
    assert cold.metrics.min_obstacle_distance < s.obstacle_separation[0] * 1.01  # the obstacle binds
    warm = refine(s, cold.states, cold.controls)
    assert warm.message.startswith("the initial iterate's vertex is a certified KKT point")
    assert warm.osqp_iterations == 0 and warm.metrics.feasible
    assert warm.metrics.fuel == pytest.approx(cold.metrics.fuel, rel=1e-6)
    # A KKT point of the LP linearized at itself is that convex LP's optimum: check against cvxpy/Clarabel.
    rows = np.array([(0, 0, t) for t in range(1, s.horizon)])
    ref_fuel, *_ = cvxpy_subproblem(s, warm.states, np.zeros((0, 3)), rows, prox=0.0,
                                    margin=RefinerSettings().collision_margin)
    assert warm.metrics.fuel == pytest.approx(ref_fuel, rel=1e-6)


def test_a_clear_start_goes_straight_to_the_final_phase():
    s = sample("di2d-1", 0)
    # A plan around an obstacle 30 % larger is clear here but touches nothing: no vertex of it is clear.
    wide = s.model_dump()
    wide["obstacles"][0]["radius"] *= 1.3
    detour = refine(Scenario.model_validate(wide))
    warm = refine(s, detour.states, detour.controls)
    assert warm.message == "the start was clear: final phase only"
    assert warm.history and all("final" in h.osqp_status for h in warm.history)  # no trust-region loop
    cold = refine(s)
    assert warm.metrics.feasible and warm.metrics.fuel <= cold.metrics.fuel * (1 + 1e-3)
    # The straight line crosses the obstacle: not clear, so the loop runs.
    line = refine(s, *interpolation(s))
    assert line.metrics.feasible and not all("final" in h.osqp_status for h in line.history)


def test_osqp_subproblem_matches_cvxpy_clarabel():
    s = sample("di2d-10", 2)
    cold = refine(s)
    ref = Refiner(s, RefinerSettings(prox_final=0.0, prox_final_control=0.0))
    fuel, states, controls = ref.solve_subproblem(cold.states, cold.controls)
    assert len(ref.pairs) > 0  # the linearization has collision rows
    ref_fuel, *_ = cvxpy_subproblem(
        s, cold.states, ref.pairs, ref.obstacle_pairs, prox=0.0, margin=ref.settings.collision_margin
    )
    assert fuel == pytest.approx(ref_fuel, rel=1e-4)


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


def test_obstacle_is_avoided_on_the_direct_path():
    s = single_agent([1, 1, 0, 0], obstacles=[{"center": [0.5, 0.5], "radius": 0.1}])
    r = refine(s)
    assert r.metrics.feasible
    assert r.metrics.min_obstacle_distance >= s.obstacle_separation[0] * (1 - 1e-6)
    # going around costs more than the obstacle-free optimum
    assert r.metrics.fuel > lp_optimum(s)[0] * 1.001


def test_unreachable_goal_is_reported_infeasible_with_best_plan():
    s = single_agent([30, 0, 0, 0])  # 30 units in 10 steps with |u| <= 0.1 is out of reach
    r = refine(s)
    assert r.status == SolverStatus.INFEASIBLE
    assert r.metrics.violations.boundary > 1.0
    assert r.states.shape == (1, 11, 4) and np.all(np.abs(r.controls) <= s.u_max + 1e-12)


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
    assert warm.warm_started and warm.metrics.feasible
    assert warm.metrics.fuel <= cold.metrics.fuel * 1.005
    assert warm.status == SolverStatus.CONVERGED


def test_time_limit_stops_and_still_returns_a_plan():
    s = sample("di2d-10", 1)
    r = refine(s, settings=RefinerSettings(time_limit_s=0.0))
    assert r.status in (SolverStatus.TIME_LIMIT, SolverStatus.INFEASIBLE)
    assert r.states.shape == (10, 11, 4)
    # The final phase obeys the limit too (up to 12 solves without it): past the deadline it stops at once.
    assert sum("final" in h.osqp_status for h in r.history) == 0


def test_time_limit_binds_the_final_phase_of_a_start_that_skips_the_loop():
    s = sample("di2d-10", 1)
    cold = refine(s)
    # A clear start goes straight to the final phase, where only the time limit can stop it early; the start
    # itself is then the plan.
    r = refine(s, cold.states, cold.controls, settings=RefinerSettings(time_limit_s=0.0))
    assert r.message == "final phase stopped after 0.0 s" and r.status == SolverStatus.TIME_LIMIT
    assert r.osqp_iterations == 0 and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(cold.metrics.fuel, rel=1e-9)
