"""Finished candidates and the choice among them: repair within its limit, feasible-least-fuel first."""

import numpy as np

from planner import evaluate
from planner.guesses import min_energy
from planner.reference import lp_optimum
from planner.refiner import Candidate, rollout
from planner.refiner.final import best_candidate
from planner.refiner.finish import finished_candidate
from tests.planner.refiner.scenarios import rest_to_rest


def grazer(overlap):
    """The minimum-energy transfer from (0, 0) to (1, 0) and an obstacle whose required distance 0.15 it misses
    by `overlap` (relative) at its middle step, (0.5, 0)."""
    need = 0.15
    s = rest_to_rest(((0, 0), (1, 0)), obstacles=[{"center": [0.5, need * (1 - overlap)], "radius": 0.05}])
    return s, *min_energy(s)


def test_a_small_overlap_is_repaired_into_a_feasible_candidate():
    s, states, controls = grazer(5e-3)
    assert evaluate(s, states, controls).relative_violations.obstacle > 1e-3
    c = finished_candidate(s, controls, repair_limit=1e-2)
    assert c.feasible
    assert c.metrics.min_obstacle_distance >= s.obstacle_separation[0]
    np.testing.assert_allclose(c.states[0, -1], s.goals[0], atol=1e-12)


def test_an_overlap_beyond_the_repair_limit_is_left_as_it_is():
    s, states, controls = grazer(5e-3)
    c = finished_candidate(s, controls, repair_limit=1e-3)
    assert not c.feasible
    np.testing.assert_allclose(c.controls, controls, atol=1e-12)  # finishing an exact plan changes nothing


def test_the_best_feasible_candidate_has_the_least_fuel():
    s = rest_to_rest(((0, 0), (1, 0)))
    _, u_opt = lp_optimum(s)
    optimum = Candidate.of(s, *rollout(s, np.asarray(u_opt, float)))
    transfer = Candidate.of(s, *min_energy(s))  # feasible too, and dearer
    assert optimum.feasible and transfer.feasible and optimum.metrics.fuel < transfer.metrics.fuel
    assert best_candidate([transfer, optimum]) is optimum


def test_a_feasible_candidate_beats_a_cheaper_infeasible_one_and_the_least_violation_wins_among_those():
    s, states, controls = grazer(5e-3)
    overlapping = Candidate.of(s, states, controls)
    repaired = finished_candidate(s, controls, repair_limit=1e-2)
    assert not overlapping.feasible and repaired.feasible
    assert overlapping.metrics.fuel < repaired.metrics.fuel
    assert best_candidate([overlapping, repaired]) is repaired
    deeper = Candidate.of(grazer(2e-2)[0], states, controls)
    assert deeper.metrics.relative_violations.max() > overlapping.metrics.relative_violations.max()
    assert best_candidate([deeper, overlapping]) is overlapping
