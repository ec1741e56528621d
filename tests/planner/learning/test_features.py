"""The paper's input layout, the seed-hash split, the baselines and the dynamics layer's linear maps."""

import numpy as np
import pytest

from planner.dynamics import discrete
from planner.families import sample
from planner.guesses import interpolation, min_energy
from planner.learning.features import (
    baseline_maps,
    baseline_states,
    boundary_from_features,
    control_maps,
    feature_layout,
    features,
    signature,
    signature_matches,
)
from planner.learning.splits import split_of
from planner.metrics import evaluate


def test_features_follow_the_paper_layout():
    for family, per_agent, per_obstacle in (("di2d-1", 12, 3), ("pro-1", 18, 0), ("di2d-10", 12, 0)):
        sc = sample(family, 5)
        f = features(sc)
        assert f.shape == (sc.n_agents * per_agent + sc.n_obstacles * per_obstacle,)
        assert len(feature_layout(sc.n_agents, sc.dim, sc.n_obstacles)) == f.size
        starts, goals = boundary_from_features(f, sc.n_agents, sc.dim)
        np.testing.assert_array_equal(starts, sc.starts)
        np.testing.assert_array_equal(goals, sc.goals)
        acc = f[: sc.n_agents * per_agent].reshape(sc.n_agents, 6, sc.dim)[:, [2, 5]]
        assert not acc.any(), "accelerations are zeros"
    sc = sample("di2d-1", 3)
    np.testing.assert_array_equal(features(sc)[-3:], [*sc.obstacle_centers[0], sc.obstacle_radii[0]])


def test_feature_names_follow_the_values():
    sc = sample("di2d-1", 3)
    names = feature_layout(sc.n_agents, sc.dim, sc.n_obstacles)
    f = dict(zip(names, features(sc), strict=True))
    assert f["agent0.goal.pos.y"] == sc.goals[0, 1]
    assert f["agent0.start.vel.x"] == sc.starts[0, 2]
    assert f["obstacle0.radius"] == sc.obstacle_radii[0]


def test_split_is_a_fixed_function_of_the_seed():
    seeds = np.arange(20000)
    s = split_of(seeds)
    np.testing.assert_array_equal(s, split_of(seeds))
    frac = np.bincount(s, minlength=3) / len(s)
    np.testing.assert_allclose(frac, [0.70, 0.15, 0.15], atol=0.01)


def test_split_of_a_seed_does_not_depend_on_the_dataset_it_is_in():
    seeds = np.arange(5000)
    np.testing.assert_array_equal(split_of(seeds[1000:]), split_of(seeds)[1000:])


def test_signature_matches_within_tolerance_and_not_across_dynamics():
    di = signature(sample("di2d-1", 0))
    assert signature_matches(di, dict(di))
    assert signature_matches(di, {**di, "dt": di["dt"] * (1 + 1e-12)})
    assert not signature_matches(di, {**di, "dt": di["dt"] * 1.01})
    assert not signature_matches(di, {**di, "horizon": di["horizon"] + 1})
    pro = signature(sample("pro-1", 0))
    assert not signature_matches(di, pro)
    assert not signature_matches(pro, {**pro, "mean_motion": None})


@pytest.mark.parametrize("family", ["di2d-1", "pro-1", "di2d-10"])
def test_baselines_are_the_guess_modules_cold_starts(family):
    sc = sample(family, 2)
    sig = signature(sc)
    for kind, start in (("interpolation", interpolation), ("min_energy", min_energy)):
        phi0, phit = baseline_maps(sig, kind)
        want, _ = start(sc)
        got = baseline_states(sc.starts, sc.goals, phi0, phit)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_unknown_baseline_is_refused():
    with pytest.raises(ValueError, match="baseline"):
        baseline_maps({**signature(sample("di2d-1", 0)), "horizon": 7}, "spline")


@pytest.mark.parametrize("family", ["di2d-10", "pro-1"])
def test_dynamics_layer_meets_the_boundary_for_any_delta(family):
    sc = sample(family, 1)
    sig = signature(sc)
    k_me, proj, phi0, psi = control_maps(sig)
    rng = np.random.default_rng(0)
    u = np.concatenate([sc.starts, sc.goals], axis=1) @ k_me.T + rng.normal(size=(sc.n_agents, k_me.shape[0])) @ proj.T
    states = np.einsum("tij,nj->nti", phi0, sc.starts) + np.einsum("tik,nk->nti", psi, u)
    controls = u.reshape(sc.n_agents, sc.horizon, sc.nu)
    m = evaluate(sc, states, controls)
    assert m.relative_violations.dynamics < 1e-9
    assert m.relative_violations.boundary < 1e-8


@pytest.mark.parametrize("family", ["di2d-1", "pro-1"])
def test_dynamics_layer_is_the_step_by_step_rollout_and_ends_at_the_goal(family):
    """Independent truth: x(t+1) = A x(t) + B u(t) with the exact ZOH (A, B), stepped by hand."""
    sc = sample(family, 4)
    k_me, proj, phi0, psi = control_maps(signature(sc))
    a, b = discrete(sc)
    rng = np.random.default_rng(1)
    delta = rng.normal(size=k_me.shape[0]) * sc.u_max
    x0, xt = sc.starts[0], sc.goals[0]
    u = k_me @ np.concatenate([x0, xt]) + proj @ delta
    x = x0.copy()
    for t, ut in enumerate(u.reshape(sc.horizon, sc.nu)):
        np.testing.assert_allclose(phi0[t] @ x0 + psi[t] @ u, x, rtol=1e-9, atol=1e-9 * np.abs(xt).max())
        x = a @ x + b @ ut
    np.testing.assert_allclose(x, xt, rtol=1e-8, atol=1e-8 * np.abs(xt).max())


def test_projection_keeps_the_final_state_and_is_idempotent():
    sc = sample("di2d-10", 0)
    k_me, proj, phi0, psi = control_maps(signature(sc))
    np.testing.assert_allclose(proj @ proj, proj, atol=1e-10)
    np.testing.assert_allclose(psi[-1] @ proj, 0.0, atol=1e-9)
    # the minimum-energy controls are orthogonal to every change that keeps x(T): least norm
    u_me = k_me @ np.concatenate([sc.starts[0], sc.goals[0]])
    np.testing.assert_allclose(proj @ u_me, 0.0, atol=1e-9 * np.abs(u_me).max())
