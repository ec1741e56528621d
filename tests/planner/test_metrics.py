"""Metrics on plans with known answers: hand-computed fuel, overlaps of known depth, brute-force distances."""

import itertools

import numpy as np
import pytest

from planner import Metrics, evaluate, load_scenario
from planner.metrics import FEASIBILITY_TOL, obstacle_distances, pair_distances, state_scale
from tests.cases import at_rest, exact_rollout

SCEN = load_scenario(
    {
        "dt": 1.0,
        "horizon": 2,
        "u_max": 1.0,
        "agent_radius": 0.1,
        "clearance": 0.0,
        "agents": [{"start": [0, 0, 0, 0], "goal": [1, 0, 0, 0]}],
    }
)


def bang_bang():
    controls = np.array([[[1.0, 0.0], [-1.0, 0.0]]])  # accelerate, then brake: 0.5 + 0.5 m
    return exact_rollout(SCEN, controls), controls


def test_bang_bang_plan_is_feasible_with_known_fuel():
    states, controls = bang_bang()
    m = evaluate(SCEN, states, controls)
    assert isinstance(m, Metrics)
    assert m.feasible
    assert m.fuel == pytest.approx(2.0) and m.fuel_per_agent == [pytest.approx(2.0)]
    assert m.violations.max() < 1e-12
    assert m.min_agent_distance is None and m.min_obstacle_distance is None  # one agent, no obstacles


def test_each_violation_is_measured():
    states, controls = bang_bang()
    controls2 = controls * 1.5
    m = evaluate(SCEN, states, controls2)
    assert m.violations.control == pytest.approx(0.5)
    assert m.violations.dynamics == pytest.approx(0.5)  # velocity residual of the first step
    states2 = states.copy()
    states2[0, -1, 0] += 0.25
    m = evaluate(SCEN, states2, controls)
    assert m.violations.boundary == pytest.approx(0.25) and not m.feasible


def test_fuel_is_the_l1_norm_of_thrust_times_dt(di3d):
    rng = np.random.default_rng(5)
    controls = rng.uniform(-di3d.u_max, di3d.u_max, (di3d.n_agents, di3d.horizon, di3d.nu))
    m = evaluate(di3d, exact_rollout(di3d, controls), controls)
    per_agent = [sum(abs(c) for step in controls[i] for c in step) * di3d.dt for i in range(di3d.n_agents)]
    assert m.fuel_per_agent == pytest.approx(per_agent, rel=1e-12)
    assert m.fuel == pytest.approx(sum(per_agent), rel=1e-12)


def test_fuel_of_hand_written_burns(single_di):
    controls = np.zeros((1, single_di.horizon, 2))
    controls[0, 0] = [0.1, -0.05]  # |0.1| + |-0.05|
    controls[0, 9] = [-0.1, 0.2]  # |-0.1| + |0.2|
    assert evaluate(single_di, exact_rollout(single_di, controls), controls).fuel == pytest.approx(0.45 * single_di.dt)


def test_collision_shortfall_between_agents():
    scen = load_scenario(
        {
            "horizon": 2,
            "agent_radius": 0.1,
            "clearance": 0.1,
            "agents": [{"start": [0, 0, 0, 0], "goal": [0, 0, 0, 0]}, {"start": [1, 0, 0, 0], "goal": [1, 0, 0, 0]}],
        }
    )
    states = np.zeros((2, 3, 4))
    states[1, :, 0] = [1.0, 0.25, 1.0]
    m = evaluate(scen, states, np.zeros((2, 2, 2)))
    assert m.violations.collision == pytest.approx(0.3 - 0.25)
    assert m.relative_violations.collision == pytest.approx((0.3 - 0.25) / 0.3)
    assert m.min_agent_distance == pytest.approx(0.25)
    assert not m.feasible


