"""The general models' committed test splits (tests/data/general-<class>.npz): the shipped general models
reproduce the metrics on their cards, the splits hold feasible plans of held-out seeds inside the models'
domains; and the export, metrics and card annotation themselves, on records and a random-weight model made here."""

import json
import shutil

import numpy as np
import pytest

from planner.guesses import interpolation, load_models, network_guess, scenario_class
from planner.learning import class_data, setsplit
from planner.learning.distribution import CLASSES, sample_class
from planner.learning.setdomain import class_violation
from planner.learning.splits import TEST, split_of, split_scenarios
from planner.metrics import evaluate, pair_distances

# On one machine the numpy inference is bit-for-bit repeatable (one thread, fixed order), so the card's numbers
# come back exactly there. Another machine's BLAS may round the float32 matrix products differently; changes of
# that size (float32 rounding of every weight) move the continuous metrics far less than this relative
# tolerance. Counts and fractions are compared exactly: a plan that turns infeasible is a changed plan.
REL = 1e-5
SPLIT_BYTES = 2**20  # each committed general split stays under 1 MB
SEEDS = range(40)  # of the synthetic records below; test-split seeds among them: 3 8 16 21 29 37


def _numbers(metrics: dict, prefix: str = "") -> dict:
    """The metrics' numbers by dotted key (the reasons, split file and seeds left out)."""
    out = {}
    for key, v in metrics.items():
        if isinstance(v, dict):
            out |= _numbers(v, f"{prefix}{key}.")
        elif isinstance(v, int | float) or v is None:
            out[prefix + key] = v
    return out


def _assert_same_metrics(got: dict, want: dict, where: str) -> None:
    g, w = _numbers(got), _numbers(want)
    assert g.keys() == w.keys(), where
    for key, v in w.items():
        if key == "n" or key.endswith((".n", ".fraction")) or v is None:
            assert g[key] == v, (where, key)
        else:
            assert g[key] == pytest.approx(v, rel=REL), (where, key)
    assert got["outside_reasons"] == want["outside_reasons"], where


# ---------- the shipped general models and their committed splits ----------


@pytest.mark.parametrize("name", CLASSES)
def test_a_shipped_general_model_reproduces_its_cards_metrics_on_the_committed_split(shipped_general, name):
    m = shipped_general(name)
    path = setsplit.split_file(name)
    assert path.exists(), f"the shipped {m.name} model has no committed test split {path}"
    want = m.card["metrics"]["committed_test_split"]
    split = setsplit.load_split(path)
    assert want["split_file"] == f"tests/data/{path.name}"
    assert want["seeds"] == split["seed"].tolist()
    _assert_same_metrics(setsplit.metrics_on_split(m, split), want, m.name)


@pytest.mark.parametrize("name", CLASSES)
def test_every_committed_split_scenario_is_inside_the_shipped_models_domain(shipped_general, name):
    m = shipped_general(name)
    split = setsplit.load_split(setsplit.split_file(name))
    for seed, sc in zip(split["seed"], split_scenarios(split), strict=True):
        assert class_violation(m.domain, sc) is None, (m.name, int(seed))


@pytest.mark.parametrize("name", CLASSES)
def test_a_committed_general_split_holds_feasible_plans_of_held_out_seeds(name):
    path = setsplit.split_file(name)
    if not path.exists():
        pytest.skip(f"no committed general test split {path} yet")
    assert path.stat().st_size < SPLIT_BYTES
    split = setsplit.load_split(path)
    seeds = split["seed"]
    # held out: every seed in the test split by its hash, so no general model trains on it
    assert (split_of(seeds) == TEST).all() and (np.diff(seeds) > 0).all()
    assert (split_of(split["left_out_seed"]) == TEST).all() and not set(split["left_out_seed"]) & set(seeds)
    for j, sc in enumerate(split_scenarios(split)):
        states, controls = split["states"][j], split["controls"][j]
        assert scenario_class(sc) == name
        assert states.shape == (sc.n_agents, sc.horizon + 1, sc.nx) and controls.shape == (sc.n_agents, sc.horizon,
                                                                                           sc.nu)
        # the stored truth checked on its own: exact metrics of the stored plan, not the record's flags
        got = evaluate(sc, states, controls)
        assert got.feasible, (int(seeds[j]), got.relative_violations)
        assert got.fuel == pytest.approx(split["fuel"][j], rel=1e-9)


