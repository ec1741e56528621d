"""The committed test splits of the general models (tests/data/general-<class>.npz) and a general model's metrics
on them, recorded in its card (`annotate`) and reproduced from the shipped weights by the tests.

A split holds the first k records (by seed) of a class (`planner.learning.class_data`) whose seed is in the test
split (`planner.learning.splits.split_of`, a fixed hash of the seed: no general model trains on these seeds),
whose plan is feasible and whose scenario is inside the class's domain (`planner.learning.setdomain`); the
records passed over on the way are listed with the reason. Scenarios differ in agents and steps, so the plans
are stored flat (float64: the refiner's plans meet the separations to within rounding, which float32 would
break), with each plan's shape beside them.

Metrics (`metrics_on_split`): the model's plan for each scenario is `planner.guesses.network_guess` naming the
model (its best candidate finished exactly), compared with the split's plan on the scenarios it serves:
    served               fraction of the scenarios the model serves (the others get the straight line)
    rmse_pos_d           RMSE of the positions over agents, steps 0..T and axes, in units of the required
                         separation d of the scenario
    rmse_vel_d_per_dt    the same for the velocities, in d per time step dt
    fuel_ratio           the plan's fuel / the split plan's fuel
    feasible             fraction of plans feasible by `planner.metrics.evaluate`
    collision_free       fraction of plans whose agents keep the separation d (within FEASIBILITY_TOL)
    min_pair_distance_d  the plan's smallest distance between two agents / d (scenarios of two or more agents)
each with n, the number of scenarios it is taken over.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planner.learning.splits import TEST, TEST_SPLIT_DIR, split_of

SPLIT_K = {"di2d": 60, "di3d": 40, "cwh": 24}  # scenarios per split: each file well under 1 MB
_TINY = 1e-300  # guards the fuel ratio against a zero denominator


def split_file(name: str) -> Path:
    """Where the committed test split of class `name` lives."""
    return TEST_SPLIT_DIR / f"general-{name}.npz"


def export_test_split(name: str, data_dir: str | Path, out_path: str | Path | None = None, k: int | None = None,
                      domain: dict | None = None) -> dict:
    """Write the test split of class `name` from the records under data_dir (module docstring): the first k
    (default SPLIT_K[name]) test-split records by seed with a feasible plan and a scenario inside `domain`
    (default: `setdomain.class_domain(name)`, as a general model's card records it). Returns its path, size,
    seeds and the records left out with their reasons."""
    from planner.learning import class_data
    from planner.learning.setdomain import class_domain, class_violation
    from planner.scenario import Scenario

    if name not in SPLIT_K:
        raise ValueError(f"class: unknown {name!r}; choose one of {', '.join(SPLIT_K)}")
    k = SPLIT_K[name] if k is None else k
    if k < 1:
        raise ValueError(f"k: expected at least 1 scenario, got {k}")
    domain = class_domain(name) if domain is None else domain
    taken: list[dict] = []
    left_out: list[tuple[int, str]] = []
    for rec in class_data.records(data_dir, name, feasible_only=False):
        seed = int(rec["seed"])
        if split_of(seed) != TEST:
            continue
        if not bool(rec["feasible"]):
            left_out.append((seed, f"plan not feasible (status {rec['status']})"))
        elif (why := class_violation(domain, Scenario.model_validate_json(rec["scenario"]))) is not None:
            left_out.append((seed, f"outside the {name} class domain: {why}"))
        else:
            taken.append(rec)
            if len(taken) == k:
                break
    if not taken:
        raise ValueError(f"{data_dir}: no feasible test-split record of class {name!r} inside its domain")
    out_path = Path(out_path or split_file(name))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out_path,
        name=np.array(name),
        seed=np.array([int(r["seed"]) for r in taken]),
        scenario_json=np.array([r["scenario"] for r in taken]),
        state_shape=np.array([r["states"].shape for r in taken]),
        control_shape=np.array([r["controls"].shape for r in taken]),
        states=np.concatenate([r["states"].ravel() for r in taken]).astype(np.float64),
        controls=np.concatenate([r["controls"].ravel() for r in taken]).astype(np.float64),
        fuel=np.array([float(r["fuel"]) for r in taken]),
        status=np.array([str(r["status"]) for r in taken]),
        solve_s=np.array([float(r["solve_s"]) for r in taken]),
        iterations=np.array([int(r["iterations"]) for r in taken]),
        left_out_seed=np.array([s for s, _ in left_out], dtype=np.int64),
        left_out_reason=np.array([why for _, why in left_out], dtype=str),
        source=np.array(f"planner.learning.class_data records under {data_dir}"),
    )
    return {"path": str(out_path), "n": len(taken), "bytes": out_path.stat().st_size,
            "seeds": [int(r["seed"]) for r in taken], "left_out": [{"seed": s, "reason": w} for s, w in left_out]}


def _unflatten(flat: np.ndarray, shapes: np.ndarray) -> list[np.ndarray]:
    sizes = np.prod(shapes, axis=1)
    parts = np.split(flat, np.cumsum(sizes)[:-1])
    return [p.reshape(tuple(int(x) for x in shape)) for p, shape in zip(parts, shapes, strict=True)]


def load_split(path: str | Path) -> dict:
    """A general test split: its arrays, with `states` and `controls` as lists of (N, T+1, nx) and (N, T, nu)
    plans (float64, as stored); `scenario_json` re-validates to Scenario (`splits.split_scenarios`)."""
    with np.load(path, allow_pickle=False) as z:
        out = {key: z[key] for key in z.files}
    out["states"] = _unflatten(out["states"], out["state_shape"])
    out["controls"] = _unflatten(out["controls"], out["control_shape"])
    return out


def _stats(values: list[float], *keys: str) -> dict:
    arr = np.asarray(values, dtype=float)
    funcs = {"mean": np.mean, "median": np.median, "fraction": np.mean}
    return {**{key: float(funcs[key](arr)) if len(arr) else None for key in keys}, "n": len(arr)}


def metrics_on_split(model, split: dict) -> dict:
    """A general model's metrics on a test split (`load_split`), as the module docstring defines them. The same
    weights give the same numbers: `network_guess` runs the numpy inference on one thread."""
    from planner.guesses import network_guess
    from planner.learning.evaluation import state_errors
    from planner.learning.splits import split_scenarios
    from planner.metrics import FEASIBILITY_TOL
    from planner.proximity import min_pair_distance

    model_dir = Path(model.path).parent
    rows = {key: [] for key in ("served", "pos", "vel", "fuel", "feasible", "collision_free", "pair")}
    reasons = set()
    for sc, truth, fuel in zip(split_scenarios(split), split["states"], split["fuel"], strict=True):
        g = network_guess(sc, model_dir, model.name)
        rows["served"].append(g.source == "mlp")
        if g.source != "mlp":
            reasons.add(g.reason)
            continue
        d, sep = sc.dim, sc.agent_separation
        err = state_errors(g.states[None], truth[None], d)
        rows["pos"].append(float(err["pos"][0]) / sep)
        rows["vel"].append(float(err["vel"][0]) * sc.dt / sep)
        rows["fuel"].append(g.metrics.fuel / max(float(fuel), _TINY))
        rows["feasible"].append(g.metrics.feasible)
        rows["collision_free"].append(g.metrics.relative_violations.collision <= FEASIBILITY_TOL)
        if sc.n_agents > 1:
            rows["pair"].append(min_pair_distance(g.states[..., :d]) / sep)
    return {
        "n": len(rows["served"]),
        "served": _stats(rows["served"], "fraction"),
        "outside_reasons": sorted(reasons),
        "rmse_pos_d": _stats(rows["pos"], "mean", "median"),
        "rmse_vel_d_per_dt": _stats(rows["vel"], "mean", "median"),
        "fuel_ratio": _stats(rows["fuel"], "median", "mean"),
        "feasible": _stats(rows["feasible"], "fraction"),
        "collision_free": _stats(rows["collision_free"], "fraction"),
        "min_pair_distance_d": _stats(rows["pair"], "median"),
    }


def annotate(model_path: str | Path, split_path: str | Path | None = None) -> dict | None:
    """Record a general model's metrics on its class's committed test split in its card, under
    metrics.committed_test_split (checked by the tests against the shipped weights); None where the class has
    no committed split yet. The models under the model's folder are loaded afresh, so the weights measured are
    the ones on disk."""
    from planner.guesses import load_models
    from planner.learning.card import write_card
    from planner.learning.setmodel import CARD, load

    model_path = Path(model_path)
    card = json.loads((model_path / CARD).read_text())
    path = Path(split_path or split_file(card["class"]))
    if not path.exists():
        return None
    split = load_split(path)
    load_models(model_path.parent, reload=True)
    got = metrics_on_split(load(model_path), split)
    got["split_file"] = f"tests/data/{path.name}"
    got["seeds"] = [int(s) for s in split["seed"]]
    card.setdefault("metrics", {})["committed_test_split"] = got
    write_card(model_path, card)
    return got
