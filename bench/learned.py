"""Learned-guess benchmark: the general models (one per dynamics class) against the targets of their issue.

Four parts, written to bench/results/learned.json (atomically, after each part):
- coverage: draws of each class's training distribution (`planner.learning.distribution.sample_class`, seeds
  from SEED0, never training seeds): the share inside the model's domain, the share a model serves
  (`planner.guesses.choose_model`) and the share whose guess (`planner.guesses.guess`) is the network's; and
  scenarios outside the domains (too many agents, deputies or obstacles, too long a horizon, too much thrust),
  which must get the straight line with a reason;
- quality: swarms (`planner.swarms.sample_swarm`: swarm-2d, pro, swarm-3d) and the paper's families
  (`planner.families.sample`), the general model's finished plan (`planner.guesses.network_guess` with the model
  named): worst pair distance / required distance, collision-free share, feasible share, its fuel / the fuel
  of the plan refined from the cold start, guess latency;
- hybrid: on some of those cases the refiner runs cold and from each guess on the same instance, interleaved
  (the order rotates from instance to instance). Each run is timed from the call, with an `on_feasible`
  callback as the service's workers pass (the time of the first feasible plan). Per instance: (guess latency +
  time to the converged plan) / cold converged time, (guess latency + time to the first feasible plan) / cold
  converged time, fuel / cold fuel; medians over the instances where both runs converged feasible. The
  paper's families are refined from their family model's guess too;
- latency: `Guess.latency_ms` of `guess` (one BLAS thread) with the general model named, at 10 agents and at
  200 (2-D; 200 agents lie outside di2d's domain, so that guess is the straight line, timed as served), and
  `SetModel.candidates` (the network and its dynamics layer, no finishing or metrics) timed directly at both.

Every statistic carries its sample size (`n`); the file records the machine, the load, the commit and each
model's card (name, path, creation, code version). The whole run holds BLAS to one thread.

    python bench/learned.py [--quick] [--models DIR] [--parts coverage quality latency] [--out FILE]
                            [--keep-other-parts]

--quick: a few seeds per case (a smoke check, under a minute); the default takes about 15-20 minutes on a
2-core machine (more while other jobs run). --models: the folder of models (default: the shipped
planner/models); every general model in it (card role "general") is measured, and the cases of a class
without one are skipped (and listed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "learned.json"
SEED0 = 1_000_000_000  # every scenario's seed from here on: far from the training seeds of every model
CLASS_OF = {"swarm-2d": "di2d", "swarm-3d": "di3d", "pro": "cwh",
            "di2d-1": "di2d", "di2d-10": "di2d", "pro-1": "cwh", "pro-10": "cwh"}
LATENCY_REPEATS = 5  # timings per latency scenario
LARGE_SWARM = 200
EXAMPLES = 10  # fallback reasons kept per class in coverage
TARGETS = {  # the targets, shown beside the measurements
    "coverage": 0.99, "worst_pair_ratio": 0.9, "collision_free": 0.5, "network_fuel_ratio": 1.10,
    "hybrid_time_ratio": {"swarm-2d": 0.5, "pro": 0.6, "di2d-10": 0.6, "pro-10": 0.6, "di2d-1": 0.4, "pro-1": 0.4},
    "first_feasible_ratio": 0.2, "hybrid_fuel_ratio": 1.005, "latency_ms": {"10": 1.0, "200": 10.0},
}


@dataclass(frozen=True)
class Size:
    """How many scenarios each part runs. quality: family -> {agents: instances}; hybrid: the swarm cases also
    refined from the guess; paper: instances per paper family (all refined from both guesses)."""

    coverage: int
    quality: dict[str, dict[int, int]]
    hybrid: dict[str, tuple[int, ...]] = field(default_factory=lambda: {"swarm-2d": (5, 10, 20, 50), "pro": (10, 20)})
    paper: int = 50
    latency: int = 20
    latency_large: int = 3


DEFAULT = Size(coverage=3000,
               quality={"swarm-2d": {5: 50, 10: 50, 20: 40, 50: 40}, "pro": {2: 40, 5: 40, 10: 30, 20: 30},
                        "swarm-3d": {5: 40, 10: 40, 20: 30}})
QUICK = Size(coverage=20, quality={"swarm-2d": {5: 2, 10: 2, 20: 2, 50: 1}, "pro": {2: 2, 5: 2, 10: 2, 20: 1},
                                   "swarm-3d": {5: 2, 10: 2, 20: 1}}, paper=2, latency=3, latency_large=1)
PAPER = ("di2d-1", "di2d-10", "pro-1", "pro-10")
PARTS = ("coverage", "quality", "latency")
PART_KEYS = {"coverage": ("coverage",), "quality": ("cases", "skipped"), "latency": ("latency",)}


# ---------- statistics (every one with its sample size) ----------


def median_of(values) -> dict:
    """{"median", "p90", "max", "n"} of the values that are not None (None for each statistic when there are
    none)."""
    v = np.array([x for x in values if x is not None], dtype=float)
    if not len(v):
        return {"median": None, "p90": None, "max": None, "n": 0}
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max()),
            "n": int(len(v))}


def fraction_of(flags) -> dict:
    """{"fraction", "count", "n"} of the true flags; fraction None when there are none."""
    flags = [bool(f) for f in flags]
    return {"fraction": sum(flags) / len(flags) if flags else None, "count": sum(flags), "n": len(flags)}


def atomic_write(path: Path, doc: dict) -> None:
    """Write doc as JSON to path through a temporary file in the same folder and a rename: a reader (or a
    killed run) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(doc, indent=1) + "\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------- the models ----------


