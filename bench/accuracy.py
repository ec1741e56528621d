"""Accuracy benchmark: is a `converged` plan a local optimum to within 0.01 % fuel?

For each family and seed the refiner runs from its cold start and from the network's guess (where a model
covers the family). Each converged plan is checked independently of the refiner and of `planner.refiner.polish`:
the collision half-spaces of the pairs within (1 + buffer) times their required distance are re-linearized at
the plan (normals between the centres, an inner approximation of the keep-out balls), and that fuel LP, in
state form (states and controls as variables, the dynamics as rows), is built with cvxpy and solved by
Clarabel (`planner.reference.cvxpy_subproblem` without a proximal term). Pairs outside the buffer that its
solution brings closer than their required distance join the rows and it is solved again; the plan it finds is
re-linearized and solved once more (--iterations). The fuel reduction of the best feasible plan, relative to the
refined plan's, is what the refiner left on the table; the target is at most 1e-4. The library's own polish
(HiGHS, condensed form) runs on the same plan, for its reduction and cost, and the check runs again on the
polished plan: what a refiner that ends with that polish would leave.

Writes bench/results/accuracy.json and prints a table.

    python bench/accuracy.py [--n 10] [--families di2d-1,di2d-10,pro-1,pro-10] [--sizes 50,100]
                             [--iterations 2] [--polish-rounds R] [--solver CLARABEL]

Swarm families (`planner.SWARM_FAMILIES`, e.g. swarm-2d) among --families run at each of --sizes agents, or at
N agents when named FAMILY:N (e.g. --families di2d-10,swarm-2d:100).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import cvxpy as cp
import numpy as np

from planner import FAMILIES, SWARM_FAMILIES, SolverStatus, evaluate, guess, refine, refine_start, sample, sample_swarm
from planner.metrics import FEASIBILITY_TOL
from planner.reference import close_pairs, cvxpy_subproblem
from planner.refiner.polish import POLISH_BUFFER, ROUNDS, polish_plan
from planner.sysinfo import cpu_model, load_average

REPO = Path(__file__).resolve().parents[1]
TARGET = 1e-4  # the accuracy target: a converged plan's fuel within 0.01 % of its polished fuel
CUTS = 4  # times at most that pairs brought close by the check's solution join its rows and it is re-solved


def git_commit() -> str:
    """HEAD's commit, "+dirty" when planner/ or bench/ has uncommitted changes; "unknown" outside a checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "planner", "bench"], cwd=REPO,
                               capture_output=True, text=True, timeout=5)
        return (head.stdout.strip() or "unknown") + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    both = np.concatenate([a, b]).reshape(-1, 3)
    return np.unique(both, axis=0) if len(both) else both


def independent_check(scenario, states, fuel: float, iterations: int, solver: str) -> dict:
    """The fuel LP re-linearized at states (N, T+1, nx), solved by cvxpy with `solver`, `iterations` times (each
    at the plan the one before found). Returns the best feasible plan's fuel, its relative reduction against
    fuel, the LPs solved and the largest relative violation of the plan it reports."""
    t0 = time.perf_counter()
    base, best, best_violation, solves, status = states, fuel, None, 0, "optimal"
    for _ in range(iterations):
        pairs, obstacles = close_pairs(scenario, base, 1 + POLISH_BUFFER)
        plan = None
        for _ in range(CUTS + 1):
            solves += 1
            try:
                _, xs, us, status = cvxpy_subproblem(scenario, base, pairs, obstacles, prox=0.0, solver=solver,
                                                     margin=0.0)
            except cp.error.SolverError as exc:
                xs, status = None, f"solver error: {exc}"
            if xs is None:
                break
            rel = evaluate(scenario, xs, us).relative_violations
            if max(rel.collision, rel.obstacle) <= FEASIBILITY_TOL:
                plan = (xs, us)
                break
            near, near_obstacles = close_pairs(scenario, xs, 1.0)
            pairs, obstacles = _union(pairs, near), _union(obstacles, near_obstacles)
        if plan is None:
            break
        m = evaluate(scenario, *plan)
        if m.fuel < best:
            best, best_violation = m.fuel, m.relative_violations.max()
        base = plan[0]
    reduction = (fuel - best) / fuel if fuel > 0 else 0.0
    return {"fuel": best, "reduction": reduction, "ok": reduction <= TARGET, "lp_solves": solves, "status": status,
            "max_rel_violation": best_violation, "wall_s": time.perf_counter() - t0}


def run_instance(scenario, seed: int, start: str, iterations: int, polish_rounds: int, solver: str) -> dict | None:
    """One refinement (start "cold" or "warm" from the network's guess; None when no model covers it), and for
    a converged plan the independent check, the library's polish, and the check of the polished plan."""
    init = (None, None)
    if start == "warm":
        init = refine_start(guess(scenario))
        if init is None:
            return None
    t0 = time.perf_counter()
    r = refine(scenario, *init)
    row = {"seed": seed, "start": start, "status": r.status.value, "refine_s": time.perf_counter() - t0,
           "fuel": r.metrics.fuel, "feasible": r.metrics.feasible,
           "max_rel_violation": r.metrics.relative_violations.max()}
    if r.status != SolverStatus.CONVERGED:
        return row
    row["check"] = independent_check(scenario, r.states, r.metrics.fuel, iterations, solver)
    t0 = time.perf_counter()
    p = polish_plan(scenario, r.states, r.controls, rounds=polish_rounds)
    row["polish"] = {"fuel": p.fuel, "reduction": p.reduction, "rounds": p.rounds, "lp_solves": p.lp_solves,
                     "status": p.status, "feasible": p.metrics.feasible,
                     "max_rel_violation": p.metrics.relative_violations.max(), "wall_s": time.perf_counter() - t0}
    polished = (p.states, p.fuel) if p.states is not None else (r.states, r.metrics.fuel)
    row["after_polish"] = independent_check(scenario, *polished, iterations, solver)
    return row


