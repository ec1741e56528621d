"""The QP over OSQP's lifecycle: the cached core rows encode the dynamics, setups and solves are counted, the
final bounds pin the slacks, and duals carried to a new setup save ADMM iterations."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from planner import sample
from planner.guesses import interpolation, min_energy
from planner.refiner.layout import core_csc, core_pattern
from planner.refiner.pattern import initial_pattern
from planner.refiner.problem import Problem
from planner.refiner.qp import QP, OneFactorOSQP


@pytest.mark.parametrize("family", ["di2d-10", "pro-1"])
def test_core_rows_hold_exactly_for_a_plan_that_obeys_the_dynamics(family):
    s = sample(family, 0)
    p = Problem.of(s)
    z = p.to_z(*min_energy(s))  # exact dynamics, both boundary states
    core = p.core
    a = sp.csr_matrix((core.vals, (core.rows, core.cols)), shape=(core.n_rows, p.lay.n_core))
    r = a @ z
    assert np.all(r >= core.lo - 1e-9) and np.all(r <= core.hi + 1e-9)
    n_dyn = s.n_agents * s.horizon * s.nx
    np.testing.assert_allclose(r[:n_dyn], 0.0, atol=1e-12)  # x(t+1) - A x(t) - B w = 0, in scaled units
    # Fuel: the linear cost on w+- is the fuel in units of u_ref * dt.
    assert core.q @ z * p.scaling.u_ref * s.dt == pytest.approx(p.fuel(z), rel=1e-12)


def test_the_core_pattern_and_its_layout_are_shared_by_scenarios_of_one_shape():
    a, b = Problem.of(sample("di2d-10", 0)), Problem.of(sample("di2d-10", 5))
    assert a.core.shape == b.core.shape
    assert core_pattern(*a.core.shape) is core_pattern(*b.core.shape)
    assert core_csc(*a.core.shape) is core_csc(*b.core.shape)
    assert not core_csc(*a.core.shape)[0].flags.writeable  # shared, so read-only
    assert not np.array_equal(a.core.lo, b.core.lo)  # each scenario's own boundary values


def started(family="di2d-10", seed=0):
    s = sample(family, seed)
    p = Problem.of(s)
    qp = QP(p)
    z = p.to_z(*interpolation(s))
    z = qp.start(z, initial_pattern(p, z), p.settings.pattern.collision_margin)
    return p, qp, z


def test_setups_and_admm_iterations_are_counted():
    p, qp, z = started()
    assert qp.setups == 1 and qp.iterations == 0 and qp.y is None
    res = qp.solve()
    assert qp.iterations == res.info.iter > 0 and qp.y is not None
    qp.repattern(res.x, qp.pattern, p.settings.pattern.collision_margin)
    assert qp.setups == 2 and qp.y is None  # a new setup has no solution yet


def test_final_bounds_pin_every_slack_to_zero():
    p, qp, z = started()
    margin = p.settings.pattern.collision_margin
    qp.update_settings(eps_abs=1e-6, eps_rel=1e-6)
    qp.relinearize(z, margin, final=True, rho=qp.final_rho())
    res = qp.solve()
    assert res.info.status == "solved"
    assert p.max_slack(res.x) <= 1e-5
    assert qp.k_rows > 0 and len(res.x) == p.lay.n_core + qp.k_rows


def test_duals_carried_to_a_new_setup_save_admm_iterations():
    p, qp, z = started()
    margin = p.settings.pattern.collision_margin
    res = qp.solve()
    x = res.x.copy()
    qp.repattern(x, qp.pattern, margin)  # the same rows again: every dual carries over
    carried = qp.solve().info.iter
    fresh = QP(p)
    fresh.setup(x, qp.pattern, margin)  # primal warm start only
    cold = fresh.solve().info.iter
    assert carried < cold


def test_a_setup_given_rho_solves_as_osqps_own_with_that_rho():
    # A small box-constrained QP: min 1/2 |x|^2 + q.x over -1 <= x_i + x_(i+1) <= 1 and -2 <= x_i <= 2.
    n = 6
    p_mat = sp.eye(n, format="csc")
    a_mat = sp.vstack([sp.eye(n - 1, n) + sp.eye(n - 1, n, k=1), sp.eye(n)], format="csc")
    q = np.linspace(-3.0, 3.0, n)
    lo, hi = np.r_[-np.ones(n - 1), -2 * np.ones(n)], np.r_[np.ones(n - 1), 2 * np.ones(n)]
    runs = []
    for cls in (osqp.OSQP, OneFactorOSQP):
        solver = cls(algebra="builtin")
        solver.setup(p_mat, q, a_mat, lo, hi, verbose=False, rho=0.37, eps_abs=1e-9, eps_rel=1e-9)
        assert solver.settings.rho == pytest.approx(0.37)
        runs.append(solver.solve(raise_error=True))
    assert runs[0].info.iter == runs[1].info.iter
    np.testing.assert_array_equal(runs[0].x, runs[1].x)
