"""The convex subproblem as an OSQP QP, over OSQP's own lifecycle.

One `setup` per collision-row pattern (the sparsity is fixed while the pattern is); each iteration only
`update`s the collision-row values, the bounds and the linear cost (P and A in one update, since each matrix
update refactors the KKT system), and OSQP reuses its primal and dual iterates as the warm start. A new
pattern's setup is warm-started with the duals of the rows the two patterns share.

Rows: the core (dynamics, boundary states with terminal slacks, control and slack bounds; `layout.core_data`),
then one collision row per candidate pair nu . (p_i - p_j) + s >= d (1 + margin), the bounds s >= 0 of their
slacks, and a box trust region on the positions in collision rows. The objective is the fuel, the exact
penalty on the slacks, and a diagonal proximal term (1/2) sum rho_k (z_k - zbar_k)^2 about the iterate.
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from planner.refiner.layout import core_csc, csc_layout
from planner.refiner.pattern import Pattern, normals
from planner.refiner.problem import Problem
from planner.scenario import Scenario

# Seconds per constraint entry of the last OSQP setup in this process: a first setup's cost, estimated before it
# runs (a time limit must not start a factorization it cannot finish).
SETUP_RATE = [0.0]
# ADMM's initial step size (OSQP's rho) by dynamics (evidence: bench/results/osqp_rho.json):
DI_RHO = 0.2  # twice OSQP's default: fewer ADMM iterations per QP of a swarm, the same or lower fuel on the medians
CWH_RHO = 0.1  # OSQP's default: 0.2 sent many pro-10 and pro-20 runs to worse local optima (fuel up to +16 %)


def admm_rho(scenario: Scenario) -> float:
    """OSQP's initial rho for a QP of `scenario`: CWH_RHO for CWH dynamics, else DI_RHO."""
    return CWH_RHO if scenario.dynamics.model == "cwh" else DI_RHO


class OneFactorOSQP(osqp.OSQP):
    """`osqp.OSQP` whose `setup` given `rho` factors the KKT system once. osqp-python 1.1's setup builds the
    solver with the settings' rho and then calls `update_rho` with the same value: a second factorization, which
    doubled the cost of every setup. Here rho reaches the settings while no solver exists yet (`update_settings`
    then only records it), and setup never sees it, so it makes no second call."""

    _initial_rho: float | None = None

    def setup(self, *data, **settings):  # data: P, q, A, l, u as osqp.OSQP.setup takes them
        self._initial_rho = settings.pop("rho", None)
        super().setup(*data, **settings)

    def update_settings(self, **kwargs):
        if self._solver is None and self._initial_rho is not None:  # inside setup, before the solver is built
            kwargs.setdefault("rho", self._initial_rho)
        super().update_settings(**kwargs)


