"""The shipped models (planner/models): one default per family, their cards reproduced by their weights on the
committed test splits, their guesses, and refinement warm-started from them."""

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from planner import refine
from planner.families import sample
from planner.guesses import DEFAULT_MODEL_DIR, controls_from_states, guess, interpolation, load_models
from planner.learning.card import annotate
from planner.learning.evaluation import evaluate_split
from planner.learning.features import signature
from planner.learning.splits import TEST_SPLIT_DIR
from planner.scenario import Scenario
from tests.planner.learning.conftest import SHIPPED_FAMILIES

MODELS = DEFAULT_MODEL_DIR


def _default(models, family):
    found = [m for m in models if m.family == family and m.card["role"] == "default"]
    assert len(found) == 1, f"exactly one default model for {family}"
    return found[0]


def test_shipped_models_have_test_splits_within_budget(models):
    total = 0
    for family in SHIPPED_FAMILIES:
        _default(models, family)
        path = TEST_SPLIT_DIR / f"{family}.npz"
        assert path.exists()
        total += path.stat().st_size
    assert total <= 5 * 2**20, "committed test splits stay within 5 MB"


def test_the_models_ship_inside_the_package():
    import planner

    package = Path(planner.__file__).parent
    assert MODELS.is_relative_to(package)
    assert len(list(MODELS.glob("*/card.json"))) == len(list(MODELS.glob("*/model.safetensors"))) > 0
    pyproject = package.parent / "pyproject.toml"
    if not pyproject.exists():
        pytest.skip("an installed package: the models found above are the ones it ships")
    # every model file is package data, so `pip install .` (no editable install) serves the same models
    patterns = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]["planner"]
    shipped = {p for pattern in patterns for p in package.glob(pattern)}
    assert {p for p in MODELS.rglob("*") if p.is_file()} <= shipped


@pytest.mark.parametrize("family", SHIPPED_FAMILIES)
def test_models_match_their_cards(models, splits, family):
    split = splits[family]
    for m in (x for x in models if x.family == family):
        card = json.loads((Path(m.path) / "card.json").read_text())
        sc = Scenario.model_validate_json(str(split["scenario_json"][0]))
        assert card["signature"] == signature(sc)
        arch = card["architecture"]
        assert [w.shape[1] for w, _ in m.weights[:-1]] == arch["hidden"]
        assert m.weights[0][0].shape[0] == card["features"]["size"] == m.x_mean.size
        assert m.weights[-1][0].shape[1] == card["targets"]["size"] == m.y_mean.size
        assert sum(w.size + b.size for w, b in m.weights) == arch["parameters"]
        # The card's metrics on the committed test split are reproduced by the loaded weights.
        sub = {k: split[k] for k in ("features", "states", "fuel")}
        got = evaluate_split(m, sub)
        want = card["metrics"]["committed_test_split"]
        for key in ("rmse_pos_mean", "rmse_vel_mean", "fuel_net_mean"):
            assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-9), (m.name, key)


def test_annotating_a_shipped_model_again_reproduces_its_card(tmp_path):
    src = MODELS / "di2d-1"
    shutil.copytree(src, tmp_path / "di2d-1")
    got = annotate(tmp_path / "di2d-1")
    want = json.loads((src / "card.json").read_text())["metrics"]["committed_test_split"]
    assert got["seeds"] == want["seeds"] and got["n"] == want["n"]
    for key in ("rmse_pos_mean", "rmse_vel_mean", "rmse_state_mean", "fuel_net_mean", "fuel_true_mean"):
        assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-9), key


@pytest.mark.parametrize("family", SHIPPED_FAMILIES)
def test_guess_shapes_boundaries_and_controls(models, splits, family):
    split = splits[family]
    for j in range(3):
        sc = Scenario.model_validate_json(str(split["scenario_json"][j]))
        g = guess(sc, MODELS)
        assert g.source == "mlp" and g.family == family
        assert g.states.shape == (sc.n_agents, sc.horizon + 1, sc.nx)
        assert g.controls.shape == (sc.n_agents, sc.horizon, sc.nu)
        np.testing.assert_array_equal(g.states[:, 0], sc.starts)
        np.testing.assert_array_equal(g.states[:, -1], sc.goals)
        np.testing.assert_allclose(g.controls, controls_from_states(sc, g.states), rtol=1e-6,
                                   atol=1e-9 * sc.u_max)
        assert g.metrics.fuel == pytest.approx(np.abs(g.controls).sum() * sc.dt)
        assert np.isfinite(g.latency_ms) and g.latency_ms > 0  # speed is measured in bench/, not asserted here
        if family == "pro-10":
            # It plans each deputy's own transfer and ignores collisions: cheaper than the collision-free
            # ground truth, which it must still approach (checked below).
            assert g.metrics.fuel < split["fuel"][j]
        # The guess is far closer to the optimum than the straight line.
        lin, _ = interpolation(sc)
        err_g = np.abs(g.states - split["states"][j]).mean()
        err_l = np.abs(lin - split["states"][j]).mean()
        assert err_g < 0.5 * err_l


def test_uncovered_scenario_falls_back_to_interpolation(models, unserved):
    other = Scenario.model_validate(unserved(sample("di2d-1", 0).model_dump(mode="json")))  # too many obstacles
    g = guess(other, MODELS)
    assert g.source == "interpolation" and g.family is None and "no model" in g.message
    states, controls = interpolation(other)
    np.testing.assert_array_equal(g.states, states)
    np.testing.assert_array_equal(g.controls, controls)


def test_load_models_is_cached(models):
    assert load_models(MODELS) is models


@pytest.mark.parametrize("family, k", [("di2d-1", 3), ("di2d-10", 2), ("pro-1", 2), ("pro-10", 1)])
def test_warm_started_refinement_ends_feasible(models, splits, family, k):
    split = splits[family]
    for j in range(k):
        sc = Scenario.model_validate_json(str(split["scenario_json"][j]))
        g = guess(sc, MODELS)
        res = refine(sc, g.states, g.controls)
        assert res.warm_started
        assert res.metrics.feasible, (family, j, res.status, res.metrics.relative_violations)
        # pro-10 is nonconvex with many local optima: a guess can lead to another one than the ground truth's.
        slack = 1.10 if family == "pro-10" else 1.05
        assert res.metrics.fuel <= slack * split["fuel"][j] + 1e-12
