"""Proximity queries: the k-d tree path of a large swarm finds exactly the pairs a brute-force pass does."""

import numpy as np
import pytest

from planner.proximity import DENSE_PAIR_STEPS, lengths, min_pair_distance, near_pairs


def brute_force(positions: np.ndarray, radius: float) -> list[tuple[int, int, int]]:
    n, steps = positions.shape[:2]
    return [(i, j, t) for i in range(n) for j in range(i + 1, n) for t in range(steps)
            if np.linalg.norm(positions[i, t] - positions[j, t]) < radius]


@pytest.mark.parametrize("n, steps, dim", [(12, 5, 2), (400, 8, 2), (300, 15, 3)])
def test_near_pairs_are_exactly_the_pairs_closer_than_the_radius(n, steps, dim):
    rng = np.random.default_rng(n)
    positions = rng.uniform(0, np.sqrt(n / 10), (n, steps, dim))
    i, j, t, dist = near_pairs(positions, 0.15)
    assert list(zip(i.tolist(), j.tolist(), t.tolist(), strict=True)) == brute_force(positions, 0.15)
    assert np.allclose(dist, np.linalg.norm(positions[i, t] - positions[j, t], axis=-1))


def test_large_swarms_take_the_tree_path_and_agree_with_the_dense_one():
    rng = np.random.default_rng(0)
    n, steps = 600, 3
    assert n * (n - 1) // 2 * steps > DENSE_PAIR_STEPS  # this case exercises the k-d tree
    positions = rng.uniform(0, 8, (n, steps, 2))
    tree = near_pairs(positions, 0.2)
    assert list(zip(*(a.tolist() for a in tree[:3]), strict=True)) == brute_force(positions, 0.2)


@pytest.mark.parametrize("n", [5, 800])
def test_min_pair_distance_is_the_closest_approach_of_any_two_agents(n):
    rng = np.random.default_rng(1)
    positions = rng.uniform(0, 10, (n, 3, 2))
    positions[3, 1] = positions[1, 1] + [0.001, 0.0]  # one known closest pair
    assert min_pair_distance(positions) == pytest.approx(0.001, rel=1e-9)


def test_no_pairs_in_a_swarm_of_one():
    i, j, t, dist = near_pairs(np.zeros((1, 4, 2)), 1.0)
    assert i.size == j.size == t.size == dist.size == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_lengths_are_numpys_norms_to_the_last_digit(dim):
    # The distance queries rely on it: a pair exactly at a threshold must fall on the same side as with np.linalg.norm.
    rng = np.random.default_rng(dim)
    vectors = rng.normal(size=(7, 40, 11, dim)) * rng.uniform(1e-3, 1e3, size=(7, 1, 1, 1))
    assert np.array_equal(lengths(vectors), np.linalg.norm(vectors, axis=-1))
    view = vectors.transpose(1, 0, 2, 3)[:, ::2]  # not contiguous
    assert np.array_equal(lengths(view), np.linalg.norm(view, axis=-1))