# ---------- export, metrics and annotation on records and a model made here ----------


@pytest.fixture(scope="module")
def records_dir(tmp_path_factory):
    """di2d records of seeds 0..39 as class_data writes them, each plan the straight line; seed 8's marked
    infeasible."""
    root = tmp_path_factory.mktemp("di2d-records")
    for seed in SEEDS:
        sc = sample_class("di2d", seed)
        states, controls = interpolation(sc)
        rec = {"scenario": np.array(sc.model_dump_json()), "seed": np.array(seed),
               "status": np.array("infeasible" if seed == 8 else "converged"), "feasible": np.array(seed != 8),
               "fuel": np.array(np.abs(controls).sum() * sc.dt), "solve_s": np.array(0.5 + seed),
               "iterations": np.array(seed), "states": states, "controls": controls}
        class_data.write_record(root / f"{class_data.record_name('di2d', seed)}.npz", rec)
    return root


@pytest.fixture(scope="module")
def general_dir(tmp_path_factory):
    """A model folder with a random-weight di2d general model carrying its class's domain."""
    from tests.planner.test_general_guess import _general_model

    root = tmp_path_factory.mktemp("general")
    _general_model(root, "di2d", 2, seed=0)
    return root


def _narrow(domain: dict, key: str, bounds: list) -> dict:
    return {**domain, key: bounds}


def test_the_export_takes_the_first_feasible_test_seeds_inside_the_domain_and_says_why_others_are_left_out(
        records_dir, general_dir, tmp_path):
    domain = json.loads((general_dir / "di2d-general" / "card.json").read_text())["domain"]
    out = tmp_path / "general-di2d.npz"
    got = setsplit.export_test_split("di2d", records_dir, out, k=3, domain=_narrow(domain, "n_agents", [1, 20]))
    # test-split seeds 3 8 16 21 29 37: 8 infeasible, 21 has 21 agents, 37 past k
    assert got["seeds"] == [3, 16, 29] and got["n"] == 3 and got["bytes"] == out.stat().st_size
    assert [r["seed"] for r in got["left_out"]] == [8, 21]
    assert got["left_out"][0]["reason"] == "plan not feasible (status infeasible)"
    assert got["left_out"][1]["reason"].startswith("outside the di2d class domain: n_agents 21 outside [1, 20]")
    split = setsplit.load_split(out)
    assert split["left_out_seed"].tolist() == [8, 21]
    for j, seed in enumerate(got["seeds"]):
        rec = np.load(records_dir / f"{class_data.record_name('di2d', seed)}.npz")
        assert split["scenario_json"][j] == str(rec["scenario"])
        np.testing.assert_array_equal(split["states"][j], rec["states"])  # float64 kept: no rounding
        np.testing.assert_array_equal(split["controls"][j], rec["controls"])
        assert split["fuel"][j] == rec["fuel"] and split["solve_s"][j] == rec["solve_s"]


def test_the_export_refuses_a_folder_without_a_usable_record_an_unknown_class_and_no_scenarios(tmp_path):
    with pytest.raises(ValueError, match="no feasible test-split record of class 'di2d'"):
        setsplit.export_test_split("di2d", tmp_path, tmp_path / "out.npz", k=3)
    with pytest.raises(ValueError, match="class: unknown 'di4d'"):
        setsplit.export_test_split("di4d", tmp_path, tmp_path / "out.npz")
    with pytest.raises(ValueError, match="k: expected at least 1 scenario, got 0"):
        setsplit.export_test_split("di2d", tmp_path, tmp_path / "out.npz", k=0)
    assert not (tmp_path / "out.npz").exists()