@pytest.mark.parametrize("delta", [0.01, 0.04])
def test_an_overlap_of_known_depth_is_reported_relative_to_the_required_distance(head_on_swap, delta):
    need = head_on_swap.agent_separation
    states = np.zeros((2, head_on_swap.horizon + 1, 4))
    states[0, :, 0] = 0.0
    states[1, :, 0] = 1.0
    states[1, 5, :2] = [need - delta, 0.0]  # agent 1 dips to within need - delta of agent 0 at t = 5
    m = evaluate(head_on_swap, states, np.zeros((2, head_on_swap.horizon, 2)))
    assert m.violations.collision == pytest.approx(delta, rel=1e-9)
    assert m.relative_violations.collision == pytest.approx(delta / need, rel=1e-9)
    assert m.min_agent_distance == pytest.approx(need - delta, rel=1e-12)


def test_obstacle_shortfall_is_reported_raw_and_relative(di3d):
    need = di3d.obstacle_separation[0]
    assert need == pytest.approx(0.05 + 0.1 + 0.05)
    states = np.zeros((2, di3d.horizon + 1, 6))
    states[0, :, :3] = [0.0, 0.0, 0.0]
    states[1, :, :3] = [1.0, 0.0, 0.0]
    states[0, 4, :3] = di3d.obstacle_centers[0] + [0.0, 0.0, need - 0.03]  # 0.03 inside the required distance
    m = evaluate(di3d, states, np.zeros((2, di3d.horizon, 3)))
    assert m.violations.obstacle == pytest.approx(0.03, rel=1e-9)
    assert m.relative_violations.obstacle == pytest.approx(0.03 / need, rel=1e-9)
    assert m.min_obstacle_distance == pytest.approx(need - 0.03, rel=1e-12)


def test_control_excess_is_measured_above_u_max_only(single_di):
    controls = np.zeros((1, single_di.horizon, 2))
    controls[0, 3] = [-1.5 * single_di.u_max, 0.9 * single_di.u_max]
    m = evaluate(single_di, exact_rollout(single_di, controls), controls)
    assert m.violations.control == pytest.approx(0.5 * single_di.u_max)
    assert m.relative_violations.control == pytest.approx(0.5)
    assert m.violations.dynamics < 1e-15


def test_a_perturbed_state_shows_as_a_dynamics_residual_relative_to_the_position_scale():
    scen = load_scenario({"horizon": 4, "u_max": 1.0, "agents": at_rest(((0, 0), (2, 0)))})
    assert state_scale(scen)[0] == pytest.approx(2.0)  # the travel, the largest length in the scenario
    controls = np.zeros((1, 4, 2))
    controls[0, 0, 0], controls[0, -1, 0] = 2 / 3, -2 / 3  # bang-coast-bang: 2 / (T - 1) per unit length
    states = exact_rollout(scen, controls)
    np.testing.assert_allclose(states[0, -1], scen.goals[0], atol=1e-12)
    assert evaluate(scen, states, controls).feasible
    states[0, 2, 1] += 1e-3  # a position off the trajectory at an interior step
    m = evaluate(scen, states, controls)
    assert m.violations.dynamics == pytest.approx(1e-3, rel=1e-9)
    assert m.relative_violations.dynamics == pytest.approx(1e-3 / 2.0, rel=1e-9)
    assert m.violations.boundary < 1e-15 and not m.feasible


@pytest.mark.parametrize("excess,feasible", [(0.5 * FEASIBILITY_TOL, True), (2 * FEASIBILITY_TOL, False)])
def test_feasible_means_every_relative_violation_within_the_tolerance(excess, feasible):
    # the bang-bang plan reaches its goal exactly; only u_max moves, so the control excess alone decides
    scen = SCEN.model_copy(update={"u_max": 1.0 / (1 + excess)})
    states, controls = bang_bang()
    m = evaluate(scen, states, controls)
    assert m.relative_violations.control == pytest.approx(excess, rel=1e-6)
    assert max(m.relative_violations.dynamics, m.relative_violations.boundary) < 1e-15
    assert m.feasible is feasible
    assert evaluate(scen, states, controls, tol=10 * FEASIBILITY_TOL).feasible


