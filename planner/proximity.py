"""Which agents come near each other, without looking at every pair: the swarm's proximity queries.

Every question the planner asks about pairs (which pairs get collision rows, which overlap, how close the
closest pair comes) is answered here. Small swarms are answered by one vectorized pass over all pairs; large
ones by a k-d tree per time step (scipy.spatial.cKDTree), whose cost grows like N log N per step instead of
N^2. Both give the same pairs, in the same order. Distances come from `lengths`, numpy's norm to the last digit,
without its slow reduction over a 2- or 3-element axis.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

# Up to this many (pair, step) distances are computed all at once; beyond, a k-d tree per step. The dense pass
# is faster below about this size, the trees above it (a guess's metrics for 200 agents, for one).
DENSE_PAIR_STEPS = 25_000


def lengths(vectors: np.ndarray) -> np.ndarray:
    """(...,) Euclidean lengths of vectors (..., d): `np.linalg.norm(vectors, axis=-1)` to the last digit (the same
    products, summed in the same order), several times faster on the short last axis of positions (d = 2 or 3),
    where numpy's reduction over an axis of two or three elements dominates the distance queries."""
    squares = vectors[..., 0] * vectors[..., 0]
    for k in range(1, vectors.shape[-1]):
        squares = squares + vectors[..., k] * vectors[..., k]
    return np.sqrt(squares)


def _dense(n: int, steps: int) -> bool:
    return n * (n - 1) // 2 * steps <= DENSE_PAIR_STEPS


@lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(n, 1), cached read-only: a service asks for the same swarm sizes again and again."""
    iu, ju = np.triu_indices(n, 1)
    iu.setflags(write=False)
    ju.setflags(write=False)
    return iu, ju


def near_pairs(positions: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every agent pair closer than radius at some step: (i, j, t, dist), each (K,), i < j, sorted by (i, j, t).

    positions: (N, S, d), S steps (any contiguous range of the horizon); t indexes those S steps."""
    n, steps = positions.shape[:2]
    if n < 2:
        empty = np.zeros(0, dtype=int)
        return empty, empty, empty, np.zeros(0)
    if _dense(n, steps):
        iu, ju = _pairs(n)
        dist = lengths(positions[iu] - positions[ju])  # (P, S)
        p, t = np.nonzero(dist < radius)
        return iu[p], ju[p], t, dist[p, t]
    chunks = []
    for t in range(steps):
        pts = positions[:, t]
        ij = cKDTree(pts).query_pairs(radius, output_type="ndarray")  # i < j, distances up to radius
        dist = lengths(pts[ij[:, 0]] - pts[ij[:, 1]])
        keep = dist < radius
        chunks.append((ij[keep, 0], ij[keep, 1], np.full(int(keep.sum()), t), dist[keep]))
    i, j, t, dist = (np.concatenate(c) for c in zip(*chunks, strict=True))
    order = np.lexsort((t, j, i))
    return i[order], j[order], t[order], dist[order]


def min_pair_distance(positions: np.ndarray) -> float:
    """The smallest distance between two agents over all steps; positions (N, S, d), N >= 2."""
    n, steps = positions.shape[:2]
    if _dense(n, steps):
        iu, ju = _pairs(n)
        return float(lengths(positions[iu] - positions[ju]).min())
    best = np.inf
    for t in range(steps):
        dist, _ = cKDTree(positions[:, t]).query(positions[:, t], k=2)
        best = min(best, float(dist[:, 1].min()))
    return best