def general_models(model_dir: Path) -> dict[str, object]:
    """class -> the general model (card role "general") of that class under model_dir."""
    from planner.guesses import is_general, load_models

    return {m.model_class: m for m in load_models(model_dir) if is_general(m) and m.card.get("role") == "general"}


def family_model(model_dir: Path, family: str) -> str | None:
    """The name of the paper family's default (family) model under model_dir, or None."""
    from planner.guesses import is_general, load_models

    return next((m.name for m in load_models(model_dir)
                 if not is_general(m) and m.family == family and m.card.get("role", "default") == "default"), None)


def model_record(m) -> dict:
    card = m.card
    return {"name": m.name, "path": str(m.path), "role": card.get("role"), "class": card.get("class"),
            "created": card.get("created"), "code_version": card.get("code_version"),
            "parameters": card.get("architecture", {}).get("parameters"), "command": card.get("command")}


# ---------- one instance ----------


def guess_row(scenario, g) -> dict:
    """What a guess is worth by the exact metrics."""
    from planner.metrics import FEASIBILITY_TOL

    m, rel = g.metrics, g.metrics.relative_violations
    return {"source": g.source, "model": g.model, "reason": g.reason, "latency_ms": g.latency_ms, "fuel": m.fuel,
            "feasible": bool(m.feasible), "max_rel_violation": rel.max(),
            "collision_free": max(rel.collision, rel.obstacle) <= FEASIBILITY_TOL,
            "worst_pair_ratio": (m.min_agent_distance / scenario.agent_separation
                                 if m.min_agent_distance is not None else None)}


def timed_refine(scenario, start) -> dict:
    """One refinement from start ((states, controls), or None for the cold start), timed from the call; the
    first feasible plan's time is taken by the `on_feasible` callback (the refiner's own clock, which starts
    after the problem is built, is kept beside it)."""
    from planner import SolverStatus, refine

    first: list[float] = []
    t0 = time.perf_counter()

    def feasible(*_) -> None:
        if not first:
            first.append(time.perf_counter() - t0)

    states, controls = start if start is not None else (None, None)
    r = refine(scenario, states, controls, on_feasible=feasible)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "first_feasible_s": first[0] if first else None,
            "refiner_first_feasible_s": r.timings.get("first_feasible_s"), "status": r.status.value,
            "ok": r.status == SolverStatus.CONVERGED and bool(r.metrics.feasible), "feasible": bool(r.metrics.feasible),
            "fuel": r.metrics.fuel, "iterations": r.iterations}


