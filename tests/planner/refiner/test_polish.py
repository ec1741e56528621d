"""Polish: the exact optimum of the fuel LP linearized at a plan, checked against cvxpy, its invariants and the
cases with known answers (no near pair: the collision-free LP optimum; coincident centres: no direction)."""

import time

import numpy as np
import pytest

from planner import RefinerSettings, SolverStatus, evaluate, refine, sample, sample_swarm
from planner.dynamics import horizon_maps
from planner.guesses import controls_from_states
from planner.metrics import state_scale
from planner.refiner import FinalSettings, rollout
from planner.refiner.polish import (
    HALF_SPACE_MARGIN,
    LONG_HORIZON_BUFFER,
    POLISH_BUFFER,
    FuelLP,
    linearized_lp,
    lp_buffer,
    near_pairs,
    polish,
    polish_plan,
)
from tests.cases import TEST_DATA

from .scenarios import rest_to_rest

cp = pytest.importorskip("cvxpy")
reference = pytest.importorskip("planner.reference")

# Plans of the ADMM final phase keep a margin on their near pairs, so polishing them gains something; the
# refiner's default for swarms already ends with these LP rounds.
ADMM_FINAL = RefinerSettings(final=FinalSettings(lp_above=10**6))


@pytest.fixture(scope="module")
def refined_di2d10():
    """di2d-10 seed 0 and its refined plan: agents near each other, so the LP has pair rows."""
    s = sample("di2d-10", 0)
    r = refine(s, settings=ADMM_FINAL)
    return s, r.states, r.controls


def cvxpy_fuel_lp(scenario) -> float:
    """The collision-free least-fuel problem in state form (states and controls variables, dynamics rows),
    solved by Clarabel through cvxpy: an independent formulation of what polish condenses."""
    from planner.dynamics import discrete

    s = scenario
    a, b = discrete(s)
    total = 0.0
    for i in range(s.n_agents):
        x, u = cp.Variable((s.horizon + 1, s.nx)), cp.Variable((s.horizon, s.nu))
        cons = [x[0] == s.starts[i], x[-1] == s.goals[i], cp.abs(u) <= s.u_max, x[1:] == x[:-1] @ a.T + u @ b.T]
        prob = cp.Problem(cp.Minimize(s.dt * cp.sum(cp.abs(u))), cons)
        prob.solve(solver="CLARABEL")
        assert prob.status == "optimal"
        total += prob.value
    return total


def test_linearized_lp_matches_cvxpy_on_the_same_half_spaces(refined_di2d10):
    s, states, _ = refined_di2d10
    pairs = near_pairs(s, states, 1 + POLISH_BUFFER)
    ref_pairs, ref_obstacles = reference.close_pairs(s, states, 1 + POLISH_BUFFER)
    assert len(pairs.agents) > 0  # the case is one with pair rows
    assert {tuple(p) for p in pairs.agents} == {tuple(p) for p in ref_pairs}
    assert {tuple(p) for p in pairs.obstacles} == {tuple(p) for p in ref_obstacles}
    controls, _ = linearized_lp(s, states, pairs)
    fuel_cvxpy, *_, status = reference.cvxpy_subproblem(s, states, ref_pairs, ref_obstacles, prox=0.0,
                                                        solver="CLARABEL", margin=HALF_SPACE_MARGIN)
    assert status == "optimal"
    assert np.abs(controls).sum() * s.dt == pytest.approx(fuel_cvxpy, rel=1e-6)


def test_warm_started_lp_reaches_the_optimum_of_a_cold_solve(refined_di2d10):
    s, states, _ = refined_di2d10
    lp = FuelLP(s)
    first, _ = lp.solve(states, near_pairs(s, states, 1 + POLISH_BUFFER))
    from_scratch = lp.iterations
    again, _ = lp.solve(states, near_pairs(s, states, 1 + POLISH_BUFFER))
    assert from_scratch > 0 and lp.iterations == 0  # the same LP from its own optimal basis: nothing to do
    np.testing.assert_allclose(again, first, rtol=0, atol=1e-12)
    moved = rollout(s, first)[0]  # relinearized at the first solution: other normals, other pairs
    pairs = near_pairs(s, moved, 1 + POLISH_BUFFER)
    warm, status = lp.solve(moved, pairs)
    cold, _ = linearized_lp(s, moved, pairs)
    assert status == "Optimal"
    assert np.abs(warm).sum() == pytest.approx(np.abs(cold).sum(), rel=1e-9)


def test_large_short_horizon_swarm_lp_matches_cvxpy():
    # Fifty agents at T = 10: the cold LP goes to the interior-point method (and crossover), not the simplex.
    s = sample_swarm("swarm-2d", 50, 3)
    _, u = reference.lp_optimum(s)  # the collision-free optimum: overlapping pairs, each with a direction
    states = rollout(s, u)[0]
    pairs = near_pairs(s, states, 1 + POLISH_BUFFER)
    controls, status = linearized_lp(s, states, pairs)
    fuel_cvxpy, *_, cvxpy_status = reference.cvxpy_subproblem(s, states, pairs.agents, pairs.obstacles, prox=0.0,
                                                              solver="CLARABEL", margin=HALF_SPACE_MARGIN)
    assert status == "Optimal" and cvxpy_status == "optimal"
    assert np.abs(controls).sum() * s.dt == pytest.approx(fuel_cvxpy, rel=1e-6)


