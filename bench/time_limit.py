"""Time-limit benchmark: how long `refine(..., RefinerSettings(time_limit_s=S))` takes to return, and what it
returns (status, feasibility by `evaluate`, largest relative violation, fuel), cold start, for a few limits
on large cases. Writes (or, with --append, adds to) bench/results/time_limit.json.

    python bench/time_limit.py [OUT.json] [--label after] [--limits 0.2 1 5] [--cases swap-circle-50 ...]
                               [--append]

Run it once per code version with the same OUT and --append (e.g. `PYTHONPATH=/path/to/old/tree python
bench/time_limit.py --label before`), so both versions' runs sit in one file, measured on one machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from planner import RefinerSettings, evaluate, load_scenario, refine
from planner.sysinfo import cpu_model, load_average

RESULTS = Path(__file__).resolve().parent / "results" / "time_limit.json"
LIMITS = (0.2, 1.0, 5.0)
SEED = 1
PROMISE_SHARE, PROMISE_MIN_S = 0.2, 0.1  # the promise: returned within max((1 + share) S, S + min)


def swap_circle(n: int, horizon: int) -> dict:
    """n agents on a circle, each flying to the opposite point: every straight line meets at the centre."""
    radius = 2.0 * n / 50  # spacing of the starts about 0.25, beyond the required distance 0.15
    ang = 2 * np.pi * np.arange(n) / n
    agents = [{"start": [radius * np.cos(a), radius * np.sin(a), 0, 0],
               "goal": [-radius * np.cos(a), -radius * np.sin(a), 0, 0]} for a in ang]
    return {"dynamics": {"model": "double_integrator", "dim": 2}, "horizon": horizon, "dt": 0.5, "u_max": 0.1,
            "agent_radius": 0.05, "clearance": 0.05, "agents": agents, "obstacles": []}


def random_square(n: int, seed: int) -> dict:
    """n agents, starts and goals random and pairwise clear (required distance 0.15) in a square of side
    sqrt(n/10), u_max 0.1 sqrt(n/10), T=10, dt=1."""
    rng = np.random.default_rng(seed)
    side = np.sqrt(n / 10)

    def points() -> list[np.ndarray]:
        out: list[np.ndarray] = []
        while len(out) < n:
            p = rng.uniform(0, side, 2)
            if all(np.linalg.norm(p - q) > 0.15 for q in out):
                out.append(p)
        return out

    agents = [{"start": [*a, 0, 0], "goal": [*b, 0, 0]} for a, b in zip(points(), points(), strict=True)]
    return {"dynamics": {"model": "double_integrator", "dim": 2}, "horizon": 10, "dt": 1.0, "u_max": 0.1 * side,
            "agent_radius": 0.05, "clearance": 0.05, "agents": agents, "obstacles": []}


CASES = {
    "swap-circle-50": lambda: swap_circle(50, 60),
    "random-square-50": lambda: random_square(50, SEED),
}


def run(case: str, limit: float) -> dict:
    scenario = load_scenario(CASES[case]())
    t0 = time.perf_counter()
    res = refine(scenario, settings=RefinerSettings(time_limit_s=limit))
    returned = time.perf_counter() - t0
    metrics = evaluate(scenario, res.states, res.controls)
    promise = max((1 + PROMISE_SHARE) * limit, limit + PROMISE_MIN_S)
    return {"case": case, "limit_s": limit, "returned_after_s": returned, "within_promise": returned <= promise,
            "status": res.status.value, "feasible": bool(metrics.feasible),
            "max_relative_violation": float(metrics.relative_violations.max()), "fuel": float(metrics.fuel),
            "iterations": res.iterations, "message": res.message}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", type=Path, default=RESULTS)
    ap.add_argument("--label", default="after", help="the code version measured, e.g. before / after")
    ap.add_argument("--limits", type=float, nargs="+", default=list(LIMITS))
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--append", action="store_true", help="add to OUT's runs instead of replacing them")
    args = ap.parse_args()
    doc = json.loads(args.out.read_text()) if args.append and args.out.exists() else {"runs": []}
    doc.setdefault("machines", []).append({
        "label": args.label,
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
                   f"load average {load_average():.1f} at start",
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
    })
    for case in args.cases:
        for limit in args.limits:
            row = {"label": args.label, **run(case, limit)}
            doc["runs"].append(row)
            print(f"{args.label:8s} {case:18s} limit {limit:5.2f} s  returned after {row['returned_after_s']:6.2f} s  "
                  f"{row['status']:14s} feasible {row['feasible']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