def run_instance(scenario, seed: int, starts: dict[str, str], model_dir: Path, hybrid: bool, turn: int) -> dict:
    """The guesses of the named models (start name -> model name), then the cold refinement and, when hybrid,
    one from each network guess, in an order rotated by `turn`."""
    from planner.guesses import network_guess, refine_start

    guesses = {name: network_guess(scenario, model_dir, model) for name, model in starts.items()}
    runs = {"cold": None}
    if hybrid:
        runs |= {name: refine_start(g) for name, g in guesses.items() if g.source == "mlp"}
    order = list(runs)
    order = order[turn % len(order):] + order[:turn % len(order)]
    return {"seed": seed, "n_agents": scenario.n_agents,
            "guesses": {name: guess_row(scenario, g) for name, g in guesses.items()},
            "runs": {name: timed_refine(scenario, runs[name]) for name in order}}


# ---------- summaries ----------


def quality_summary(rows: list[dict], start: str) -> dict:
    """The guesses of start `start` over a case's instances; fuel against the cold refined plan's."""
    served = [r for r in rows if r["guesses"][start]["source"] == "mlp"]
    fallback = [r["guesses"][start]["reason"] for r in rows if r["guesses"][start]["source"] != "mlp"]
    g = [r["guesses"][start] for r in served]
    return {"network_guesses": fraction_of(r["guesses"][start]["source"] == "mlp" for r in rows),
            "worst_pair_ratio": median_of(x["worst_pair_ratio"] for x in g),
            "collision_free": fraction_of(x["collision_free"] for x in g),
            "feasible": fraction_of(x["feasible"] for x in g),
            "network_fuel_ratio": median_of(r["guesses"][start]["fuel"] / r["runs"]["cold"]["fuel"] for r in served
                                            if r["runs"]["cold"]["ok"] and r["runs"]["cold"]["fuel"] > 0),
            "latency_ms": median_of(x["latency_ms"] for x in g),
            "fallback_reasons": dict(Counter(fallback))}


def hybrid_summary(rows: list[dict], start: str) -> dict:
    """Refinement from start `start`'s guess against the cold start, instance by instance."""
    pairs = [(r["runs"]["cold"], r["runs"][start], r["guesses"][start]["latency_ms"] / 1e3)
             for r in rows if start in r["runs"]]
    both = [(c, w, g) for c, w, g in pairs if c["ok"] and w["ok"]]
    return {"pairs": len(pairs), "cold_ok": fraction_of(c["ok"] for c, _, _ in pairs),
            "warm_ok": fraction_of(w["ok"] for _, w, _ in pairs),
            "warm_statuses": dict(Counter(w["status"] for _, w, _ in pairs)),
            "cold_s": median_of(c["wall_s"] for c, _, _ in both), "warm_s": median_of(w["wall_s"] for _, w, _ in both),
            "time_ratio": median_of((g + w["wall_s"]) / c["wall_s"] for c, w, g in both),
            "refine_time_ratio": median_of(w["wall_s"] / c["wall_s"] for c, w, _ in both),
            "first_feasible_ratio": median_of((g + w["first_feasible_s"]) / c["wall_s"] for c, w, g in both
                                              if w["first_feasible_s"] is not None),
            "cold_first_feasible_ratio": median_of(c["first_feasible_s"] / c["wall_s"] for c, _, _ in both
                                                   if c["first_feasible_s"] is not None),
            "fuel_ratio": median_of(w["fuel"] / c["fuel"] for c, w, _ in both if c["fuel"] > 0)}


