"""The report's measurements and its targets table, on small known inputs (the full build takes minutes)."""

import numpy as np
import pytest

from planner.guesses import DEFAULT_MODEL_DIR, min_energy
from planner.learning.features import signature
from planner.learning.model import load
from planner.learning.report import _target_rows
from planner.learning.report_measure import baseline_eval, hybrid_eval, network_eval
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
