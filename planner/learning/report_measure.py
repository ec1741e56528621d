"""The measurements behind reports/paper.md: network accuracy, fuel, violations and inference time on a
committed test split (a family model's forward pass; a general model's whole `network_guess`); the
minimum-energy baseline; refinement from the network guesses against the cold start.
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


def _violations(metrics) -> list[float]:
    rel = metrics.relative_violations
    return [rel.dynamics, rel.control, rel.collision, rel.obstacle]


def general_of(models: list, scenario: Scenario):
    """The general model (card role "general") of the scenario's dynamics class among models, or None."""
    from planner.guesses import is_general, scenario_class

    cls = scenario_class(scenario)
    return next((m for m in models if is_general(m) and m.card.get("role") == "general" and m.model_class == cls),
                None)


def general_eval(model, model_dir: str | Path, split: dict, scenarios: list[Scenario]) -> dict:
    """A general model on a committed test split: its plan for each instance is `network_guess(scenario,
    model=model.name)` (the best candidate finished exactly), compared with the split's ground truth on the
    instances its domain holds (`served`, a (K,) mask); the others get the straight line and are left out of
    every statistic, their reasons kept. t_one_s: the median latency of the whole call (model choice,
    candidates, their order, finishing and the exact metrics), one thread, after one untimed call."""
    from scipy import stats

    from planner.guesses import network_guess

    network_guess(scenarios[0], model_dir, model.name)  # untimed: loading the models is not inference
    gs = [network_guess(sc, model_dir, model.name) for sc in scenarios]
    served = np.array([g.source == "mlp" for g in gs])
    pred = np.stack([g.states for g in gs])
    controls = np.stack([g.controls for g in gs])
    gt_fuel = split["fuel"][served]
    out = {"served": served, "reasons": sorted({g.reason for g in gs if g.source != "mlp"}), "pred": pred,
           "controls": controls, "gt_fuel": gt_fuel}
    if not served.any():
        return out
    sig = scenarios[0]
    fuel = plan_fuel(controls[served], sig.dt)
    rel = np.array([_violations(g.metrics) for g, s in zip(gs, served, strict=True) if s])
    p = float(stats.ttest_ind(fuel, gt_fuel, equal_var=False).pvalue) if len(fuel) > 1 else float("nan")
    return {**out, "err": state_errors(pred[served], split["states"][served], sig.dim), "fuel": fuel, "p": p,
            "feasible": float(np.mean([g.metrics.feasible for g, s in zip(gs, served, strict=True) if s])),
            "viol_median": np.median(rel, axis=0), "viol_max": rel.max(axis=0),
            "t_one_s": float(np.median([g.latency_ms for g, s in zip(gs, served, strict=True) if s])) / 1e3}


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
                oracle: dict | None = None, general: str | None = None, model_dir: str | Path | None = None) -> dict:
    """Refine from the network guess vs from the cold start. recorded: take the cold-start side from the
    test split's datagen records (same refiner run, same instances) instead of solving again. oracle: also
    refine from the ground-truth plan itself (the best any guess could do). general: also refine from that
    general model's guess ("general", with its `model` and how many instances it `served`), on the same
    instances against the same cold runs; an instance outside its domain starts cold, as `refine_start` has it
    (the cold run is reused, not repeated). The guesses are the networks' own (`network_guess`), never the
    straight line that `guess` may prefer: the report measures the networks. model_dir: where the models are
    (default: the family model's folder)."""
    from planner.guesses import network_guess
    from planner.refiner import refine

    model_dir = Path(model.path).parent if model_dir is None else model_dir
    rows = {"cold": [], "warm": [], "oracle": [], "general": []}
    served = 0
    for j, sc in enumerate(scenarios):
        if oracle is not None:
            rows["oracle"].append(_row(refine(sc, oracle["states"][j], oracle["controls"][j])))
        rows["cold"].append(_recorded_row(recorded, j) if recorded is not None else _row(refine(sc)))
        rows["warm"].append(_warm_row(sc, network_guess(sc, model_dir, model.name)))
        if general is not None:
            g = network_guess(sc, model_dir, general)
            served += g.source == "mlp"
            rows["general"].append(_warm_row(sc, g) if g.source == "mlp"
                                   else (*rows["cold"][-1], float("nan"), g.latency_ms))
    out = {key: _summary(rs) for key, rs in rows.items() if rs}
    for key in ("warm", "general"):
        if key in out:
            out[key]["guess_ms_median"] = float(np.median([r[6] for r in rows[key]]))
    if general is not None:
        out["general"] |= {"model": general, "served": served}
    out["gt_fuel_mean"] = float(np.mean(gt_fuel[: len(scenarios)]))
    return out


def _warm_row(scenario: Scenario, g) -> tuple:
    """A refinement from guess g: the summary row, the wall time of the call and the guess's latency."""
    from planner.refiner import refine

    t0 = time.perf_counter()
    r = refine(scenario, g.states, g.controls)
    return (*_row(r), time.perf_counter() - t0, g.latency_ms)
