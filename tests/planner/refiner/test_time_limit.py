"""The time limit binds every phase, and a plan is always returned."""

import pytest

from planner import RefinerSettings, SolverStatus, refine, sample


def test_a_zero_time_limit_stops_before_the_first_solve_and_still_returns_a_plan():
    s = sample("di2d-10", 1)
    r = refine(s, settings=RefinerSettings(time_limit_s=0.0))
    assert r.status in (SolverStatus.TIME_LIMIT, SolverStatus.INFEASIBLE)
    assert r.states.shape == (10, 11, 4) and r.controls.shape == (10, 10, 2)
    # The final phase obeys the limit too: past the deadline it stops at once.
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


def test_a_generous_time_limit_changes_nothing():
    s = sample("di2d-10", 2)
    free, limited = refine(s), refine(s, settings=RefinerSettings(time_limit_s=1e6))
    assert limited.status == free.status == SolverStatus.CONVERGED
    assert limited.osqp_iterations == free.osqp_iterations
    assert limited.metrics.fuel == free.metrics.fuel


def test_the_coarse_stage_runs_under_its_share_of_the_time_limit(pro10_four):
    # With no time at all, the coarse run stops at once too; its plan is then no start and the fine run, past
    # its own deadline, returns what it has.
    r = refine(pro10_four, settings=RefinerSettings(time_limit_s=0.0))
    assert r.status in (SolverStatus.TIME_LIMIT, SolverStatus.INFEASIBLE)
    assert r.states.shape == (4, 101, 6)
    assert all("final" not in h.osqp_status for h in r.history)
