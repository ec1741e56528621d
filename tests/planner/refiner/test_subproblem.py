"""The OSQP subproblem against an independent cvxpy/Clarabel formulation of the same convex problem."""

import numpy as np
import pytest

from planner import refine, sample
from planner.guesses import interpolation
from planner.reference import cvxpy_subproblem, lp_optimum
from planner.refiner import FinalSettings, RefinerSettings, solve_subproblem

NO_PROX = RefinerSettings(final=FinalSettings(prox=0.0, prox_control=0.0))  # the fuel LP itself


@pytest.mark.parametrize("family,seed", [("di2d-10", 2), ("di2d-1", 3)])
def test_osqp_subproblem_at_a_refined_plan_matches_cvxpy_clarabel(family, seed):
    s = sample(family, seed)
    cold = refine(s)
    sub = solve_subproblem(s, cold.states, cold.controls, NO_PROX)
    assert len(sub.pairs) + len(sub.obstacle_pairs) > 0  # the linearization has collision rows
    ref_fuel, ref_states, _, status = cvxpy_subproblem(
        s, cold.states, sub.pairs, sub.obstacle_pairs, prox=0.0, margin=NO_PROX.pattern.collision_margin
    )
    assert status == "optimal"
    assert sub.fuel == pytest.approx(ref_fuel, rel=1e-4)
    assert sub.states.shape == ref_states.shape and sub.controls.shape == (s.n_agents, s.horizon, s.nu)


def test_subproblem_solution_obeys_its_own_half_spaces():
    s = sample("di2d-10", 2)
    # A plan of the ADMM final phase, which keeps the collision margin the subproblem's rows ask for.
    cold = refine(s, settings=RefinerSettings(final=FinalSettings(lp_above=s.n_agents)))
    sub = solve_subproblem(s, cold.states, cold.controls, NO_PROX)
    pos, ref = sub.states[:, :, : s.dim], cold.states[:, :, : s.dim]
    i, j, t = sub.pairs.T
    normal = ref[i, t] - ref[j, t]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    need = s.agent_separation * (1 + NO_PROX.pattern.collision_margin)
    # Hard rows, up to OSQP's (polished) accuracy: an inner approximation of every keep-out ball.
    assert np.einsum("kd,kd->k", normal, pos[i, t] - pos[j, t]).min() >= need * (1 - 1e-5)
    np.testing.assert_allclose(sub.states[:, 0], s.starts, atol=1e-6)
    np.testing.assert_allclose(sub.states[:, -1], s.goals, atol=1e-5 * np.abs(s.goals).max())


def test_subproblem_fuel_is_bounded_below_by_the_collision_free_optimum():
    # At the straight line through the obstacle, the half-spaces only add constraints to the fuel LP, whose
    # optimum HiGHS gives: the subproblem can cost more, never less.
    s = sample("di2d-1", 0)
    states, controls = interpolation(s)
    sub = solve_subproblem(s, states, controls, NO_PROX)
    assert len(sub.obstacle_pairs) > 0
    assert sub.fuel >= lp_optimum(s)[0] * (1 - 1e-6)
