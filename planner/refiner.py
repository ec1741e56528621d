"""Sequential convex programming (SCP) for min-fuel swarm plans, each convex subproblem a QP solved by OSQP.

Formulation (all in non-dimensional units, see `Scaling`):
    minimize   sum |u| dt  +  M * (slacks)  +  (1/2) sum_k rho_k (z_k - zbar_k)^2
    subject to exact discrete dynamics, x(0) = start, x(T) = goal (+ terminal slack),
               |u| <= u_max (u = u+ - u-, 0 <= u+-),
               nu_ijt . (p_i(t) - p_j(t)) + s_ijt >= d     for candidate close pairs (i, j, t),
               nu_imt . (p_i(t) - c_m)   + s_imt >= d_m    for candidate agent-obstacle pairs,
               |p - pbar| <= trust radius                  for positions in those rows (loop only),
with nu the unit vector between the two centers at the linearization point zbar (taken across the
relative motion when the centres nearly coincide). A half-space is an inner approximation of the keep-out
ball, so a subproblem solution with zero slack is feasible for the true problem. The slacks are exact
penalties (weight M), so an infeasible linearization still yields a step.

The cold start (no initial iterate given) is the straight line (`planner.guess.interpolation`). A convex problem
(one agent, no obstacles) starts instead from the minimum-energy transfer (`planner.guess.min_energy`), which
obeys the dynamics and meets both boundary states: the first QP starts nearer its solution (pro-1, 100 seeds,
interleaved: 0.91x the time, the same LP optimum). With collision rows the start picks the local optimum, and
the straight line's cost less fuel (pro-10, 40 seeds: 1.3 % less).

Phases:
0. Warm start only: the vertex of the given iterate (see finishing, below). Certified optimal for every agent's
   collision-free LP and clear of every keep-out zone, it is the global optimum; certified with obstacle
   half-spaces held tight, a KKT point of the problem. Either way it is returned with no QP.
   A start whose vertex or finished plan is merely clear goes straight to the final phase (3): linearized
   at a clear plan, the hard half-spaces admit it, so every final solve is feasible without a trust region.
1. A better first linearization point. For long horizons: the same scenario solved on a coarser grid
   (from the start's samples on that grid, for a warm start), its controls held over each coarse step; a
   warm start also solves the cold coarse problem and keeps the plan with less fuel (`coarse_portfolio`). Else,
   for a cold start: the collision-free optimum (one loose QP), far better than lines that cross each other.
2. SCP loop at a loose OSQP tolerance: relinearize, recentre the proximal terms (positions in collision
   rows, controls) and the trust region, solve. Converged when the slacks are below slack_tol and either
   the largest position step is below step_tol or the relative fuel change is below fuel_tol; after
   stall_iterations the tolerance tightens; a loop that stops moving with a slack left (a stationary point of
   the penalized problem) hands over to the final phase; max_iterations otherwise. Without collision rows
   there is no loop.
3. Final phase: slacks pinned to zero (hard constraints), no trust region, a lighter proximal term, a tighter
   tolerance and polishing (until a polish fails: on long horizons it always does, at a factorization each
   time); each solve is relinearized at the one before (proximal-point steps), until a
   polished solution stops moving or a feasible plan's fuel settles. Without collision rows its limit is the
   LP optimum, reached at 1e-5; with them, many cheap steps at 1e-4 reach the local optimum sooner.

Lifecycle (OSQP's own): the QP is set up once per problem with a fixed sparsity pattern; each iteration only
`update`s the collision-row values, the bounds and the linear cost, and OSQP reuses its primal and dual
iterates as the warm start. The pattern is rebuilt only if a pair outside it comes close; it then grows
with a wider buffer so that it settles in few setups, and the new setup is warm-started with the duals of
the rows the two patterns share.

Finishing makes each candidate plan exactly feasible: controls are clipped to the bound, a minimum-norm
change of the unsaturated controls lands x(T) on the goal, and the states are rolled out with the exact
dynamics. Collision rows carry a small relative margin so that these corrections rarely create overlap; where
ADMM's residuals exceed it, the minimum-norm control change that moves the overlapping pairs apart (to first
order, keeping x(T)) repairs the plan (`_repair`).
Final-phase iterates also yield vertex candidates (`_vertex`, `planner.vertex`), per agent: saturated controls at the bound; the
terminal condition and the obstacle half-spaces that are nearly tight, held tight, solved exactly on a small
subset of the largest other controls; then, where the primer vector asks for burns outside that subset,
re-solved with them (simplex-like pivots), and the tight set corrected by the half-spaces' multipliers and
violations, with the normals re-taken at the vertex. ADMM leaves a tail of tiny burns and OSQP's polishing
often fails on these degenerate LPs; the vertex removes the tail. A clear vertex whose multipliers meet the
optimality conditions, with no two agents near each other, ends the final phase: without collision rows it is
the LP optimum, usually found from the first, loose solve; with obstacles, a KKT point of the problem.
The best finished candidate is returned: feasible with least fuel, else least violation.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from functools import lru_cache

import numpy as np
import osqp
import scipy.sparse as sp

from planner.dynamics import discrete, horizon_maps
from planner.guess import controls_from_states, interpolation, min_energy
from planner.metrics import Metrics, evaluate, pair_distances, state_scale
from planner.scenario import Scenario
from planner.vertex import VertexSearch


class SolverStatus(StrEnum):
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    INFEASIBLE = "infeasible"
    ERROR = "error"


@dataclass(frozen=True)
class RefinerSettings:
    """SCP and OSQP settings; all tolerances are in non-dimensional units, so one set serves every family."""

    max_iterations: int = 40
    time_limit_s: float | None = None
    prox_weight: float = 1.0  # trust-region weight on positions that appear in collision rows
    prox_min: float = 1e-3  # small proximal weight on every variable, for a strongly convex QP
    penalty: float = 1e2  # M: exact-penalty weight on slacks
    prox_control: float = 0.05  # proximal weight on controls (non-dimensional w)
    prox_final: float = 1e-3  # proximal weight in the final phase (states and slacks)
    prox_final_control: float = 1.0  # ... on the controls, after an SCP loop (the centre is near-optimal)
    prox_convex_control: float = 0.05  # ... on the controls without collision rows (the centre is the cold start)
    # OSQP tolerances of the final proximal solves. With collision rows the limit is a local optimum and many
    # cheap inexact steps beat few exact ones (pro-10, 2 seeds: a third of the ADMM iterations, +0.2-0.3 % fuel);
    # without them it is the LP optimum, which needs the tight tolerance. At most 12 solves: the slowest pro-10
    # instances crept on to 20 for little (40 seeds, same runs: fuel +0.03 %, per-instance time 0.94x).
    final_eps: tuple[float, ...] = (1e-4,) * 12
    # Without collision rows a certified vertex usually ends the phase at the first solve, and a loose one
    # already shows the optimal support (pro-1, 40 seeds: half the ADMM iterations, the same LP optimum).
    convex_final_eps: tuple[float, ...] = (1e-3, 1e-4) + (1e-5,) * 8
    final_step_tol: float = 1e-7  # a polished final solve that moves the controls less than this ends the phase
    final_fuel_tol: float = 1e-4  # with collision rows: relative fuel change between final solves that ends the phase
    convex_fuel_tol: float = 1e-6  # ... and without collision rows
    # After a failed polish the final phase stops polishing: on pro-10 it fails every time (40 of 40 solves; di2d-10
    # 24 of 86, di2d-1 4 of 100) and costs a factorization each time (pro-10 started from the ground truth,
    # 8 seeds: 0.84x the time, the same plans; di2d-1 and di2d-10: 0.98-1.0x).
    repolish_after_failure: bool = False
    accept_polished: bool = False  # with collision rows, let the first polished final solve end the phase
    step_tol: float = 1e-2  # largest position change (units of L) that counts as converged
    fuel_tol: float = 3e-3  # relative fuel change that counts as converged
    slack_tol: float = 3e-3  # largest slack tolerated in the loop: at eps_loose, ADMM's residuals alone leave 1-2e-3
    eps_loose: float = 1e-3  # OSQP tolerance during the SCP loop
    stall_iterations: int = 15  # a loop still running after this many iterations ...
    stuck_iterations: int = 3  # ... and one that moved less than step_tol / 10 this many times in a row ends
    eps_stalled: float = 1e-4  # ... continues at this tolerance
    eps_final: float = 1e-5  # ... for `solve_subproblem`
    infeasible_slack: float = 1e-5  # a final slack above this means no feasible plan was found
    vertex_tol: float = 1e-6  # finishing: controls within this (relative to u_max) of 0 or the bound are at it
    vertex_support: int = 8  # ... and vertices on the this many largest other controls are tried
    vertex_pivots: int = 8  # ... then up to this many times, the burns the primer vector asks for are added
    vertex_near: float = 0.05  # vertices: obstacle half-spaces and controls this close (relative) to tight are tight
    collision_margin: float = 1e-3  # relative margin added to required distances
    repair_limit: float = 1e-2  # finished plans that overlap by at most this (relative) are repaired (`_repair`)
    convex_init: bool = True  # cold starts begin from the collision-free optimum of the straight line ...
    coarse_factor: int = 5  # ... or, for long horizons, from the plan on a grid this many times coarser
    coarse_min_steps: int = 10  # ... when that grid still has this many steps
    warm_coarse: bool = True  # ... and so do long-horizon warm starts, from the start's samples on that grid
    coarse_portfolio: bool = True  # ... which then also solve the cold coarse problem and keep the better plan
    certify_start: bool = True  # first try the vertex of a given start: certified optimal and clear, it is final
    clear_start_final: bool = True  # ... and a start whose exact plan is clear goes straight to the final phase
    trust_radius: float = 1.0  # loop trust region, in units of the smallest required distance
    # Pairs closer than (1 + buffer) * d in the initial iterate get rows. Fewer rows make each ADMM iteration
    # cheaper (pro-10: 0.33 ms without collision rows, 0.7 ms with the pattern of 0.5 and 1.0); 0.25 and 0.5
    # against 0.5 and 1.0, same runs: pro-10 median time 0.65-1.03x on three groups of 8-24 seeds (fuel within
    # +-0.3 %), di2d-10 cold 0.88x.
    candidate_buffer: float = 0.25
    deep_fraction: float = 0.5  # centres closer than this * d: the normal is taken across the motion
    growth_buffer: float = 0.5  # when the pattern must grow, pairs closer than (1 + this) * d join it
    osqp_max_iter: int = 4000
    polish: bool = False
    osqp_extra: dict = field(default_factory=dict)  # further OSQP settings, passed to setup as they are
    alpha: float = 1.6
    check_termination: int = 10  # OSQP checks convergence every this many ADMM iterations (its default: 25)


@dataclass
class IterationRecord:
    iteration: int
    fuel: float
    max_violation: float  # largest slack (non-dimensional), i.e. how far the linearization is from feasible
    step: float  # |z_{k+1} - z_k|_inf, non-dimensional
    osqp_iterations: int
    osqp_status: str


@dataclass
class RefineResult:
    """states: (N, T+1, nx); controls: (N, T, nu); timings in seconds."""

    status: SolverStatus
    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    iterations: int
    osqp_iterations: int
    history: list[IterationRecord]
    timings: dict[str, float]
    warm_started: bool
    message: str = ""
    setups: int = 1

    def solver_report(self) -> dict:
        """The JSON-ready solver section of a plan."""
        return {
            "status": self.status.value,
            "iterations": self.iterations,
            "osqp_iterations": self.osqp_iterations,
            "setups": self.setups,
            "solve_ms": self.timings["total_s"] * 1e3,
            "timings_s": self.timings,
            "warm_started": self.warm_started,
            "message": self.message,
            "history": [asdict(h) for h in self.history],
        }


@dataclass
class Scaling:
    """Non-dimensionalization: positions by L, velocities by V, controls by u_ref = min(u_max, V/dt), the
    acceleration that changes the velocity by V in one step (so a meaningful burn is w of order one)."""

    state: np.ndarray  # (nx,)
    length: float
    u_ref: float
    w_max: float  # u_max / u_ref >= 1

    @classmethod
    def of(cls, scenario: Scenario) -> Scaling:
        s = state_scale(scenario)
        u_ref = min(scenario.u_max, float(s[-1]) / scenario.dt)
        return cls(state=s, length=float(s[0]), u_ref=u_ref, w_max=scenario.u_max / u_ref)


@dataclass
class _Layout:
    """Indices of the decision vector z = [per agent: X (T+1, nx), W+ (T, nu), W- (T, nu), S+ (nx), S- (nx)]
    followed by one slack per collision/obstacle row."""

    n: int
    t: int
    nx: int
    nu: int
    block: int = field(init=False)

    def __post_init__(self) -> None:
        self.block = (self.t + 1) * self.nx + 2 * self.t * self.nu + 2 * self.nx

    def x(self, i, t, k):
        return i * self.block + t * self.nx + k

    def wp(self, i, t, k):
        return i * self.block + (self.t + 1) * self.nx + t * self.nu + k

    def wm(self, i, t, k):
        return self.wp(i, t, k) + self.t * self.nu

    def sp(self, i, k):
        return i * self.block + (self.t + 1) * self.nx + 2 * self.t * self.nu + k

    def sm(self, i, k):
        return self.sp(i, k) + self.nx

    @property
    def n_core(self) -> int:
        return self.n * self.block


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """(K, d) unit vectors perpendicular to the rows of v (any unit vector where a row is zero)."""
    k, d = v.shape
    out = np.zeros((k, d))
    if d == 2:
        out[:, 0], out[:, 1] = -v[:, 1], v[:, 0]
    else:
        out = np.cross(v, np.array([0.0, 0.0, 1.0]))
        flat = np.linalg.norm(out, axis=1) < 1e-12 * np.maximum(np.linalg.norm(v, axis=1), 1e-300)
        out[flat] = np.cross(v[flat], np.array([1.0, 0.0, 0.0]))
    zero = np.linalg.norm(out, axis=1) < 1e-300
    out[zero] = np.eye(d)[0]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


@dataclass(frozen=True)
class _CorePattern:
    """Sparsity of the rows that never change, for one problem shape: entries (rows, cols), the index of each
    entry's value in [1, -1, -A_s (row-major), -B_s, B_s] (`source`), the row count, and the columns of the
    controls w+- and of the terminal slacks."""

    rows: np.ndarray
    cols: np.ndarray
    source: np.ndarray
    n_rows: int
    w_cols: np.ndarray
    slack_cols: np.ndarray


@lru_cache(maxsize=64)
def _core_pattern(n: int, t: int, nx: int, nu: int, a_nonzero: bytes, b_nonzero: bytes) -> _CorePattern:
    """The `_CorePattern` of n agents over t steps; a_nonzero, b_nonzero: the nonzero masks of A (nx, nx) and
    B (nx, nu) as bytes (scaling never changes them)."""
    lay = _Layout(n, t, nx, nu)
    a_nz = np.frombuffer(a_nonzero, dtype=bool).reshape(nx, nx)
    b_nz = np.frombuffer(b_nonzero, dtype=bool).reshape(nx, nu)
    rows, cols, src = [], [], []
    ii, tt, kk = np.meshgrid(np.arange(n), np.arange(t), np.arange(nx), indexing="ij")
    k_flat = kk.ravel()
    dyn_rows = (ii * t * nx + tt * nx + kk).ravel()
    # x(t+1) - A x(t) - B (w+ - w-) = 0
    rows.append(dyn_rows)
    cols.append(lay.x(ii, tt + 1, kk).ravel())
    src.append(np.zeros(dyn_rows.size, dtype=int))
    for j in range(nx):
        mask = a_nz[k_flat, j]
        rows.append(dyn_rows[mask])
        cols.append(lay.x(ii, tt, j).ravel()[mask])
        src.append(2 + k_flat[mask] * nx + j)
    for m in range(nu):
        mask = b_nz[k_flat, m]
        for offset, fn in ((2 + nx * nx, lay.wp), (2 + nx * nx + nx * nu, lay.wm)):
            rows.append(dyn_rows[mask])
            cols.append(fn(ii, tt, m).ravel()[mask])
            src.append(offset + k_flat[mask] * nu + m)
    r = n * t * nx
    # boundary: x(0) = start, x(T) - s+ + s- = goal
    i2, k2 = np.meshgrid(np.arange(n), np.arange(nx), indexing="ij")
    b0 = r + (i2 * nx + k2).ravel()
    rows.append(b0)
    cols.append(lay.x(i2, 0, k2).ravel())
    src.append(np.zeros(b0.size, dtype=int))
    r += n * nx
    bt = r + (i2 * nx + k2).ravel()
    for c, v in ((lay.x(i2, t, k2), 0), (lay.sp(i2, k2), 1), (lay.sm(i2, k2), 0)):
        rows.append(bt)
        cols.append(c.ravel())
        src.append(np.full(bt.size, v))
    r += n * nx
    # bounds: 0 <= w+- <= w_max, s+- >= 0
    i3, t3, m3 = np.meshgrid(np.arange(n), np.arange(t), np.arange(nu), indexing="ij")
    w_cols = np.concatenate([lay.wp(i3, t3, m3).ravel(), lay.wm(i3, t3, m3).ravel()])
    slack_cols = np.concatenate([lay.sp(i2, k2).ravel(), lay.sm(i2, k2).ravel()])
    bound_cols = np.concatenate([w_cols, slack_cols])
    rows.append(r + np.arange(bound_cols.size))
    cols.append(bound_cols)
    src.append(np.zeros(bound_cols.size, dtype=int))
    r += bound_cols.size
    out = _CorePattern(np.concatenate(rows), np.concatenate(cols), np.concatenate(src), r, w_cols, slack_cols)
    for a in (out.rows, out.cols, out.source, out.w_cols, out.slack_cols):
        a.setflags(write=False)
    return out


def _csc_layout(rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSC (indptr, indices, order) of the entries (rows, cols): the data of entry values v is v[order]."""
    # Unique ids as data, so that the CSC order of every entry is known (explicit zeros survive).
    ids = np.arange(rows.size, dtype=float) + 1.0
    a = sp.csc_matrix((ids, (rows, cols)), shape=(n_rows, n_cols))
    return a.indptr, a.indices, a.data.astype(np.int64) - 1


