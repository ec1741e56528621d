"""Exact LP vertices near an iterate, and the multipliers that certify them: the refiner's finishing step.

Per agent, the fuel LP is: minimize sum |u| subject to the terminal condition x(T) = goal (rows g u = rhs of
the scaled controls-to-x(T) map), |u| <= u_max, and the obstacle half-spaces n . (p(t) - c_m) >= need that are
nearly tight in the iterate, held tight. A vertex has as many nonzero unsaturated controls ("burns") as those
rows have rank; `VertexSearch.agent` finds the admissible one with least fuel on the burns the iterate suggests,
pivots like the simplex method where the primer vector asks for other burns, and corrects the tight set. Its
certificate (`primer`) is the LP's optimality conditions: multipliers lam, free on the terminal rows and >= 0
on the half-spaces, whose primer vector is sign(u) on the burns, at most 1 in size on the coasts and at least
1 with u's sign where u is saturated.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations
from typing import TYPE_CHECKING

import numpy as np

from planner.dynamics import HorizonMaps
from planner.metrics import obstacle_distances
from planner.scenario import Scenario

if TYPE_CHECKING:
    from planner.refiner import RefinerSettings


@lru_cache(maxsize=128)
def _subsets(k: int, r: int) -> np.ndarray:
    """(C(k, r), r) index array of the r-subsets of range(k)."""
    out = np.array(list(combinations(range(k), r)), dtype=int).reshape(-1, r)
    out.setflags(write=False)
    return out


class VertexSearch:
    """Vertices of one scenario's per-agent LPs. scale: (nx,) state scale; length: the position scale."""

    def __init__(self, scenario: Scenario, settings: RefinerSettings, maps: HorizonMaps, scale: np.ndarray,
                 length: float):
        self.scenario, self.settings, self.maps = scenario, settings, maps
        self.phi, self.gamma, self.length = maps.phi, maps.gamma, length
        self.g = maps.g / scale[:, None]  # (nx, T*nu): controls -> scaled x(T), the terminal rows
        self.rhs = (scenario.goals - scenario.starts @ maps.a_t.T) / scale  # (N, nx): their right-hand sides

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
                # Two overlapping agents make the plan infeasible and uncertifiable: stop before the others
                # (network guesses for di2d-10 overlap by about a quarter; the search cost a tenth of the refine).
                pos = self.maps.states(s.starts[i], u[i]).reshape(s.horizon + 1, s.nx)[:, : s.dim]
                if done and np.linalg.norm(np.array(done) - pos, axis=-1).min() < s.agent_separation * (1 - 1e-6):
                    return None, False, held
                done.append(pos)
        return (u if changed else None), certified, held

    def agent(self, i: int, u: np.ndarray, pos: np.ndarray, margin: float) -> tuple[np.ndarray | None, bool, bool]:
        """Agent i's controls u (T*nu,) moved to the best vertex of its LP near them; pos (T+1, dim) are the
        positions of the iterate. Rows held as equalities: the terminal condition x(T) = goal and the obstacle
        half-spaces within vertex_near of tight in pos (normals at pos). Saturated controls stay at the bound;
        on every subset of the vertex_support largest others (plus one per tight half-space) as large as the
        rank of those rows, they are solved exactly, keeping the admissible solution with least fuel. When
        those controls contain the optimal support, this is the exact LP vertex that OSQP's polishing often
        misses on these degenerate problems (ADMM leaves a tail of tiny burns). When they do not, the primer
        vector points at the missing burns (coasts where it exceeds 1, as in a simplex pivot): up to
        vertex_pivots times, those join the support and the search is repeated. Then the active set is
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
        if np.any(inner < self.settings.deep_fraction * s.obstacle_separation[:, None]):
            return None, False, False  # a path deep inside a keep-out zone has no meaningful tangent
        active = {(int(m), int(t) + 1) for m, t in zip(*np.nonzero(inner < need[:, None] * (1 + cfg.vertex_near)),
                                                      strict=True)}
        found, optimal = None, False
        for _ in range(6):
            rows, rows_rhs = self._tangent_rows(i, sorted(active), pos, margin)
            e, e_rhs = np.vstack([g, rows]), np.concatenate([rhs, rows_rhs])
            new, optimal, mu = self._lp_vertex(e, e_rhs, u if found is None else found, s.nx)
            if new is None:
                break
            moved = found is None or np.abs(new - found).max() > 1e-12 * s.u_max
            found = new
            pos = self.maps.states(s.starts[i], found).reshape(-1, s.nx)[:, : s.dim]
            dist = obstacle_distances(s, pos[None])[0]
            violated = {(int(m), int(t) + 1) for m, t in zip(*np.nonzero(dist[:, 1:-1] < need[:, None] * (1 - 1e-9)),
                                                             strict=True)} - active
            if violated:
                active |= violated
            elif mu is not None and mu.size and mu.min() < -1e-9:
                active.discard(sorted(active)[int(np.argmin(mu))])
            elif not active or not moved:
                break  # no half-space held, or its normals are taken at the vertex itself: a fixed point
        return found, optimal and found is not None, bool(active)

    def _tangent_rows(self, i: int, active: list, pos: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Agent i's obstacle half-spaces n . (p(t) - c_m) >= need_m for the (m, t) in active, as rows of
        scaled controls: ((K, T*nu), (K,)); n is the unit normal at pos (T+1, dim)."""
        s, nx, dim = self.scenario, self.scenario.nx, self.scenario.dim
        if not active:
            return np.zeros((0, s.horizon * s.nu)), np.zeros(0)
        m, t = np.array(active).T
        diff = pos[t] - s.obstacle_centers[m]
        normal = diff / np.linalg.norm(diff, axis=1, keepdims=True)  # (K, dim)
        idx = t[:, None] * nx + np.arange(dim)  # (K, dim) rows of the rollout maps
        rows = np.einsum("kd,kdc->kc", normal, self.gamma[idx])
        free = np.einsum("kd,kdc,c->k", normal, self.phi[idx], s.starts[i])  # the start's share of n . p(t)
        need = s.obstacle_separation[m] * (1 + margin)
        rhs = need + np.einsum("kd,kd->k", normal, s.obstacle_centers[m]) - free
        return rows / self.length, rhs / self.length

    def _lp_vertex(self, e: np.ndarray, rhs: np.ndarray, u: np.ndarray, n_free: int
                   ) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """The vertex search of `_agent_vertex` for rows e u = rhs (e: (R, T*nu)), from controls u; the
        multipliers of rows after the first n_free must be >= 0 for optimality. Returns (controls or None,
        optimal, those multipliers or None)."""
        s, cfg = self.scenario, self.settings
        tol = cfg.vertex_tol * s.u_max
        strict = self._lp_vertex_at(e, rhs, u, n_free, s.u_max - tol)
        near = (np.abs(u) >= s.u_max * (1 - cfg.vertex_near)) & (np.abs(u) < s.u_max - tol)
        if strict[1] or not near.any():
            return strict
        # Controls near the bound, taken at it: a guess or a loose ADMM iterate rarely saturates exactly.
        loose = self._lp_vertex_at(e, rhs, u, n_free, s.u_max * (1 - cfg.vertex_near))
        return loose if loose[1] or strict[0] is None else strict

    def _lp_vertex_at(self, e: np.ndarray, rhs: np.ndarray, u: np.ndarray, n_free: int, bound: float
                      ) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """`_lp_vertex` with the controls whose size is at least `bound` held saturated."""
        s, cfg = self.scenario, self.settings
        tol = cfg.vertex_tol * s.u_max
        sat = np.abs(u) >= bound
        size = np.where(sat, 0.0, np.abs(u))
        support = np.argsort(-size)[: cfg.vertex_support + e.shape[0] - n_free]
        support = support[size[support] > tol]
        u_sat = np.where(sat, np.sign(u) * s.u_max, 0.0)
        rest = rhs - e @ u_sat
        found, optimal, mu = None, False, None
        for _ in range(cfg.vertex_pivots + 1):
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
            enter = np.flatnonzero(coast & (np.abs(p) > 1 + 1e-9))
            if enter.size == 0:
                break
            support = np.union1d(best[0], enter[np.argsort(-np.abs(p[enter]))][:2])
        return found, optimal, mu


