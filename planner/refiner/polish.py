"""Polish: a plan moved to the exact optimum of the fuel LP linearized at it, by HiGHS. Pure functions.

At a plan, each agent-agent pair (i, j) and agent-obstacle pair (i, m) that comes within (1 + buffer) times its
required distance d at a step 0 < t < T gets the half-space n . (p_i(t) - p_j(t)) >= d (p_j = c_m for an
obstacle), n the unit vector between the centres at the plan. A half-space of any unit normal lies inside the
keep-out ball's complement (n . r >= d implies |r| >= d), so every solution of the LP is collision-free
exactly, with no trust region. The LP is condensed: the controls are its only variables (u = u_max (w+ - w-),
w+ and w- in [0, 1]), positions are affine in them (the rollout maps of `planner.dynamics.horizon_maps`), each
agent's x(T) equals its goal, and fuel is sum |u| dt. A pair row has nonzeros in its two agents' columns only,
so the matrix is sparse; the near pairs come from `planner.proximity` and a k-d tree, never from a loop over all pairs.

A pair outside the buffer can come close in the LP's solution (nothing holds it apart): its row joins, taken
at the plan, and the LP is solved again (constraint generation). The polished plan is then relinearized and
polished again, up to `rounds` times while a round still lowers its fuel by more than SETTLED. Each LP has the
plan it was linearized at as a feasible point (the normal at the plan makes its half-space tight at the
centres' distance), so the fuel never rises, and a plan is only ever replaced by a feasible one with less fuel.

Centres nearly coincident (a deep crossing) have no direction to take a normal along: polish declines.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from highspy import _core  # the core class: highspy.Highs logs a banner to stdout before output_flag can be set
from scipy.spatial import cKDTree

from planner.dynamics import HorizonMaps, horizon_maps
from planner.metrics import Metrics, evaluate, state_scale
from planner.proximity import near_pairs as agent_pairs
from planner.refiner.finish import rollout
from planner.scenario import Scenario

POLISH_BUFFER = 0.5  # pairs closer than (1 + this) * d get half-spaces: the ones a local optimum can make tight
# ... and on long horizons (more than IPM_MAX_CONTROLS controls per agent) only pairs closer than (1 + this) * d: a
# pair stays near for many steps, each step's row is dense, and constraint generation brings in the rest
LONG_HORIZON_BUFFER = 0.2
HALF_SPACE_MARGIN = 1e-8  # relative margin on each required distance: HiGHS's feasibility tolerance cannot undo it
COINCIDENT = 1e-6  # centres closer than this times d have no meaningful direction: no normal, polish declines
FUEL_DECREASE = 1e-9  # a round must lower the fuel by at least this (relative) to replace the plan
SETTLED = 1e-5  # a round that lowered the fuel by less than this (relative) is the last: the next gains less still
ROUNDS = 50  # linearizations at most by default (the refiner passes `FinalSettings.lp_rounds`): crowded swarms take tens
CUT_ROUNDS = 10  # pairs outside the buffer that come closer than d: their rows join, this many times at most (warm, cheap)
HIGHS_OPTIONS = {
    "output_flag": False,  # silent: the library never writes to stdout
    "presolve": "off",  # these LPs have no redundant rows or fixed columns to remove; presolve costs a solve's time
    "primal_feasibility_tolerance": 1e-9,  # on rows in units of the state scale: far inside evaluate's tolerance
    "dual_feasibility_tolerance": 1e-9,  # optimal to the same digits
    # No scaling by HiGHS: the rows are already in units of the state scale and the columns in [0, 1]. Its own
    # scaling made the tolerances apply to rescaled rows, and CWH's terminal rows then missed their goals by
    # 1e-5 of the state scale (an "optimal" LP whose plan `evaluate` rejects).
    "simplex_scale_strategy": 0,
}
IPM_MAX_CONTROLS = 60  # a cold LP of agents with at most this many controls each (short horizons, sparse rows) ...
IPM_MIN_AGENTS = 50  # ... and at least this many agents goes to HiGHS's interior-point method with crossover, far
#                      faster there than the dual simplex, which wins on long horizons' dense rows
LP_MIN_TIME_S = 1e-3  # an LP begun at its cut-off still gets this long (HiGHS needs a positive time limit)
# HiGHS notices its time limit between batches of simplex iterations and then finishes its answer: an LP is cut
# this many of the last solve's iterations before its stop time (a 100-agent CWH LP ran 0.04 s past it).
OVERRUN_ITERATIONS = 200
COLUMNWISE, MINIMIZE = 1, 1  # HiGHS's codes for a column-wise matrix and for minimization
# HiGHS's primal simplex for warm starts: a relinearized LP moves every row, so the last basis is neither primal nor
# dual feasible, and the primal simplex repairs it in far less time than the dual (bench/results/lp_primal.json)
PRIMAL_SIMPLEX = 4

PlanCallback = Callable[[np.ndarray, np.ndarray, Metrics], None]  # (states, controls, metrics) of a plan found


def highs_model(a: sp.csc_matrix, cost: np.ndarray, col_upper: np.ndarray, row_lower: np.ndarray,
                row_upper: np.ndarray) -> _core._Highs:
    """A silent HiGHS instance (HIGHS_OPTIONS) holding the LP: minimize cost . x subject to 0 <= x <= col_upper
    and row_lower <= a x <= row_upper, a in CSC form."""
    h = _core._Highs()
    for option, value in HIGHS_OPTIONS.items():
        h.setOptionValue(option, value)
    n_cols = a.shape[1]
    h.passModel(n_cols, a.shape[0], a.nnz, COLUMNWISE, MINIMIZE, 0.0, cost, np.zeros(n_cols), col_upper, row_lower,
                row_upper, a.indptr.astype(np.int32), a.indices.astype(np.int32), a.data, np.zeros(n_cols, dtype=np.int32))
    return h


@dataclass(frozen=True)
class NearPairs:
    """Pairs closer than a factor of their required distance at steps 0 < t < T: agents (K, 3) rows (i, j, t)
    with i < j; obstacles (L, 3) rows (i, m, t)."""

    agents: np.ndarray
    obstacles: np.ndarray

    def union(self, other: NearPairs) -> NearPairs:
        """Both sets of pairs, each pair once."""
        return NearPairs(_unique_rows(self.agents, other.agents), _unique_rows(self.obstacles, other.obstacles))

    @property
    def size(self) -> int:
        return len(self.agents) + len(self.obstacles)


@dataclass(frozen=True)
class PolishResult:
    """What `polish_plan` did. states (N, T+1, nx), controls (N, T, nu): the polished plan, or None when no
    feasible plan with less fuel than the given one was found; fuel_before: the given plan's fuel; fuel: the
    returned plan's (fuel_before when None); rounds: linearizations that lowered the fuel; lp_solves: LPs solved
    (constraint generation included); rows: half-spaces of the last LP; status: "polished", "optimal" (the
    first LP found no better plan), "coincident" (a near pair's centres coincide), "time_limit" (the deadline
    passed before the first LP), or the reason an LP failed;
    metrics: of the returned plan, or of the given one when None; cut: the deadline stopped the rounds; capped:
    the last of `rounds` rounds still lowered the fuel by more than SETTLED (not yet a KKT point)."""

    states: np.ndarray | None
    controls: np.ndarray | None
    fuel_before: float
    fuel: float
    rounds: int
    lp_solves: int
    rows: int
    status: str
    metrics: Metrics
    cut: bool = False  # the deadline stopped the rounds before the fuel settled
    capped: bool = False  # the rounds ran out (`rounds` of them) with the fuel still falling by more than SETTLED

    @property
    def reduction(self) -> float:
        """Relative fuel reduction, (fuel_before - fuel) / fuel_before (0 for a plan without fuel)."""
        return (self.fuel_before - self.fuel) / self.fuel_before if self.fuel_before > 0 else 0.0


def _unique_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    both = np.concatenate([a, b]).reshape(-1, 3)
    return np.unique(both, axis=0) if len(both) else both


def near_pairs(scenario: Scenario, states: np.ndarray, factor: float) -> NearPairs:
    """The pairs of states (N, T+1, nx) whose centres are closer than factor times their required distance at a
    step 0 < t < T: the agents' from `planner.proximity`, the obstacles' from one k-d tree over every position."""
    s = scenario
    pos = states[:, 1 : s.horizon, : s.dim]  # (N, T-1, dim): the inner steps
    i, j, k, _ = agent_pairs(pos, factor * s.agent_separation)
    agents = np.column_stack([i, j, k + 1])
    obstacles = np.zeros((0, 3), dtype=int)
    if s.n_obstacles and pos.shape[1]:
        flat = pos.reshape(-1, s.dim)  # row i * (T-1) + k
        hits = cKDTree(flat).sparse_distance_matrix(cKDTree(s.obstacle_centers),
                                                    factor * float(s.obstacle_separation.max()), output_type="ndarray")
        hits = hits[hits["v"] < factor * s.obstacle_separation[hits["j"]]]
        i, k = np.divmod(hits["i"].astype(int), pos.shape[1])
        obstacles = np.column_stack([i, hits["j"].astype(int), k + 1])
    return NearPairs(agents.astype(int).reshape(-1, 3), obstacles.astype(int).reshape(-1, 3))


def _normals(diff: np.ndarray, need: np.ndarray) -> np.ndarray | None:
    """Unit normals (K, dim) of centre differences diff (K, dim); None when a pair's centres are closer than
    COINCIDENT times its required distance need (K,)."""
    dist = np.linalg.norm(diff, axis=1)
    if np.any(dist < COINCIDENT * need):
        return None
    return diff / dist[:, None]


def _half_spaces(scenario: Scenario, maps: HorizonMaps, states: np.ndarray, pairs: NearPairs, margin: float,
                 length: float) -> tuple[sp.csr_matrix, np.ndarray] | None:
    """The half-spaces of pairs, linearized at states (N, T+1, nx), as rows m u >= rhs of the stacked controls
    u (N*T*nu,) of every agent, in units of length: (m (K+L, N*T*nu) sparse, rhs (K+L,)); None when a pair's
    centres coincide."""
    s, dim, n_u = scenario, scenario.dim, scenario.horizon * scenario.nu
    blocks, rhs = [], []
    i, j, t = pairs.agents.T
    need = np.full(len(i), s.agent_separation)
    obs_i, obs_m, obs_t = pairs.obstacles.T
    obs_need = s.obstacle_separation[obs_m]
    for kind, (a, t_, other, d) in (("agents", (i, t, states[j, t, :dim], need)),
                                   ("obstacles", (obs_i, obs_t, s.obstacle_centers[obs_m], obs_need))):
        normal = _normals(states[a, t_, :dim] - other, d)
        if normal is None:
            return None
        w = maps.control_rows(normal, t_)  # (K, T*nu): n . p(t) per control of the agent
        free = maps.drift(normal, t_, s.starts[a])  # the start's share of n . p(t)
        row0 = sum(len(r) for r in rhs)
        rows = np.repeat(np.arange(len(a)) + row0, n_u)
        blocks.append((w.ravel(), rows, (a[:, None] * n_u + np.arange(n_u)).ravel()))
        if kind == "agents":
            blocks.append((-w.ravel(), rows, (j[:, None] * n_u + np.arange(n_u)).ravel()))
            free = free - maps.drift(normal, t_, s.starts[j])
            rhs.append(d * (1 + margin) - free)
        else:
            rhs.append(d * (1 + margin) + np.einsum("kd,kd->k", normal, other) - free)
    data, rows, cols = (np.concatenate(parts) for parts in zip(*blocks, strict=True))
    keep = data != 0.0  # a step's position depends on the controls before it only
    m = sp.csr_matrix((data[keep] / length, (rows[keep], cols[keep])), shape=(pairs.size, s.n_agents * n_u))
    return m, np.concatenate(rhs) / length


class FuelLP:
    """One scenario's condensed fuel LP in HiGHS: the terminal rows x(T) = goal, fixed, and the half-space rows
    of each `solve`. Columns w+ and w- in [0, 1] per control (u = u_max (w+ - w-)), cost their sum; rows in
    units of the state scale. The optimal basis of each solve warm-starts the next: rows are matched by their
    pair, new rows enter basic, so a relinearized LP (whose rows barely move) and a solve with rows added by
    constraint generation take a few (primal) simplex iterations instead of a solve from scratch."""

    def __init__(self, scenario: Scenario, maps: HorizonMaps | None = None):
        s = self.scenario = scenario
        self.maps = horizon_maps(s) if maps is None else maps
        self.scale = state_scale(s)
        g = sp.csr_matrix(self.maps.g / self.scale[:, None] * s.u_max)  # (nx, T*nu): scaled controls -> scaled x(T)
        eq = sp.kron(sp.identity(s.n_agents, format="csr"), g, format="csr")
        self.eq = sp.hstack([eq, -eq], format="csr")  # (N*nx, 2*N*T*nu)
        self.eq_rhs = ((s.goals - s.starts @ self.maps.a_t.T) / self.scale).ravel()
        self.n_cols = self.eq.shape[1]
        self._basis: tuple | None = None  # statuses of the columns, terminal rows and half-space rows; their keys, sorted
        self.stop_at: float | None = None  # a `time.perf_counter()` reading: each solve is cut there (HiGHS's limit)
        self.iterations = 0  # simplex iterations of the last solve
        self.iteration_s = 0.0  # seconds per simplex iteration of the last simplex solve

    def solve(self, states: np.ndarray, pairs: NearPairs, margin: float = HALF_SPACE_MARGIN
              ) -> tuple[np.ndarray | None, str]:
        """The least-fuel controls (N, T, nu) with |u| <= u_max, each x(T) on its goal and the half-spaces of
        pairs linearized at states (N, T+1, nx), their required distances raised by the relative margin.
        Returns (controls or None, HiGHS's model status)."""
        s = self.scenario
        spaces = _half_spaces(s, self.maps, states, pairs, margin, float(self.scale[0]))
        if spaces is None:
            return None, "coincident"
        m, rhs = spaces
        m = sp.hstack([m, -m], format="csr") * s.u_max
        a = sp.vstack([self.eq, m], format="csc")
        lower = np.concatenate([self.eq_rhs, rhs])
        upper = np.concatenate([self.eq_rhs, np.full(len(rhs), np.inf)])
        h = highs_model(a, np.ones(self.n_cols), np.ones(self.n_cols), lower, upper)
        cold_ipm = self._basis is None and not dense_rows(s) and s.n_agents >= IPM_MIN_AGENTS
        h.setOptionValue("solver", "ipm" if cold_ipm else "simplex")  # crossover (on by default) gives the basis
        keys = _row_keys(s, pairs)
        if self._warm_start(h, keys):
            h.setOptionValue("simplex_strategy", PRIMAL_SIMPLEX)
        if self.stop_at is not None:
            room = self.stop_at - time.perf_counter() - OVERRUN_ITERATIONS * self.iteration_s
            h.setOptionValue("time_limit", max(room, LP_MIN_TIME_S))
        t_run = time.perf_counter()
        h.run()
        status, self.iterations = h.getModelStatus(), int(h.getInfo().simplex_iteration_count)
        if not cold_ipm:  # an interior-point solve counts only its crossover's simplex iterations
            self.iteration_s = (time.perf_counter() - t_run) / max(self.iterations, 1)
        if status != _core.HighsModelStatus.kOptimal:
            self._basis = None
            return None, h.modelStatusToString(status)
        basis = h.getBasis()
        rows = np.array(basis.row_status, dtype=object)
        order = np.argsort(keys, kind="stable")
        self._basis = (basis.col_status, rows[: len(self.eq_rhs)], rows[len(self.eq_rhs) :][order], keys[order])
        x = np.asarray(h.getSolution().col_value)
        w = x[: self.n_cols // 2] - x[self.n_cols // 2 :]
        return (np.clip(w, -1.0, 1.0) * s.u_max).reshape(s.n_agents, s.horizon, s.nu), h.modelStatusToString(status)

    def _warm_start(self, h, keys: np.ndarray) -> bool:
        """Give h the last solve's basis: its column statuses, the statuses of the rows whose pairs it had, the
        others basic; whether it was given. A basis whose count of basic variables no longer matches the rows (a
        nonbasic row was dropped) is not: the solve starts from scratch."""
        if self._basis is None:
            return False
        cols, eq_rows, rows, old_keys = self._basis
        basic = _core.HighsBasisStatus.kBasic
        status = np.full(len(keys), basic, dtype=object)
        where = np.minimum(np.searchsorted(old_keys, keys), max(len(old_keys) - 1, 0))
        found = old_keys[where] == keys if len(old_keys) else np.zeros(len(keys), dtype=bool)
        status[found] = rows[where[found]]
        row_status = np.concatenate([eq_rows, status])
        n_basic = int(np.sum(np.array(cols, dtype=object) == basic)) + int(np.sum(row_status == basic))
        if n_basic != len(row_status):
            return False
        b = _core.HighsBasis()
        b.col_status, b.row_status, b.valid = cols, list(row_status), True
        h.setBasis(b)
        return True


def _row_keys(scenario: Scenario, pairs: NearPairs) -> np.ndarray:
    """(K+L,) int64 codes of the half-space rows, in row order: (kind, i, j or m, t), agents' rows first."""
    s = scenario
    others = max(s.n_agents, s.n_obstacles)
    codes = [((kind * s.n_agents + rows[:, 0]) * others + rows[:, 1]) * (s.horizon + 1) + rows[:, 2]
             for kind, rows in enumerate((pairs.agents.astype(np.int64), pairs.obstacles.astype(np.int64)))]
    return np.concatenate(codes)


def linearized_lp(scenario: Scenario, states: np.ndarray, pairs: NearPairs, margin: float = HALF_SPACE_MARGIN,
                  maps: HorizonMaps | None = None) -> tuple[np.ndarray | None, str]:
    """`FuelLP.solve` once, from scratch: the least-fuel controls (N, T, nu) of the LP linearized at states
    (N, T+1, nx) with the half-spaces of pairs, or None, and HiGHS's model status."""
    return FuelLP(scenario, maps).solve(states, pairs, margin)


def _polish_round(lp: FuelLP, states: np.ndarray, buffer: float, margin: float
                  ) -> tuple[np.ndarray | None, np.ndarray | None, int, int, str]:
    """One linearization at states (N, T+1, nx): the LP's plan (states, controls), or (None, None), with the
    LPs solved, the rows of the last and its status. Pairs outside the buffer that the solution brings closer
    than their required distance join the rows (normals at states) and the LP is solved again."""
    scenario = lp.scenario
    pairs = near_pairs(scenario, states, 1 + buffer)
    for solves in range(1, CUT_ROUNDS + 2):
        controls, status = lp.solve(states, pairs, margin)
        if controls is None:
            return None, None, solves, pairs.size, status
        new = rollout(scenario, controls, lp.maps)[0]
        close = near_pairs(scenario, new, 1.0)
        grown = pairs.union(close)
        if grown.size == pairs.size:
            return new, controls, solves, pairs.size, status
        pairs = grown
    return None, None, solves, pairs.size, "pairs outside the buffer still collide"


def dense_rows(scenario: Scenario) -> bool:
    """Whether each agent has more than IPM_MAX_CONTROLS controls (a long horizon): each half-space row is then
    dense in them."""
    return scenario.horizon * scenario.nu > IPM_MAX_CONTROLS


def lp_buffer(scenario: Scenario) -> float:
    """The buffer of the pairs that get half-spaces in the LP rounds: LONG_HORIZON_BUFFER where rows are dense
    (`dense_rows`), else POLISH_BUFFER."""
    return LONG_HORIZON_BUFFER if dense_rows(scenario) else POLISH_BUFFER


def polish_plan(scenario: Scenario, states: np.ndarray, controls: np.ndarray, *, rounds: int = ROUNDS,
                buffer: float | None = None, margin: float = HALF_SPACE_MARGIN, deadline: float | None = None,
                first_round_s: float = 0.0, lp_deadline: float | None = None,
                on_plan: PlanCallback | None = None) -> PolishResult:
    """Polish the plan (states (N, T+1, nx), controls (N, T, nu)): linearize its half-spaces (pairs within
    (1 + buffer) d; None: `lp_buffer`), solve that LP exactly, and repeat at the new plan up to `rounds` times while the fuel
    drops: a round that lowers it by less than FUEL_DECREASE is discarded, one that lowers it by less than
    SETTLED is the last. deadline: a `time.perf_counter()` reading by which the rounds must have ended: a round
    starts only when the last one's duration (first_round_s, an estimate, before the first) fits before it
    (status "time_limit" when none did). lp_deadline: a reading at which a running LP is cut (HiGHS's own time
    limit; the round then fails and the best plan so far stands); None: LPs run to the end. A round's plan
    replaces the one before only when it is feasible by `evaluate` and has less fuel (any feasible plan
    replaces an infeasible given one), and then goes to on_plan (states, controls, metrics) as it is found.
    See `PolishResult`."""
    buffer = lp_buffer(scenario) if buffer is None else buffer
    lp = FuelLP(scenario)
    lp.stop_at = lp_deadline
    given = evaluate(scenario, states, controls)
    best, best_metrics, base = None, given, states
    done = solves = rows = 0
    status = "optimal"
    round_s = first_round_s
    cut = False
    capped = False
    for _ in range(rounds):
        t_round = time.perf_counter()
        if deadline is not None and t_round + round_s > deadline:
            status, cut = (status if done else "time_limit"), True
            break
        new_states, new_controls, n_solves, rows, lp_status = _polish_round(lp, base, buffer, margin)
        solves += n_solves
        round_s = time.perf_counter() - t_round
        capped = False  # unless this round lowers the fuel by more than SETTLED and is the last
        if new_states is None:
            status = status if done else lp_status
            break
        metrics = evaluate(scenario, new_states, new_controls)
        if not metrics.feasible:
            status = status if done else "the LP's plan is not feasible"
            break
        drop = (best_metrics.fuel - metrics.fuel) / best_metrics.fuel if best_metrics.fuel > 0 else 0.0
        if best_metrics.feasible and drop < FUEL_DECREASE:
            break
        settled = best_metrics.feasible and drop < SETTLED
        best, best_metrics, base = (new_states, new_controls), metrics, new_states
        done, status = done + 1, "polished"
        if on_plan is not None:
            on_plan(new_states, new_controls, metrics)
        if settled:
            break
        capped = True
    plan = best or (None, None)
    return PolishResult(*plan, given.fuel, best_metrics.fuel, done, solves, rows, status, best_metrics, cut, capped)


def polish(scenario: Scenario, states: np.ndarray, controls: np.ndarray, *, rounds: int = ROUNDS,
           buffer: float | None = None, margin: float = HALF_SPACE_MARGIN, deadline: float | None = None
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """The polished plan (states (N, T+1, nx), controls (N, T, nu)) of `polish_plan`: feasible with less fuel
    than the given plan, or None when there is none (the given plan is already the LP's optimum, a near
    pair's centres coincide, or an LP failed)."""
    result = polish_plan(scenario, states, controls, rounds=rounds, buffer=buffer, margin=margin, deadline=deadline)
    return None if result.states is None else (result.states, result.controls)