def test_a_plan_with_a_missing_number_is_infeasible(single_di):
    controls = np.zeros((1, single_di.horizon, 2))
    states = exact_rollout(single_di, controls)
    states[0, 5, 0] = np.nan
    assert not evaluate(single_di, states, controls).feasible


def test_the_velocity_scale_is_the_mean_speed_of_the_longest_travel_or_the_largest_boundary_speed():
    rest = load_scenario({"dt": 2.0, "horizon": 5, "agents": at_rest(((0, 0), (3, 4)))})
    np.testing.assert_allclose(state_scale(rest), [5, 5, 0.5, 0.5])  # travel 5 in 10 s
    fast = load_scenario({"dt": 2.0, "horizon": 5, "agents": [{"start": [0, 0, 0, -2], "goal": [3, 4, 0, 0]}]})
    np.testing.assert_allclose(state_scale(fast), [5, 5, 2, 2])


def test_pair_distances_equal_a_brute_force_loop():
    pos = np.random.default_rng(2).normal(size=(5, 4, 3))
    dist = pair_distances(pos)
    for i, j, t in itertools.product(range(5), range(5), range(4)):
        want = np.inf if i == j else np.sqrt(((pos[i, t] - pos[j, t]) ** 2).sum())
        assert dist[i, j, t] == pytest.approx(want, rel=1e-14)


def test_obstacle_distances_equal_a_brute_force_loop(di3d):
    pos = np.random.default_rng(3).normal(size=(2, di3d.horizon + 1, 3))
    dist = obstacle_distances(di3d, pos)
    assert dist.shape == (2, 1, di3d.horizon + 1)
    for i, t in itertools.product(range(2), range(di3d.horizon + 1)):
        assert dist[i, 0, t] == pytest.approx(np.linalg.norm(pos[i, t] - di3d.obstacle_centers[0]), rel=1e-14)


def test_min_agent_distance_is_the_closest_approach_over_all_pairs_and_steps(sampled):
    states = np.random.default_rng(4).normal(size=(sampled.n_agents, sampled.horizon + 1, sampled.nx))
    m = evaluate(sampled, states, np.zeros((sampled.n_agents, sampled.horizon, sampled.nu)))
    d = sampled.dim
    if sampled.n_agents == 1:
        assert m.min_agent_distance is None and m.violations.collision == 0.0
    else:
        closest = min(np.linalg.norm(states[i, t, :d] - states[j, t, :d])
                      for i, j in itertools.combinations(range(sampled.n_agents), 2) for t in range(sampled.horizon + 1))
        assert m.min_agent_distance == pytest.approx(closest, rel=1e-12)
        assert m.violations.collision == pytest.approx(max(sampled.agent_separation - closest, 0.0), rel=1e-12)


def test_an_exact_rollout_of_bounded_controls_has_no_dynamics_or_control_violation(sampled):
    u = np.random.default_rng(6).uniform(-sampled.u_max, sampled.u_max, (sampled.n_agents, sampled.horizon, sampled.nu))
    m = evaluate(sampled, exact_rollout(sampled, u), u)
    assert m.relative_violations.dynamics < 1e-12 and m.violations.control == 0.0


def test_metrics_to_dict_carries_every_field():
    states, controls = bang_bang()
    d = evaluate(SCEN, states, controls).to_dict()
    assert set(d) == {"fuel", "fuel_per_agent", "violations", "relative_violations", "feasible",
                      "min_agent_distance", "min_obstacle_distance"}
    assert set(d["violations"]) == {"dynamics", "control", "boundary", "collision", "obstacle"}
    assert d["fuel"] == pytest.approx(2.0) and d["feasible"] is True
