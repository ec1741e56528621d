"""Shared fixtures: small hand-made scenarios with known answers, sampled scenarios of every family, the
shipped models (the family models alone; the general model of a class, where one is shipped), and scenarios
no shipped model serves."""

from pathlib import Path

import numpy as np
import pytest

from planner import FAMILIES, Scenario, guesses, load_scenario, sample
from planner.scenario import DEFAULT_MEAN_MOTION
from tests.cases import at_rest


@pytest.fixture
def single_di() -> Scenario:
    """One 2-D double-integrator agent from (0, 0) to (1, 1), rest to rest, T = 10, dt = 1, no obstacles.
    u_max = 0.2 leaves the bang-coast-bang optimum (1/9 per axis) unsaturated."""
    return load_scenario({"dt": 1.0, "horizon": 10, "u_max": 0.2, "agent_radius": 0.05, "clearance": 0.05,
                          "agents": at_rest(((0, 0), (1, 1)))})


@pytest.fixture
def single_cwh() -> Scenario:
    """One CWH deputy from 40 m radial to 30 m along-track of the chief, rest to rest, over a quarter orbit."""
    return load_scenario({"dynamics": {"model": "cwh", "mean_motion": DEFAULT_MEAN_MOTION}, "dt": 60.0, "horizon": 23,
                          "u_max": 0.01, "agent_radius": 5.0, "clearance": 5.0,
                          "agents": at_rest(((40, 0, 0), (0, 30, 5)))})


@pytest.fixture
def head_on_swap() -> Scenario:
    """Two 2-D agents swapping ends of a unit segment along x: the straight lines meet head-on at t = T/2."""
    return load_scenario({"dt": 1.0, "horizon": 10, "u_max": 0.2, "agent_radius": 0.05, "clearance": 0.05,
                          "agents": at_rest(((0, 0), (1, 0)), ((1, 0), (0, 0)))})


@pytest.fixture
def di3d() -> Scenario:
    """Two 3-D double-integrator agents, one obstacle off their paths."""
    return load_scenario({"dynamics": {"model": "double_integrator", "dim": 3}, "dt": 0.5, "horizon": 12,
                          "u_max": 0.5, "agent_radius": 0.05, "clearance": 0.05,
                          "agents": at_rest(((0, 0, 0), (1, 1, 1)), ((1, 0, 0), (0, 1, 1))),
                          "obstacles": [{"center": [0.5, -0.5, 0.5], "radius": 0.1}]})


@pytest.fixture(params=sorted(FAMILIES))
def family(request) -> str:
    """Each of the paper's four families by name."""
    return request.param


@pytest.fixture(params=[0, 1, 7])
def seed(request) -> int:
    return request.param


@pytest.fixture
def sampled(family: str, seed: int) -> Scenario:
    """The scenario of `family` drawn with `seed` (every family and seed combination)."""
    return sample(family, seed)


@pytest.fixture(scope="session")
def family_model_dir(tmp_path_factory) -> Path:
    """A model directory holding links to the shipped family models only: tests of the family models' own
    signature and domain matching run on it, since a general model serves what no family model does."""
    from planner.learning.model import CARD
    from planner.learning.setmodel import is_set_model

    root = tmp_path_factory.mktemp("family-models")
    for card in sorted(Path(guesses.DEFAULT_MODEL_DIR).glob(f"*/{CARD}")):
        if not is_set_model(card.parent):
            (root / card.parent.name).symlink_to(card.parent, target_is_directory=True)
    return root


@pytest.fixture
def shipped_general():
    """shipped_general(name): the shipped general model of class name (di2d, di3d, cwh); the test is skipped
    where none is shipped yet."""

    def get(name: str):
        for m in guesses.load_models():
            if guesses.is_general(m) and m.model_class == name and m.card.get("role") == "general":
                return m
        pytest.skip(f"no general {name} model is shipped in {guesses.DEFAULT_MODEL_DIR} yet")

    return get


@pytest.fixture
def unserved():
    """unserved(doc): scenario document doc with MAX_OBSTACLES + 1 more obstacles, small and a swarm's width past
    its agents, so that no shipped model serves it, with or without general models: a family model's signature
    fixes its obstacle count (0 or 1), a general model's domain holds the counts of its class's draws (at most
    MAX_OBSTACLES, planner.learning.distribution)."""
    from planner.learning.distribution import MAX_OBSTACLES

    def add(doc: dict) -> dict:
        dim = len(doc["agents"][0]["start"]) // 2
        pos = np.array([a[key][:dim] for a in doc["agents"] for key in ("start", "goal")])
        low, high = pos.min(axis=0), pos.max(axis=0)
        width = max(float((high - low).max()), 1.0)
        added = [{"center": [float(high[0]) + width * (1 + k), *map(float, low[1:])], "radius": 0.05 * width}
                 for k in range(MAX_OBSTACLES + 1)]
        return {**doc, "obstacles": [*doc.get("obstacles", []), *added]}

    return add
