"""Independent groups: agents whose reachable tubes never meet are refined apart, each group as if it were alone,
and the plans merged; a swarm that is one group takes the whole-swarm path unchanged."""

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from planner import RefinerSettings, Scenario, SolverStatus, evaluate, refine, sample, sample_swarm
from planner.dynamics import discrete, rollout
from planner.refiner import StartSettings
from planner.refiner.groups import groups, reach_tubes, refine_groups, unsplit
from planner.refiner.problem import Problem
from planner.refiner.run import _run
from planner.refiner.state import GRACE_MIN_S, GRACE_SHARE

WHOLE = RefinerSettings(start=StartSettings(split_groups=False))
FAR = 1000  # separation lengths between copies of a swarm: far beyond its tubes (a few units wide)
LIMIT_S = 60.0  # a time limit far above what a copy of di2d-10 takes: never an expected duration


def moved(scenario: Scenario, dx: float) -> list[dict]:
    """The scenario's agents (JSON data) moved by dx along x."""
    return [{"start": [a.start[0] + dx, *a.start[1:]], "goal": [a.goal[0] + dx, *a.goal[1:]]} for a in scenario.agents]


def with_agents(scenario: Scenario, agents: list[dict], **changes) -> Scenario:
    """The scenario with these agents (and other fields changed)."""
    return Scenario.model_validate({**scenario.model_dump(), "agents": agents, **changes})


def same_run(a, b) -> bool:
    """Whether two results are the same run: status, message, counts, history and bit-identical plans."""
    return (
        a.status == b.status
        and a.message == b.message
        and a.iterations == b.iterations
        and a.osqp_iterations == b.osqp_iterations
        and a.setups == b.setups
        and [(h.fuel, h.osqp_iterations, h.osqp_status) for h in a.history]
        == [(h.fuel, h.osqp_iterations, h.osqp_status) for h in b.history]
        and np.array_equal(a.states, b.states)
        and np.array_equal(a.controls, b.controls)
    )


@pytest.fixture(scope="module")
def paper():
    """di2d-10 and pro-10 seed 0 and their refined plans (default settings), refined once for the module."""
    return {family: (s, refine(s)) for family in ("di2d-10", "pro-10") for s in [sample(family, 0)]}


@pytest.fixture(scope="module")
def two_copies():
    """Two copies of di2d-10 seed 0, FAR separation lengths apart along x: (the swarm, each copy alone)."""
    base = sample("di2d-10", 0)
    dx = FAR * base.agent_separation
    copies = [with_agents(base, moved(base, 0.0)), with_agents(base, moved(base, dx))]
    return with_agents(base, moved(base, 0.0) + moved(base, dx)), copies


def test_two_far_apart_copies_of_a_swarm_are_two_groups_each_refined_as_if_alone(two_copies):
    swarm, copies = two_copies
    assert [g.tolist() for g in groups(swarm)] == [list(range(10)), list(range(10, 20))]
    r = refine(swarm)
    alone = [refine(c) for c in copies]
    assert r.status == SolverStatus.CONVERGED and r.message.startswith("2 independent groups")
    assert r.metrics.fuel == pytest.approx(sum(a.metrics.fuel for a in alone), abs=1e-9)
    assert np.array_equal(r.states[:10], alone[0].states) and np.array_equal(r.states[10:], alone[1].states)
    assert evaluate(swarm, r.states, r.controls).feasible
    assert r.iterations == sum(a.iterations for a in alone) and r.setups == sum(a.setups for a in alone)
    assert len(r.history) == sum(len(a.history) for a in alone)
    assert r.timings["total_s"] >= r.timings["setup_s"] + r.timings["solve_s"]


def test_a_warm_start_is_split_by_group(two_copies):
    swarm, copies = two_copies
    cold = refine(swarm)
    r = refine(swarm, cold.states, cold.controls)
    alone = [refine(c, cold.states[k * 10 : (k + 1) * 10], cold.controls[k * 10 : (k + 1) * 10]) for k, c in enumerate(copies)]
    assert r.warm_started and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(sum(a.metrics.fuel for a in alone), abs=1e-9)
    assert r.osqp_iterations == sum(a.osqp_iterations for a in alone)