class QP:
    """The QP of one run: its OSQP solver, the pattern it is set up for, the duals of its last solve, and
    counts of setups and ADMM iterations."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.pattern = Pattern.empty()
        self.solver: OneFactorOSQP | None = None
        self.y: np.ndarray | None = None  # duals of the last solve, for the next setup
        self.tr_cols = np.zeros(0, dtype=int)  # columns under the trust region
        self.setups = 0
        self.iterations = 0
        self.last_setup_s = 0.0  # how long the last setup took (a factorization, which cannot be interrupted)
        self.last_update_s = 0.0  # ... and the last relinearization (a refactorization)

    @property
    def k_rows(self) -> int:
        """The number of collision rows."""
        return self.pattern.k_rows

    @property
    def refactor_s(self) -> float:
        """What the next relinearization or setup of this QP will take, about: each (re)factors the KKT system."""
        return max(self.last_setup_s, self.last_update_s)

    def setup_estimate(self, pattern: Pattern) -> float:
        """About how long a setup for `pattern` will take: this run's last setup or, before one, the process's
        last measured setup time per constraint entry (`SETUP_RATE`) times this QP's entries."""
        if self.last_setup_s:
            return self.refactor_s
        entries = self.problem.core.rows.size + (self.problem.scenario.dim + 3) * pattern.k_rows
        return SETUP_RATE[0] * entries

    def _collision_entries(self, pattern: Pattern) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the collision entries: one per position component of each pair, plus the slack."""
        lay, dim = self.problem.lay, self.problem.scenario.dim
        n_pairs, n_obs = len(pattern.pairs), len(pattern.obs)
        k_rows = n_pairs + n_obs
        coll_r, coll_c = [], []
        if n_pairs:
            i, j, t = pattern.pairs.T
            for k in range(dim):
                coll_r += [np.arange(n_pairs), np.arange(n_pairs)]
                coll_c += [lay.x(i, t, k), lay.x(j, t, k)]
        if n_obs:
            i, m, t = pattern.obs.T
            for k in range(dim):
                coll_r.append(n_pairs + np.arange(n_obs))
                coll_c.append(lay.x(i, t, k))
        coll_r.append(np.arange(k_rows))
        coll_c.append(lay.n_core + np.arange(k_rows))
        return np.concatenate(coll_r).astype(int), np.concatenate(coll_c).astype(int)

    def _matrix(self, z: np.ndarray, margin: float) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
        """The constraint matrix of the current pattern at z, its CSC positions of the collision entries set
        (`coll_pos`) and the trust-region columns (`tr_cols`); returns (A, collision lower bounds, columns of
        the positions in collision rows)."""
        lay, core = self.problem.lay, self.problem.core
        k_rows = self.k_rows
        n_var = lay.n_core + k_rows
        rows, cols, vals = [core.rows], [core.cols], [core.vals]
        r0 = core.n_rows
        coll_r, coll_c = self._collision_entries(self.pattern)
        n_coll_entries = coll_r.size
        # slack bound rows s >= 0, then trust-region rows on the positions that appear in collision rows
        tr_cols = np.unique(coll_c[coll_c < lay.n_core])
        self.tr_cols = tr_cols
        rows += [r0 + coll_r, r0 + k_rows + np.arange(k_rows), r0 + 2 * k_rows + np.arange(tr_cols.size)]
        cols += [coll_c, lay.n_core + np.arange(k_rows), tr_cols]
        vals += [np.ones(n_coll_entries), np.ones(k_rows), np.ones(tr_cols.size)]
        n_rows = r0 + 2 * k_rows + tr_cols.size
        if k_rows:
            indptr, indices, order = csc_layout(np.concatenate(rows), np.concatenate(cols), n_rows, n_var)
        else:  # the core alone: its layout is shared by every scenario of this shape
            indptr, indices, order = core_csc(*core.shape)
        position = np.empty_like(order)
        position[order] = np.arange(order.size)  # entry id -> CSC position
        self.coll_pos = position[core.rows.size : core.rows.size + n_coll_entries]
        coll_vals, coll_lo = self._collision_values(z, margin)
        data = np.concatenate(vals)
        data[core.rows.size : core.rows.size + n_coll_entries] = coll_vals
        a_csc = sp.csc_matrix((data[order], indices, indptr), shape=(n_rows, n_var))
        return a_csc, coll_lo, coll_c[coll_c < lay.n_core]

    def setup(self, z: np.ndarray, pattern: Pattern, margin: float) -> None:
        """Set OSQP up for `pattern`, warm-started at z (core variables and the pattern's slacks) and, when the
        QP was solved before, at the last solve's duals on the rows the two patterns share."""
        t0 = time.perf_counter()
        p = self.problem
        cfg, lay, core = p.settings, p.lay, p.core
        carry = None if self.y is None else (self.y, self.pattern, self.tr_cols)
        self.pattern = pattern
        k_rows = self.k_rows
        n_var = lay.n_core + k_rows
        r0 = core.n_rows
        a_csc, coll_lo, pos_cols = self._matrix(z, margin)
        n_rows = a_csc.shape[0]
        self._hi = np.concatenate([core.hi, np.full(2 * k_rows, np.inf)])
        lo, hi = self._bounds(z, coll_lo, final=False)
        n_term = 2 * lay.n * lay.nx  # s+- bound rows close the core block
        self._slack_rows = np.concatenate([np.arange(r0 - n_term, r0), r0 + k_rows + np.arange(k_rows)])
        rho = np.full(n_var, cfg.loop.prox_min)
        rho[core.w_cols] = cfg.loop.prox_control
        rho[pos_cols] = cfg.loop.prox_weight
        self._rho = self._rho_now = rho
        p_mat = sp.csc_matrix((rho, np.arange(n_var), np.arange(n_var + 1)), shape=(n_var, n_var))  # diagonal
        self._q_lin = np.concatenate([core.q, np.full(k_rows, cfg.loop.penalty)])
        self.solver = OneFactorOSQP(algebra="builtin")  # named: the default probes (and fails to import) CUDA and MKL
        self.solver.setup(
            p_mat,
            self._q_lin - rho * z,
            a_csc,
            lo,
            hi,
            verbose=False,
            eps_abs=cfg.loop.eps,
            eps_rel=cfg.loop.eps,
            scaled_termination=False,
            max_iter=cfg.osqp.max_iter,
            polishing=False,  # the final phase turns it on: it costs a factorization
            check_dualgap=False,
            warm_starting=True,
            alpha=cfg.osqp.alpha,
            rho=admm_rho(p.scenario) if cfg.osqp.rho is None else cfg.osqp.rho,
            check_termination=cfg.osqp.check_termination,
        )
        if carry is not None:
            self.solver.warm_start(x=z, y=self._carried_duals(carry, n_rows))
        else:
            self.solver.warm_start(x=z)
        self.y = None  # no solution of this QP yet
        self.setups += 1
        self.last_setup_s = time.perf_counter() - t0
        SETUP_RATE[0] = self.last_setup_s / a_csc.nnz

    def start(self, z: np.ndarray, pattern: Pattern, margin: float) -> np.ndarray:
        """Set up for `pattern` from core variables z; returns z extended by the rows' slacks (zero)."""
        z = np.concatenate([z, np.zeros(pattern.k_rows)])
        self.setup(z, pattern, margin)
        return z

    def repattern(self, z: np.ndarray, pattern: Pattern, margin: float) -> np.ndarray:
        """Set up again for `pattern`, keeping the iterate z: slacks of the pairs both patterns have carry over,
        new ones start at zero. Returns the iterate for the new pattern."""
        n_core = self.problem.lay.n_core
        z = np.concatenate([z[:n_core], pattern.carry(z[n_core:], self.pattern)])
        self.setup(z, pattern, margin)
        return z

    def _carried_duals(self, carry: tuple, n_rows: int) -> np.ndarray:
        """Duals for the new rows: the core rows' as they were; collision, slack-bound and trust-region rows by
        their pair or column; zero for the rows that are new. Saves ADMM the iterations to rebuild them."""
        y_old, old, old_tr = carry
        r0, k, k_old = self.problem.core.n_rows, self.k_rows, old.k_rows
        y = np.zeros(n_rows)
        y[:r0] = y_old[:r0]
        y[r0 : r0 + k] = self.pattern.carry(y_old[r0 : r0 + k_old], old)
        y[r0 + k : r0 + 2 * k] = self.pattern.carry(y_old[r0 + k_old : r0 + 2 * k_old], old)
        tr_pos = {c: n for n, c in enumerate(old_tr.tolist())}
        src = np.array([tr_pos.get(c, -1) for c in self.tr_cols.tolist()], dtype=int)
        have = np.flatnonzero(src >= 0)
        y[r0 + 2 * k + have] = y_old[r0 + 2 * k_old + src[have]]
        return y

    def _collision_values(self, z: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Values of the collision entries (in `_collision_entries` order) and the rows' lower bounds at z;
        margin: relative margin on the required distances."""
        p = self.problem
        nu_p, nu_o = normals(p, self.pattern, z)
        n_pairs, n_obs = len(self.pattern.pairs), len(self.pattern.obs)
        vals = []
        for k in range(p.scenario.dim):
            if n_pairs:
                vals += [nu_p[:, k], -nu_p[:, k]]
        for k in range(p.scenario.dim):
            if n_obs:
                vals.append(nu_o[:, k])
        vals.append(np.ones(self.k_rows))
        margin = 1 + margin
        lo_pairs = np.full(n_pairs, p.d_agent * margin)
        if n_obs:
            m = self.pattern.obs[:, 1]
            lo_obs = p.d_obs[m] * margin + np.einsum("kd,kd->k", nu_o, p.obs_c[m])
        else:
            lo_obs = np.zeros(0)
        return np.concatenate(vals) if vals else np.zeros(0), np.concatenate([lo_pairs, lo_obs])

    def _bounds(self, z: np.ndarray, coll_lo: np.ndarray, final: bool) -> tuple[np.ndarray, np.ndarray]:
        """Row bounds at iterate z. In the loop: slacks >= 0 and a box trust region of half-width
        trust_radius * (smallest required distance) on the positions in collision rows. In the final
        phase: slacks pinned to zero (hard constraints) and no trust region."""
        p = self.problem
        radius = np.inf if final else p.settings.loop.trust_radius * p.d_min
        centre = z[self.tr_cols]
        lo = np.concatenate([p.core.lo, coll_lo, np.zeros(self.k_rows), centre - radius])
        hi = np.concatenate([self._hi, centre + radius])
        if final:
            hi[self._slack_rows] = 0.0
        return lo, hi

    def relinearize(self, z: np.ndarray, margin: float, final: bool = False, rho: np.ndarray | None = None) -> None:
        """Re-linearize the collision rows at z and recentre the proximal term; final: the final phase's bounds
        (`_bounds`); rho: new proximal weights (the diagonal of P) from now on, else the current ones. P and A
        change in one update: each matrix update refactors the KKT system."""
        t0 = time.perf_counter()
        kwargs = {}
        coll_vals, coll_lo = self._collision_values(z, margin)
        if self.k_rows:
            kwargs.update(Ax=coll_vals, Ax_idx=self.coll_pos.astype(np.int64))
        if rho is not None and not np.array_equal(rho, self._rho_now):
            kwargs["Px"] = self._rho_now = rho
        lo, hi = self._bounds(z, coll_lo, final)
        # l and u travel together: OSQP validates l <= u in its scaled units, where an equality row
        # updated on one side only can fail by rounding (and then the whole update is dropped).
        self.solver.update(q=self._q_lin - self._rho_now * z, l=lo, u=hi, **kwargs)
        self.last_update_s = time.perf_counter() - t0

    def final_rho(self) -> np.ndarray:
        """Proximal weights of the final phase: light on states and slacks; on the controls, prox_control after
        a loop (its centre is near-optimal) or prox_convex_control without collision rows."""
        cfg = self.problem.settings.final
        rho = np.full_like(self._rho, cfg.prox)
        rho[self.problem.core.w_cols] = cfg.prox_control if self.k_rows else cfg.prox_convex_control
        return rho

    def update_settings(self, **settings) -> None:
        """OSQP settings from now on (tolerances, polishing, max_iter)."""
        self.solver.update_settings(**settings)

    def solve(self):
        """One OSQP solve, its ADMM iterations counted; its duals are kept for a later setup."""
        res = self.solver.solve(raise_error=False)
        self.y = res.y if res.y is not None and np.all(np.isfinite(res.y)) else None
        self.iterations += res.info.iter
        return res
