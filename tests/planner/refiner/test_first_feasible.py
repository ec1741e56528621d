"""The refiner reports its first feasible plan as soon as it has one (`on_feasible`), and a run stopped after
that point returns a feasible plan: the best one it met, not its last iterate.

No test here depends on machine speed: stops are requested from the callback, never by a clock.
"""

import numpy as np

from planner import SolverStatus, evaluate, refine, sample


class FirstFeasible:
    """An `on_feasible` that records what it was given; `should_stop` answers True once it has been called."""

    def __init__(self):
        self.plans = []

    def __call__(self, states, controls, metrics):
        self.plans.append((states.copy(), controls.copy(), metrics))

    def should_stop(self) -> bool:
        return bool(self.plans)


def test_the_first_feasible_plan_is_reported_once_and_is_feasible_by_evaluate():
    s = sample("di2d-10", 4)
    seen = FirstFeasible()
    r = refine(s, on_feasible=seen)
    assert len(seen.plans) == 1
    states, controls, metrics = seen.plans[0]
    assert metrics.feasible and evaluate(s, states, controls).feasible
    assert metrics.fuel >= r.metrics.fuel * (1 - 1e-9)  # the final plan is at least as good
    assert 0.0 < r.timings["first_feasible_s"] <= r.timings["total_s"]


def test_watching_the_first_feasible_plan_does_not_change_the_result():
    s = sample("di2d-10", 5)
    plain, watched = refine(s), refine(s, on_feasible=lambda *_: None)
    assert watched.status == plain.status and watched.iterations == plain.iterations
    assert np.array_equal(watched.controls, plain.controls)


def test_a_run_stopped_right_after_its_first_feasible_plan_returns_a_feasible_plan():
    for seed in (1, 2, 3):
        s = sample("di2d-10", seed)
        seen = FirstFeasible()
        r = refine(s, on_feasible=seen, should_stop=seen.should_stop)
        assert seen.plans, "every di2d-10 run finds a feasible plan"
        if r.status == SolverStatus.TIME_LIMIT:
            assert r.metrics.feasible and evaluate(s, r.states, r.controls).feasible
            assert r.metrics.fuel <= seen.plans[0][2].fuel * (1 + 1e-12)


def test_a_certified_warm_start_reports_its_plan_as_the_first_feasible_one():
    s = sample("di2d-1", 0)
    cold = refine(s)
    seen = FirstFeasible()
    r = refine(s, cold.states, cold.controls, on_feasible=seen)  # the converged plan, certified at once
    assert r.osqp_iterations == 0 and len(seen.plans) == 1 and seen.plans[0][2].feasible