def test_the_metrics_measure_the_finished_plans_against_the_split_in_separations(records_dir, general_dir, tmp_path):
    out = tmp_path / "split.npz"
    setsplit.export_test_split("di2d", records_dir, out, k=4,
                               domain=json.loads((general_dir / "di2d-general" / "card.json").read_text())["domain"])
    split = setsplit.load_split(out)  # seeds 3 16 21 29 (8 infeasible): 1, 9, 21 and 1 agents
    m = next(x for x in load_models(general_dir, reload=True) if x.name == "di2d-general")
    scen = split_scenarios(split)
    gs = [network_guess(sc, general_dir, m.name) for sc in scen]
    assert all(g.source == "mlp" for g in gs)
    seps = [sc.agent_separation for sc in scen]
    # the truth is the model's own plan: no error, the same fuel
    same = setsplit.metrics_on_split(m, {**split, "states": [g.states for g in gs],
                                         "fuel": np.array([g.metrics.fuel for g in gs])})
    assert same["served"] == {"fraction": 1.0, "n": 4} and same["outside_reasons"] == []
    assert same["rmse_pos_d"]["mean"] == same["rmse_vel_d_per_dt"]["mean"] == 0.0
    assert same["fuel_ratio"]["median"] == pytest.approx(1.0, rel=1e-12)
    # the truth moved by 0.5 d in every position and 0.25 d per step in every velocity
    moved = []
    for g, sc, sep in zip(gs, scen, seps, strict=True):
        shift = np.concatenate([np.full(sc.dim, 0.5 * sep), np.full(sc.dim, 0.25 * sep / sc.dt)])
        moved.append(g.states + shift)
    got = setsplit.metrics_on_split(m, {**split, "states": moved})
    assert got["rmse_pos_d"] == pytest.approx({"mean": 0.5, "median": 0.5, "n": 4}, rel=1e-9)
    assert got["rmse_vel_d_per_dt"] == pytest.approx({"mean": 0.25, "median": 0.25, "n": 4}, rel=1e-9)
    ratios = [g.metrics.fuel / f for g, f in zip(gs, split["fuel"], strict=True)]
    assert got["fuel_ratio"] == pytest.approx({"median": np.median(ratios), "mean": np.mean(ratios), "n": 4})
    # worst pair distance, by brute force over every pair and step, of the plans with two or more agents
    pairs = [pair_distances(g.states[..., :sc.dim]).min() / sep
             for g, sc, sep in zip(gs, scen, seps, strict=True) if sc.n_agents > 1]
    assert got["min_pair_distance_d"] == pytest.approx({"median": np.median(pairs), "n": 2}, rel=1e-12)
    assert got["feasible"]["n"] == got["collision_free"]["n"] == 4
    assert got["collision_free"]["fraction"] == np.mean([g.metrics.min_agent_distance is None
                                                         or g.metrics.min_agent_distance >= sep * (1 - 1e-6)
                                                         for g, sep in zip(gs, seps, strict=True)])


def test_scenarios_outside_the_models_domain_are_left_out_of_its_metrics_with_the_reason(records_dir, general_dir,
                                                                                          tmp_path):
    root = tmp_path / "models"
    shutil.copytree(general_dir, root)
    card_path = root / "di2d-general" / "card.json"
    card = json.loads(card_path.read_text())
    card["domain"] = _narrow(card["domain"], "n_agents", [2, 50])
    card_path.write_text(json.dumps(card))
    out = tmp_path / "split.npz"
    setsplit.export_test_split("di2d", records_dir, out, k=4, domain=_narrow(card["domain"], "n_agents", [1, 50]))
    m = next(x for x in load_models(root, reload=True) if x.name == "di2d-general")
    got = setsplit.metrics_on_split(m, setsplit.load_split(out))  # seeds 3 and 29: one agent each
    assert got["n"] == 4 and got["served"] == {"fraction": 0.5, "n": 4}
    assert got["rmse_pos_d"]["n"] == got["feasible"]["n"] == 2 and got["min_pair_distance_d"]["n"] == 2
    assert len(got["outside_reasons"]) == 1 and "n_agents 1 outside [2, 50]" in got["outside_reasons"][0]


def test_annotating_records_the_metrics_the_weights_reproduce(records_dir, general_dir, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(general_dir, root)
    out = tmp_path / "general-di2d.npz"
    setsplit.export_test_split("di2d", records_dir, out, k=4,
                               domain=json.loads((root / "di2d-general" / "card.json").read_text())["domain"])
    got = setsplit.annotate(root / "di2d-general", out)
    card = json.loads((root / "di2d-general" / "card.json").read_text())
    assert card["metrics"]["committed_test_split"] == got
    assert got["split_file"] == "tests/data/general-di2d.npz" and got["seeds"] == [3, 16, 21, 29]
    assert card["domain"]["n_agents"] == [1, 50]  # the rest of the card kept
    m = next(x for x in load_models(root) if x.name == "di2d-general")
    _assert_same_metrics(setsplit.metrics_on_split(m, setsplit.load_split(out)), got, m.name)
    assert setsplit.annotate(root / "di2d-general", tmp_path / "none.npz") is None
