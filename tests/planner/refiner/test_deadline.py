"""A caller can stop a refinement cooperatively (`should_stop`), and a run stopped early says so.

No test here depends on machine speed: stops are requested by counting the refiner's checks, never by a clock.
"""

from planner import RefinerSettings, SolverStatus, load_scenario, refine, sample
from tests.cases import at_rest, scenario_dict


def swap() -> object:
    """Two agents trading places along one line: the straight-line start collides halfway."""
    return load_scenario(scenario_dict(agents=at_rest(((0.0, 0.0), (1.0, 0.0)), ((1.0, 0.0), (0.0, 0.0)))))


class StopAfter:
    """A `should_stop` that answers False `n` times, then True; counts how often it was asked."""

    def __init__(self, n: int):
        self.n, self.asked = n, 0

    def __call__(self) -> bool:
        self.asked += 1
        return self.asked > self.n


def test_a_stop_requested_before_the_first_solve_returns_the_start_with_status_time_limit_and_no_qp():
    s = swap()
    r = refine(s, should_stop=lambda: True)
    assert r.status == SolverStatus.TIME_LIMIT and r.osqp_iterations == 0 and r.history == []
    assert r.states.shape == (2, 11, 4) and r.controls.shape == (2, 10, 2)
    assert not r.metrics.feasible  # the straight line collides: the plan carries its violation ...
    assert "stopped on request" in r.message and "largest relative violation" in r.message  # ... and says so


def test_a_stop_request_ends_the_run_at_the_next_check_with_the_best_plan_so_far():
    s = sample("di2d-10", 3)
    free = refine(s)
    stop = StopAfter(2)
    r = refine(s, settings=RefinerSettings(), should_stop=stop)
    assert r.status == SolverStatus.TIME_LIMIT and "stopped on request" in r.message
    assert r.iterations < free.iterations and r.osqp_iterations < free.osqp_iterations
    assert not any("final" in h.osqp_status for h in r.history)  # no final solve after the request
    assert r.states.shape == free.states.shape


def test_a_run_stopped_early_with_no_feasible_plan_keeps_status_time_limit_not_infeasible():
    # A time limit of 0 stops the loop before its first solve; whatever the plan, the status says why it ended.
    r = refine(swap(), settings=RefinerSettings(time_limit_s=0.0))
    assert r.status == SolverStatus.TIME_LIMIT
    assert r.metrics.feasible or "largest relative violation" in r.message


def test_after_a_stop_request_the_wider_margin_repair_does_not_run():
    # Even where no candidate is feasible, a run asked to stop starts no repair solve.
    r = refine(swap(), settings=RefinerSettings(time_limit_s=60.0), should_stop=lambda: True)
    assert not any("wider margin" in h.osqp_status for h in r.history) and r.osqp_iterations == 0


def test_a_stop_check_that_never_fires_changes_nothing():
    s = sample("di2d-10", 2)
    free, checked = refine(s), refine(s, should_stop=lambda: False)
    assert checked.status == free.status and checked.osqp_iterations == free.osqp_iterations
    assert checked.metrics.fuel == free.metrics.fuel and (checked.controls == free.controls).all()
