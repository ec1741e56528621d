"""Scale benchmark: cold-start refinement of swarms of growing size, and time limits on large ones.

Three tables, written to bench/results/scale.json:
- paper: the paper's four families against the baseline, instance by instance (time and fuel ratios);
- size: 2-D double integrator swarms (`swarm-2d`) and CWH PRO-to-PRO swarms (`pro`) of N agents, each N on
  --seeds seeds: wall time, status, feasibility by `evaluate`, fuel, peak RSS, and the time to the first
  feasible plan where the refiner reports it;
- time limit: `RefinerSettings(time_limit_s=S)` on large cases, for each S: the time the call returned after,
  whether that kept the promise max(1.2 S, S + 0.1 s), status, feasibility and fuel.

Every run is its own process (peak RSS is per process). With --baseline DIR (a checkout of other code, e.g.
`git worktree add /tmp/base <commit>`), the same scenarios are also refined by that code, each run next to
ours (interleaved), up to the sizes in --baseline-max.

    python bench/scale.py [--seeds 3] [--large 2d=500 pro=100 --large-seeds 1]
                          [--paper di2d-1 di2d-10 pro-1 pro-10 --paper-seeds 20]
                          [--sizes 2d=10,20,50,100,200,500,1000 pro=10,20,50,100]
                          [--limits 0.2 1 5] [--limit-cases 2d=50,100,200,500 pro=50]
                          [--baseline DIR] [--baseline-max 2d=200 pro=50] [--timeout 600] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "scale.json"
FAMILY = {"2d": "swarm-2d", "3d": "swarm-3d", "pro": "pro"}
PROMISE_SHARE, PROMISE_MIN_S = 0.2, 0.1  # the promise of a time limit S: max((1 + share) S, S + min)
NO_LIMIT = 10**9  # validation limits for the child: the benchmark decides the sizes


def child(path: str, limit: float | None, watch: bool) -> None:
    """Refine the scenario in `path` cold (with time limit `limit`; watch: with an `on_feasible` callback, which
    makes the refiner finish near-feasible loop iterates, stopping at the first feasible plan) and print one JSON
    line about it."""
    import inspect
    import resource

    from planner import Limits, RefinerSettings, Scenario, evaluate, refine

    scenario = Scenario.model_validate(json.loads(Path(path).read_text()),
                                       context={"limits": Limits(NO_LIMIT, NO_LIMIT, NO_LIMIT)})
    from planner import sample

    refine(sample("di2d-10", 0))  # untimed: the process's one-time costs (imports, solver libraries' first use)
    first = []
    t0 = time.perf_counter()
    kwargs = {}
    if watch and "on_feasible" in inspect.signature(refine).parameters:
        # A watched run times its first feasible plan and stops there: the rest is the unwatched run's business.
        kwargs["on_feasible"] = lambda *_: first.append(time.perf_counter() - t0) if not first else None
        kwargs["should_stop"] = lambda: bool(first)
    result = refine(scenario, settings=RefinerSettings(time_limit_s=limit), **kwargs)
    wall = time.perf_counter() - t0
    metrics = evaluate(scenario, result.states, result.controls)
    print(json.dumps({
        "wall_s": wall, "status": result.status.value, "feasible": bool(metrics.feasible),
        "max_rel_violation": float(metrics.relative_violations.max()), "fuel": float(metrics.fuel),
        "iterations": result.iterations,
        "first_feasible_s": first[0] if first else result.timings.get("first_feasible_s"),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }))


def run_one(code: Path, scenario_file: Path, limit: float | None, timeout: float, watch: bool = False) -> dict:
    """One child run with the planner of checkout `code`; a run past `timeout` is recorded as such."""
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(scenario_file)]
    if limit is not None:
        cmd += ["--limit", str(limit)]
    if watch:
        cmd.append("--watch")
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, check=True)
    except subprocess.TimeoutExpired:
        return {"wall_s": None, "status": f"killed after {timeout} s"}
    except subprocess.CalledProcessError as exc:
        return {"wall_s": None, "status": "error", "error": exc.stderr.strip().splitlines()[-1:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def parse_sizes(items: list[str]) -> dict[str, list[int]]:
    """["2d=10,20", "pro=10"] -> {"2d": [10, 20], "pro": [10]}."""
    out = {}
    for item in items:
        key, _, values = item.partition("=")
        if key not in FAMILY:
            raise SystemExit(f"error: unknown family {key!r}; choose from {', '.join(FAMILY)}")
        out[key] = [int(v) for v in values.split(",") if v]
    return out


def scenario_file(tmp: Path, key: str, n: int, seed: int) -> Path:
    from planner import sample_swarm

    path = tmp / f"{key}-{n}-{seed}.json"
    if not path.exists():
        path.write_text(json.dumps(sample_swarm(FAMILY[key], n, seed).model_dump(mode="json")))
    return path


def paper_file(tmp: Path, family: str, seed: int) -> Path:
    from planner import sample

    path = tmp / f"{family}-{seed}.json"
    if not path.exists():
        path.write_text(json.dumps(sample(family, seed).model_dump(mode="json")))
    return path


def paper_rows(tmp: Path, families: list[str], seeds: int, baseline: Path | None, timeout: float) -> list[dict]:
    """The paper's families on seeds 10000.., ours and the baseline's run by run: per family the medians and
    the median of the per-instance time and fuel ratios."""
    rows = []
    for family in families:
        ours, base = [], []
        for k in range(seeds):
            path = paper_file(tmp, family, 10_000 + k)
            ours.append(run_one(ROOT, path, None, timeout))
            if baseline:
                base.append(run_one(baseline, path, None, timeout))
        row = {"family": family, "ours": summary(ours), "ours_runs": ours}
        if base:
            pairs = [(a, b) for a, b in zip(ours, base, strict=True) if a.get("wall_s") and b.get("wall_s")]
            row |= {"baseline": summary(base), "baseline_runs": base,
                    "time_ratio_median": float(np.median([a["wall_s"] / b["wall_s"] for a, b in pairs])),
                    "fuel_ratio_median": float(np.median([a["fuel"] / b["fuel"] for a, b in pairs if b["fuel"]])),
                    "fuel_ratio_max": float(max(a["fuel"] / b["fuel"] for a, b in pairs if b["fuel"]))}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if not k.endswith("_runs")}), flush=True)
    return rows


def summary(runs: list[dict]) -> dict:
    """Medians over seeds of the runs that finished."""
    done = [r for r in runs if r.get("wall_s") is not None]
    med = lambda key: float(np.median([r[key] for r in done if r.get(key) is not None])) if done else None  # noqa: E731
    return {"runs": len(runs), "finished": len(done), "feasible": sum(bool(r.get("feasible")) for r in done),
            "statuses": sorted({r["status"] for r in runs}), "wall_s": med("wall_s"), "fuel": med("fuel"),
            "peak_rss_mb": med("peak_rss_mb"),
            "first_feasible_s": med("first_feasible_s") if any(r.get("first_feasible_s") for r in done) else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--limit", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--watch", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--large", nargs="*", default=[], help="per family, the size from which on --large-seeds seeds run")
    ap.add_argument("--large-seeds", type=int, default=1)
    ap.add_argument("--sizes", nargs="*", default=["2d=10,20,50,100,200,500,1000", "pro=10,20,50,100"])
    ap.add_argument("--limits", nargs="*", type=float, default=[0.2, 1.0, 5.0])
    ap.add_argument("--limit-cases", nargs="*", default=["2d=50,100,200,500", "pro=50"])
    ap.add_argument("--baseline", type=Path, default=None, help="a checkout of the code to compare with")
    ap.add_argument("--baseline-max", nargs="*", default=["2d=200", "pro=50"])
    ap.add_argument("--reference-max", nargs="*", default=["2d=200", "pro=50"],
                    help="time-limit cases up to these sizes also run once unlimited, watched: the first feasible time")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per run before it is killed")
    ap.add_argument("--paper", nargs="*", default=["di2d-1", "di2d-10", "pro-1", "pro-10"],
                    help="the paper's families, run on --paper-seeds seeds against the baseline")
    ap.add_argument("--paper-seeds", type=int, default=20)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.limit, args.watch)
        return
    from planner.sysinfo import cpu_model, load_average

    sizes, limit_cases = parse_sizes(args.sizes), parse_sizes(args.limit_cases)
    base_max = {k: v[0] for k, v in parse_sizes(args.baseline_max).items()}
    ref_max = {k: v[0] for k, v in parse_sizes(args.reference_max).items()}
    large = {k: v[0] for k, v in parse_sizes(args.large).items()}
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}",
              "date": datetime.now(UTC).isoformat(timespec="seconds"), "commit": commit,
              "baseline": str(args.baseline) if args.baseline else None, "seeds": args.seeds,
              "large": args.large, "large_seeds": args.large_seeds, "timeout_s": args.timeout,
              "load_average_start": load_average(), "paper": [], "size": [], "time_limit": []}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        result["paper"] = paper_rows(tmp, args.paper, args.paper_seeds, args.baseline, args.timeout)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        for key, ns in sizes.items():
            for n in ns:
                ours, base = [], []
                seeds = args.large_seeds if n >= large.get(key, n + 1) else args.seeds
                for seed in range(seeds):
                    path = scenario_file(tmp, key, n, seed)
                    ours.append({"seed": seed, **run_one(ROOT, path, None, args.timeout)})
                    if args.baseline and n <= base_max.get(key, 0):
                        base.append({"seed": seed, **run_one(args.baseline, path, None, args.timeout)})
                row = {"family": FAMILY[key], "n_agents": n, "ours": summary(ours), "ours_runs": ours}
                if base:
                    row |= {"baseline": summary(base), "baseline_runs": base}
                result["size"].append(row)
                print(json.dumps({k: v for k, v in row.items() if not k.endswith("_runs")}), flush=True)
                args.out.write_text(json.dumps(result, indent=1) + "\n")
        for key, ns in limit_cases.items():
            for n in ns:
                # The time to a first feasible plan of each case, unlimited: a limit beyond 4x that should give one.
                first = {seed: run_one(ROOT, scenario_file(tmp, key, n, seed), None, args.timeout, watch=True)
                         .get("first_feasible_s") if n <= ref_max.get(key, 0) else None for seed in range(args.seeds)}
                for limit in args.limits:
                    promise = max((1 + PROMISE_SHARE) * limit, limit + PROMISE_MIN_S)
                    runs = []
                    for seed in range(args.seeds):
                        r = run_one(ROOT, scenario_file(tmp, key, n, seed), limit, args.timeout)
                        r["within_promise"] = r.get("wall_s") is not None and r["wall_s"] <= promise
                        r["unlimited_first_feasible_s"] = first[seed]
                        runs.append({"seed": seed, **r})
                    owed = [r for r in runs if r["unlimited_first_feasible_s"] is not None
                            and limit > 4 * r["unlimited_first_feasible_s"]]
                    row = {"family": FAMILY[key], "n_agents": n, "limit_s": limit, "promise_s": promise,
                           "within_promise": sum(r["within_promise"] for r in runs),
                           "feasible": sum(bool(r.get("feasible")) for r in runs),
                           "owed_feasible": len(owed), "owed_and_feasible": sum(bool(r.get("feasible")) for r in owed),
                           "max_wall_s": max((r["wall_s"] for r in runs if r.get("wall_s") is not None), default=None),
                           "runs": runs}
                    result["time_limit"].append(row)
                    print(json.dumps({k: v for k, v in row.items() if k != "runs"}), flush=True)
                    args.out.write_text(json.dumps(result, indent=1) + "\n")
    result["load_average_end"] = load_average()
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