def summarize(rows: list[dict]) -> dict:
    """Counts, and medians and maxima of the converged plans' reductions, for rows of one family and start."""
    checked = [r for r in rows if "check" in r]
    out = {"instances": len(rows), "converged": len(checked),
           "converged_and_feasible": sum(r["feasible"] for r in checked),
           "max_rel_violation": max((r["max_rel_violation"] for r in rows), default=None),
           "refine_s_median": float(np.median([r["refine_s"] for r in rows])) if rows else None}
    if checked:
        red = np.array([r["check"]["reduction"] for r in checked])
        pol = np.array([r["polish"]["reduction"] for r in checked])
        out.update({
            "within_target": int(np.sum(red <= TARGET)),
            "reduction_median": float(np.median(red)), "reduction_max": float(red.max()),
            "check_s_median": float(np.median([r["check"]["wall_s"] for r in checked])),
            "polish_reduction_median": float(np.median(pol)), "polish_reduction_max": float(pol.max()),
            "polish_s_median": float(np.median([r["polish"]["wall_s"] for r in checked])),
            "polish_s_max": float(max(r["polish"]["wall_s"] for r in checked)),
            "polish_vs_check_max": float(np.abs(pol - red).max()),
            "polish_feasible": sum(r["polish"]["feasible"] for r in checked),
            "after_polish_within_target": sum(r["after_polish"]["ok"] for r in checked),
            "after_polish_reduction_median": float(np.median([r["after_polish"]["reduction"] for r in checked])),
            "after_polish_reduction_max": float(max(r["after_polish"]["reduction"] for r in checked)),
        })
    return out


def instances(families: list[str], sizes: list[int]) -> list[tuple[str, object]]:
    """(name, sampler of a seed) for each family; a swarm family at each of sizes, or at N when named FAMILY:N."""
    out = []
    for entry in families:
        family, _, size = entry.partition(":")
        if family in FAMILIES and not size:
            out.append((family, lambda seed, f=family: sample(f, seed)))
        elif family in SWARM_FAMILIES:
            counts = [int(size)] if size else sizes
            out += [(f"{family}-{n}", lambda seed, f=family, n=n: sample_swarm(f, n, seed)) for n in counts]
        else:
            raise SystemExit(f"error: unknown family {family!r}; choose from {', '.join([*FAMILIES, *SWARM_FAMILIES])}")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=10, help="seeds per family")
    p.add_argument("--seed", type=int, default=10_000, help="first seed")
    p.add_argument("--families", default=",".join(FAMILIES), help="paper families, swarm families, FAMILY:N")
    p.add_argument("--sizes", default="50", help="agent counts of the swarm families")
    p.add_argument("--iterations", type=int, default=2, help="re-linearizations of the check (and polish rounds)")
    p.add_argument("--polish-rounds", type=int, default=ROUNDS, help="rounds of the library's polish at most")
    p.add_argument("--solver", default="CLARABEL", help="cvxpy solver of the check")
    p.add_argument("--out", default=str(REPO / "bench/results/accuracy.json"))
    args = p.parse_args()
    out = {"machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
                      f"load average {load_average():.1f} at start",
           "date": time.strftime("%Y-%m-%d %H:%M"), "commit": git_commit(), "target": TARGET,
           "buffer": POLISH_BUFFER, "iterations": args.iterations, "polish_rounds": args.polish_rounds,
           "solver": args.solver, "families": {}}
    print(f"{'family':12} {'start':5} {'conv':>6} {'in 1e-4':>7} {'red med':>9} {'red max':>9} {'polish med':>10} "
          f"{'polish ms':>9} {'after med':>9} {'after max':>9} {'max viol':>9}")
    for name, draw in instances(args.families.split(","), [int(n) for n in args.sizes.split(",")]):
        rows = []
        for k in range(args.n):
            s = draw(args.seed + k)
            rows += [r for start in ("cold", "warm") if (r := run_instance(s, args.seed + k, start, args.iterations,
                                                                             args.polish_rounds, args.solver)) is not None]
        fam = {"instances": rows, **{start: summarize([r for r in rows if r["start"] == start]) for start in ("cold", "warm")},
               "all": summarize(rows)}
        out["families"][name] = fam
        for start in ("cold", "warm"):
            sm = fam[start]
            if sm.get("within_target") is None:
                continue
            print(f"{name:12} {start:5} {sm['converged']:3d}/{sm['instances']:<2d} {sm['within_target']:7d} "
                  f"{sm['reduction_median']:9.2e} {sm['reduction_max']:9.2e} {sm['polish_reduction_median']:10.2e} "
                  f"{sm['polish_s_median'] * 1e3:9.1f} {sm['after_polish_reduction_median']:9.2e} "
                  f"{sm['after_polish_reduction_max']:9.2e} {sm['max_rel_violation']:9.1e}", flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
