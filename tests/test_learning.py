"""Learned guesses: features, dynamics layer, datagen shards, shipped models vs their cards, guesses, warm starts.

Uses only the committed models (models/) and test splits (tests/data/); no training or datagen beyond a
three-instance datagen smoke run.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from planner.families import sample
from planner.guess import DEFAULT_MODEL_DIR, controls_from_states, guess, interpolation, load_models
from planner.learning import datagen
from planner.learning.features import (
    boundary_from_features,
    control_maps,
    feature_layout,
    features,
    signature,
)
from planner.learning.train import evaluate_split, load_test_split, split_of
from planner.metrics import evaluate
from planner.refiner import refine
from planner.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
MODELS = DEFAULT_MODEL_DIR
FAMILIES = ("di2d-1", "di2d-10", "pro-1", "pro-10")


def test_features_follow_the_paper_layout():
    for family, per_agent, per_obstacle in (("di2d-1", 12, 3), ("pro-1", 18, 0), ("di2d-10", 12, 0)):
        sc = sample(family, 5)
        f = features(sc)
        assert f.shape == (sc.n_agents * per_agent + sc.n_obstacles * per_obstacle,)
        assert len(feature_layout(sc.n_agents, sc.dim, sc.n_obstacles)) == f.size
        starts, goals = boundary_from_features(f, sc.n_agents, sc.dim)
        np.testing.assert_array_equal(starts, sc.starts)
        np.testing.assert_array_equal(goals, sc.goals)
        acc = f[: sc.n_agents * per_agent].reshape(sc.n_agents, 6, sc.dim)[:, [2, 5]]
        assert not acc.any(), "accelerations are zeros"
    sc = sample("di2d-1", 3)
    np.testing.assert_array_equal(features(sc)[-3:], [*sc.obstacle_centers[0], sc.obstacle_radii[0]])


@pytest.mark.parametrize("family", ["di2d-10", "pro-1"])
def test_dynamics_layer_meets_the_boundary_for_any_delta(family):
    sc = sample(family, 1)
    sig = signature(sc)
    k_me, proj, phi0, psi = control_maps(sig)
    rng = np.random.default_rng(0)
    u = np.concatenate([sc.starts, sc.goals], axis=1) @ k_me.T + rng.normal(size=(sc.n_agents, k_me.shape[0])) @ proj.T
    states = np.einsum("tij,nj->nti", phi0, sc.starts) + np.einsum("tik,nk->nti", psi, u)
    controls = u.reshape(sc.n_agents, sc.horizon, sc.nu)
    m = evaluate(sc, states, controls)
    assert m.relative_violations.dynamics < 1e-9
    assert m.relative_violations.boundary < 1e-8


def test_split_is_a_fixed_function_of_the_seed():
    seeds = np.arange(20000)
    s = split_of(seeds)
    np.testing.assert_array_equal(s, split_of(seeds))
    frac = np.bincount(s, minlength=3) / len(s)
    np.testing.assert_allclose(frac, [0.70, 0.15, 0.15], atol=0.01)


def test_datagen_shards_resume_and_count_every_outcome(tmp_path):
    out = tmp_path / "di2d-1"
    res = datagen.run("di2d-1", 3, seed=7, out_dir=out, workers=1, shard_size=2, progress=False)
    assert res.solved_now == 3 and sorted(p.name for p in out.glob("shard_*.npz")) == [
        "shard_00000000.npz", "shard_00000001.npz"]
    again = datagen.run("di2d-1", 3, seed=7, out_dir=out, workers=1, shard_size=2, progress=False)
    assert again.solved_now == 0, "finished shards are skipped"
    arrays, report = datagen.load(out, policy="near")
    assert report["attempted"] == 3
    assert report["accepted"] + report["left_out"] == 3
    assert sum(report["status_counts"].values()) == 3
    assert arrays["states"].shape[1:] == (1, 11, 4) and arrays["controls"].shape[1:] == (1, 10, 2)
    np.testing.assert_array_equal(arrays["features"][0], features(sample("di2d-1", int(arrays["seed"][0]))))
    with pytest.raises(ValueError, match="holds family"):
        datagen.run("di2d-1", 3, seed=8, out_dir=out, workers=1, shard_size=2, progress=False)


@pytest.fixture(scope="module")
def models():
    return load_models(MODELS)


def _default(models, family):
    found = [m for m in models if m.family == family and m.card["role"] == "default"]
    assert len(found) == 1, f"exactly one default model for {family}"
    return found[0]


def test_shipped_models_have_test_splits_within_budget(models):
    total = 0
    for family in FAMILIES:
        _default(models, family)
        path = ROOT / "tests" / "data" / f"{family}.npz"
        assert path.exists()
        total += path.stat().st_size
    assert total <= 5 * 2**20, "committed test splits stay within 5 MB"


@pytest.mark.parametrize("family", FAMILIES)
def test_models_match_their_cards(models, family):
    split = load_test_split(family)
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


@pytest.mark.parametrize("family", FAMILIES)
def test_guess_shapes_boundaries_and_controls(models, family):
    split = load_test_split(family)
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
        assert np.isfinite(g.latency_ms) and g.latency_ms < 50
        if family == "pro-10":
            # Trained on pro-1 only, it plans each deputy's own transfer and ignores collisions: cheaper than
            # the collision-free ground truth, which it must still approach (checked below).
            assert g.metrics.fuel < split["fuel"][j]
        # The guess is far closer to the optimum than the straight line.
        lin, _ = interpolation(sc)
        err_g = np.abs(g.states - split["states"][j]).mean()
        err_l = np.abs(lin - split["states"][j]).mean()
        assert err_g < 0.5 * err_l


def test_uncovered_scenario_falls_back_to_interpolation(models):
    sc = sample("di2d-1", 0)
    other = Scenario.model_validate({**sc.model_dump(), "horizon": 12})
    g = guess(other, MODELS)
    assert g.source == "interpolation" and g.family is None and "no model" in g.message
    states, controls = interpolation(other)
    np.testing.assert_array_equal(g.states, states)
    np.testing.assert_array_equal(g.controls, controls)


def test_load_models_is_cached(models):
    assert load_models(MODELS) is models


def test_model_loads_without_code_execution():
    from safetensors.numpy import load_file

    for card in MODELS.glob("*/card.json"):
        tensors = load_file(str(card.parent / "model.safetensors"))
        assert all(k.startswith(("layers.", "norm.")) for k in tensors)


@pytest.mark.parametrize("family, k", [("di2d-1", 3), ("di2d-10", 2), ("pro-1", 2), ("pro-10", 1)])
def test_warm_started_refinement_ends_feasible(models, family, k):
    split = load_test_split(family)
    for j in range(k):
        sc = Scenario.model_validate_json(str(split["scenario_json"][j]))
        g = guess(sc, MODELS)
        res = refine(sc, g.states, g.controls)
        assert res.warm_started
        assert res.metrics.feasible, (family, j, res.status, res.metrics.relative_violations)
        # pro-10 is nonconvex with many local optima: a guess can lead to another one (test instance 0: 1.075x
        # the ground truth's fuel with the 7020-instance network; the report's mean over 30 is 1.03x).
        slack = 1.10 if family == "pro-10" else 1.05
        assert res.metrics.fuel <= slack * split["fuel"][j] + 1e-12