def run_case(label: str, family: str, sampler: Callable[[int], object], count: int, starts: dict[str, str],
             model_dir: Path, hybrid: bool) -> dict:
    rows = [run_instance(sampler(SEED0 + k), SEED0 + k, starts, model_dir, hybrid, k) for k in range(count)]
    case = {"case": label, "family": family, "class": CLASS_OF[family], "starts": starts, "instances": count,
            "cold_ok": fraction_of(r["runs"]["cold"]["ok"] for r in rows),
            "quality": {name: quality_summary(rows, name) for name in starts},
            "hybrid": {name: hybrid_summary(rows, name) for name in starts} if hybrid else {}, "rows": rows}
    brief = {name: (q["worst_pair_ratio"]["median"], q["collision_free"]["fraction"],
                    case["hybrid"].get(name, {}).get("time_ratio", {}).get("median"))
             for name, q in case["quality"].items()}
    print(f"{label}: {count} instances; worst pair, clear, hybrid time ratio: {brief}", flush=True)
    return case


def cases(size: Size, models: dict, model_dir: Path) -> tuple[list[dict], list[str]]:
    """Every swarm and paper case whose class has a general model; the skipped ones, with why."""
    from planner import sample, sample_swarm

    out, skipped = [], []
    for family, counts in size.quality.items():
        cls = CLASS_OF[family]
        for n, count in counts.items():
            if cls not in models:
                skipped.append(f"{family}-{n}: no general model of class {cls}")
                continue
            out.append(run_case(f"{family}-{n}", family, lambda seed, f=family, n=n: sample_swarm(f, n, seed), count,
                                {"general": models[cls].name}, model_dir, n in size.hybrid.get(family, ())))
    for family in PAPER:
        own = family_model(model_dir, family)
        starts = {"family": own} if own else {}
        if CLASS_OF[family] in models:
            starts["general"] = models[CLASS_OF[family]].name
        if not starts:
            skipped.append(f"{family}: no family model and no general model of class {CLASS_OF[family]}")
            continue
        out.append(run_case(family, family, lambda seed, f=family: sample(f, seed), size.paper, starts, model_dir,
                            True))
    return out, skipped


# ---------- coverage ----------


def coverage_class(cls: str, model, model_dir: Path, count: int) -> dict:
    from planner.guesses import choose_model, guess
    from planner.learning.distribution import sample_class
    from planner.learning.setdomain import class_violation

    inside, served, kept, by_model, reasons = [], [], [], Counter(), []
    for k in range(count):
        s = sample_class(cls, SEED0 + k)
        inside.append(class_violation(model.domain, s) is None)
        m, why = choose_model(s, model_dir)
        served.append(m is not None)
        by_model[m.name if m is not None else "none"] += 1
        g = guess(s, model_dir)
        kept.append(g.source == "mlp")
        if g.source != "mlp" and len(reasons) < EXAMPLES:
            reasons.append({"seed": SEED0 + k, "inside_domain": inside[-1], "reason": g.reason})
    return {"class": cls, "model": model.name, "draws": count, "seeds": [SEED0, SEED0 + count - 1],
            "inside_domain": fraction_of(inside),
            "served_inside": fraction_of(s for s, i in zip(served, inside, strict=True) if i),
            "served": fraction_of(served), "network_guess": fraction_of(kept),
            "network_guess_inside": fraction_of(g for g, i in zip(kept, inside, strict=True) if i),
            "served_by": dict(by_model), "fallback_examples": reasons}


def with_obstacles(scenario, count: int, seed: int):
    """scenario with `count` obstacles of radius 0.2 d added at random, each clear of every start and goal."""
    from planner import Limits, Scenario

    rng = np.random.default_rng(seed)
    d, dim = scenario.agent_separation, scenario.dim
    ends = np.concatenate([scenario.starts[:, :dim], scenario.goals[:, :dim]])
    low, high = ends.min(axis=0), ends.max(axis=0)
    need = scenario.agent_radius + 0.2 * d + scenario.clearance
    centres: list[np.ndarray] = []
    while len(centres) < count:
        c = rng.uniform(low, high)
        if np.linalg.norm(ends - c, axis=1).min() > need * 1.01:
            centres.append(c)
    doc = scenario.model_dump(mode="json")
    doc["obstacles"] = [{"center": c.tolist(), "radius": 0.2 * d} for c in centres]
    return Scenario.model_validate(doc, context={"limits": Limits.unlimited()})


