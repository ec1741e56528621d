"""Independent groups of agents: agents whose reachable tubes never come near each other cannot collide, whatever
either does, so the swarm's problem splits into one problem per connected component of the interaction graph.

An agent's tube at step t is a ball that holds every position it can be at there under |u_k| <= u_max per
component while leaving its start at t = 0 and still reaching its goal at t = T. Two balls are built per step,
each from exact linear algebra on the discrete dynamics (`planner.dynamics.discrete`, the double integrator and
CWH alike), and the smaller one is kept:

- forward: x(t) = phi_t x(0) + Gamma_t u, so the position is the free drift of the start (the position rows of
  phi_t x(0)) plus p = P Gamma_t u, P the position rows;
- backward: x(t) = A^-(T-t) x(T) - sum_{k=t}^{T-1} A^-(k+1-t) B u_k (A is a matrix exponential, so invertible),
  so the position is the goal's free drift run backwards plus the effect of the controls after t.

Why the ball holds the set (conservative): each component r of p is linear in u, so over the box its largest
magnitude is exactly u_max * sum_k |M_rk| (M the matrix from u to p, attained at u = u_max sign(M_r)); p lies in
the box of those half-widths h, and that box in the ball of radius ||h||_2 about the centre. This radius is at
most u_max * sum_k ||M[:, k]||_2, the bound of the triangle inequality, and smaller by a factor of up to sqrt(dim)
(exactly that for the double integrator, whose columns are axis-aligned). Every admissible plan lies in both
balls, so in the smaller one; the two radii do not depend on the agent, only on t, the dynamics and u_max.

Obstacles are static: they constrain agents one at a time and never couple two of them.

`refine_groups` refines the groups one after another, each as its own scenario, and merges their plans. They
are not spread over processes: a time limit is shared in order, the caller's callbacks (`should_stop`,
`on_feasible`) live in its process, and the service already keeps every core busy with whole plans.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from planner.dynamics import discrete
from planner.metrics import Metrics, evaluate, plan_rank, state_scale
from planner.refiner.result import RefineResult, SolverStatus
from planner.refiner.settings import RefinerSettings
from planner.refiner.state import FeasibleCallback, StopCheck
from planner.scenario import Limits, Scenario

# Tubes closer than the required distance plus this share of the scenario's length scale L are linked: a plan
# that `evaluate` accepts may miss its boundary states and exceed u_max by 1e-6 of their scales, which puts its
# positions outside the exact tubes by about that much (times the horizon's amplification); 100 times it keeps
# two such plans of different groups apart.
LINK_SLACK = 1e-4
# A group stopped at its share of a time limit continues with the time the others left only if its share of it is
# at least this: a continued run sets its problem up again, which costs milliseconds.
CONTINUE_MIN_S = 0.02
SIZES_SHOWN = 10  # the message lists this many group sizes, then a count


def _powers(a: np.ndarray, count: int) -> np.ndarray:
    """(count, nx, nx): a^0 .. a^(count-1)."""
    out = np.empty((count, *a.shape))
    out[0] = np.eye(a.shape[0])
    for s in range(1, count):
        out[s] = a @ out[s - 1]
    return out


def _drift(x: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """(N, S, dim): the maps (S, dim, nx) applied to the states x (N, nx)."""
    return (x @ maps.reshape(-1, maps.shape[2]).T).reshape(len(x), *maps.shape[:2])


def _radii(blocks: np.ndarray, u_max: float) -> np.ndarray:
    """Radii (S+1,) of the balls holding the sum of the first k terms M_s u_s (k = 0..S), |u_s| <= u_max per
    component, for maps M_s (S, dim, nu): u_max * ||h_k||_2, h_k the rows' L1 norms summed over those terms
    (the box of each component's exact range)."""
    reach = np.cumsum(np.abs(blocks).sum(axis=2), axis=0)  # (S, dim)
    return u_max * np.linalg.norm(np.vstack([np.zeros((1, blocks.shape[1])), reach]), axis=1)


def reach_tubes(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(centres (N, T+1, dim), radii (N, T+1)): for each agent and step a ball holding every position the agent can
    be at under |u_k| <= u_max per component while starting at its start and reaching its goal at T (the
    module's docstring says why). Radii are 0 at t = 0 and t = T, where the centres are the start and goal."""
    n, steps, dim = scenario.n_agents, scenario.horizon + 1, scenario.dim
    a, b = discrete(scenario)
    ahead, back = _powers(a, steps), _powers(np.linalg.inv(a), steps)  # A^s, A^-s for s = 0..T
    # p(t) = P A^t x(0) + sum_{s=0}^{t-1} P A^s B u_{t-1-s}: the rows of phi_t and of Gamma_t's columns
    forward_c = _drift(scenario.starts, ahead[:, :dim])
    forward_r = _radii(ahead[:-1, :dim] @ b, scenario.u_max)  # t controls before step t
    # p(t) = P A^-(T-t) x(T) - sum_{s=1}^{T-t} P A^-s B u_{t+s-1}
    backward_c = _drift(scenario.goals, back[::-1, :dim])
    backward_r = _radii(back[1:, :dim] @ b, scenario.u_max)[::-1]  # T-t controls after step t
    use_forward = forward_r <= backward_r  # (T+1,): the same choice for every agent
    centres = np.where(use_forward[None, :, None], forward_c, backward_c)
    radii = np.broadcast_to(np.minimum(forward_r, backward_r), (n, steps)).copy()
    return centres, radii


def groups(scenario: Scenario) -> list[np.ndarray]:
    """The connected components of the interaction graph, each a sorted array of agent indices, ordered by their
    first agent: i and j are linked when at some step 0 < t < T their tubes (`reach_tubes`) come within the
    required distance, |c_i - c_j| < r_i + r_j + agent_separation (plus LINK_SLACK of the length scale).

    One k-d tree per step finds the candidate pairs (within 2 max r + d), filtered by the exact test; steps are
    taken widest tubes first, and the search stops once every agent is in one group. A step whose centres all
    fit within the link distance links everyone without a tree."""
    n = scenario.n_agents
    if n == 1:
        return [np.zeros(1, dtype=int)]
    centres, radii = reach_tubes(scenario)
    need = scenario.agent_separation + LINK_SLACK * float(state_scale(scenario)[0])  # beyond r_i + r_j
    labels = np.arange(n)  # the component of each agent so far
    inner = np.arange(1, scenario.horizon)
    for t in inner[np.argsort(-radii[:, inner].max(axis=0), kind="stable")]:
        pts, r = centres[:, t], radii[:, t]
        reach = 2 * float(r.max()) + need
        if np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)) < 2 * float(r.min()) + need:
            labels[:] = 0  # the bounding box's diagonal is shorter than every pair's link distance
            break
        ij = cKDTree(pts).query_pairs(reach, output_type="ndarray")
        if not len(ij):
            continue
        i, j = ij[:, 0], ij[:, 1]
        near = np.linalg.norm(pts[i] - pts[j], axis=1) < r[i] + r[j] + need
        li, lj = labels[i[near]], labels[j[near]]
        apart = li != lj
        if not apart.any():
            continue
        graph = coo_matrix((np.ones(int(apart.sum())), (li[apart], lj[apart])), shape=(n, n))
        labels = connected_components(graph, directed=False)[1][labels]
        if (labels == labels[0]).all():
            break
    _, first = np.unique(labels, return_index=True)  # components in the order of their first agent
    return [np.flatnonzero(labels == labels[k]) for k in np.sort(first)]


# Statuses from best to worst: the status of a swarm refined in groups is its worst group's.
STATUS_ORDER = (
    SolverStatus.CONVERGED,
    SolverStatus.MAX_ITERATIONS,
    SolverStatus.TIME_LIMIT,
    SolverStatus.INFEASIBLE,
    SolverStatus.ERROR,
)


class GroupRefine(Protocol):
    """`planner.refiner.refine` (with split_groups off): how one group is refined."""

    def __call__(
        self,
        scenario: Scenario,
        states: np.ndarray | None,
        controls: np.ndarray | None,
        settings: RefinerSettings,
        *,
        should_stop: StopCheck | None,
        on_feasible: FeasibleCallback | None,
    ) -> RefineResult: ...


def unsplit(settings: RefinerSettings) -> RefinerSettings:
    """`settings` with split_groups off: for the runs of a swarm already split (and their coarse stages)."""
    return replace(settings, start=replace(settings.start, split_groups=False))


def subset(scenario: Scenario, agents: np.ndarray) -> Scenario:
    """The scenario of `agents` (indices) alone: the same dynamics, grid, bounds, geometry and obstacles. Built
    by validation, so its cached arrays (`starts`, `goals`) are its own; no size limit, as its swarm's passed."""
    fields = {name: getattr(scenario, name) for name in type(scenario).model_fields}
    return Scenario.model_validate(
        {**fields, "agents": [scenario.agents[k] for k in agents]}, context={"limits": Limits.unlimited()}
    )


def _merged(
    scenario: Scenario, parts: list[np.ndarray], plans: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """The swarm's plan (states (N, T+1, nx), controls (N, T, nu)) from each group's, in the agents' order."""
    n, horizon = scenario.n_agents, scenario.horizon
    states, controls = np.empty((n, horizon + 1, scenario.nx)), np.empty((n, horizon, scenario.nu))
    for agents, (x, u) in zip(parts, plans, strict=True):
        states[agents], controls[agents] = x, u
    return states, controls


def _better(before: RefineResult, after: RefineResult) -> RefineResult:
    """A group's result once it continued from its plan: the better plan of the two (a feasible one, then the
    lower fuel; with neither feasible, the smaller violation), with the counts, histories and times of both."""
    best = min((after, before), key=lambda r: plan_rank(r.metrics))
    return replace(
        best,
        iterations=before.iterations + after.iterations,
        osqp_iterations=before.osqp_iterations + after.osqp_iterations,
        history=before.history + after.history,
        timings={key: before.timings[key] + after.timings[key] for key in ("setup_s", "solve_s", "finish_s", "total_s")},
        setups=before.setups + after.setups,
    )


def _assembled(
    scenario: Scenario,
    parts: list[np.ndarray],
    results: list[RefineResult],
    continued: int,
    total: float,
    first_feasible_s: float | None,
    warm_started: bool,
) -> RefineResult:
    """The swarm's result from its groups': plans in the agents' order, the merged plan's metrics, the worst
    status, counts, histories and times summed (total_s the wall time)."""
    plan = _merged(scenario, parts, [(r.states, r.controls) for r in results])
    metrics = evaluate(scenario, *plan)
    status = max((r.status for r in results), key=STATUS_ORDER.index)
    shown = ", ".join(str(len(agents)) for agents in parts[:SIZES_SHOWN])
    sizes = shown if len(parts) <= SIZES_SHOWN else f"{shown} and {len(parts) - SIZES_SHOWN} more"
    notes = [f"{len(parts)} independent groups of agents ({sizes}), refined apart"]
    if continued:
        notes.append(f"{continued} stopped at their share of the time limit continued with the time left")
    notes += [
        f"group {k}: {r.message}"
        for k, r in enumerate(results)
        if r.status == status and r.message and status != SolverStatus.CONVERGED
    ]
    if status in (SolverStatus.CONVERGED, SolverStatus.MAX_ITERATIONS) and not metrics.feasible:  # across groups
        status = SolverStatus.INFEASIBLE
        notes.append(f"no feasible plan found: largest relative violation {metrics.relative_violations.max():.3g}")
    setup, solve = (sum(r.timings[key] for r in results) for key in ("setup_s", "solve_s"))
    timings = {"setup_s": setup, "solve_s": solve, "finish_s": total - setup - solve, "total_s": total}
    if first_feasible_s is not None:
        timings["first_feasible_s"] = first_feasible_s
    return RefineResult(
        status=status,
        states=plan[0],
        controls=plan[1],
        metrics=metrics,
        iterations=sum(r.iterations for r in results),
        osqp_iterations=sum(r.osqp_iterations for r in results),
        history=[record for r in results for record in r.history],
        timings=timings,
        warm_started=warm_started,
        message="; ".join(notes),
        setups=sum(r.setups for r in results),
    )


def refine_groups(
    scenario: Scenario,
    states: np.ndarray | None,
    controls: np.ndarray | None,
    settings: RefinerSettings,
    refine: GroupRefine,
    should_stop: StopCheck | None = None,
    on_feasible: FeasibleCallback | None = None,
) -> RefineResult | None:
    """The swarm refined group by group (`groups`), each group as its own scenario from its part of the start
    (states (N, T+1, nx), controls (N, T, nu), or None), merged; None when the swarm is one group.

    A time limit is shared: each group gets the time left times its share of the agents still to come, so it
    ends by the call's deadline plus its own grace (the promise holds). The groups stopped at their share then
    continue from their plans, in turn, with the time the others left (shared the same way), so that one slow
    group among many quick ones is not cut off while most of the limit is still unused. `should_stop` goes to
    every group. `on_feasible` is called once, with the merged plan, as soon as every group has a feasible plan
    (reported by the last group to find one while it runs)."""
    t_start = time.perf_counter()
    parts = groups(scenario)
    if len(parts) == 1:
        return None
    limit = settings.time_limit_s
    results: list[RefineResult] = []
    first_feasible_s = None

    def left() -> float:
        return max(limit - (time.perf_counter() - t_start), 0.0)

    def run(k: int, start: tuple, time_limit_s: float | None) -> RefineResult:
        """Group k refined from `start` (its states and controls, None for the refiner's own); the merged plan
        is watched for the swarm's first feasible one when every other group's plan is feasible."""
        watched = on_feasible is not None and first_feasible_s is None and all(
            r.metrics.feasible for j, r in enumerate(results) if j != k) and len(results) >= len(parts) - 1

        def report(x: np.ndarray, u: np.ndarray, _: Metrics) -> None:
            nonlocal first_feasible_s
            plans = [(r.states, r.controls) for r in results]
            plans[k:k + 1] = [(x, u)]  # the group's plan in its place (appended while the first pass runs)
            plan = _merged(scenario, parts, plans)
            metrics = evaluate(scenario, *plan)
            if metrics.feasible and first_feasible_s is None:
                first_feasible_s = time.perf_counter() - t_start
                on_feasible(*plan, metrics)

        cfg = settings if time_limit_s is None else replace(settings, time_limit_s=time_limit_s)
        return refine(subset(scenario, parts[k]), *start, cfg, should_stop=should_stop,
                      on_feasible=report if watched else None)

    for k, agents in enumerate(parts):
        start = tuple(None if a is None else np.asarray(a)[agents] for a in (states, controls))
        # The time left, shared by the groups still to come in proportion to their agents.
        share = None if limit is None else left() * len(agents) / sum(len(rest) for rest in parts[k:])
        results.append(run(k, start, share))
    continued = 0
    if limit is not None:  # the time the others left goes to the groups stopped at their share, from their plans
        stopped = [k for k, r in enumerate(results) if r.status == SolverStatus.TIME_LIMIT]
        for i, k in enumerate(stopped):
            share = left() * len(parts[k]) / sum(len(parts[j]) for j in stopped[i:])
            if share < CONTINUE_MIN_S or (should_stop is not None and should_stop()):
                break
            results[k] = _better(results[k], run(k, (results[k].states, results[k].controls), share))
            continued += 1
    return _assembled(scenario, parts, results, continued, time.perf_counter() - t_start, first_feasible_s,
                      warm_started=states is not None)