def test_obstacles_do_not_couple_agents(two_copies):
    swarm, _ = two_copies
    dx = FAR * swarm.agent_separation
    walled = with_agents(swarm, [a.model_dump() for a in swarm.agents], obstacles=[{"center": [dx / 2, 0.5], "radius": dx / 4}])
    assert len(groups(walled)) == 2


def test_an_agent_far_from_the_others_is_its_own_group():
    base = sample("di2d-10", 0)
    dx = FAR * base.agent_separation
    lone = {"start": [dx, 0.0, 0.0, 0.0], "goal": [dx + 0.5, 0.5, 0.0, 0.0]}
    swarm = with_agents(base, moved(base, 0.0) + [lone])
    assert [g.tolist() for g in groups(swarm)] == [list(range(10)), [10]]
    r, alone = refine(swarm), refine(with_agents(base, [lone]))
    assert np.array_equal(r.controls[10:], alone.controls) and r.metrics.feasible


def test_the_swarms_status_is_its_worst_groups():
    # A lone agent 10 away in ten steps at u_max 0.1 (reach 2.5 from rest to rest) cannot arrive: infeasible,
    # while the swarm beside it converges.
    base = sample("di2d-10", 0)
    dx = FAR * base.agent_separation
    swarm = with_agents(base, moved(base, 0.0) + [{"start": [dx, 0.0, 0.0, 0.0], "goal": [dx + 10, 0.0, 0.0, 0.0]}])
    r = refine(swarm)
    assert r.status == SolverStatus.INFEASIBLE and "group 1: no feasible plan found" in r.message
    assert np.array_equal(r.controls[:10], refine(base).controls)


def test_tube_radii_of_the_double_integrator_are_its_box_reach():
    # From rest, |p_r(t) - p_r(0)| <= u_max t^2 / 2 per axis (dt = 1), so the ball about the box has radius
    # sqrt(2) u_max t^2 / 2 up to halfway, and likewise back from the goal after it.
    s = sample("di2d-10", 0)
    centres, radii = reach_tubes(s)
    t = np.arange(s.horizon + 1)
    assert np.allclose(radii, math.sqrt(2) * s.u_max * np.minimum(t, s.horizon - t) ** 2 / 2, rtol=1e-12, atol=1e-15)
    assert np.allclose(centres[:, 0], s.starts[:, :2]) and np.allclose(centres[:, -1], s.goals[:, :2])


@pytest.mark.parametrize("family", ["di2d-10", "pro-10"])
def test_tubes_hold_every_bang_bang_plan_that_reaches_its_goal(family):
    # Controls at the box's vertices (where the reach is widest), the goal where they end: admissible plans.
    s = sample(family, 0)
    rng = np.random.default_rng(0)
    u = s.u_max * rng.choice([-1.0, 1.0], (s.n_agents, s.horizon, s.nu))
    states = rollout(*discrete(s), s.starts, u)
    s = with_agents(s, [{"start": a.start, "goal": x.tolist()} for a, x in zip(s.agents, states[:, -1], strict=True)])
    centres, radii = reach_tubes(s)
    dist = np.linalg.norm(states[:, :, : s.dim] - centres, axis=-1)
    assert np.all(dist <= radii * (1 + 1e-9) + 1e-9 * np.abs(centres).max())


@pytest.mark.parametrize("family", ["di2d-10", "pro-10"])
def test_tubes_hold_the_refined_positions(paper, family):
    s, r = paper[family]
    centres, radii = reach_tubes(s)
    dist = np.linalg.norm(r.states[:, :, : s.dim] - centres, axis=-1)
    assert r.metrics.feasible and np.all(dist <= radii + 1e-9 * np.abs(centres).max())


@pytest.mark.parametrize("family", ["di2d-10", "pro-10"])
def test_a_swarm_of_one_group_takes_the_whole_swarm_path_unchanged(paper, family):
    s, r = paper[family]
    assert len(groups(s)) == 1
    assert same_run(r, refine(s, settings=WHOLE))
    assert same_run(r, _run(Problem.of(s, WHOLE), None, None, None))