def retimed(scenario, horizon: int, dt: float | None = None, thrust: float = 1.0):
    """scenario with another horizon (and dt), its u_max times `thrust`."""
    from planner import Limits, Scenario

    doc = scenario.model_dump(mode="json")
    doc.update({"horizon": horizon, "dt": dt or doc["dt"], "u_max": doc["u_max"] * thrust})
    return Scenario.model_validate(doc, context={"limits": Limits.unlimited()})


def outside_cases(models: dict) -> list[tuple[str, object]]:
    """(label, scenario) outside each general model's domain, built from the domain's own bounds."""
    from planner import sample_swarm

    out = []
    for cls, m in models.items():
        dom = m.domain
        family = {"di2d": "swarm-2d", "di3d": "swarm-3d", "cwh": "pro"}[cls]
        many = dom["n_agents"][1] + 10
        out.append((f"{cls}: {many} agents (domain {dom['n_agents'][0]}..{dom['n_agents'][1]})",
                    sample_swarm(family, many, SEED0)))
        base = sample_swarm(family, 10, SEED0)
        long = 2 * dom["horizon"][1]
        dt = base.dt * base.horizon / long if cls == "cwh" else None  # CWH: the same orbit in more steps
        out.append((f"{cls}: horizon {long} (domain {dom['horizon'][0]}..{dom['horizon'][1]})",
                    retimed(base, long, dt)))
        if cls != "cwh":
            k = dom["n_obstacles"][1] + 3
            out.append((f"{cls}: {k} obstacles (domain {dom['n_obstacles'][0]}..{dom['n_obstacles'][1]})",
                        with_obstacles(base, k, SEED0)))
            out.append((f"{cls}: u_max 100x (reach outside the domain)", retimed(base, base.horizon, thrust=100.0)))
    return out


def coverage(models: dict, model_dir: Path, count: int) -> dict:
    from planner.guesses import guess

    classes = {}
    for cls, m in models.items():
        classes[cls] = coverage_class(cls, m, model_dir, count)
        print(f"coverage {cls}: {json.dumps({k: v for k, v in classes[cls].items() if k != 'fallback_examples'})}",
              flush=True)
    outside = []
    for label, s in outside_cases(models):
        g = guess(s, model_dir)
        outside.append({"case": label, "n_agents": s.n_agents, "source": g.source, "reason": g.reason,
                        "fallback_with_reason": g.source == "interpolation" and bool(g.reason)})
    print(f"outside the domains: {sum(o['fallback_with_reason'] for o in outside)}/{len(outside)} fall back "
          "with a reason", flush=True)
    return {"classes": classes, "outside": outside,
            "outside_fallback_with_reason": fraction_of(o["fallback_with_reason"] for o in outside)}


# ---------- latency ----------


