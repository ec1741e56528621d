"""Long horizons start from the plan on a coarser grid: an exact fine plan, and for a warm start the better
of its own coarse plan and the cold one."""

import numpy as np
import pytest

from planner import RefinerSettings, Scenario, SolverStatus, refine, sample
from planner.guesses import guess, min_energy
from planner.reference import close_pairs, cvxpy_subproblem
from planner.refiner import StartSettings, rollout
from tests.cases import TEST_DATA


def test_coarse_controls_held_over_each_coarse_step_are_an_exact_fine_plan(pro10_four):
    # Zero-order hold: a control held for 5 fine steps does what it does held for one coarse step of 5 dt.
    s = pro10_four
    coarse = s.model_copy(update={"horizon": s.horizon // 5, "dt": s.dt * 5})
    u = np.random.default_rng(3).uniform(-s.u_max, s.u_max, (s.n_agents, coarse.horizon, s.nu))
    coarse_states, _ = rollout(coarse, u)
    fine_states, _ = rollout(s, np.repeat(u, 5, axis=1))
    np.testing.assert_allclose(fine_states[:, ::5], coarse_states, rtol=1e-9, atol=1e-9 * np.abs(coarse_states).max())


def test_a_long_horizon_cold_start_begins_from_the_coarse_plan(pro10_four):
    r = refine(pro10_four)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.history[0].osqp_status.startswith("coarse start from the straight line: T=20")
    assert r.history[0].iteration == 0
    assert r.osqp_iterations == sum(h.osqp_iterations for h in r.history)
    # Short horizons (T // coarse_factor below coarse_min_steps) start without it.
    assert not refine(sample("di2d-10", 1)).history[0].osqp_status.startswith("coarse")


def test_a_coarse_factor_of_one_turns_the_coarse_stage_off(pro10_four):
    r = refine(pro10_four, settings=RefinerSettings(start=StartSettings(coarse_factor=1)))
    assert r.metrics.feasible and not r.history[0].osqp_status.startswith("coarse")


def test_a_coarse_started_swarm_goes_from_the_coarse_plan_straight_to_the_lp_rounds(pro10_four):
    s = pro10_four
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.message == "coarse plan and exact LP rounds" and r.metrics.feasible
    assert [h.osqp_status.split(":")[0] for h in r.history] == ["coarse start from the straight line", "exact LP rounds"]
    # A local optimum: the fuel LP linearized at the plan (pairs within 1.5 d, no margin; cvxpy and Clarabel)
    # finds no plan with less fuel.
    pairs, obstacles = close_pairs(s, r.states, 1.5)
    assert len(pairs)  # the pairs bind
    lp_fuel, *_ = cvxpy_subproblem(s, r.states, pairs, obstacles, prox=0.0)
    assert r.metrics.fuel <= lp_fuel * (1 + 1e-6)
    # The fine SCP loop (the setting off) reaches no less fuel, with more setups.
    loop = refine(s, settings=RefinerSettings(start=StartSettings(coarse_lp=False)))
    assert loop.metrics.feasible and r.metrics.fuel <= loop.metrics.fuel * (1 + 1e-4)
    assert r.setups < loop.setups


def test_a_watched_run_gets_the_first_lp_rounds_plan_as_soon_as_it_is_found(pro10_four):
    seen = []
    r = refine(pro10_four, on_feasible=lambda states, controls, metrics: seen.append(metrics.fuel))
    assert r.history[-1].osqp_status.startswith("exact LP rounds") and not r.history[-1].osqp_status.startswith(
        "exact LP rounds: 1 ")
    assert len(seen) == 1 and seen[0] > r.metrics.fuel  # the first round's plan, not the last one's
    assert r.timings["first_feasible_s"] < r.timings["total_s"]


def test_a_long_horizon_warm_start_is_refined_first_on_the_coarse_grid(pro10_four):
    s = pro10_four
    cold = refine(s)
    # (A clear start would go straight to the final phase; this checks the path of starts that are not.)
    r = refine(s, cold.states, cold.controls, settings=RefinerSettings(start=StartSettings(clear_start_final=False)))
    assert r.warm_started and r.status == SolverStatus.CONVERGED and r.metrics.feasible
    # Its coarse plan from the start or the cold one, whichever has less fuel (the portfolio, below).
    assert r.history[0].osqp_status.startswith("coarse start from the ") and ": T=20" in r.history[0].osqp_status
    assert r.metrics.fuel <= cold.metrics.fuel * 1.005


def network_start():
    """The first pro-10 test scenario, whose network guess leads to a coarse plan that loses to the cold one."""
    with np.load(TEST_DATA / "pro-10.npz") as split:
        s = Scenario.model_validate_json(str(split["scenario_json"][0]))
    g = guess(s)
    return s, (g.states, g.controls)


@pytest.mark.parametrize("start_of", ["min_energy", "network"])
def test_a_long_horizon_warm_start_keeps_the_better_of_its_own_and_the_cold_coarse_plan(pro10_four, start_of):
    if start_of == "min_energy":  # obeys the dynamics, but ignores the other agents: here its coarse plan wins
        full = sample("pro-10", 7).model_dump()
        s = Scenario.model_validate({**full, "agents": full["agents"][:4]})
        start = min_energy(s)
    else:
        s, start = network_start()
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
    assert r.setups >= own.setups + cold.setups
    off = refine(s, *start, settings=RefinerSettings(start=StartSettings(coarse_portfolio=False)))
    assert off.history[0].fuel == pytest.approx(own.metrics.fuel, rel=1e-12)
