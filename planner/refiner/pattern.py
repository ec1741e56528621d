"""The collision-row pattern: which pairs and steps get a linearized keep-out row, and the rows' normals.

Only pairs (agent-agent (i, j, t) or agent-obstacle (i, m, t), 0 < t < T) that come within (1 + candidate_buffer)
times their required distance get rows: fewer rows make each ADMM iteration cheaper. The pattern grows only if
another pair comes within half that buffer, and then by every pair within (1 + growth_buffer), so that it
settles in few setups. A row is the half-space nu . (p_i - p_j) >= d, nu the unit vector between the two
centres at the linearization point: an inner approximation of the keep-out ball.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from planner.proximity import near_pairs
from planner.refiner.problem import Problem

GROW_TRIGGER = 0.5  # a pair outside the pattern forces a new setup within this share of the candidate buffer
TINY = 1e-300  # guards divisions by a norm that may be zero
PARALLEL = 1e-12  # a cross product below this (relative) means the vectors are parallel
HEAD_ON = 1e-9  # an offset across the relative motion below this (units of L) is none: a head-on crossing


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class Pattern:
    """Candidate rows: agent pairs (K, 3) of (i, j, t), then agent-obstacle pairs (K', 3) of (i, m, t),
    each sorted; the QP's collision rows are in this order."""

    pairs: np.ndarray
    obs: np.ndarray

    @classmethod
    def of(cls, pairs: set, obs: set) -> Pattern:
        return cls(np.array(sorted(pairs), dtype=int).reshape(-1, 3), np.array(sorted(obs), dtype=int).reshape(-1, 3))

    @classmethod
    def empty(cls) -> Pattern:
        return cls(np.zeros((0, 3), dtype=int), np.zeros((0, 3), dtype=int))

    @property
    def k_rows(self) -> int:
        return len(self.pairs) + len(self.obs)

    @cached_property
    def row_index(self) -> dict:
        """Collision-row position of each candidate pair, keyed ("p", i, j, t) or ("o", i, m, t)."""
        keys = [("p", *p) for p in self.pairs.tolist()] + [("o", *o) for o in self.obs.tolist()]
        return {key: n for n, key in enumerate(keys)}

    def carry(self, old_values: np.ndarray, old: Pattern) -> np.ndarray:
        """Per collision row of this pattern, the value old_values had on the same pair in the pattern `old`;
        zero for pairs new to this pattern."""
        old_index = old.row_index
        src = np.array([old_index.get(key, -1) for key in self.row_index], dtype=int)
        out = np.zeros(src.size)
        out[src >= 0] = old_values[src[src >= 0]]
        return out

    def with_rows(self, pairs: set, obs: set) -> Pattern:
        """This pattern and the given pairs."""
        known_pairs = {tuple(p) for p in self.pairs.tolist()}
        known_obs = {tuple(o) for o in self.obs.tolist()}
        return Pattern.of(known_pairs | pairs, known_obs | obs)


def close_pairs(problem: Problem, z: np.ndarray, factor: float) -> tuple[set, set]:
    """Agent pairs (i, j, t) and agent-obstacle pairs (i, m, t), 0 < t < T, closer than factor * d in z."""
    pos = problem.positions(z)
    pairs, obs = set(), set()
    n = problem.lay.n
    if n > 1:
        i, j, t, _ = near_pairs(pos[:, 1:-1], factor * problem.d_agent)
        pairs = set(zip(i.tolist(), j.tolist(), (t + 1).tolist(), strict=True))
    if problem.scenario.n_obstacles:
        diff = pos[:, None, 1:-1] - problem.obs_c[None, :, None, :]
        dist = np.linalg.norm(diff, axis=-1)  # (N, M, T-1)
        i_idx, m_idx, t_idx = np.nonzero(dist < factor * problem.d_obs[None, :, None])
        obs = {(int(i), int(m), int(t + 1)) for i, m, t in zip(i_idx, m_idx, t_idx, strict=True)}
    return pairs, obs


def initial_pattern(problem: Problem, z: np.ndarray) -> Pattern:
    """The rows for the pairs within (1 + candidate_buffer) * d in z."""
    return Pattern.of(*close_pairs(problem, z, 1 + problem.settings.pattern.candidate_buffer))


def grown_pattern(problem: Problem, pattern: Pattern, z: np.ndarray) -> Pattern | None:
    """If pairs outside the pattern came within (1 + GROW_TRIGGER * candidate_buffer) * d in z, the pattern
    with every pair within (1 + growth_buffer) * d added (generously, so that it settles in few setups);
    None when none did."""
    cfg = problem.settings.pattern
    known_pairs = {tuple(p) for p in pattern.pairs.tolist()}
    known_obs = {tuple(o) for o in pattern.obs.tolist()}
    pairs, obs = close_pairs(problem, z, 1 + GROW_TRIGGER * cfg.candidate_buffer)
    if pairs <= known_pairs and obs <= known_obs:
        return None
    pairs, obs = close_pairs(problem, z, 1 + cfg.growth_buffer)
    return pattern.with_rows(pairs - known_pairs, obs - known_obs)


def perpendicular(v: np.ndarray) -> np.ndarray:
    """(K, d) unit vectors perpendicular to the rows of v (any unit vector where a row is zero)."""
    k, d = v.shape
    out = np.zeros((k, d))
    if d == 2:
        out[:, 0], out[:, 1] = -v[:, 1], v[:, 0]
    else:
        out = np.cross(v, np.array([0.0, 0.0, 1.0]))
        flat = np.linalg.norm(out, axis=1) < PARALLEL * np.maximum(np.linalg.norm(v, axis=1), TINY)
        out[flat] = np.cross(v[flat], np.array([1.0, 0.0, 0.0]))
    zero = np.linalg.norm(out, axis=1) < TINY
    out[zero] = np.eye(d)[0]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def normals(problem: Problem, pattern: Pattern, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (K, dim) of the pattern's rows at iterate z, agent pairs then obstacles.

    The deep-crossing rule: where the two centres are closer than deep_fraction * d (a path straight through
    an obstacle or another agent), normals along the offset would push the steps before and after the
    crossing to opposite sides (an infeasible linearization). The normal is then the offset across the
    relative motion only, on the same side at every step."""
    s, dim = problem.scenario, problem.scenario.dim
    pos = problem.positions(z)
    out = []
    for kind, arr in (("pair", pattern.pairs), ("obs", pattern.obs)):
        if len(arr) == 0:
            out.append(np.zeros((0, dim)))
            continue
        i, j, t = arr.T
        if kind == "pair":
            diff = pos[i, t] - pos[j, t]
            motion = (s.goals[i, :dim] - s.starts[i, :dim]) - (s.goals[j, :dim] - s.starts[j, :dim])
        else:
            diff = pos[i, t] - problem.obs_c[j]
            motion = s.goals[i, :dim] - s.starts[i, :dim]
        need = problem.d_agent if kind == "pair" else problem.d_obs[j]
        out.append(offset_normals(diff, motion, need, problem.settings.pattern.deep_fraction, HEAD_ON))
    return out[0], out[1]


def offset_normals(diff: np.ndarray, motion: np.ndarray, need: np.ndarray | float, deep_fraction: float,
                   head_on: float) -> np.ndarray:
    """Unit normals (K, dim) for keep-out half-spaces of centre offsets diff (K, dim) (p_i - p_j, or p_i - c_m)
    with relative motions motion (K, dim) and required distances need: along the offset, except where the
    centres are closer than deep_fraction * need (a deep crossing), where the offset across the relative motion
    is taken instead, so that every step of a crossing is pushed to the same side (`normals`). head_on: an
    offset across the motion shorter than this is none, and any perpendicular of the motion serves."""
    diff = np.array(diff, dtype=float)
    deep = np.linalg.norm(diff, axis=1) < deep_fraction * np.broadcast_to(need, len(diff))
    if deep.any():
        m = motion[deep] / np.maximum(np.linalg.norm(motion[deep], axis=1, keepdims=True), TINY)
        across = diff[deep] - np.einsum("kd,kd->k", diff[deep], m)[:, None] * m
        flat = np.linalg.norm(across, axis=1) < head_on
        across[flat] = perpendicular(motion[deep][flat])
        diff[deep] = across
    return diff / np.linalg.norm(diff, axis=1, keepdims=True)