def test_the_first_feasible_plan_of_a_grouped_swarm_is_the_merged_one_reported_once(two_copies):
    swarm, _ = two_copies
    seen = []
    r = refine(swarm, on_feasible=lambda x, u, m: seen.append((x.copy(), u.copy(), m)))
    assert len(seen) == 1
    states, controls, metrics = seen[0]
    assert states.shape == (20, 11, 4) and metrics.feasible and evaluate(swarm, states, controls).feasible
    assert metrics.fuel >= r.metrics.fuel * (1 - 1e-9)
    assert 0.0 < r.timings["first_feasible_s"] <= r.timings["total_s"]


def test_a_stop_request_reaches_every_group(two_copies):
    swarm, _ = two_copies
    r = refine(swarm, should_stop=lambda: True)
    assert r.status == SolverStatus.TIME_LIMIT and r.osqp_iterations == 0 and "stopped on request" in r.message
    assert r.states.shape == (20, 11, 4)


def test_a_time_limit_on_a_grouped_swarm_is_shared_and_keeps_its_promise():
    # Three far-apart swarms of 50 (refined in a few seconds) under one limit of 1 s: the groups share it.
    swarms = [sample_swarm("swarm-2d", 50, seed) for seed in range(3)]
    dx = FAR * swarms[0].agent_separation
    swarm = with_agents(swarms[0], [a for k, s in enumerate(swarms) for a in moved(s, k * dx)])
    assert len(groups(swarm)) == 3
    limit = 1.0
    t0 = time.perf_counter()
    r = refine(swarm, settings=RefinerSettings(time_limit_s=limit))
    wall = time.perf_counter() - t0
    assert wall <= max((1 + GRACE_SHARE) * limit, limit + GRACE_MIN_S)
    assert r.status in (SolverStatus.TIME_LIMIT, SolverStatus.CONVERGED) and r.states.shape == (150, 11, 4)
    assert r.timings["total_s"] <= wall


def test_a_group_stopped_at_its_share_of_the_limit_continues_with_the_time_the_others_left(two_copies):
    # The first copy's run stops at once, as on a loaded machine whose share of the limit passed in a pause;
    # the second copy converges well within the limit, so the first continues from its plan and converges.
    swarm, copies = two_copies
    calls = []

    def first_run_cut_short(scenario, states, controls, settings, *, should_stop, on_feasible):
        calls.append(settings.time_limit_s)
        if len(calls) == 1:
            settings = replace(settings, time_limit_s=0.0)
        return refine(scenario, states, controls, settings, should_stop=should_stop, on_feasible=on_feasible)

    seen = []
    r = refine_groups(swarm, None, None, unsplit(RefinerSettings(time_limit_s=LIMIT_S)), first_run_cut_short,
                      on_feasible=lambda x, u, m: seen.append(m))
    assert len(calls) == 3 and calls[2] > calls[0]  # group 0, group 1, then group 0 again with more time
    assert r.status == SolverStatus.CONVERGED and "1 stopped at their share of the time limit continued" in r.message
    cut = refine(copies[0], settings=RefinerSettings(time_limit_s=0.0))  # what the first run returned
    continued = evaluate(copies[0], r.states[:10], r.controls[:10])
    assert not cut.metrics.feasible and continued.feasible and r.metrics.feasible
    # Another local optimum than the cold run's may be reached from the cut plan: within 1 % of its fuel.
    assert continued.fuel <= 1.01 * refine(copies[0]).metrics.fuel
    assert len(seen) == 1 and seen[0].feasible


def test_a_swarm_of_many_groups_names_a_few_sizes_and_counts_the_rest():
    base = sample("di2d-10", 0)
    lone = [{"start": [k * FAR, 0.0, 0.0, 0.0], "goal": [k * FAR + 0.5, 0.0, 0.0, 0.0]} for k in range(12)]
    r = refine(with_agents(base, lone))
    assert r.message.startswith("12 independent groups of agents (1, 1, 1, 1, 1, 1, 1, 1, 1, 1 and 2 more)")
