"""The report's measurements and its targets table, on small known inputs (the full build takes minutes)."""

import json

import numpy as np
import pytest

from planner.guesses import DEFAULT_MODEL_DIR, load_models, min_energy
from planner.learning.features import signature
from planner.learning.model import load
from planner.learning.report import Doc, _general_row, _target_rows
from planner.learning.report_measure import baseline_eval, general_eval, hybrid_eval, network_eval
from planner.learning.splits import split_scenarios
from tests.planner.learning.conftest import head


def test_minimum_energy_baseline_is_the_guess_modules_min_energy_start(splits):
    split = head(splits["pro-1"], 5)
    scen = split_scenarios(split)
    base = baseline_eval(split, signature(scen[0]))
    for j, sc in enumerate(scen):
        _, controls = min_energy(sc)
        # the split stores states in float32, so its boundary states carry float32 rounding
        assert base["fuel"][j] == pytest.approx(np.abs(controls).sum() * sc.dt, rel=1e-6)


def test_network_eval_counts_feasible_plans_and_times_inference(splits):
    split = head(splits["di2d-10"], 4)
    m = load(DEFAULT_MODEL_DIR / "di2d-10-100k")
    ev = network_eval(m, split, split_scenarios(split))
    assert 0.0 <= ev["feasible"] <= 1.0 and ev["t_one_s"] > 0 and ev["t_batch_s"] > 0
    assert ev["pred"].shape == split["states"].shape and ev["fuel"].shape == (4,)


def test_hybrid_eval_on_a_convex_family_reaches_one_optimum_from_every_start(splits):
    split = head(splits["pro-1"], 2)
    m = load(DEFAULT_MODEL_DIR / "pro-1")
    hy = hybrid_eval(m, split_scenarios(split), split["fuel"], oracle=split)
    assert hy["oracle"]["n"] == hy["cold"]["n"] == hy["warm"]["n"] == 2
    assert hy["oracle"]["feasible"] == 1.0
    # pro-1 is convex: every start reaches the same LP optimum, no worse than the recorded ground truth
    assert hy["oracle"]["fuel_mean"] == pytest.approx(hy["cold"]["fuel_mean"], rel=1e-6)
    assert hy["warm"]["fuel_mean"] == pytest.approx(hy["cold"]["fuel_mean"], rel=1e-6)
    assert hy["cold"]["fuel_mean"] <= hy["gt_fuel_mean"] * (1 + 1e-6)


def test_targets_are_judged_against_their_thresholds():
    fam = {"models": {"a": {"role": "default", "rmse_state": 0.01, "fuel_ratio": 1.2, "size": 10}},
           "hybrid": {"cold": {"time_median_s": 1.0, "fuel_mean": 1.0},
                      "warm": {"time_median_s": 0.4, "fuel_mean": 1.01, "feasible": 1.0}}}
    rows = {name: ok for name, _, ok, _ in _target_rows({"families": {"di2d-1": fam, "di2d-10": fam}})}
    assert rows["di2d-1 state RMSE <= 0.0129 (paper); aim 0.005"]
    assert not rows["di2d-10 network fuel within 10 % of GT (at 10 instances; 100k asked)"]
    assert rows["di2d-1 hybrid: median refine time from guess <= 0.5x cold"]
    assert not rows["di2d-1 hybrid: mean refined fuel <= 1.005x cold"]
    assert rows["di2d-10 hybrid: 100 % feasible after refinement"]


# ---------- the general model's rows ----------

GENERAL = "cwh-general"


@pytest.fixture(scope="module")
def general_dirs(tmp_path_factory):
    """Two model folders with the shipped pro-1 model beside a random-weight cwh general model: one whose card
    has its class's domain (pro-1's instances inside it), one whose domain starts at 2 agents (all outside)."""
    from tests.planner.test_general_guess import _general_model

    dirs = {}
    for key in ("inside", "outside"):
        root = tmp_path_factory.mktemp(key)
        _general_model(root, "cwh", 3, seed=2)
        (root / "pro-1").symlink_to(DEFAULT_MODEL_DIR / "pro-1")
        dirs[key] = root
    card_path = dirs["outside"] / GENERAL / "card.json"
    card = json.loads(card_path.read_text())
    card["domain"]["n_agents"] = [2, card["domain"]["n_agents"][1]]
    card_path.write_text(json.dumps(card))
    return dirs


