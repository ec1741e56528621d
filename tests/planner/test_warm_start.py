"""The one warm-start policy (`planner.guesses.refine_start`): refine from a network's guess, else cold."""

import dataclasses

import numpy as np

from planner import guess, load_scenario, refine, sample
from planner.guesses import refine_start


def test_a_networks_guess_is_the_start_when_warm_start_is_asked_for():
    s = sample("di2d-1", 3)
    g = guess(s)
    assert g.source == "mlp"
    states, controls = refine_start(g, warm_start=True)
    assert states is g.states and controls is g.controls
    assert refine(s, states, controls).warm_started is True


def test_the_straight_line_fallback_gives_the_refiners_cold_start(unserved):
    s = load_scenario(unserved(sample("di2d-1", 3).model_dump(mode="json")))  # more obstacles than any model takes
    g = guess(s)
    assert g.source == "interpolation"
    assert refine_start(g, warm_start=True) is None
    cold, from_line = refine(s), refine(s, g.states, g.controls)
    assert cold.warm_started is False and from_line.warm_started is True  # what the policy avoids


def test_warm_start_false_always_gives_the_cold_start():
    g = guess(sample("pro-1", 0))
    assert g.source == "mlp" and refine_start(g, warm_start=False) is None
    assert refine_start(dataclasses.replace(g, source="interpolation"), warm_start=False) is None


def test_the_default_is_warm():
    g = guess(sample("di2d-1", 0))
    start = refine_start(g)
    assert start is not None and np.array_equal(start[0], g.states)
