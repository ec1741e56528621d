"""Finishing: an exact plan from an inexact QP iterate, and the repair of a small overlap. Pure functions.

A QP solution meets the dynamics and x(T) = goal only to ADMM's tolerance. `finish` makes it exact: controls
clipped to the bound, a minimum-norm change of the unsaturated controls landing x(T) on the goal, and the
states rolled out with the exact dynamics. Collision rows carry a small relative margin so that these
corrections rarely create overlap; where ADMM's residuals exceed it, `repair` moves the overlapping pairs
apart by the minimum-norm control change that keeps every x(T).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from planner.dynamics import HorizonMaps, horizon_maps
from planner.metrics import state_scale
from planner.proximity import near_pairs
from planner.refiner.result import Candidate
from planner.scenario import Scenario

FINISH_ROUNDS = 3  # terminal corrections at most: clipping after a correction can move x(T) again
TERMINAL_TOL = 1e-12  # x(T) within this of the goal (relative to the state scale) is exact
SATURATED = 1e-9  # controls within this (relative) of u_max are saturated: corrections leave them at the bound
REPAIR_OVERSHOOT = 1e-5  # repairs aim this far (relative) past the required distance, so rounding cannot undo them
REPAIR_MAX_ROWS = 10  # more overlaps than this per agent and state component: not a small overlap, no repair
REPAIR_ROUNDS = 3  # a repair can nudge a pair that was just clear: repeat on what is left, this many times


def rollout(scenario: Scenario, controls: np.ndarray, maps: HorizonMaps | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The plan (states (N, T+1, nx), controls (N, T, nu)) of controls (N, T, nu) or (N, T*nu), rolled out
    exactly from the scenario's starts. maps: the scenario's `horizon_maps`, when at hand."""
    s = scenario
    maps = horizon_maps(s) if maps is None else maps
    u = controls.reshape(s.n_agents, -1)
    states = maps.states(s.starts, u).reshape(s.n_agents, s.horizon + 1, s.nx)
    return states, u.reshape(s.n_agents, s.horizon, s.nu)