def test_polished_plan_is_exact_bounded_feasible_and_cheaper(refined_di2d10):
    s, states, controls = refined_di2d10
    result = polish_plan(s, states, controls)
    assert result.status == "polished" and result.rounds >= 1
    assert result.fuel < result.fuel_before == pytest.approx(evaluate(s, states, controls).fuel)
    scale = state_scale(s)
    assert np.array_equal(result.states[:, 0], s.starts)
    assert np.abs((result.states[:, -1] - s.goals) / scale).max() <= 1e-9
    assert np.abs(result.controls).max() <= s.u_max
    np.testing.assert_allclose(result.states, rollout(s, result.controls)[0], rtol=0, atol=1e-12)
    metrics = evaluate(s, result.states, result.controls)
    assert metrics.feasible and metrics.fuel == pytest.approx(result.fuel, rel=1e-12)
    assert metrics.relative_violations.max() <= 1e-9


# Not di2d-1: its plans hold their obstacle half-spaces at the vertex search's tiny margin, and polishing gains nothing.
@pytest.mark.parametrize(("family", "seed"), [("di2d-10", 1), ("di2d-10", 2), ("pro10_four", None)])
def test_fuel_never_rises_from_round_to_round(family, seed, request):
    s = request.getfixturevalue(family) if seed is None else sample(family, seed)
    r = refine(s, settings=ADMM_FINAL)
    fuels = [r.metrics.fuel] + [polish_plan(s, r.states, r.controls, rounds=k).fuel for k in (1, 2, 3)]
    assert all(later <= earlier for earlier, later in zip(fuels, fuels[1:], strict=False))
    assert fuels[-1] < fuels[0]  # these plans keep a margin on their near pairs: polishing gains something


def test_plan_at_the_optimum_of_its_own_linearization_is_left_as_it_is(refined_di2d10):
    s, states, controls = refined_di2d10
    converged = polish_plan(s, states, controls, rounds=10)
    assert converged.rounds < 10  # it stopped because a round no longer lowered the fuel
    again = polish_plan(s, converged.states, converged.controls)
    assert again.states is None and again.status == "optimal" and again.fuel == again.fuel_before
    assert polish(s, converged.states, converged.controls) is None


def test_plan_without_near_pairs_polishes_to_the_collision_free_lp_optimum():
    # Three agents kilometres apart relative to their travel: no pair ever comes near, no half-space.
    s = rest_to_rest(((0, 0), (1, 0.5)), ((10, 0), (10.5, 1)), ((0, 10), (-0.8, 10.3)), u_max=0.2)
    controls = horizon_maps(s).min_energy(s.starts, s.goals).reshape(s.n_agents, s.horizon, s.nu)
    states = rollout(s, controls)[0]
    assert near_pairs(s, states, 1 + POLISH_BUFFER).size == 0
    result = polish_plan(s, states, controls)
    assert result.status == "polished" and result.rows == 0
    assert result.fuel == pytest.approx(cvxpy_fuel_lp(s), rel=1e-7)
    assert result.metrics.feasible


def test_coincident_centres_have_no_normal_and_polish_declines():
    # Two agents swapping places on the straight minimum-energy line meet head-on at the middle step.
    s = rest_to_rest(((0, 0), (1, 0)), ((1, 0), (0, 0)))
    controls = horizon_maps(s).min_energy(s.starts, s.goals).reshape(s.n_agents, s.horizon, s.nu)
    states = rollout(s, controls)[0]
    assert np.linalg.norm(states[0, 5, :2] - states[1, 5, :2]) < 1e-12
    result = polish_plan(s, states, controls)
    assert result.states is None and result.status == "coincident"
    assert polish(s, states, controls) is None


def test_overlapping_plan_whose_centres_are_apart_becomes_feasible():
    # The same swap, offset sideways: the pair overlaps but has a direction, and every half-space of a unit
    # normal lies outside the keep-out ball, so the LP's plan is clear exactly.
    s = rest_to_rest(((0, 0), (1, 0)), ((1, 0.02), (0, 0.02)))
    controls = horizon_maps(s).min_energy(s.starts, s.goals).reshape(s.n_agents, s.horizon, s.nu)
    states = rollout(s, controls)[0]
    assert not evaluate(s, states, controls).feasible
    result = polish_plan(s, states, controls)
    assert result.status == "polished" and result.metrics.feasible
    assert result.metrics.min_agent_distance >= s.agent_separation


