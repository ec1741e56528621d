"""Solver benchmark: our OSQP SCP against a straightforward cvxpy SCP on the same seeded instances, cold
start. The baseline runs with each of --baseline-solvers: OSQP (cvxpy's interface at its defaults: 1e-5
absolute tolerances, polishing) and CLARABEL (an interior-point method that solves these LPs accurately).
Writes bench/results/solver.json and prints a table.

    python bench/solver.py [--n 50] [--baseline-n 10] [--families di2d-1,di2d-10,pro-1,pro-10]
                           [--baseline-solvers OSQP,CLARABEL]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from planner import FAMILIES, SolverStatus, refine, sample
from planner.reference import cvxpy_scp
from planner.sysinfo import cpu_model, load_average


def stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))}


def run_family(family: str, n: int, baseline_n: int, seed0: int, check_n: int = 0,
               solvers: tuple[str, ...] = ("OSQP",)) -> dict:
    ours, base = [], {solver: [] for solver in solvers}
    # Ours on every instance first, then each baseline on its instances: each solver runs in its own loop, so
    # neither pays for the other's cache footprint (interleaved, our 5-10 ms solves slowed by about a third).
    for k in range(max(n, check_n)):
        s = sample(family, seed0 + k)
        t0 = time.perf_counter()
        r = refine(s)  # timed whole, like the baseline: building the problem counts
        wall = time.perf_counter() - t0
        ours.append(
            {
                "seed": seed0 + k,
                "wall_s": wall,
                "iterations": r.iterations,
                "osqp_iterations": r.osqp_iterations,
                "fuel": r.metrics.fuel,
                "max_rel_violation": r.metrics.relative_violations.max(),
                "ok": r.status == SolverStatus.CONVERGED and r.metrics.feasible,
                "status": r.status.value,
                "feasible": r.metrics.feasible,
            }
        )
    for solver in solvers:
        for k in range(min(baseline_n, n)):
            b = cvxpy_scp(sample(family, seed0 + k), solver=solver)
            base[solver].append(
                {"seed": seed0 + k, "wall_s": b.wall_s, "iterations": b.iterations, "fuel": b.fuel,
                 "feasible": b.feasible, "max_rel_violation": b.max_relative_violation}
            )
    checked = ours
    ours = ours[:n]
    result = {
        "instances": n,
        "converged_and_feasible": sum(o["ok"] for o in ours),
        "feasibility_check": {
            "instances": len(checked),
            "converged_and_feasible": sum(o["ok"] for o in checked),
            "feasible": sum(o["feasible"] for o in checked),
            "statuses": {st: sum(o["status"] == st for o in checked) for st in sorted({o["status"] for o in checked})},
            "not_ok_seeds": [o["seed"] for o in checked if not o["ok"]],
        },
        "ours": {key: stats([o[key] for o in ours]) for key in ("wall_s", "iterations", "osqp_iterations", "fuel",
                                                                  "max_rel_violation")},
    }
    result["baselines"] = {}
    for solver, rows in base.items():
        if not rows:
            continue
        paired = ours[: len(rows)]
        result["baselines"][solver] = {
            "instances": len(rows),
            "feasible": sum(b["feasible"] for b in rows),
            **{key: stats([b[key] for b in rows]) for key in ("wall_s", "iterations", "fuel", "max_rel_violation")},
            "speedup_median": float(np.median([b["wall_s"] for b in rows]) / np.median([o["wall_s"] for o in paired])),
            "fuel_ratio_mean": float(np.mean([o["fuel"] / b["fuel"] for o, b in zip(paired, rows, strict=True)])),
        }
    return result


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=50)
    p.add_argument("--baseline-n", type=int, default=10, help="instances also run through the cvxpy baseline")
    p.add_argument("--families", default=",".join(FAMILIES))
    p.add_argument("--check-n", type=int, default=0, help="instances (from the same seeds) checked for feasibility only")
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--out", default="bench/results/solver.json")
    p.add_argument("--baseline-solvers", default="OSQP,CLARABEL", help="cvxpy solvers of the baseline SCP")
    args = p.parse_args()
    out = {
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"load average {load_average():.1f} at start",
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "families": {},
    }
    solvers = tuple(args.baseline_solvers.split(",")) if args.baseline_solvers else ()
    print(f"{'family':8} {'ok':>7} {'med ms':>8} {'p90 ms':>8} {'SCP it':>6} {'OSQP it':>7} {'fuel':>9}"
          + "".join(f" | {solver:>8} ms  feas  speedup  fuel/base" for solver in solvers))
    for family in args.families.split(","):
        r = run_family(family, args.n, min(args.baseline_n, args.n), args.seed, args.check_n, solvers)
        out["families"][family] = r
        o, check = r["ours"], r["feasibility_check"]
        line = (f"{family:8} {check['converged_and_feasible']:3d}/{check['instances']:<3d} {o['wall_s']['median'] * 1e3:8.1f} "
                f"{o['wall_s']['p90'] * 1e3:8.1f} {o['iterations']['median']:6.1f} {o['osqp_iterations']['median']:7.0f} "
                f"{o['fuel']['median']:9.5g}")
        for b in r["baselines"].values():
            line += (f" | {b['wall_s']['median'] * 1e3:11.1f} {b['feasible']:2d}/{b['instances']:<2d} "
                     f"{b['speedup_median']:7.2f} {b['fuel_ratio_mean']:10.4f}")
        print(line, flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
