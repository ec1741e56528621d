"""A fast feasible plan for a large swarm from a cold start: agents planned one at a time, then the conflicts
left repaired in small blocks. Pure functions; every LP is small, so the cost grows about like N.

Priority planning: each agent in turn solves its own least-fuel LP exactly (HiGHS), its x(T) on its goal,
with half-spaces keeping it clear of the obstacles and of the agents planned before it, whose plans are held
fixed. The half-spaces are elastic (a slack at PENALTY per unit of length), so every LP has a solution; the
agent's LP is relinearized at its new plan, and pairs that its plan brings close join the rows, until no slack
and no close pair is left or ROUNDS pass. Agents still in conflict are then re-planned jointly with their
nearest neighbours, the rest held fixed (a block LP: a pair inside the block has a two-sided row, a pair with
an agent outside a one-sided row against that agent's fixed plan); the blocks grow from sweep to sweep.

A half-space of any unit normal lies outside its keep-out ball, so an LP that ends with zero slack and no close
pair has a plan clear of everything it was checked against; the plan returned is checked by `evaluate` anyway.
The normals are those of the SCP loop's rows (`pattern.offset_normals`): a deep crossing is pushed to one side.

Its fuel is above the local optimum of the SCP loop and the LP rounds (the agents planned first take the short
ways), so it serves as a run's first feasible plan under a time limit, and as the start of the exact LP rounds
for swarms too large for the SCP loop (`StartSettings.sequential_above`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from highspy import _core
from scipy.sparse.csgraph import connected_components

from planner.dynamics import horizon_maps
from planner.metrics import Metrics, evaluate, state_scale
from planner.proximity import lengths, near_pairs
from planner.refiner.pattern import HEAD_ON, offset_normals
from planner.refiner.polish import LP_MIN_TIME_S, highs_model
from planner.refiner.state import StopCheck
from planner.scenario import Scenario

BUFFER = 0.5  # pairs closer than (1 + this) * d at the linearization get rows: the ones the LP can make tight
MARGIN = 1e-6  # relative margin on each required distance: far above HiGHS's tolerance, below evaluate's slack
PENALTY = 1e4  # cost of a unit of slack (in units of the state scale) against fuel (in units of u_max dt)
SLACK_TOL = 1e-9  # an LP whose largest slack is below this (units of the state scale) kept every row
ROUNDS = 8  # LPs per agent or block at most (relinearizations and new close pairs): most agents clear in 1-3
SWEEPS = 16  # repair sweeps at most: each re-plans every conflict's block once
BLOCK_MIN = 4  # agents per repair block in the first sweep: most conflicts are two agents and their neighbours
BLOCK_MAX = 64  # ... at most, in later sweeps: the conflict and its nearest neighbours, still a small LP
IMPROVE_SWEEPS = 2  # once clear, each agent is re-planned against all the others this many times: the agents
#                     planned first now make room for the later ones; each sweep is N small LPs
BLOCK_AGENTS = 48  # agents per block of the block sweeps: an LP of this size solves in tens of milliseconds
BLOCKS_ABOVE = 2 * BLOCK_AGENTS  # a swarm of more agents gets block sweeps; a smaller one's LP over all is cheap
BLOCK_SWEEPS = 30  # block sweeps at most ...
BLOCK_SETTLED = 1e-3  # ... ending when a sweep lowers the fuel by less than this (relative): the exact LP rounds,
#                       over all agents at once, take it from there with few simplex pivots
GOLDEN_ANGLE = np.pi * (3 - np.sqrt(5))  # each sweep's partition is turned by this: block borders move every sweep
DEEP_FRACTION = 0.5  # a pair closer than this share of d at the linearization is a crossing (`offset_normals`)


@dataclass(frozen=True)
class FastPlan:
    """What `sequential_plan` found: states (N, T+1, nx), controls (N, T, nu), their metrics (feasible when every
    conflict was resolved), the LPs solved, the agents left in conflict after the priority pass, the repair
    sweeps run, and the seconds taken."""

    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    lps: int
    priority_conflicts: int
    sweeps: int
    seconds: float


class _Swarm:
    """One scenario's plan being built: u (N, T*nu) the controls, pos (N, T+1, dim) the positions; gam
    (T+1, dim, T*nu) and phi (T+1, dim, nx) the position rows of the rollout maps, p(t) = phi[t] x(0) + gam[t] u."""

    def __init__(self, scenario: Scenario, controls: np.ndarray, deadline: float | None = None):
        s = self.s = scenario
        self.maps = horizon_maps(s)
        self.scale = state_scale(s)
        self.length = float(self.scale[0])
        rows = (np.arange(s.horizon + 1)[:, None] * s.nx + np.arange(s.dim)).ravel()
        self.gam = self.maps.gamma[rows].reshape(s.horizon + 1, s.dim, -1)
        self.phi = self.maps.phi[rows].reshape(s.horizon + 1, s.dim, s.nx)
        self.u = controls.reshape(s.n_agents, -1).copy()
        self.pos = self.positions(self.u, np.arange(s.n_agents))
        self.lps = 0
        self.deadline = deadline  # a `time.perf_counter()` reading at which a running LP is cut (HiGHS's limit)

    def positions(self, u: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """(B, T+1, dim) positions of agents (B,) flying controls u (B, T*nu)."""
        return np.einsum("tdc,bc->btd", self.gam, u) + np.einsum("tdx,bx->btd", self.phi, self.s.starts[agents])

    def velocity(self, agents: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """(K, dim) displacement of agents (K,) across steps t-1 to t+1 (0 < t < T): the local direction of motion,
        which a crossing is pushed across (the straight line from start to goal says nothing on an orbit)."""
        return self.pos[agents, steps + 1] - self.pos[agents, steps - 1]

    def close(self, block: np.ndarray, active: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
        """Rows near the block's plans at steps 0 < t < T: agent pairs (K, 3) (i, j, t), i in block, j active, each
        pair inside the block once (i < j); obstacle pairs (L, 3) (i, m, t); all closer than factor times their
        required distance."""
        s = self.s
        others = np.flatnonzero(active)
        inner = self.pos[:, 1:-1]
        dist = lengths(inner[block][:, None] - inner[others][None])  # (B, M, T-1)
        b, m, t = np.nonzero(dist < factor * s.agent_separation)
        i, j = block[b], others[m]
        in_block = np.isin(j, block)
        keep = (i != j) & ~(in_block & (i > j))
        pairs = np.column_stack([i[keep], j[keep], t[keep] + 1])
        obstacles = np.zeros((0, 3), dtype=int)
        if s.n_obstacles:
            d_obs = lengths(inner[block][:, None] - s.obstacle_centers[None, :, None])  # (B, M, T-1)
            b, m, t = np.nonzero(d_obs < factor * s.obstacle_separation[None, :, None])
            obstacles = np.column_stack([block[b], m, t + 1])
        return pairs, obstacles

    def block_lp(self, block: np.ndarray, pairs: np.ndarray, obstacles: np.ndarray) -> np.ndarray | None:
        """Re-plan the agents of block (B,) jointly, the others held at their plans, linearized at the current
        plan: the least fuel plus PENALTY times the slacks of the rows of pairs (K, 3) and obstacles (L, 3).
        Updates u and pos of the block and returns the slacks (K+L,), or None when HiGHS failed."""
        s, n_u, length = self.s, self.s.horizon * self.s.nu, self.length
        n_b = len(block)
        col = np.full(s.n_agents, -1)
        col[block] = np.arange(n_b)
        i, j, t = pairs.T
        oi, om, ot = obstacles.T
        d = s.agent_separation
        head_on = HEAD_ON * length
        n_pair = offset_normals(self.pos[i, t] - self.pos[j, t], self.velocity(i, t) - self.velocity(j, t), d,
                                DEEP_FRACTION, head_on)
        n_obs = offset_normals(self.pos[oi, ot] - s.obstacle_centers[om], self.velocity(oi, ot),
                               s.obstacle_separation[om], DEEP_FRACTION, head_on)
        inside = col[j] >= 0
        # Row k: n . (gam[t] u_i) - [n . (gam[t] u_j) when j is in the block] + slack >= rhs, in units of length.
        own = np.concatenate([i, oi])
        steps = np.concatenate([t, ot])
        normal = np.concatenate([n_pair, n_obs])
        w = self.maps.control_rows(normal, steps) / length  # (K+L, T*nu)
        free = self.maps.drift(normal, steps, s.starts[own])
        other = np.where(inside, self.maps.drift(n_pair, t, s.starts[j]), np.einsum("kd,kd->k", n_pair, self.pos[j, t]))
        need = np.concatenate([np.full(len(i), d), s.obstacle_separation[om]]) * (1 + MARGIN)
        rhs = (need + np.concatenate([other, np.einsum("kd,kd->k", n_obs, s.obstacle_centers[om])]) - free) / length
        n_rows = len(rhs)
        rows = [np.repeat(np.arange(n_rows), n_u)]
        cols = [(col[own][:, None] * n_u + np.arange(n_u)).ravel()]
        data = [w.ravel()]
        k_in = np.flatnonzero(inside)
        rows.append(np.repeat(k_in, n_u))
        cols.append((col[j[k_in]][:, None] * n_u + np.arange(n_u)).ravel())
        data.append(-w[k_in].ravel())
        g = self.maps.g / self.scale[:, None]  # (nx, T*nu): controls -> x(T), in units of the state scale
        eq_r, eq_c = np.meshgrid(np.arange(s.nx), np.arange(n_u), indexing="ij")
        for b in range(n_b):  # the terminal rows x(T) = goal, one block per agent
            rows.append(n_rows + b * s.nx + eq_r.ravel())
            cols.append(b * n_u + eq_c.ravel())
            data.append(g.ravel())
        rows, cols, data = (np.concatenate(x) for x in (rows, cols, data))
        keep = data != 0.0
        rows, cols, data = rows[keep], cols[keep], data[keep] * s.u_max
        # Columns w+ and w- (u = u_max (w+ - w-)), then one slack per half-space row: [M, -M, I; 0], built at once.
        n_w = 2 * n_b * n_u
        n_cols = n_w + n_rows
        slack_rows = np.arange(n_rows)
        a = sp.csc_matrix((np.concatenate([data, -data, np.ones(n_rows)]),
                           (np.concatenate([rows, rows, slack_rows]),
                            np.concatenate([cols, cols + n_b * n_u, n_w + slack_rows]))),
                          shape=(n_rows + n_b * s.nx, n_cols))
        eq_rhs = ((s.goals[block] - s.starts[block] @ self.maps.a_t.T) / self.scale).ravel()
        cost = np.concatenate([np.ones(n_w), np.full(n_rows, PENALTY)])
        upper_col = np.concatenate([np.ones(n_w), np.full(n_rows, np.inf)])
        lower = np.concatenate([rhs, eq_rhs])
        upper = np.concatenate([np.full(n_rows, np.inf), eq_rhs])
        h = highs_model(a, cost, upper_col, lower, upper)
        if self.deadline is not None:
            h.setOptionValue("time_limit", max(self.deadline - time.perf_counter(), LP_MIN_TIME_S))
        h.run()
        self.lps += 1
        if h.getModelStatus() != _core.HighsModelStatus.kOptimal:
            return None
        x = np.asarray(h.getSolution().col_value)
        u = (np.clip(x[: n_w // 2] - x[n_w // 2 : n_w], -1.0, 1.0) * s.u_max).reshape(n_b, n_u)
        self.u[block] = u
        self.pos[block] = self.positions(u, block)
        return x[n_w:]

    def plan_block(self, block: np.ndarray, active: np.ndarray, stop: StopCheck, fresh: bool = False) -> bool:
        """Re-plan block (B,) against the active agents (N,) bool until it is clear of them and of the obstacles:
        whether it is. The rows of every LP stay in the next (constraint generation); a block already clear
        still gets one LP, its least-fuel plan. fresh: the first LP has no rows (the block's own optimum), and the
        rows are taken at its plan: rows taken at a plan far from the optimum (the cold start) cost detours."""
        if fresh:
            pairs, obstacles = np.zeros((0, 3), dtype=int), np.zeros((0, 3), dtype=int)
        else:
            pairs, obstacles = self.close(block, active, 1 + BUFFER)
        for _ in range(ROUNDS):  # the first LP, even without rows, moves the block onto its least-fuel plan
            if stop():
                return False
            slack = self.block_lp(block, pairs, obstacles)
            if slack is None:
                return False
            new_pairs, new_obstacles = self.close(block, active, 1.0)
            if slack.max(initial=0.0) <= SLACK_TOL and len(new_pairs) + len(new_obstacles) == 0:
                return True
            near_pairs_, near_obstacles = self.close(block, active, 1 + BUFFER)
            pairs = np.unique(np.concatenate([pairs, near_pairs_]), axis=0)
            obstacles = np.unique(np.concatenate([obstacles, near_obstacles]), axis=0)
        return False

    def improve(self, block: np.ndarray, stop: StopCheck) -> None:
        """Re-plan block (B,) against every other agent's plan, keeping the new plan only when it is clear and
        uses less fuel. Linearized at a clear plan, every half-space admits that plan (its normal lies along the
        offset), so the LP can only lower the fuel."""
        u, pos = self.u[block].copy(), self.pos[block].copy()
        if not self.plan_block(block, np.ones(self.s.n_agents, dtype=bool), stop) or (
                np.abs(self.u[block]).sum() >= np.abs(u).sum()):
            self.u[block], self.pos[block] = u, pos

    def conflicts(self) -> np.ndarray:
        """(K, 2) agent pairs closer than d at some inner step, and (i, -1) rows for agents inside an obstacle's
        keep-out ball."""
        s = self.s
        i, j, _, _ = near_pairs(self.pos[:, 1:-1], s.agent_separation)
        rows = [np.column_stack([i, j])]
        if s.n_obstacles:
            dist = lengths(self.pos[:, None, 1:-1] - s.obstacle_centers[None, :, None])
            hit = np.flatnonzero((dist < s.obstacle_separation[None, :, None]).any(axis=(1, 2)))
            rows.append(np.column_stack([hit, np.full(len(hit), -1)]))
        return np.unique(np.concatenate(rows).reshape(-1, 2), axis=0)

    def neighbours(self, members: np.ndarray, count: int) -> np.ndarray:
        """members (B,) and up to count - B other agents, those passing nearest to a member at some step first."""
        if len(members) >= count:
            return members[:count]
        gap = lengths(self.pos[members][:, None, 1:-1] - self.pos[None, :, 1:-1]).min(axis=(0, 2))
        gap[members] = -1.0  # the members themselves first
        return np.sort(np.argsort(gap, kind="stable")[:count])


def sequential_plan(scenario: Scenario, controls: np.ndarray, should_stop: StopCheck | None = None,
                    deadline: float | None = None) -> FastPlan | None:
    """A fast feasible plan (see the module's docstring) from controls (N, T, nu) (the cold start's), or None when
    should_stop (asked between LPs) answered True first. deadline: a `time.perf_counter()` reading at which a
    running LP is cut. The plan returned is infeasible (its metrics say so) when conflicts were left after
    SWEEPS."""
    t0 = time.perf_counter()
    s = scenario
    stop = should_stop or (lambda: False)
    swarm = _Swarm(s, controls, deadline)
    active = np.zeros(s.n_agents, dtype=bool)
    conflicted = 0
    for k in range(s.n_agents):
        active[k] = True
        if not swarm.plan_block(np.array([k]), active, stop, fresh=True):
            conflicted += 1
        if stop():
            return None
    sweeps = 0
    everyone = np.ones(s.n_agents, dtype=bool)
    for sweep in range(SWEEPS):
        bad = swarm.conflicts()
        if len(bad) == 0:
            break
        sweeps += 1
        linked = bad[bad[:, 1] >= 0]
        graph = sp.coo_matrix((np.ones(len(linked)), (linked[:, 0], linked[:, 1])), shape=(s.n_agents, s.n_agents))
        _, label = connected_components(graph, directed=False)
        involved = np.unique(bad[:, 0] if not len(linked) else np.concatenate([bad[:, 0], linked[:, 1]]))
        size = min(BLOCK_MAX, BLOCK_MIN << sweep)  # blocks double sweep by sweep: small ones are cheap
        for component in np.unique(label[involved]):
            members = np.intersect1d(np.flatnonzero(label == component), involved)
            block = swarm.neighbours(members, max(size, min(len(members), BLOCK_MAX)))
            swarm.plan_block(block, everyone, stop)
            if stop():
                return None
    if len(swarm.conflicts()) == 0:
        for _ in range(IMPROVE_SWEEPS):
            for k in range(s.n_agents):
                swarm.improve(np.array([k]), stop)
            if stop():
                break
    states = swarm.maps.states(s.starts, swarm.u).reshape(s.n_agents, s.horizon + 1, s.nx)
    controls = swarm.u.reshape(s.n_agents, s.horizon, s.nu)
    return FastPlan(states, controls, evaluate(s, states, controls), swarm.lps, conflicted, sweeps,
                    time.perf_counter() - t0)


@dataclass(frozen=True)
class BlockResult:
    """What `improve_in_blocks` did: the plan (states (N, T+1, nx), controls (N, T, nu)), its metrics, the sweeps
    run, the LPs solved, and whether the last sweep's gain was below BLOCK_SETTLED."""

    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    sweeps: int
    lps: int
    settled: bool


def blocks(centres: np.ndarray, size: int, angle: float) -> list[np.ndarray]:
    """A partition of the agents into blocks of at most size by recursive bisection at the median of the
    agents' centres (N, dim), turned by angle in the first plane: neighbours share a block."""
    c = centres.copy()
    cos, sin = np.cos(angle), np.sin(angle)
    c[:, 0], c[:, 1] = cos * centres[:, 0] - sin * centres[:, 1], sin * centres[:, 0] + cos * centres[:, 1]
    out, todo = [], [np.arange(len(c))]
    while todo:
        idx = todo.pop()
        if len(idx) <= size:
            out.append(idx)
            continue
        axis = int(np.argmax(np.ptp(c[idx], axis=0)))
        order = idx[np.argsort(c[idx, axis], kind="stable")]
        todo += [order[: len(order) // 2], order[len(order) // 2 :]]
    return out


def improve_in_blocks(scenario: Scenario, controls: np.ndarray, should_stop: StopCheck | None = None,
                      size: int = BLOCK_AGENTS, deadline: float | None = None) -> BlockResult:
    """Block coordinate descent on a feasible plan's controls (N, T, nu): each block of neighbouring agents
    re-planned jointly by one exact LP (pairs inside the block two-sided, pairs with agents outside one-sided
    against their plans), keeping a block's new plan only when it is clear and uses less fuel; sweeps over a
    partition turned each time, until a sweep gains less than BLOCK_SETTLED or should_stop answers True. The
    fuel never rises and the plan stays feasible. Each LP is small, so a sweep costs about N / size of them,
    where an LP over all agents at once costs far more on large swarms. deadline: as in `sequential_plan`."""
    s = scenario
    stop = should_stop or (lambda: False)
    swarm = _Swarm(s, controls, deadline)
    fuel = np.abs(swarm.u).sum()
    sweeps, settled = 0, False
    for sweep in range(BLOCK_SWEEPS):
        if stop():
            break
        for block in blocks(swarm.pos.mean(axis=1), size, sweep * GOLDEN_ANGLE):
            swarm.improve(np.sort(block), stop)
        sweeps += 1
        new = np.abs(swarm.u).sum()
        settled = fuel - new < BLOCK_SETTLED * fuel
        fuel = new
        if settled:
            break
    states = swarm.maps.states(s.starts, swarm.u).reshape(s.n_agents, s.horizon + 1, s.nx)
    controls = swarm.u.reshape(s.n_agents, s.horizon, s.nu)
    return BlockResult(states, controls, evaluate(s, states, controls), sweeps, swarm.lps, settled)