def _timed_ms(fn: Callable[[], object], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def latency(models: dict, model_dir: Path, size: Size) -> dict:
    """Guess latency (as served, one thread) and the network's candidates alone, at 10 and 200 agents (2-D)."""
    from planner import sample_swarm
    from planner.guesses import guess, single_thread

    m = models["di2d"]
    out = {"model": m.name, "repeats": LATENCY_REPEATS, "rows": []}
    for n, count in ((10, size.latency), (LARGE_SWARM, size.latency_large)):
        scenarios = [sample_swarm("swarm-2d", n, SEED0 + k) for k in range(count)]
        guesses = [guess(s, model_dir, m.name) for s in scenarios for _ in range(LATENCY_REPEATS)]
        sources = Counter(g.source for g in guesses)
        out["rows"].append({"what": "guess", "n_agents": n, "scenarios": count,
                            "latency_ms": median_of(g.latency_ms for g in guesses), "sources": dict(sources),
                            "reasons": sorted({g.reason for g in guesses if g.reason})})
        with single_thread():
            times = [t for s in scenarios for t in _timed_ms(lambda s=s: m.candidates(s), LATENCY_REPEATS)]
        out["rows"].append({"what": "candidates", "n_agents": n, "scenarios": count, "latency_ms": median_of(times),
                            "candidates": m.card["architecture"]["candidates"]})
    for row in out["rows"]:
        print(f"latency {row['what']} at {row['n_agents']} agents: {row['latency_ms']}", flush=True)
    return out


# ---------- the run ----------


def header(size_name: str, models: dict, model_dir: Path) -> dict:
    from planner.learning.datagen import git_commit
    from planner.sysinfo import cpu_model, load_average

    return {"machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "date": datetime.now(UTC).isoformat(timespec="seconds"), "commit": git_commit(),
            "size": size_name, "seed0": SEED0, "blas_threads": 1, "load_average_start": load_average(),
            "model_dir": str(model_dir), "models": {cls: model_record(m) for cls, m in models.items()},
            "targets": TARGETS}


def warm_up(models: dict, model_dir: Path) -> None:
    """Untimed: the process's one-time costs (imports, the solvers' first use, loading the models)."""
    from planner import refine, sample
    from planner.guesses import network_guess
    from planner.learning.distribution import sample_class

    for family in ("di2d-10", "pro-1"):
        refine(sample(family, 0))
    for cls, m in models.items():
        network_guess(sample_class(cls, SEED0), model_dir, m.name)


def run(size: Size, size_name: str, model_dir: Path, parts: list[str], out: Path, keep: bool = False) -> dict:
    from planner.guesses import single_thread
    from planner.sysinfo import load_average

    t0 = time.perf_counter()
    models = general_models(model_dir)
    if not models:
        raise SystemExit(f"error: no general model (card role 'general') under {model_dir}")
    doc = header(size_name, models, model_dir)
    here = {"commit": doc["commit"], "date": doc["date"], "load_average_start": doc["load_average_start"]}
    doc["provenance"] = {part: here for part in parts}
    if keep and out.exists():  # the parts not rerun, as the file had them, with where they came from
        old = json.loads(out.read_text())
        for part in PARTS:
            if part not in parts and all(k in old for k in PART_KEYS[part]):
                doc.update({k: old[k] for k in PART_KEYS[part]})
                doc["provenance"][part] = old.get("provenance", {}).get(part, {
                    k: old.get(k) for k in ("commit", "date", "load_average_start")})
    with single_thread():
        warm_up(models, model_dir)
        if "coverage" in parts:
            doc["coverage"] = coverage(models, model_dir, size.coverage)
            atomic_write(out, doc)
        if "quality" in parts:
            doc["cases"], skipped = cases(size, models, model_dir)
            doc.setdefault("skipped", []).extend(skipped)
            atomic_write(out, doc)
        if "latency" in parts and "di2d" in models:
            doc["latency"] = latency(models, model_dir, size)
        elif "latency" in parts:
            doc.setdefault("skipped", []).append("latency: no general model of class di2d")
    doc["load_average_end"] = load_average()
    doc["wall_s"] = time.perf_counter() - t0
    atomic_write(out, doc)
    return doc


def main(argv: list[str] | None = None) -> int:
    from planner.guesses import DEFAULT_MODEL_DIR

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few seeds per case: a smoke check")
    ap.add_argument("--models", type=Path, default=DEFAULT_MODEL_DIR, help="folder of models (default: shipped)")
    ap.add_argument("--parts", nargs="*", choices=PARTS, default=list(PARTS), help="quality includes the hybrid runs")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--keep-other-parts", action="store_true",
                    help="keep the parts not rerun from the existing --out file (each part records its commit and date)")
    args = ap.parse_args(argv)
    if not args.models.is_dir():
        print(f"error: --models: {args.models} is not a folder", file=sys.stderr)
        return 2
    doc = run(QUICK if args.quick else DEFAULT, "quick" if args.quick else "default", args.models.resolve(),
              args.parts, args.out, args.keep_other_parts)
    print(f"wrote {args.out} in {doc['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