def best_subset(g: np.ndarray, support: np.ndarray, rest: np.ndarray, u_max: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The least-fuel exact solution v of g[:, c] v = rest with |v| <= u_max, over the subsets c of support as
    large as its rank: (c, v), or None when there is none."""
    # A vertex has as many nonzero free controls as the terminal equations have rank (below nx for an
    # in-plane CWH transfer, whose out-of-plane rows are zero).
    rank = np.linalg.matrix_rank(g[:, support])
    subsets = support[_subsets(support.size, rank)]  # (C, rank)
    m = g[:, subsets].transpose(1, 0, 2)  # (C, nx, rank)
    # Least squares on each subset by its normal equations, batched (a tiny ridge keeps singular subsets
    # solvable); the cheapest few that pass a loose residual test are re-solved exactly.
    mt = m.transpose(0, 2, 1)
    mtm = mt @ m
    mtm += 1e-13 * np.trace(mtm, axis1=1, axis2=2)[:, None, None] * np.eye(rank)
    sol = np.linalg.solve(mtm, (mt @ rest)[..., None])[..., 0]  # (C, rank)
    residual = np.abs(np.einsum("cnk,ck->cn", m, sol) - rest).max(axis=1)
    scale = max(1.0, np.abs(rest).max())
    ok = np.flatnonzero((residual <= 1e-8 * scale) & (np.abs(sol).max(axis=1) <= u_max * (1 + 1e-9)))
    for c in ok[np.argsort(np.abs(sol[ok]).sum(axis=1))][:8]:
        exact, *_ = np.linalg.lstsq(m[c], rest, rcond=None)
        if np.abs(m[c] @ exact - rest).max() <= 1e-12 * scale and np.abs(exact).max() <= u_max:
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
        np.abs(primer[burn] - np.sign(u[burn])).max() <= 1e-7
        and np.all(np.abs(primer[coast]) <= 1 + 1e-9)
        and np.all(primer[sat] * np.sign(u[sat]) >= 1 - 1e-9)
        and np.all(lam[n_free:] >= -1e-9)
    )
    return optimal, primer, lam