@lru_cache(maxsize=64)
def _core_csc(n: int, t: int, nx: int, nu: int, a_nonzero: bytes, b_nonzero: bytes
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_csc_layout` of the `_core_pattern` of this shape, read-only."""
    pattern = _core_pattern(n, t, nx, nu, a_nonzero, b_nonzero)
    n_var = _Layout(n, t, nx, nu).n_core
    out = _csc_layout(pattern.rows, pattern.cols, pattern.n_rows, n_var)
    for a in out:
        a.setflags(write=False)
    return out


class Refiner:
    """SCP refiner for one scenario. Build once; call `refine` with any initial iterate."""

    def __init__(self, scenario: Scenario, settings: RefinerSettings | None = None):
        self.scenario = scenario
        self.settings = settings or RefinerSettings()
        self.a, self.b = discrete(scenario)
        self.scaling = Scaling.of(scenario)
        sc = self.scaling.state
        self.a_s = self.a * sc[None, :] / sc[:, None]  # D^-1 A D
        self.b_s = self.b * self.scaling.u_ref / sc[:, None]  # D^-1 B u_ref
        self.lay = _Layout(scenario.n_agents, scenario.horizon, scenario.nx, scenario.nu)
        maps = horizon_maps(scenario)
        self._maps = maps
        self._g, self._a_t, self._gamma = maps.g, maps.a_t, maps.gamma
        self.d_agent = scenario.agent_separation / self.scaling.length
        self.d_obs = scenario.obstacle_separation / self.scaling.length
        self.obs_c = scenario.obstacle_centers / self.scaling.length
        required = ([self.d_agent] if scenario.n_agents > 1 else []) + list(self.d_obs)
        self._d_min = float(min(required, default=1.0))
        self._vertices = VertexSearch(scenario, self.settings, maps, self.scaling.state, self.scaling.length)
        self._held_tight = False  # whether the last vertex held an obstacle half-space tight
        self._margin = self.settings.collision_margin  # relative margin on required distances (`_final_phase` widens it)
        self._deadline, self._late = None, False  # `refine` sets the time limit's deadline
        self._build_core()

    # ---------- problem data ----------

    def _build_core(self) -> None:
        """Rows that never change: dynamics, boundary, bounds; the linear fuel cost. The sparsity pattern is
        shared by every scenario of the same shape (`_core_pattern`); only the values and bounds are its own."""
        s, lay = self.scenario, self.lay
        n, t, nx, nu = lay.n, lay.t, lay.nx, lay.nu
        self._shape = (n, t, nx, nu, (self.a_s != 0).tobytes(), (self.b_s != 0).tobytes())  # the pattern's key
        pattern = _core_pattern(*self._shape)
        # The values, by the pattern's `source` index into [1, -1, -A_s, -B_s, B_s].
        table = np.concatenate([[1.0, -1.0], -self.a_s.ravel(), -self.b_s.ravel(), self.b_s.ravel()])
        self._core = (pattern.rows, pattern.cols, table[pattern.source])
        self._core_rows = pattern.n_rows
        start_s = (s.starts / self.scaling.state).ravel()
        goal_s = (s.goals / self.scaling.state).ravel()
        n_dyn, n_w, n_slack = n * t * nx, 2 * n * t * nu, 2 * n * nx
        self._core_lo = np.concatenate([np.zeros(n_dyn), start_s, goal_s, np.zeros(n_w + n_slack)])
        self._core_hi = np.concatenate([np.zeros(n_dyn), start_s, goal_s, np.full(n_w, self.scaling.w_max),
                                        np.full(n_slack, np.inf)])
        q = np.zeros(lay.n_core)
        q[pattern.w_cols] = 1.0  # fuel in units of u_ref * dt
        q[pattern.slack_cols] = self.settings.penalty
        self._q_core = q
        self._w_cols = pattern.w_cols
        self._term_slack_cols = pattern.slack_cols

    def _positions(self, z: np.ndarray) -> np.ndarray:
        """(N, T+1, dim) scaled positions in z."""
        lay = self.lay
        x = z[: lay.n_core].reshape(lay.n, lay.block)[:, : (lay.t + 1) * lay.nx]
        return x.reshape(lay.n, lay.t + 1, lay.nx)[:, :, : self.scenario.dim]

    def _close_pairs(self, z: np.ndarray, factor: float) -> tuple[set, set]:
        """Agent pairs (i, j, t) and agent-obstacle pairs (i, m, t), 0 < t < T, closer than factor * d."""
        pos = self._positions(z)
        pairs, obs = set(), set()
        n = self.lay.n
        if n > 1:
            iu, ju = np.triu_indices(n, 1)
            dist = np.linalg.norm(pos[iu] - pos[ju], axis=-1)[:, 1:-1]  # (P, T-1)
            p_idx, t_idx = np.nonzero(dist < factor * self.d_agent)
            pairs = {(int(iu[p]), int(ju[p]), int(t + 1)) for p, t in zip(p_idx, t_idx, strict=True)}
        if self.scenario.n_obstacles:
            diff = pos[:, None, 1:-1] - self.obs_c[None, :, None, :]
            dist = np.linalg.norm(diff, axis=-1)  # (N, M, T-1)
            i_idx, m_idx, t_idx = np.nonzero(dist < factor * self.d_obs[None, :, None])
            obs = {(int(i), int(m), int(t + 1)) for i, m, t in zip(i_idx, m_idx, t_idx, strict=True)}
        return pairs, obs

    def _normals(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals (K, dim) of the candidate rows at iterate z, agent pairs then obstacles."""
        pos = self._positions(z)
        dim = self.scenario.dim
        out = []
        for kind, arr in (("pair", self._pairs), ("obs", self._obs)):
            if len(arr) == 0:
                out.append(np.zeros((0, dim)))
                continue
            i, j, t = arr.T
            if kind == "pair":
                diff = pos[i, t] - pos[j, t]
                motion = (self.scenario.goals[i, :dim] - self.scenario.starts[i, :dim]) - (
                    self.scenario.goals[j, :dim] - self.scenario.starts[j, :dim]
                )
            else:
                diff = pos[i, t] - self.obs_c[j]
                motion = self.scenario.goals[i, :dim] - self.scenario.starts[i, :dim]
            need = self.d_agent if kind == "pair" else self.d_obs[j]
            deep = np.linalg.norm(diff, axis=1) < self.settings.deep_fraction * need
            if deep.any():
                # A path straight through an obstacle or another agent: normals along the motion would push
                # steps before and after the crossing to opposite sides (an infeasible linearization). Step
                # aside instead: keep only the offset across the relative motion, the same side at every step.
                m = motion[deep] / np.maximum(np.linalg.norm(motion[deep], axis=1, keepdims=True), 1e-300)
                across = diff[deep] - np.einsum("kd,kd->k", diff[deep], m)[:, None] * m
                flat = np.linalg.norm(across, axis=1) < 1e-9
                across[flat] = _perpendicular(motion[deep][flat])
                diff[deep] = across
            out.append(diff / np.linalg.norm(diff, axis=1, keepdims=True))
        return out[0], out[1]

    def _setup(self, z: np.ndarray, carry: tuple | None = None) -> None:
        """(Re)build the QP with the current candidate pattern and set up OSQP, warm-started at z and, given the
        previous pattern's `_dual_carry`, at its duals on the rows the two patterns share."""
        lay, dim = self.lay, self.scenario.dim
        n_pairs, n_obs = len(self._pairs), len(self._obs)
        k_rows = n_pairs + n_obs
        n_var = lay.n_core + k_rows
        rows, cols, vals = [self._core[0]], [self._core[1]], [self._core[2]]
        r0 = self._core_rows
        # collision rows: one entry per position component of each agent, plus the slack
        coll_r, coll_c = [], []
        if n_pairs:
            i, j, t = self._pairs.T
            for k in range(dim):
                coll_r += [np.arange(n_pairs), np.arange(n_pairs)]
                coll_c += [lay.x(i, t, k), lay.x(j, t, k)]
        if n_obs:
            i, m, t = self._obs.T
            for k in range(dim):
                coll_r.append(n_pairs + np.arange(n_obs))
                coll_c.append(lay.x(i, t, k))
        coll_r.append(np.arange(k_rows))
        coll_c.append(lay.n_core + np.arange(k_rows))
        coll_r = np.concatenate(coll_r).astype(int)
        coll_c = np.concatenate(coll_c).astype(int)
        n_coll_entries = coll_r.size
        # slack bound rows s >= 0, then trust-region rows on the positions that appear in collision rows
        tr_cols = np.unique(coll_c[coll_c < lay.n_core])
        self._tr_cols = tr_cols
        rows += [r0 + coll_r, r0 + k_rows + np.arange(k_rows), r0 + 2 * k_rows + np.arange(tr_cols.size)]
        cols += [coll_c, lay.n_core + np.arange(k_rows), tr_cols]
        vals += [np.ones(n_coll_entries), np.ones(k_rows), np.ones(tr_cols.size)]
        n_rows = r0 + 2 * k_rows + tr_cols.size
        if k_rows:
            indptr, indices, order = _csc_layout(np.concatenate(rows), np.concatenate(cols), n_rows, n_var)
        else:  # the core alone: its layout is shared by every scenario of this shape
            indptr, indices, order = _core_csc(*self._shape)
        position = np.empty_like(order)
        position[order] = np.arange(order.size)  # entry id -> CSC position
        self._coll_pos = position[self._core[0].size : self._core[0].size + n_coll_entries]
        self._k_rows = k_rows

        coll_vals, coll_lo = self._collision_values(z)
        data = np.concatenate(vals)
        data[self._core[0].size : self._core[0].size + n_coll_entries] = coll_vals
        a_csc = sp.csc_matrix((data[order], indices, indptr), shape=(n_rows, n_var))
        self._hi = np.concatenate([self._core_hi, np.full(2 * k_rows, np.inf)])
        lo, hi = self._bounds(z, coll_lo, final=False)
        n_term = 2 * lay.n * lay.nx  # s+- bound rows close the core block
        self._slack_rows = np.concatenate([np.arange(r0 - n_term, r0), r0 + k_rows + np.arange(k_rows)])
        rho = np.full(n_var, self.settings.prox_min)
        rho[self._w_cols] = self.settings.prox_control
        pos_cols = coll_c[coll_c < lay.n_core]
        rho[pos_cols] = self.settings.prox_weight
        self._rho = self._rho_now = rho
        p = sp.csc_matrix((rho, np.arange(n_var), np.arange(n_var + 1)), shape=(n_var, n_var))  # diagonal
        self._q_lin = np.concatenate([self._q_core, np.full(k_rows, self.settings.penalty)])
        self._qp = osqp.OSQP(algebra="builtin")  # named: the default probes (and fails to import) CUDA and MKL
        self._qp.setup(
            p,
            self._q_lin - rho * z,
            a_csc,
            lo,
            hi,
            verbose=False,
            eps_abs=self.settings.eps_loose,
            eps_rel=self.settings.eps_loose,
            scaled_termination=False,
            max_iter=self.settings.osqp_max_iter,
            polishing=self.settings.polish,
            check_dualgap=False,
            warm_starting=True,
            alpha=self.settings.alpha,
            check_termination=self.settings.check_termination,
            **self.settings.osqp_extra,
        )
        if carry is not None:
            self._qp.warm_start(x=z, y=self._carried_duals(carry, n_rows))
        else:
            self._qp.warm_start(x=z)
        self._y = None  # no solution of this QP yet
        self._setups += 1

    def _solve(self):
        """One OSQP solve, counted; its duals are kept for a later setup (`_dual_carry`)."""
        res = self._qp.solve(raise_error=False)
        self._y = res.y if res.y is not None and np.all(np.isfinite(res.y)) else None
        self._osqp_total += res.info.iter
        return res

    def _row_index(self) -> dict:
        """Collision-row position of each candidate pair, keyed ("p", i, j, t) or ("o", i, m, t)."""
        keys = [("p", *p) for p in self._pairs.tolist()] + [("o", *o) for o in self._obs.tolist()]
        return {key: n for n, key in enumerate(keys)}

    def _carry_rows(self, old: np.ndarray, old_index: dict) -> np.ndarray:
        """Per collision row of the current pattern, the value `old` had on the same pair in the pattern that
        `old_index` (a `_row_index`) described; zero for pairs new to the pattern."""
        src = np.array([old_index.get(key, -1) for key in self._row_index()], dtype=int)
        out = np.zeros(src.size)
        out[src >= 0] = old[src[src >= 0]]
        return out

    def _dual_carry(self) -> tuple | None:
        """What a new setup needs to keep the duals of the last solve: (y, row index, trust-region columns)."""
        return None if self._y is None else (self._y, self._row_index(), self._tr_cols)

    def _carried_duals(self, carry: tuple, n_rows: int) -> np.ndarray:
        """Duals for the new rows: the core rows' as they were; collision, slack-bound and trust-region rows by
        their pair or column; zero for the rows that are new. Saves ADMM the iterations to rebuild them."""
        y_old, old_index, old_tr = carry
        r0, k, k_old = self._core_rows, self._k_rows, len(old_index)
        y = np.zeros(n_rows)
        y[:r0] = y_old[:r0]
        y[r0 : r0 + k] = self._carry_rows(y_old[r0 : r0 + k_old], old_index)
        y[r0 + k : r0 + 2 * k] = self._carry_rows(y_old[r0 + k_old : r0 + 2 * k_old], old_index)
        tr_pos = {c: n for n, c in enumerate(old_tr.tolist())}
        src = np.array([tr_pos.get(c, -1) for c in self._tr_cols.tolist()], dtype=int)
        have = np.flatnonzero(src >= 0)
        y[r0 + 2 * k + have] = y_old[r0 + 2 * k_old + src[have]]
        return y

    def _collision_values(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values of the collision entries (in `_coll_r/_coll_c` order) and the rows' lower bounds at z."""
        nu_p, nu_o = self._normals(z)
        dim = self.scenario.dim
        n_pairs, n_obs = len(self._pairs), len(self._obs)
        vals = []
        for k in range(dim):
            if n_pairs:
                vals += [nu_p[:, k], -nu_p[:, k]]
        for k in range(dim):
            if n_obs:
                vals.append(nu_o[:, k])
        vals.append(np.ones(self._k_rows))
        margin = 1 + self._margin
        lo_pairs = np.full(n_pairs, self.d_agent * margin)
        if n_obs:
            m = self._obs[:, 1]
            lo_obs = self.d_obs[m] * margin + np.einsum("kd,kd->k", nu_o, self.obs_c[m])
        else:
            lo_obs = np.zeros(0)
        return np.concatenate(vals) if vals else np.zeros(0), np.concatenate([lo_pairs, lo_obs])

    # ---------- iterate conversion ----------

    def _to_z(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        lay = self.lay
        z = np.zeros(lay.n_core)
        blocks = z.reshape(lay.n, lay.block)
        xs = states / self.scaling.state
        w = controls / self.scaling.u_ref
        nxs = (lay.t + 1) * lay.nx
        nw = lay.t * lay.nu
        blocks[:, :nxs] = xs.reshape(lay.n, -1)
        blocks[:, nxs : nxs + nw] = np.maximum(w, 0).reshape(lay.n, -1)
        blocks[:, nxs + nw : nxs + 2 * nw] = np.maximum(-w, 0).reshape(lay.n, -1)
        return z

    def _from_z(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lay = self.lay
        blocks = z[: lay.n_core].reshape(lay.n, lay.block)
        nxs = (lay.t + 1) * lay.nx
        nw = lay.t * lay.nu
        states = blocks[:, :nxs].reshape(lay.n, lay.t + 1, lay.nx) * self.scaling.state
        w = blocks[:, nxs : nxs + nw] - blocks[:, nxs + nw : nxs + 2 * nw]
        return states, w.reshape(lay.n, lay.t, lay.nu) * self.scaling.u_ref

    def _fuel(self, z: np.ndarray) -> float:
        return float(z[self._w_cols].sum() * self.scaling.u_ref * self.scenario.dt)

    def _max_slack(self, z: np.ndarray) -> float:
        slacks = np.concatenate([z[self._term_slack_cols], z[self.lay.n_core :]])
        return float(np.maximum(slacks, 0).max(initial=0.0))

    # ---------- SCP ----------

    def refine(self, states: np.ndarray | None = None, controls: np.ndarray | None = None) -> RefineResult:
        """Run SCP from (states (N, T+1, nx), controls (N, T, nu)); the cold start when None."""
        t_start = time.perf_counter()
        cfg = self.settings
        warm = states is not None
        convex = self.scenario.n_agents == 1 and self.scenario.n_obstacles == 0  # no collision rows, ever
        if states is None:
            states, controls = (min_energy if convex else interpolation)(self.scenario)
        elif controls is None:
            controls = controls_from_states(self.scenario, states)
        z = self._to_z(np.asarray(states, float), np.asarray(controls, float))
        self._setups, self._osqp_total, self._history = 0, 0, []
        self._y = None
        self._margin = cfg.collision_margin
        self._deadline = None if cfg.time_limit_s is None else t_start + cfg.time_limit_s
        self._late = False  # whether the final phase stopped at the deadline
        clear = None  # a warm start's exact plan, clear of every keep-out zone
        if warm and cfg.certify_start:  # (the straight line's burns at every step are a vertex by chance only)
            vertex, certified = self._vertex(z)
            if vertex is not None and (plan := self._scored(vertex))[2].feasible:
                if certified:
                    # Each agent's LP is solved exactly, the plan is clear of everything, and the multipliers
                    # certify it: with no obstacle half-space held tight, no constraint left out binds, so this
                    # is the global optimum; with some, a KKT point (what SCP converges to). No QP is needed.
                    # A good network guess often is one (pro-1: 38 of 40 guesses, di2d-1: 23 of 40).
                    message = ("the initial iterate's vertex is a certified KKT point (a local optimum)"
                               if self._held_tight else "the initial iterate's vertex is the certified optimum")
                    return self._result(SolverStatus.CONVERGED, message, [plan], t_start, 0.0, 0.0, warm)
                clear = plan
            if clear is None and cfg.clear_start_final and (plan := self._candidate(z))[2].feasible:
                clear = plan
        final_only = clear is not None and cfg.clear_start_final
        if final_only:
            z = self._to_z(clear[0], clear[1])
        elif not convex:
            z = self._first_iterate(z, np.asarray(states, float) if warm else None)
        z = self._start_pattern(z)
        t_setup = time.perf_counter() - t_start
        if final_only:
            # Linearized at a clear plan, the final phase's hard half-spaces admit that plan, so every solve
            # is feasible and no trust-region loop is needed (di2d-1: half of the network guesses).
            status, message = SolverStatus.CONVERGED, "the start was clear: final phase only"
        else:
            status, message, z = self._loop(z, t_start)
        candidates = self._final_phase(z, warm) if status != SolverStatus.ERROR else [self._candidate(z)]
        if self._late and status == SolverStatus.CONVERGED:
            status, message = SolverStatus.TIME_LIMIT, f"final phase stopped after {cfg.time_limit_s} s"
        t_solve = time.perf_counter() - t_start - t_setup
        return self._result(status, message, candidates, t_start, t_setup, t_solve, warm)

    def _first_iterate(self, z: np.ndarray, states: np.ndarray | None = None) -> np.ndarray:
        """A better first linearization point than z (core variables): for long horizons the plan on a coarser
        grid, refined from the samples of `states` (a warm start) when given; else, for a cold start, the
        collision-free optimum."""
        cfg = self.settings
        portfolio = states is not None and cfg.coarse_portfolio
        coarse = self._coarse_start(states, 0.25 if portfolio else 0.5) if states is None or cfg.warm_coarse else None
        origin = "the start" if states is not None else "the straight line"
        paid = 0 if coarse is None else coarse.osqp_iterations  # ADMM iterations of every coarse solve
        if coarse is not None and portfolio:
            # A guess can lead to a worse local optimum than the straight line (pro-10: 4 % more fuel), and the
            # coarse plans' fuels rank the fine optima they lead to (in the same order on 12 of 12 pro-10 test
            # instances): solve the cold coarse problem too and keep the better plan.
            cold = self._coarse_start(None, 0.25)
            if cold is not None:
                paid += cold.osqp_iterations
                if cold.metrics.fuel < coarse.metrics.fuel:
                    coarse, origin = cold, "the straight line (it beat the start's)"
        if coarse is not None:
            # Its controls, held over each coarse step, are an exact plan on this grid and a near-optimal start
            # (pro-10, 12 cold seeds: about 0.6x the time of the collision-free start, fuel 0.99x).
            u = np.repeat(coarse.controls, cfg.coarse_factor, axis=1).reshape(self.lay.n, -1)
            self._osqp_total += paid
            self._history.append(IterationRecord(0, coarse.metrics.fuel, float("nan"), float("nan"), paid,
                                                 f"coarse start from {origin}: T={coarse.controls.shape[1]}, "
                                                 f"{coarse.iterations} iterations, {coarse.status.value}"))
            return self._to_z(*self._rollout(u))
        if states is not None:
            return z  # a warm start is a better point than the collision-free optimum
        if cfg.convex_init:
            # The collision-free optimum (one loose QP): lines that cross each other linearize badly.
            self._pairs = self._obs = np.zeros((0, 3), dtype=int)
            self._setup(z)
            res = self._solve()
            if res.x is not None and np.all(np.isfinite(res.x)):
                return res.x[: self.lay.n_core]
        return z

    def _loop(self, z: np.ndarray, t_start: float) -> tuple[SolverStatus, str, np.ndarray]:
        """The SCP loop at the loose tolerance (no loop without collision rows): (status, message, last iterate)."""
        cfg = self.settings
        fuel_prev = np.inf
        stuck = 0  # consecutive loop iterations that moved less than step_tol / 10
        for it in range(1, cfg.max_iterations + 1 if self._k_rows else 1):
            if cfg.time_limit_s is not None and time.perf_counter() - t_start > cfg.time_limit_s:
                return SolverStatus.TIME_LIMIT, f"stopped after {cfg.time_limit_s} s", z
            res = self._solve()
            if res.x is None or not np.all(np.isfinite(res.x)):
                return SolverStatus.ERROR, f"OSQP returned no solution ({res.info.status})", z
            step = float(np.abs(self._positions(res.x) - self._positions(z)).max())
            z = res.x
            fuel, slack = self._fuel(z), self._max_slack(z)
            self._history.append(IterationRecord(it, fuel, slack, step, res.info.iter, res.info.status))
            converged = slack <= cfg.slack_tol and (
                step <= cfg.step_tol or abs(fuel - fuel_prev) <= cfg.fuel_tol * max(abs(fuel), 1e-12)
            )
            fuel_prev = fuel
            # A loop that stops moving with its slack still above slack_tol sits at a stationary point of the
            # penalized problem: leave it to the final phase, whose hard constraints decide feasibility.
            stuck = stuck + 1 if step <= 0.1 * cfg.step_tol else 0
            z, grown = self._grow_if_close(z)  # pairs that came close outside the pattern force a new setup
            if not grown:
                if converged:
                    return SolverStatus.CONVERGED, "", z
                if stuck >= cfg.stuck_iterations:
                    return SolverStatus.CONVERGED, f"SCP loop stalled at slack {slack:.2g}; the final phase took over", z
                self._relinearize(z)
            if it == cfg.stall_iterations:
                # ADMM jitter at the loose tolerance keeps this loop from settling: tighten it.
                self._qp.update_settings(eps_abs=cfg.eps_stalled, eps_rel=cfg.eps_stalled)
        return (SolverStatus.MAX_ITERATIONS if self._k_rows else SolverStatus.CONVERGED), "", z

    def _final_phase(self, z: np.ndarray, warm: bool) -> list:
        """Proximal-point solves with a light proximal term on the controls, a tighter tolerance and polishing,
        until a solution stops moving or the fuel of consecutive feasible plans settles; its fixed point is the
        optimum of the convex problem (the LP optimum without collision rows). Returns the finished
        candidates (states, controls, metrics)."""
        cfg = self.settings
        # extra: vertex plans, which never steer the stopping rules. A convex cold start is no
        # candidate: the final solves start from it.
        candidates = [self._candidate(z)] if self._k_rows or warm else []
        extra = []
        final_eps = cfg.final_eps if self._k_rows else cfg.convex_final_eps
        grown = True  # the final weights go in at the first solve and after every new setup
        vertex_of = None  # the iterate whose vertex was last tried
        polish_ok = True  # (`repolish_after_failure`)
        for eps in final_eps:
            if self._deadline is not None and time.perf_counter() > self._deadline and (candidates or extra):
                self._late = True  # the time limit binds here too, once there is a plan to return
                break
            # Polishing costs a factorization; a loose first convex solve only shows the vertex its support.
            self._qp.update_settings(eps_abs=eps, eps_rel=eps, polishing=eps < 1e-3 and polish_ok)
            self._relinearize(z, final=True, rho=self._final_rho() if grown else None)
            res = self._solve()
            if res.x is None or not np.all(np.isfinite(res.x)):
                break
            step = float(np.abs(res.x[self._w_cols] - z[self._w_cols]).max())
            polish_ok = polish_ok and (res.info.status_polish != -1 or cfg.repolish_after_failure)
            # Free of the trust region, a pair outside the pattern can come close: give it rows too.
            z, grown = self._grow_if_close(res.x)
            self._history.append(IterationRecord(len(self._history) + 1, self._fuel(z), self._max_slack(z), step,
                                                 res.info.iter,
                                                 f"{res.info.status} (final, polish {res.info.status_polish})"))
            if self._may_certify(self._positions(z)):
                vertex, certified = self._vertex(z)
                vertex_of = z
                if vertex is not None:
                    extra.append(self._scored(vertex))
                    if certified and extra[-1][2].feasible:
                        # Certified by its multipliers: the LP optimum without collision rows (no candidate can
                        # beat it), else a KKT point of the problem, the fixed point of these solves.
                        break
            candidates.append(self._candidate(z))
            if grown:
                continue  # the new rows have not been solved with yet
            if res.info.status_polish == 1 and (
                step <= cfg.final_step_tol * self.scaling.w_max or (self._k_rows and cfg.accept_polished)
            ):
                break
            prev, last = candidates[-2][2] if len(candidates) > 1 else None, candidates[-1][2]
            fuel_tol = cfg.final_fuel_tol if self._k_rows else cfg.convex_fuel_tol
            if prev and prev.feasible and last.feasible and abs(prev.fuel - last.fuel) <= fuel_tol * last.fuel:
                break  # a feasible plan whose fuel has stopped moving is final
        if self._k_rows and vertex_of is not z:
            vertex, _ = self._vertex(z)
            if vertex is not None:
                extra.append(self._scored(vertex))
        candidates = candidates + extra or [self._candidate(z)]
        if self._k_rows and not any(c[2].feasible for c in candidates):
            # ADMM residuals exceeded the margin: one more solve about the best candidate, wider margin.
            best = min(candidates, key=lambda c: c[2].relative_violations.max())
            zb = np.concatenate([self._to_z(best[0], best[1]), np.zeros(self._k_rows)])
            self._margin = 10 * cfg.collision_margin
            self._qp.update_settings(eps_abs=cfg.eps_final, eps_rel=cfg.eps_final, polishing=True)
            self._relinearize(zb, final=True)
            res = self._solve()
            if res.x is not None and np.all(np.isfinite(res.x)):
                candidates.append(self._candidate(res.x))
                self._history.append(IterationRecord(len(self._history) + 1, self._fuel(res.x),
                                                     self._max_slack(res.x), float("nan"), res.info.iter,
                                                     f"{res.info.status} (repair, wider margin)"))
        return candidates

    def _result(self, status: SolverStatus, message: str, candidates: list, t_start: float, t_setup: float,
                t_solve: float, warm: bool) -> RefineResult:
        """The result of the best finished candidate: feasible and least fuel, else least violation."""
        final_states, final_controls, metrics = min(
            candidates, key=lambda c: (not c[2].feasible, c[2].fuel if c[2].feasible else c[2].relative_violations.max())
        )
        if status != SolverStatus.ERROR and not metrics.feasible:
            status = SolverStatus.INFEASIBLE
            message = "; ".join(
                filter(None, [message, f"no feasible plan found: largest relative violation "
                                       f"{metrics.relative_violations.max():.3g}"])
            )
        total = time.perf_counter() - t_start
        return RefineResult(
            status=status,
            states=final_states,
            controls=final_controls,
            metrics=metrics,
            iterations=len(self._history),
            osqp_iterations=self._osqp_total,
            history=self._history,
            timings={"setup_s": t_setup, "solve_s": t_solve, "finish_s": total - t_setup - t_solve, "total_s": total},
            warm_started=warm,
            message=message,
            setups=self._setups,
        )

    def solve_subproblem(self, states: np.ndarray, controls: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """The convex subproblem linearized at (states, controls), with hard constraints and the proximal
        term nearly off, solved once by OSQP (polished). For cross-checks against a reference formulation.
        Returns (fuel, states, controls) of the QP solution; the candidate rows are in `pairs`/`obstacle_pairs`."""
        self._setups, self._osqp_total, self._history = 0, 0, []
        self._y = None
        self._margin = self.settings.collision_margin
        z = self._to_z(np.asarray(states, float), np.asarray(controls, float))
        z = self._start_pattern(z)
        self._relinearize(z, final=True, rho=self._final_rho())
        for eps in (self.settings.eps_final, 1e-7, 1e-9):  # tighten until polishing succeeds
            self._qp.update_settings(eps_abs=eps, eps_rel=eps, polishing=True, max_iter=20000)
            res = self._solve()
            if res.info.status_polish == 1:
                break
        x, u = self._from_z(res.x)
        return self._fuel(res.x), x, u

    @property
    def pairs(self) -> np.ndarray:
        """(K, 3) candidate agent pairs (i, j, t) of the current pattern."""
        return self._pairs

    @property
    def obstacle_pairs(self) -> np.ndarray:
        """(K, 3) candidate agent-obstacle pairs (i, m, t) of the current pattern."""
        return self._obs

    def _bounds(self, z: np.ndarray, coll_lo: np.ndarray, final: bool) -> tuple[np.ndarray, np.ndarray]:
        """Row bounds at iterate z. In the loop: slacks >= 0 and a box trust region of half-width
        trust_radius * (smallest required distance) on the positions in collision rows. In the final
        phase: slacks pinned to zero (hard constraints) and no trust region."""
        radius = np.inf if final else self.settings.trust_radius * self._d_min
        centre = z[self._tr_cols]
        lo = np.concatenate([self._core_lo, coll_lo, np.zeros(self._k_rows), centre - radius])
        hi = np.concatenate([self._hi, centre + radius])
        if final:
            hi[self._slack_rows] = 0.0
        return lo, hi

    def _candidate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, Metrics]:
        """The finished plan of QP iterate z, scored; where ADMM's residuals left a small overlap, repaired."""
        plan = self._finish(z)
        scored = self._scored(plan)
        rel = scored[2].relative_violations
        if not scored[2].feasible and max(rel.collision, rel.obstacle) <= self.settings.repair_limit:
            for _ in range(3):  # a repair can nudge a pair that was just clear: repeat on what is left
                plan = self._repair(*plan)
                if plan is None:
                    break
                if (fixed := self._scored(plan))[2].feasible:
                    return fixed
        return scored

    def _repair(self, states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Remove a small overlap exactly: the minimum-norm control change that moves each pair (agent-agent or
        agent-obstacle, any step) closer than required apart along its normal, to first order, while keeping
        every x(T) and every saturated burn. The overlaps come from ADMM residuals (about 1e-4 of the
        distance), so the first-order move is exact to far below the feasibility tolerance. None when nothing
        overlaps or the change would push a control past u_max."""
        s = self.scenario
        dim, nx, n_u = s.dim, s.nx, s.horizon * s.nu
        pos = states[:, :, :dim]
        target = 1 + 1e-5  # a sliver above the required distance, so that rounding cannot undo the repair
        rows = []  # (agent i, agent j or -1, step t, unit normal, needed move)
        if s.n_agents > 1:
            iu, ju = np.triu_indices(s.n_agents, 1)
            diff = pos[iu] - pos[ju]  # (P, T+1, dim)
            dist = np.linalg.norm(diff, axis=-1)
            for p, t in zip(*np.nonzero(dist < s.agent_separation * target), strict=True):
                rows.append((iu[p], ju[p], t, diff[p, t] / dist[p, t], s.agent_separation * target - dist[p, t]))
        for m in range(s.n_obstacles):
            diff = pos - s.obstacle_centers[m]  # (N, T+1, dim)
            dist = np.linalg.norm(diff, axis=-1)
            for i, t in zip(*np.nonzero(dist < s.obstacle_separation[m] * target), strict=True):
                rows.append((i, -1, t, diff[i, t] / dist[i, t], s.obstacle_separation[m] * target - dist[i, t]))
        if not rows or len(rows) > 10 * s.n_agents * nx:
            return None
        agents = sorted({r[0] for r in rows} | {r[1] for r in rows if r[1] >= 0})
        col = {a: k * n_u for k, a in enumerate(agents)}
        m = np.zeros((len(rows) + len(agents) * nx, len(agents) * n_u))
        rhs = np.zeros(m.shape[0])
        for k, (i, j, t, normal, need) in enumerate(rows):
            move = normal @ self._gamma[t * nx : t * nx + dim]  # (T*nu,): change of n . p(t) per control
            m[k, col[i] : col[i] + n_u] += move
            if j >= 0:
                m[k, col[j] : col[j] + n_u] -= move
            rhs[k] = need
        u = controls.reshape(s.n_agents, -1).copy()
        for k, a in enumerate(agents):
            m[len(rows) + k * nx : len(rows) + (k + 1) * nx, col[a] : col[a] + n_u] = self._g  # x(T) stays
            m[:, col[a] : col[a] + n_u][:, np.abs(u[a]) >= s.u_max * (1 - 1e-9)] = 0.0  # saturated burns stay
        delta, *_ = np.linalg.lstsq(m, rhs, rcond=None)
        for a in agents:
            u[a] += delta[col[a] : col[a] + n_u]
        if np.abs(u).max() > s.u_max:
            return None
        return self._rollout(u)

    def _scored(self, plan: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, Metrics]:
        """(states, controls, metrics) of a finished plan."""
        return (*plan, evaluate(self.scenario, *plan))

    def _relinearize(self, z: np.ndarray, final: bool = False, rho: np.ndarray | None = None) -> None:
        """Re-linearize the collision rows at z and recentre the proximal term; rho: new proximal weights
        (the diagonal of P) from now on, else the current ones. P and A change in one update: each matrix
        update refactors the KKT system."""
        kwargs = {}
        coll_vals, coll_lo = self._collision_values(z)
        if self._k_rows:
            kwargs.update(Ax=coll_vals, Ax_idx=self._coll_pos.astype(np.int64))
        if rho is not None and not np.array_equal(rho, self._rho_now):
            kwargs["Px"] = self._rho_now = rho
        lo, hi = self._bounds(z, coll_lo, final)
        # l and u travel together: OSQP validates l <= u in its scaled units, where an equality row
        # updated on one side only can fail by rounding (and then the whole update is dropped).
        self._qp.update(q=self._q_lin - self._rho_now * z, l=lo, u=hi, **kwargs)

    def _final_rho(self) -> np.ndarray:
        """Proximal weights of the final phase: light on states and slacks, prox_final_control (after a loop) or
        prox_convex_control (no collision rows) on the controls."""
        cfg = self.settings
        rho = np.full_like(self._rho, cfg.prox_final)
        rho[self._w_cols] = cfg.prox_final_control if self._k_rows else cfg.prox_convex_control
        return rho

    def _coarse_start(self, states: np.ndarray | None = None, share: float = 0.5) -> RefineResult | None:
        """The scenario refined on a grid coarse_factor times coarser (same start, goal and u_max), from the
        samples of `states` there (cold when None), when the horizon divides into at least coarse_min_steps such
        steps; None otherwise or when that plan failed. share: the part of time_limit_s it may use."""
        f, s = self.settings.coarse_factor, self.scenario
        if f <= 1 or s.horizon % f or s.horizon // f < self.settings.coarse_min_steps:
            return None
        # A copy keeps the cached starts, goals and obstacle centres, which do not depend on horizon or dt.
        coarse = s.model_copy(update={"horizon": s.horizon // f, "dt": s.dt * f})
        limit = self.settings.time_limit_s  # the fine clock started before the coarse solve
        settings = replace(self.settings, time_limit_s=None if limit is None else limit * share)
        # itself coarse-started where its horizon allows
        result = Refiner(coarse, settings).refine(None if states is None else states[:, ::f])
        self._setups += result.setups
        return result if result.metrics.feasible else None

    def _start_pattern(self, z: np.ndarray) -> np.ndarray:
        """Candidate rows for the pairs close in iterate z (core variables only); set OSQP up; returns z
        extended by the rows' slacks (zero)."""
        pairs, obs = self._close_pairs(z, 1 + self.settings.candidate_buffer)
        carry = self._dual_carry()
        self._pairs = np.array(sorted(pairs), dtype=int).reshape(-1, 3)
        self._obs = np.array(sorted(obs), dtype=int).reshape(-1, 3)
        z = np.concatenate([z, np.zeros(len(self._pairs) + len(self._obs))])
        self._setup(z, carry)
        return z

    def _grow_if_close(self, z: np.ndarray) -> tuple[np.ndarray, bool]:
        """If pairs outside the pattern came close in z, add them (and, generously, every pair within the wider
        growth buffer, so that the pattern settles in few setups) and set the QP up again."""
        cfg = self.settings
        known_pairs = {tuple(p) for p in self._pairs.tolist()}
        known_obs = {tuple(o) for o in self._obs.tolist()}
        pairs, obs = self._close_pairs(z, 1 + 0.5 * cfg.candidate_buffer)
        if pairs <= known_pairs and obs <= known_obs:
            return z, False
        pairs, obs = self._close_pairs(z, 1 + cfg.growth_buffer)
        return self._grow_pattern(z, pairs - known_pairs, obs - known_obs), True

    def _grow_pattern(self, z: np.ndarray, new_pairs: set, new_obs: set) -> np.ndarray:
        """Add candidate rows and set the QP up again, keeping the iterate (new slacks start at zero)."""
        n_core = self.lay.n_core
        carry, old_index = self._dual_carry(), self._row_index()
        pairs = sorted({tuple(p) for p in self._pairs.tolist()} | new_pairs)
        obs = sorted({tuple(o) for o in self._obs.tolist()} | new_obs)
        self._pairs = np.array(pairs, dtype=int).reshape(-1, 3)
        self._obs = np.array(obs, dtype=int).reshape(-1, 3)
        z = np.concatenate([z[:n_core], self._carry_rows(z[n_core:], old_index)])
        self._setup(z, carry)
        return z

    def _finish(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact plan from the QP iterate: clip controls, correct x(T) by a minimum-norm change of the
        unsaturated controls (x(T) = A^T x(0) + G u is exact and cheap), then roll out once."""
        s = self.scenario
        _, controls = self._from_z(z)
        u = np.clip(controls, -s.u_max, s.u_max).reshape(s.n_agents, -1)  # (N, T*nu)
        g, a_t, scale = self._g, self._a_t, self.scaling.state
        for _ in range(3):
            err = s.goals - s.starts @ a_t.T - u @ g.T  # (N, nx)
            if np.all(np.abs(err) / scale <= 1e-12):
                break
            for i in range(s.n_agents):
                free = np.abs(u[i]) < s.u_max * (1 - 1e-9)
                if free.sum() < s.nx:
                    free[:] = True
                delta, *_ = np.linalg.lstsq(g[:, free] / scale[:, None], err[i] / scale, rcond=None)
                u[i, free] += delta
                u[i] = np.clip(u[i], -s.u_max, s.u_max)
        return self._rollout(u)

    def _rollout(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plan (states, controls) of the controls u (N, T*nu), rolled out exactly from the starts."""
        s = self.scenario
        states = self._maps.states(s.starts, u).reshape(s.n_agents, s.horizon + 1, s.nx)
        return states, u.reshape(s.n_agents, s.horizon, s.nu)

    def _vertex(self, z: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray] | None, bool]:
        """Each agent's controls moved to the best vertex near iterate z (`planner.vertex`), with the obstacle
        half-spaces that are nearly tight in z held tight.

        Returns (plan or None when nothing changed, certified). certified: every agent's vertex meets the
        optimality conditions of its LP (terminal condition, |u| <= u_max, the tight obstacle half-spaces),
        and no two agents come near each other. With no half-space tight, that is the collision-free optimum
        (global, if the plan is clear); with some, it is a KKT point of the collision-avoiding problem, the
        fixed point SCP converges to."""
        states, controls = self._from_z(z)
        u, certified, self._held_tight = self._vertices.search(states, controls, self._margin)
        plan = self._rollout(u) if u is not None else None
        if certified and plan is not None:
            # A pair that nearly touches may bind, and its multiplier couples two agents' LPs: no certificate.
            certified = self._may_certify(plan[0][:, :, : self.scenario.dim] / self.scaling.length)
        return plan, certified

    def _may_certify(self, pos: np.ndarray) -> bool:
        """Whether a vertex of a plan with scaled positions pos (N, T+1, dim) could be certified (`_vertex`): no
        two agents nearly touch."""
        if self.scenario.n_agents == 1:
            return True
        return bool(pair_distances(pos).min() >= self.d_agent * (1 + self.settings.vertex_near))


def refine(
    scenario: Scenario,
    states: np.ndarray | None = None,
    controls: np.ndarray | None = None,
    settings: RefinerSettings | None = None,
) -> RefineResult:
    """Refine a plan for `scenario` from the given initial iterate (the cold start when None)."""
    return Refiner(scenario, settings).refine(states, controls)