def finish(scenario: Scenario, controls: np.ndarray, maps: HorizonMaps | None = None,
           scale: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The exact plan (states, controls) nearest controls (N, T, nu): clipped to |u| <= u_max, x(T) landed on
    the goal by a minimum-norm change of the unsaturated controls (x(T) = A^T x(0) + G u is exact and cheap),
    then rolled out once. maps, scale: the scenario's `horizon_maps` and `state_scale`, when at hand."""
    s = scenario
    maps = horizon_maps(s) if maps is None else maps
    scale = state_scale(s) if scale is None else scale
    u = np.clip(controls, -s.u_max, s.u_max).reshape(s.n_agents, -1)  # (N, T*nu)
    g, a_t = maps.g, maps.a_t
    for _ in range(FINISH_ROUNDS):
        err = s.goals - s.starts @ a_t.T - u @ g.T  # (N, nx)
        if np.all(np.abs(err) / scale <= TERMINAL_TOL):
            break
        for i in range(s.n_agents):
            free = np.abs(u[i]) < s.u_max * (1 - SATURATED)
            if free.sum() < s.nx:
                free[:] = True
            delta, *_ = np.linalg.lstsq(g[:, free] / scale[:, None], err[i] / scale, rcond=None)
            u[i, free] += delta
            u[i] = np.clip(u[i], -s.u_max, s.u_max)
    return rollout(s, u, maps)


def _overlaps(scenario: Scenario, states: np.ndarray, target: float) -> list:
    """Every pair closer than target times its required distance: (agent i, agent j or -1 for an obstacle,
    step t, unit normal from j to i, distance still needed)."""
    s = scenario
    pos = states[:, :, : s.dim]
    rows = []
    if s.n_agents > 1:
        need = s.agent_separation * target
        for i, j, t, dist in zip(*near_pairs(pos, need), strict=True):
            rows.append((i, j, t, (pos[i, t] - pos[j, t]) / dist, need - dist))
    for m in range(s.n_obstacles):
        diff = pos - s.obstacle_centers[m]  # (N, T+1, dim)
        dist = np.linalg.norm(diff, axis=-1)
        for i, t in zip(*np.nonzero(dist < s.obstacle_separation[m] * target), strict=True):
            rows.append((i, -1, t, diff[i, t] / dist[i, t], s.obstacle_separation[m] * target - dist[i, t]))
    return rows


def repair(scenario: Scenario, states: np.ndarray, controls: np.ndarray, maps: HorizonMaps | None = None
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """Remove a small overlap exactly: the minimum-norm control change that moves each pair (agent-agent or
    agent-obstacle, any step) closer than required apart along its normal, to first order, while keeping
    every x(T) and every saturated burn; the plan (states, controls) rolled out. The overlaps come from ADMM
    residuals, small against the distance, so the first-order move is exact to far below the feasibility
    tolerance. Agents linked by overlaps form clusters whose changes are independent: each is one small
    least-squares solve. None when nothing overlaps, when too much does, or when the change would push a
    control past u_max."""
    s = scenario
    maps = horizon_maps(s) if maps is None else maps
    rows = _overlaps(s, states, 1 + REPAIR_OVERSHOOT)
    if not rows or len(rows) > REPAIR_MAX_ROWS * s.n_agents * s.nx:
        return None
    u = controls.reshape(s.n_agents, -1).copy()
    for cluster_rows in _clusters(s.n_agents, rows):
        _repair_cluster(s, maps, cluster_rows, u)
    if np.abs(u).max() > s.u_max:
        return None
    return rollout(s, u, maps)


def _clusters(n_agents: int, rows: list) -> list[list]:
    """The overlap rows grouped by the connected components of the agents they link, in order of each
    component's first agent."""
    first = np.array([r[0] for r in rows])
    second = np.array([r[1] if r[1] >= 0 else r[0] for r in rows])
    graph = sp.coo_matrix((np.ones(len(rows)), (first, second)), shape=(n_agents, n_agents))
    _, label = connected_components(graph, directed=False)
    groups: dict[int, list] = {}
    for row, component in zip(rows, label[first], strict=True):
        groups.setdefault(int(component), []).append(row)
    return list(groups.values())


def _repair_cluster(s: Scenario, maps: HorizonMaps, rows: list, u: np.ndarray) -> None:
    """`repair`'s least-squares change for one cluster's overlap rows, added to controls u (N, T*nu) in place."""
    dim, nx, n_u = s.dim, s.nx, s.horizon * s.nu
    agents = sorted({r[0] for r in rows} | {r[1] for r in rows if r[1] >= 0})
    col = {a: k * n_u for k, a in enumerate(agents)}
    m = np.zeros((len(rows) + len(agents) * nx, len(agents) * n_u))
    rhs = np.zeros(m.shape[0])
    for k, (i, j, t, normal, need) in enumerate(rows):
        move = normal @ maps.gamma[t * nx : t * nx + dim]  # (T*nu,): change of n . p(t) per control
        m[k, col[i] : col[i] + n_u] += move
        if j >= 0:
            m[k, col[j] : col[j] + n_u] -= move
        rhs[k] = need
    for k, a in enumerate(agents):
        m[len(rows) + k * nx : len(rows) + (k + 1) * nx, col[a] : col[a] + n_u] = maps.g  # x(T) stays
        m[:, col[a] : col[a] + n_u][:, np.abs(u[a]) >= s.u_max * (1 - SATURATED)] = 0.0  # saturated burns stay
    delta, *_ = np.linalg.lstsq(m, rhs, rcond=None)
    for a in agents:
        u[a] += delta[col[a] : col[a] + n_u]


def finished_candidate(scenario: Scenario, controls: np.ndarray, repair_limit: float,
                       maps: HorizonMaps | None = None, scale: np.ndarray | None = None) -> Candidate:
    """The `finish`ed plan of controls (N, T, nu), scored; where it overlaps something by at most repair_limit
    (relative to the required distance), `repair`ed, up to REPAIR_ROUNDS times, if that makes it feasible."""
    plan = finish(scenario, controls, maps, scale)
    scored = Candidate.of(scenario, *plan)
    rel = scored.metrics.relative_violations
    if not scored.feasible and max(rel.collision, rel.obstacle) <= repair_limit:
        for _ in range(REPAIR_ROUNDS):
            plan = repair(scenario, *plan, maps)
            if plan is None:
                break
            if (fixed := Candidate.of(scenario, *plan)).feasible:
                return fixed
    return scored