def test_pair_outside_the_buffer_that_the_lp_brings_close_gets_its_row():
    # One agent detours 0.5 below an obstacle on its straight path (a null-space detour of the fuel-optimal
    # bang-coast-bang burns), far outside the buffer; the LP without rows would fly straight through it.
    s = rest_to_rest(((0, 0), (1, 0)), u_max=1.0, obstacles=[{"center": [0.5, 0.0], "radius": 0.05}])
    controls = np.zeros((1, s.horizon, 2))
    controls[0, [0, -1], 0] = 1 / 9, -1 / 9
    controls[0, [0, 1, -2, -1], 1] = -0.5, 0.5, 0.5, -0.5
    states = rollout(s, controls)[0]
    assert np.abs(states[0, -1] - s.goals[0]).max() < 1e-12 and np.abs(states[0, 2:-2, 1] + 0.5).max() < 1e-12
    assert near_pairs(s, states, 1 + POLISH_BUFFER).size == 0
    result = polish_plan(s, states, controls, rounds=1)
    assert result.status == "polished" and result.lp_solves >= 2 and result.rows > 0
    assert result.metrics.feasible and result.metrics.min_obstacle_distance >= s.obstacle_separation[0]
    assert result.fuel < result.fuel_before


def test_deadline_already_past_starts_no_lp(refined_di2d10):
    s, states, controls = refined_di2d10
    result = polish_plan(s, states, controls, deadline=time.perf_counter() - 1.0)
    assert result.states is None and result.status == "time_limit" and result.lp_solves == 0
    assert result.fuel == result.fuel_before


@pytest.mark.parametrize(("family", "seed"), [("di2d-10", 1), ("pro10_four", None)])
def test_a_converged_swarm_plan_is_at_the_optimum_of_its_own_linearization(family, seed, request):
    s = request.getfixturevalue(family) if seed is None else sample(family, seed)
    r = refine(s)  # the default final phase of a swarm: exact LP rounds until the fuel settles
    assert r.status == "converged" and r.metrics.feasible
    again = polish_plan(s, r.states, r.controls, rounds=2)
    assert again.fuel >= r.metrics.fuel * (1 - 1e-4)  # within 0.01 % of the local optimum


def test_a_long_horizon_plan_of_the_tight_buffer_is_at_the_optimum_of_the_wide_one():
    s = sample("pro-10", 1)  # T = 100: dense rows, so its LP rounds take half-spaces for the nearest pairs only
    assert lp_buffer(s) == LONG_HORIZON_BUFFER < POLISH_BUFFER == lp_buffer(sample("di2d-10", 1))
    r = refine(s)
    assert r.status == "converged" and r.metrics.feasible
    wide = polish_plan(s, r.states, r.controls, rounds=2, buffer=POLISH_BUFFER)  # every pair within 1.5 d
    assert wide.fuel >= r.metrics.fuel * (1 - 1e-4)  # within 0.01 % of the local optimum of the wider LP


def test_long_horizon_cwh_lp_plan_meets_its_goals_exactly():
    """A stored linearization point of 50 PRO deputies over T=100 (the refiner's plan before its LP rounds, from
    `sample_swarm("pro", 50, 0)`): the LP's plan reaches every goal to the LP's tolerance. With HiGHS's own
    scaling its terminal rows missed by 1e-5 of the state scale, and `evaluate` rejected the "optimal" plan."""
    s = sample_swarm("pro", 50, 0)
    states = np.load(TEST_DATA / "lp-point-pro50.npz")["states"]
    controls, status = linearized_lp(s, states, near_pairs(s, states, 1 + POLISH_BUFFER))
    assert status == "Optimal"
    plan = rollout(s, controls)
    metrics = evaluate(s, *plan)
    assert metrics.relative_violations.boundary <= 1e-9
    assert metrics.relative_violations.collision <= 1e-6


def test_rounds_that_run_out_while_the_fuel_still_falls_say_so(refined_di2d10):
    s, states, controls = refined_di2d10
    one = polish_plan(s, states, controls, rounds=1)
    assert one.rounds == 1 and one.reduction > 1e-5 and one.capped  # not yet a KKT point
    settled = polish_plan(s, states, controls)
    assert settled.rounds < 50 and not settled.capped


def test_a_refinement_whose_lp_rounds_run_out_is_not_called_converged():
    s = sample("di2d-10", 1)
    assert refine(s).status == SolverStatus.CONVERGED
    r = refine(s, settings=RefinerSettings(final=FinalSettings(lp_rounds=1)))
    assert r.status == SolverStatus.MAX_ITERATIONS and "ran out (1)" in r.message
    assert r.metrics.feasible


def test_an_lp_past_its_cut_off_is_stopped_and_the_given_plan_stands():
    # The stored 50-deputy CWH point: an LP of seconds, cut at once by HiGHS's own time limit.
    s = sample_swarm("pro", 50, 0)
    states = np.load(TEST_DATA / "lp-point-pro50.npz")["states"]
    result = polish_plan(s, states, controls_from_states(s, states), lp_deadline=time.perf_counter())
    assert result.states is None and result.rounds == 0 and "time limit" in result.status.lower()
    assert result.fuel == result.fuel_before
