"""The measurements behind reports/paper.md: network accuracy, fuel, violations and inference time on a
committed test split; the minimum-energy baseline; refinement from the network guess against the cold start.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from planner.learning.evaluation import plan_fuel, state_errors
from planner.learning.features import baseline_maps, baseline_states, control_maps
from planner.learning.splits import TEST_SPLIT_DIR
from planner.scenario import Scenario

ONE_SAMPLE_REPEATS = 300  # one-sample inference is sub-millisecond: many repeats for a stable median
BATCH_SIZE = 2000  # the paper's batch timing (pro-1: 2000 samples)
BATCH_REPEATS = 5
FEASIBLE_REL = 1e-6  # a recorded plan is feasible when every relative violation is at most this


def _timeit(fn, repeat: int) -> float:
    """Median wall time of `repeat` calls, seconds."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def gt_hashes(family: str, models) -> list[str]:
    """Refiner hash(es) of a family's committed test split: recorded in the split file, else those of the
    family's own data source in its default model's card."""
    path = TEST_SPLIT_DIR / f"{family}.npz"
    if path.exists():
        with np.load(path) as z:
            if "refiner_hashes" in z.files:
                return sorted(str(h) for h in np.atleast_1d(z["refiner_hashes"]))
    for m in models:
        if m.family == family and m.card["role"] == "default":
            for src in m.card["data"]["sources"]:
                if src["family"] == family:
                    return sorted(src.get("refiner_hashes", []))
    return []


def _inference_times(model, feats: np.ndarray) -> tuple[float, float]:
    """Median seconds of one sample (BLAS on one thread, as `planner.guesses.guess` runs it) and of a batch."""
    from planner.guesses import single_thread

    one = feats[:1]
    with single_thread():
        t_one = _timeit(lambda: model.predict(one), ONE_SAMPLE_REPEATS)
    reps = int(np.ceil(BATCH_SIZE / len(feats)))
    batch = np.tile(feats, (reps, 1))[:BATCH_SIZE]
    return t_one, _timeit(lambda: model.predict(batch), BATCH_REPEATS)


def network_eval(model, split: dict, scenarios: list[Scenario]) -> dict:
    """Accuracy, fuel, violations and timing of one model on a committed test split."""
    from scipy import stats

    from planner.metrics import evaluate

    pred, controls = model.predict(split["features"])
    err = state_errors(pred, split["states"], model.signature["dim"])
    fuel = plan_fuel(controls, model.signature["dt"])
    mets = [evaluate(sc, pred[j], controls[j]) for j, sc in enumerate(scenarios)]
    rel = np.array([[m.relative_violations.dynamics, m.relative_violations.control, m.relative_violations.collision,
                     m.relative_violations.obstacle] for m in mets])
    t_one, t_batch = _inference_times(model, split["features"])
    p = float(stats.ttest_ind(fuel, split["fuel"], equal_var=False).pvalue) if len(fuel) > 1 else float("nan")
    return {
        "err": err, "fuel": fuel, "pred": pred, "controls": controls, "p": p,
        "feasible": float(np.mean([m.feasible for m in mets])),
        "viol_median": np.median(rel, axis=0), "viol_max": rel.max(axis=0),
        "t_one_s": t_one, "t_batch_s": t_batch,
    }


def baseline_eval(split: dict, sig: dict) -> dict:
    """The minimum-energy transfer (no network): the starting point of our residual models."""
    phi0, phit = baseline_maps(sig, "min_energy")
    st = split["states"]
    pred = baseline_states(st[:, :, 0], st[:, :, -1], phi0, phit)
    k_me = control_maps(sig)[0]
    u = np.concatenate([st[:, :, 0], st[:, :, -1]], axis=-1) @ k_me.T
    fuel = np.abs(u).sum(axis=(1, 2)) * sig["dt"]
    return {"err": state_errors(pred, st, sig["dim"]), "fuel": fuel}


def _row(r) -> tuple:
    return r.iterations, r.timings["total_s"], r.metrics.fuel, r.metrics.feasible, r.status.value


def _recorded_row(recorded: dict, j: int) -> tuple:
    return (int(recorded["iterations"][j]), float(recorded["solve_s"][j]), float(recorded["fuel"][j]),
            bool(recorded["max_rel_violation"][j] <= FEASIBLE_REL), str(recorded["status"][j]))


def _summary(rows: list[tuple]) -> dict:
    a = np.array([r[:4] for r in rows], dtype=float)
    return {"iters_median": float(np.median(a[:, 0])), "time_median_s": float(np.median(a[:, 1])),
            "fuel_mean": float(a[:, 2].mean()), "feasible": float(a[:, 3].mean()),
            "statuses": dict(zip(*np.unique([r[4] for r in rows], return_counts=True), strict=True)),
            "n": len(rows)}


def hybrid_eval(model, scenarios: list[Scenario], gt_fuel: np.ndarray, recorded: dict | None = None,
                oracle: dict | None = None) -> dict:
    """Refine from the network guess vs from the cold start. recorded: take the cold-start side from the
    test split's datagen records (same refiner run, same instances) instead of solving again. oracle: also
    refine from the ground-truth plan itself (the best any guess could do). The guess is the network's own
    (`network_guess`), never the straight line that `guess` may prefer: the report measures the network."""
    from planner.guesses import network_guess
    from planner.refiner import refine

    rows = {"cold": [], "warm": [], "oracle": []}
    for j, sc in enumerate(scenarios):
        if oracle is not None:
            rows["oracle"].append(_row(refine(sc, oracle["states"][j], oracle["controls"][j])))
        rows["cold"].append(_recorded_row(recorded, j) if recorded is not None else _row(refine(sc)))
        g = network_guess(sc, model_dir=Path(model.path).parent, model=model.name)
        t0 = time.perf_counter()
        r = refine(sc, g.states, g.controls)
        wall = time.perf_counter() - t0
        rows["warm"].append((*_row(r), wall, g.latency_ms))
    out = {key: _summary(rs) for key, rs in rows.items() if rs}
    out["warm"]["guess_ms_median"] = float(np.median([r[6] for r in rows["warm"]]))
    out["gt_fuel_mean"] = float(np.mean(gt_fuel[: len(scenarios)]))
    return out
