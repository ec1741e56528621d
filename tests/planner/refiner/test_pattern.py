"""The collision-row pattern: close pairs against a brute-force reference, normals, the deep-crossing rule,
growth and the carry-over of row values between patterns."""

import numpy as np
import pytest

from planner import sample
from planner.guesses import interpolation
from planner.reference import close_pairs as reference_close_pairs
from planner.refiner.pattern import Pattern, close_pairs, grown_pattern, initial_pattern, normals, perpendicular
from planner.refiner.problem import Problem
from tests.planner.refiner.scenarios import rest_to_rest


@pytest.mark.parametrize("family,seed", [("di2d-10", 0), ("di2d-1", 0), ("pro-10", 2)])
def test_close_pairs_match_a_brute_force_search(family, seed):
    s = sample(family, seed)
    p = Problem.of(s)
    states, controls = interpolation(s)
    pairs, obs = close_pairs(p, p.to_z(states, controls), 1.5)
    ref_pairs, ref_obs = reference_close_pairs(s, states, 1.5)
    assert pairs == {tuple(map(int, r)) for r in ref_pairs}
    assert obs == {tuple(map(int, r)) for r in ref_obs}
    assert all(0 < t < s.horizon for *_, t in pairs | obs)  # boundary states are fixed: no rows there


def test_initial_pattern_takes_the_pairs_within_the_candidate_buffer_sorted():
    s = sample("di2d-10", 0)
    p = Problem.of(s)
    z = p.to_z(*interpolation(s))
    pattern = initial_pattern(p, z)
    pairs, obs = close_pairs(p, z, 1 + p.settings.pattern.candidate_buffer)
    assert [tuple(r) for r in pattern.pairs.tolist()] == sorted(pairs)
    assert [tuple(r) for r in pattern.obs.tolist()] == sorted(obs)
    assert pattern.k_rows == len(pairs) + len(obs) > 0


def test_normals_point_from_the_other_centre_to_the_agent():
    s = sample("di2d-10", 1)
    p = Problem.of(s)
    states, controls = interpolation(s)
    z = p.to_z(states, controls)
    pattern = Pattern.of(*close_pairs(p, z, 3.0))
    nu_p, nu_o = normals(p, pattern, z)
    pos = states[:, :, : s.dim]
    i, j, t = pattern.pairs.T
    diff = pos[i, t] - pos[j, t]
    shallow = np.linalg.norm(diff, axis=1) >= p.settings.pattern.deep_fraction * s.agent_separation
    assert shallow.any()
    expect = diff[shallow] / np.linalg.norm(diff[shallow], axis=1, keepdims=True)
    np.testing.assert_allclose(nu_p[shallow], expect, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(nu_p, axis=1), 1.0, atol=1e-12)
    assert nu_o.shape == (len(pattern.obs), 2)


def test_a_head_on_crossing_steps_aside_on_one_side_at_every_step():
    # Two agents swapping ends of a segment along x meet at its middle: the offset between them is along the
    # motion, so normals along it would push the steps before and after the crossing to opposite sides.
    s = rest_to_rest(((0, 0), (1, 0)), ((1, 0), (0, 0)))
    p = Problem.of(s)
    z = p.to_z(*interpolation(s))
    pattern = Pattern.of({(0, 1, t) for t in range(1, s.horizon)}, set())
    nu_p, _ = normals(p, pattern, z)
    pos = p.positions(z)
    deep = np.linalg.norm(pos[0, 1:-1] - pos[1, 1:-1], axis=1) < p.settings.pattern.deep_fraction * p.d_agent
    assert deep.any()
    motion = (s.goals[0, :2] - s.starts[0, :2]) - (s.goals[1, :2] - s.starts[1, :2])
    np.testing.assert_allclose(nu_p[deep] @ motion, 0.0, atol=1e-12)  # across the relative motion
    assert np.all(nu_p[deep] == nu_p[deep][0])  # the same side at every deep step


@pytest.mark.parametrize("v", [[[3.0, 4.0]], [[0.0, 0.0]], [[1.0, 2.0, 3.0]], [[0.0, 0.0, 2.0]], [[0.0, 0.0, 0.0]]])
def test_perpendicular_gives_unit_vectors_at_right_angles(v):
    v = np.array(v)
    out = perpendicular(v)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.einsum("kd,kd->k", out, v), 0.0, atol=1e-12)


def test_the_pattern_grows_only_when_a_pair_outside_it_comes_close():
    s = sample("di2d-10", 0)
    p = Problem.of(s)
    z = p.to_z(*interpolation(s))
    pattern = initial_pattern(p, z)
    assert grown_pattern(p, pattern, z) is None  # nothing outside the pattern is close
    # Without its rows, the close pairs force growth, and every pair within (1 + growth_buffer) d joins.
    grown = grown_pattern(p, Pattern.empty(), z)
    pairs, obs = close_pairs(p, z, 1 + p.settings.pattern.growth_buffer)
    assert {tuple(r) for r in grown.pairs.tolist()} == pairs and {tuple(r) for r in grown.obs.tolist()} == obs
    assert grown.k_rows > pattern.k_rows


def test_row_values_carry_over_by_pair():
    old = Pattern.of({(0, 1, 3), (0, 2, 5)}, {(1, 0, 4)})
    new = Pattern.of({(0, 1, 3), (1, 2, 2)}, {(1, 0, 4), (2, 0, 7)})
    values = np.array([10.0, 20.0, 30.0])  # rows (0, 1, 3), (0, 2, 5), obstacle (1, 0, 4)
    carried = new.carry(values, old)
    # new rows: pairs (0, 1, 3), (1, 2, 2), obstacles (1, 0, 4), (2, 0, 7)
    np.testing.assert_array_equal(carried, [10.0, 0.0, 30.0, 0.0])
    np.testing.assert_array_equal(Pattern.empty().carry(values, old), np.zeros(0))