def _counting_refine(monkeypatch) -> list:
    import planner.refiner

    calls, refine = [], planner.refiner.refine
    monkeypatch.setattr(planner.refiner, "refine", lambda *a, **k: calls.append(1) or refine(*a, **k))
    return calls


def test_general_eval_measures_the_finished_plans_against_the_ground_truth(splits, general_dirs):
    split = head(splits["pro-1"], 4)
    scen = split_scenarios(split)
    m = next(x for x in load_models(general_dirs["inside"], reload=True) if x.name == GENERAL)
    ev = general_eval(m, general_dirs["inside"], split, scen)
    assert ev["served"].all() and ev["reasons"] == []
    d = ev["pred"] - split["states"]
    assert ev["err"]["state"] == pytest.approx(np.sqrt((d**2).mean(axis=(1, 2, 3))))
    assert ev["err"]["pos"] == pytest.approx(np.sqrt((d[..., :3] ** 2).mean(axis=(1, 2, 3))))
    assert ev["fuel"] == pytest.approx(np.abs(ev["controls"]).sum(axis=(1, 2, 3)) * scen[0].dt)
    # finished plans: exact dynamics, controls within u_max
    assert ev["viol_max"][0] <= 1e-9 and ev["viol_max"][1] <= 1e-9
    assert ev["t_one_s"] > 0


def test_general_eval_leaves_out_the_instances_outside_the_domain_with_the_reason(splits, general_dirs):
    split = head(splits["pro-1"], 3)
    m = next(x for x in load_models(general_dirs["outside"], reload=True) if x.name == GENERAL)
    ev = general_eval(m, general_dirs["outside"], split, split_scenarios(split))
    assert not ev["served"].any() and "err" not in ev
    assert len(ev["reasons"]) == 1 and "n_agents 1 outside [2," in ev["reasons"][0]


def test_hybrid_eval_refines_from_the_general_guess_against_the_same_cold_runs(splits, general_dirs, monkeypatch):
    split = head(splits["pro-1"], 2)
    family = next(x for x in load_models(general_dirs["inside"], reload=True) if x.name == "pro-1")
    calls = _counting_refine(monkeypatch)
    hy = hybrid_eval(family, split_scenarios(split), split["fuel"], general=GENERAL, model_dir=general_dirs["inside"])
    assert len(calls) == 3 * 2  # cold, family guess, general guess: the cold start is solved once per instance
    g = hy["general"]
    assert (g["model"], g["served"], g["n"]) == (GENERAL, 2, 2) and g["guess_ms_median"] > 0
    # pro-1 is convex: the general model's start reaches the cold start's LP optimum too
    assert g["fuel_mean"] == pytest.approx(hy["cold"]["fuel_mean"], rel=1e-6) and g["feasible"] == 1.0


def test_an_instance_outside_the_general_domain_starts_cold_from_the_same_cold_run(splits, general_dirs, monkeypatch):
    split = head(splits["pro-1"], 2)
    family = next(x for x in load_models(general_dirs["outside"], reload=True) if x.name == "pro-1")
    calls = _counting_refine(monkeypatch)
    hy = hybrid_eval(family, split_scenarios(split), split["fuel"], general=GENERAL, model_dir=general_dirs["outside"])
    assert len(calls) == 2 * 2  # cold and family guess only
    g, c = hy["general"], hy["cold"]
    assert g["served"] == 0
    assert (g["time_median_s"], g["fuel_mean"], g["iters_median"]) == (c["time_median_s"], c["fuel_mean"],
                                                                       c["iters_median"])


def test_a_family_without_a_general_model_gets_a_one_line_note_and_no_row(splits, tmp_path):
    split = head(splits["pro-1"], 2)
    doc = Doc(tmp_path, DEFAULT_MODEL_DIR, [load(DEFAULT_MODEL_DIR / "pro-1")], {})
    fnum = {"models": {}}
    _general_row(doc, "pro-1", split, split_scenarios(split), fnum)
    assert doc.lines == ["\n(No general model of class cwh under the model folder: no row for it.)"]
    assert fnum == {"models": {}}
