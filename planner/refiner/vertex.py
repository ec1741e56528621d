"""Exact LP vertices near an iterate, and the multipliers that certify them: the refiner's finishing step.

Per agent, the fuel LP is: minimize sum |u| subject to the terminal condition x(T) = goal (rows g u = rhs of
the scaled controls-to-x(T) map), |u| <= u_max, and the obstacle half-spaces n . (p(t) - c_m) >= need that are
nearly tight in the iterate, held tight. A vertex has as many nonzero unsaturated controls ("burns") as those
rows have rank; `VertexSearch.agent` finds the admissible one with least fuel on the burns the iterate suggests,
pivots like the simplex method where the primer vector asks for other burns, and corrects the tight set. Its
certificate (`primer`) is the LP's optimality conditions: multipliers lam, free on the terminal rows and >= 0
on the half-spaces, whose primer vector is sign(u) on the burns, at most 1 in size on the coasts and at least
1 with u's sign where u is saturated. ADMM leaves a tail of tiny burns and OSQP's polishing often fails on
these degenerate LPs; the vertex removes the tail. Where no subset gives a certified vertex (the iterate has a
control half-way to the bound that the vertex saturates), HiGHS's simplex solves the same LP exactly.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations
from math import comb
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from highspy import _core

from planner.dynamics import HorizonMaps, horizon_maps
from planner.metrics import obstacle_distances, state_scale
from planner.proximity import min_pair_distance
from planner.refiner.finish import rollout
from planner.refiner.polish import highs_model
from planner.refiner.settings import RefinerSettings, VertexSettings
from planner.scenario import Scenario

SUBSET_CACHE = 128  # (k, r) index arrays of subsets kept: few distinct sizes occur
MAX_SUBSETS = 100_000  # more subsets than this are not tried (their arrays alone would take gigabytes)
TANGENT_ROUNDS = 6  # active-set corrections at most: each adds, releases or re-takes the normals of half-spaces
MOVED = 1e-12  # a vertex that moved less than this (relative to u_max) is the one before
VIOLATED = 1e-9  # a half-space violated by more than this (relative) joins the tight set
OVERLAP = 1e-6  # two agents' vertices closer than (1 - this) * d overlap: infeasible and uncertifiable
RIDGE = 1e-13  # relative ridge of the batched normal equations: keeps singular subsets solvable
SCREEN = 1e-8  # residual (relative) that passes the batched screen of subsets ...
BOUND_SLACK = 1e-9  # ... with controls up to (1 + this) * u_max
EXACT_TRIES = 8  # the cheapest this many screened subsets are re-solved exactly
EXACT = 1e-12  # residual (relative) of an exact subset solution
PRIMER_TOL = 1e-7  # the primer vector equals sign(u) on the burns to this
KKT_SLACK = 1e-9  # coasts' primer at most 1 + this, saturated ones at least 1 - this, multipliers at least -this
ENTERING = 2  # burns that join the support per pivot, the largest primer first


class VertexPlan(NamedTuple):
    """A vertex search's outcome: plan (states, controls) or None when nothing changed; whether it is certified
    (every agent's LP optimal, no two agents near each other); whether a half-space is held tight."""

    plan: tuple[np.ndarray, np.ndarray] | None
    certified: bool
    held_tight: bool


@lru_cache(maxsize=SUBSET_CACHE)
def _subsets(k: int, r: int) -> np.ndarray:
    """(C(k, r), r) index array of the r-subsets of range(k)."""
    out = np.array(list(combinations(range(k), r)), dtype=int).reshape(-1, r)
    out.setflags(write=False)
    return out


class VertexSearch:
    """Vertices of one scenario's per-agent LPs. deep_fraction: a path whose centre comes closer than this
    times an obstacle's required distance has no meaningful tangent; scale: (nx,) state scale; length: the
    position scale."""

    def __init__(self, scenario: Scenario, settings: VertexSettings, deep_fraction: float, maps: HorizonMaps,
                 scale: np.ndarray, length: float):
        self.scenario, self.settings, self.deep_fraction, self.maps = scenario, settings, deep_fraction, maps
        self.length = length
        self.g = maps.g / scale[:, None]  # (nx, T*nu): controls -> scaled x(T), the terminal rows
        self.rhs = (scenario.goals - scenario.starts @ maps.a_t.T) / scale  # (N, nx): their right-hand sides
        self.d_agent = scenario.agent_separation / length

    def plan(self, states: np.ndarray, controls: np.ndarray, margin: float) -> VertexPlan:
        """Each agent's controls moved to the best vertex near the plan (`search`), rolled out. certified: every
        agent's vertex meets the optimality conditions of its LP (terminal condition, |u| <= u_max, the tight
        obstacle half-spaces), and no two agents come near each other (`may_certify`). With no half-space
        tight, that is the collision-free optimum (global, if the plan is clear); with some, it is a KKT point
        of the collision-avoiding problem, the fixed point SCP converges to."""
        u, certified, held = self.search(states, controls, margin)
        plan = rollout(self.scenario, u, self.maps) if u is not None else None
        if certified and plan is not None:
            certified = self.may_certify(plan[0][:, :, : self.scenario.dim] / self.length)
        return VertexPlan(plan, certified, held)

    def may_certify(self, pos: np.ndarray) -> bool:
        """Whether a vertex of a plan with positions pos (N, T+1, dim), in units of length, could be certified:
        no two agents nearly touch (a pair that may bind couples two agents' LPs by its multiplier)."""
        if self.scenario.n_agents == 1:
            return True
        return bool(min_pair_distance(pos) >= self.d_agent * (1 + self.settings.near))

    def search(self, states: np.ndarray, controls: np.ndarray, margin: float
               ) -> tuple[np.ndarray | None, bool, bool]:
        """Every agent's controls moved to its vertex (`agent`), from the plan (states (N, T+1, nx), controls
        (N, T, nu)); margin: relative margin on the obstacle distances. Returns (controls (N, T*nu) or None when
        no agent's changed, or when two agents' vertices overlap, whether every agent's vertex is certified,
        whether some holds a half-space tight)."""
        s = self.scenario
        u = np.clip(controls, -s.u_max, s.u_max).reshape(s.n_agents, -1)  # (N, T*nu)
        changed, certified, held = False, True, False
        done = []  # positions (T+1, dim) of the agents searched so far
        for i in range(s.n_agents):
            new, optimal, tight = self.agent(i, u[i], states[i, :, : s.dim], margin)
            if new is not None:
                u[i], changed = new, True
            certified, held = certified and optimal, held or tight
            if s.n_agents > 1:
                # Two overlapping agents make the plan infeasible and uncertifiable: stop before the others.
                pos = self.maps.states(s.starts[i], u[i]).reshape(s.horizon + 1, s.nx)[:, : s.dim]
                if done and np.linalg.norm(np.array(done) - pos, axis=-1).min() < s.agent_separation * (1 - OVERLAP):
                    return None, False, held
                done.append(pos)
        return (u if changed else None), certified, held

    def agent(self, i: int, u: np.ndarray, pos: np.ndarray, margin: float) -> tuple[np.ndarray | None, bool, bool]:
        """Agent i's controls u (T*nu,) moved to the best vertex of its LP near them; pos (T+1, dim) are the
        positions of the iterate. Rows held as equalities: the terminal condition x(T) = goal and the obstacle
        half-spaces within `near` of tight in pos (normals at pos). Saturated controls stay at the bound;
        on every subset of the `support` largest others (plus one per tight half-space) as large as the
        rank of those rows, they are solved exactly, keeping the admissible solution with least fuel. When
        those controls contain the optimal support, this is the exact LP vertex that OSQP's polishing often
        misses on these degenerate problems (ADMM leaves a tail of tiny burns). When they do not, the primer
        vector points at the missing burns (coasts where it exceeds 1, as in a simplex pivot): up to
        `pivots` times, those join the support and the search is repeated. Then the active set is
        corrected: a half-space whose multiplier is negative is released, a violated one is added, and the
        normals are re-taken at the vertex (Newton steps on the tangency), a few rounds in all.

        Returns (controls or None when no vertex was found, optimal, whether a half-space is held tight).
        optimal: multipliers lam (free, on the terminal rows) and mu >= 0 (on the half-spaces) make the primer
        vector g_k . lam + n_k . mu equal sign(u_k) on the burns, at most 1 in size on the coasts, at least 1
        with u's sign where saturated."""
        s, cfg = self.scenario, self.settings
        g, rhs = self.g, self.rhs[i]
        if not s.n_obstacles:
            return (*self._lp_vertex(g, rhs, u, s.nx)[:2], False)
        need = s.obstacle_separation * (1 + margin)  # (M,)
        dist = obstacle_distances(s, pos[None])[0]  # (M, T+1)
        inner = dist[:, 1:-1]
        if np.any(inner < self.deep_fraction * s.obstacle_separation[:, None]):
            return None, False, False  # a path deep inside a keep-out zone has no meaningful tangent
        active = {(int(m), int(t) + 1) for m, t in zip(*np.nonzero(inner < need[:, None] * (1 + cfg.near)),
                                                      strict=True)}
        found, optimal = None, False
        for _ in range(TANGENT_ROUNDS):
            rows, rows_rhs = self._tangent_rows(i, sorted(active), pos, margin)
            e, e_rhs = np.vstack([g, rows]), np.concatenate([rhs, rows_rhs])
            new, optimal, mu = self._lp_vertex(e, e_rhs, u if found is None else found, s.nx)
            if new is None:
                break
            moved = found is None or np.abs(new - found).max() > MOVED * s.u_max
            found = new
            pos = self.maps.states(s.starts[i], found).reshape(-1, s.nx)[:, : s.dim]
            dist = obstacle_distances(s, pos[None])[0]
            violated = {(int(m), int(t) + 1) for m, t in zip(*np.nonzero(dist[:, 1:-1] < need[:, None] * (1 - VIOLATED)),
                                                             strict=True)} - active
            if violated:
                active |= violated
            elif mu is not None and mu.size and mu.min() < -KKT_SLACK:
                active.discard(sorted(active)[int(np.argmin(mu))])
            elif not active or not moved:
                break  # no half-space held, or its normals are taken at the vertex itself: a fixed point
        return found, optimal and found is not None, bool(active)

    def _tangent_rows(self, i: int, active: list, pos: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Agent i's obstacle half-spaces n . (p(t) - c_m) >= need_m for the (m, t) in active, as rows of
        scaled controls: ((K, T*nu), (K,)); n is the unit normal at pos (T+1, dim)."""
        s = self.scenario
        if not active:
            return np.zeros((0, s.horizon * s.nu)), np.zeros(0)
        m, t = np.array(active).T
        diff = pos[t] - s.obstacle_centers[m]
        normal = diff / np.linalg.norm(diff, axis=1, keepdims=True)  # (K, dim)
        rows = self.maps.control_rows(normal, t)
        free = self.maps.drift(normal, t, np.broadcast_to(s.starts[i], (len(t), s.nx)))  # the start's share
        need = s.obstacle_separation[m] * (1 + margin)
        rhs = need + np.einsum("kd,kd->k", normal, s.obstacle_centers[m]) - free
        return rows / self.length, rhs / self.length

    def _lp_vertex(self, e: np.ndarray, rhs: np.ndarray, u: np.ndarray, n_free: int
                   ) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """The vertex search of `agent` for rows e u = rhs (e: (R, T*nu)), from controls u; the multipliers of
        rows after the first n_free must be >= 0 for optimality. Returns (controls or None, optimal, those
        multipliers or None)."""
        s, cfg = self.scenario, self.settings
        tol = cfg.tol * s.u_max
        strict = self._lp_vertex_at(e, rhs, u, n_free, s.u_max - tol)
        near = (np.abs(u) >= s.u_max * (1 - cfg.near)) & (np.abs(u) < s.u_max - tol)
        found = strict
        if not strict[1] and near.any():
            # Controls near the bound, taken at it: a guess or a loose ADMM iterate rarely saturates exactly.
            loose = self._lp_vertex_at(e, rhs, u, n_free, s.u_max * (1 - cfg.near))
            found = loose if loose[1] or strict[0] is None else strict
        if found[1]:
            return found
        exact = self._exact_vertex(e, rhs, n_free)
        return exact if exact[0] is not None else found

    def _exact_vertex(self, e: np.ndarray, rhs: np.ndarray, n_free: int) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """The vertex of `_lp_vertex`'s LP (rows e u = rhs, |u| <= u_max) solved exactly by HiGHS's simplex, for
        iterates whose burns miss the optimal support by more than the subsets and pivots reach (a control that
        the vertex saturates, half-way to the bound in the iterate). Returns (controls or None, optimal,
        multipliers of the rows after n_free or None), certified by `primer` as the subsets' are."""
        s = self.scenario
        a = np.hstack([e, -e]) * s.u_max  # columns w+ and w- in [0, 1]: u = u_max (w+ - w-)
        n_cols = a.shape[1]
        h = highs_model(sp.csc_matrix(a), np.ones(n_cols), np.ones(n_cols), rhs, rhs)
        h.setOptionValue("solver", "simplex")
        h.run()
        if h.getModelStatus() != _core.HighsModelStatus.kOptimal:
            return None, False, None
        x = np.asarray(h.getSolution().col_value)
        u = np.clip(x[: n_cols // 2] - x[n_cols // 2 :], -1.0, 1.0) * s.u_max
        optimal, _, lam = primer(e, u, s.u_max, self.settings.tol * s.u_max, n_free)
        return u, optimal, None if lam is None else lam[n_free:]

    def _lp_vertex_at(self, e: np.ndarray, rhs: np.ndarray, u: np.ndarray, n_free: int, bound: float
                      ) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """`_lp_vertex` with the controls whose size is at least `bound` held saturated."""
        s, cfg = self.scenario, self.settings
        tol = cfg.tol * s.u_max
        sat = np.abs(u) >= bound
        size = np.where(sat, 0.0, np.abs(u))
        support = np.argsort(-size)[: cfg.support + e.shape[0] - n_free]
        support = support[size[support] > tol]
        u_sat = np.where(sat, np.sign(u) * s.u_max, 0.0)
        rest = rhs - e @ u_sat
        found, optimal, mu = None, False, None
        for _ in range(cfg.pivots + 1):
            best = best_subset(e, np.sort(support), rest, s.u_max) if support.size else None
            if best is None:
                break
            found = u_sat.copy()
            found[best[0]] = best[1]
            optimal, p, lam = primer(e, found, s.u_max, tol, n_free)
            mu = None if lam is None else lam[n_free:]
            if optimal or p is None:
                break
            coast = (np.abs(found) <= tol) & ~sat
            enter = np.flatnonzero(coast & (np.abs(p) > 1 + KKT_SLACK))
            if enter.size == 0:
                break
            support = np.union1d(best[0], enter[np.argsort(-np.abs(p[enter]))][:ENTERING])
        return found, optimal, mu


def best_subset(g: np.ndarray, support: np.ndarray, rest: np.ndarray, u_max: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The least-fuel exact solution v of g[:, c] v = rest with |v| <= u_max, over the subsets c of support as
    large as its rank: (c, v), or None when there is none."""
    # A vertex has as many nonzero free controls as the terminal equations have rank (below nx for an
    # in-plane CWH transfer, whose out-of-plane rows are zero).
    rank = np.linalg.matrix_rank(g[:, support])
    if comb(support.size, rank) > MAX_SUBSETS:
        return None  # a long horizon's iterate with many burns: too many subsets to try, no vertex
    subsets = support[_subsets(support.size, rank)]  # (C, rank)
    m = g[:, subsets].transpose(1, 0, 2)  # (C, nx, rank)
    # Least squares on each subset by its normal equations, batched (a tiny ridge keeps singular subsets
    # solvable); the cheapest few that pass a loose residual test are re-solved exactly.
    mt = m.transpose(0, 2, 1)
    mtm = mt @ m
    mtm += RIDGE * np.trace(mtm, axis1=1, axis2=2)[:, None, None] * np.eye(rank)
    sol = np.linalg.solve(mtm, (mt @ rest)[..., None])[..., 0]  # (C, rank)
    residual = np.abs(np.einsum("cnk,ck->cn", m, sol) - rest).max(axis=1)
    scale = max(1.0, np.abs(rest).max())
    ok = np.flatnonzero((residual <= SCREEN * scale) & (np.abs(sol).max(axis=1) <= u_max * (1 + BOUND_SLACK)))
    for c in ok[np.argsort(np.abs(sol[ok]).sum(axis=1))][:EXACT_TRIES]:
        exact, *_ = np.linalg.lstsq(m[c], rest, rcond=None)
        if np.abs(m[c] @ exact - rest).max() <= EXACT * scale and np.abs(exact).max() <= u_max:
            return subsets[c], exact
    return None


def primer_optimal(g: np.ndarray, u: np.ndarray, u_max: float, tol: float) -> bool:
    """Whether controls u (T*nu,) minimize sum |u| among controls with the same g u and |u| <= u_max."""
    return primer(g, u, u_max, tol)[0]


def primer(g: np.ndarray, u: np.ndarray, u_max: float, tol: float, n_free: int | None = None
           ) -> tuple[bool, np.ndarray | None, np.ndarray | None]:
    """(optimal, primer vector (T*nu,), multipliers (R,)), the last two None when there are no burns: the
    primer-vector conditions for u to minimize sum |u| subject to g u = g u (g: (R, T*nu)) and |u| <= u_max,
    with multipliers fitted on the unsaturated burns. Rows after the first n_free (all rows when None)
    are inequalities g_r u >= held tight, whose multipliers must be >= 0."""
    sat = np.abs(u) >= u_max - tol
    burn = (np.abs(u) > tol) & ~sat
    if not burn.any():
        return False, None, None
    lam, *_ = np.linalg.lstsq(g[:, burn].T, np.sign(u[burn]), rcond=None)
    primer = g.T @ lam
    coast = ~burn & ~sat
    n_free = g.shape[0] if n_free is None else n_free
    optimal = bool(
        np.abs(primer[burn] - np.sign(u[burn])).max() <= PRIMER_TOL
        and np.all(np.abs(primer[coast]) <= 1 + KKT_SLACK)
        and np.all(primer[sat] * np.sign(u[sat]) >= 1 - KKT_SLACK)
        and np.all(lam[n_free:] >= -KKT_SLACK)
    )
    return optimal, primer, lam


def vertex(scenario: Scenario, states: np.ndarray, controls: np.ndarray, settings: RefinerSettings | None = None,
           margin: float | None = None) -> VertexPlan:
    """The vertex plan near (states (N, T+1, nx), controls (N, T, nu)) and its certificate (`VertexSearch.plan`);
    margin: relative margin on the obstacle distances (the settings' `VertexSettings.margin` when None)."""
    cfg = settings or RefinerSettings()
    scale = state_scale(scenario)
    search = VertexSearch(scenario, cfg.vertex, cfg.pattern.deep_fraction, horizon_maps(scenario), scale,
                          float(scale[0]))
    return search.plan(states, controls, cfg.vertex.margin if margin is None else margin)
