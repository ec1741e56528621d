"""OSQP rho study: cold refinements with ADMM's initial step size set to --rho against the library's default
(`planner.refiner.qp.admm_rho`), on the same instances in one process, the order alternating by seed. Per
instance: time, fuel, status and SCP iterations of both; per case: the median time ratio and the fuel ratios
(median, range, how many above or below 1 by more than 0.1 %). Writes JSON under the key "study" of OUT (a
results file of bench/scale.py keeps its other keys).

    python bench/osqp_rho.py --rho 0.2 [--paper pro-10 --paper-seeds 20] [--swarms pro=20 --seeds 5]
                             [--out bench/results/osqp_rho.json]

Times in one process share its caches and the machine's load; the fuel ratios are what decides.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from planner import RefinerSettings, refine, sample, sample_swarm
from planner.learning.datagen import git_commit
from planner.refiner.settings import OsqpSettings
from planner.sysinfo import cpu_model, load_average

RESULTS = Path(__file__).resolve().parent / "results" / "osqp_rho.json"
PAPER_SEED0 = 10_000  # the paper families' test seeds, as bench/scale.py's paper rows
SAME_FUEL = 1e-3  # fuel ratios within this of 1 count as the same


def _run(scenario, settings: RefinerSettings) -> dict:
    t0 = time.perf_counter()
    r = refine(scenario, settings=settings)
    return {"wall_s": time.perf_counter() - t0, "fuel": r.metrics.fuel, "status": r.status.value,
            "feasible": r.metrics.feasible, "iterations": r.iterations}


def case(name: str, scenarios: list, rho: float) -> dict:
    """Both settings on each scenario, alternating which runs first."""
    tried = RefinerSettings(osqp=replace(OsqpSettings(), rho=rho))
    runs = []
    for k, s in enumerate(scenarios):
        order = [("default", RefinerSettings()), ("tried", tried)]
        runs.append({label: _run(s, cfg) for label, cfg in (order if k % 2 == 0 else order[::-1])})
    fuel = [r["tried"]["fuel"] / r["default"]["fuel"] for r in runs]
    out = {"case": name, "instances": len(runs),
           "time_ratio_median": statistics.median(r["tried"]["wall_s"] / r["default"]["wall_s"] for r in runs),
           "fuel_ratio_median": statistics.median(fuel), "fuel_ratio_min": min(fuel), "fuel_ratio_max": max(fuel),
           "fuel_higher": sum(f > 1 + SAME_FUEL for f in fuel), "fuel_lower": sum(f < 1 - SAME_FUEL for f in fuel),
           "feasible": sum(r["tried"]["feasible"] for r in runs), "runs": runs}
    print(json.dumps({k: v for k, v in out.items() if k != "runs"}), flush=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rho", type=float, required=True)
    p.add_argument("--paper", nargs="*", default=["pro-10"])
    p.add_argument("--paper-seeds", type=int, default=20)
    p.add_argument("--swarms", nargs="*", default=["pro=20"], help="FAMILY=N, sampled by sample_swarm")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--out", default=str(RESULTS))
    a = p.parse_args()
    study = {"rho": a.rho, "commit": git_commit(), "machine": cpu_model(),
             "date": datetime.now(UTC).isoformat(timespec="seconds"), "load_average_start": load_average(), "cases": []}
    for family in a.paper:
        study["cases"].append(case(family, [sample(family, PAPER_SEED0 + k) for k in range(a.paper_seeds)], a.rho))
    for spec in a.swarms:
        family, n = spec.split("=")
        scenarios = [sample_swarm(family, int(n), seed) for seed in range(a.seeds)]
        study["cases"].append(case(f"{family} {n}", scenarios, a.rho))
    study["load_average_end"] = load_average()
    out = Path(a.out)
    doc = json.loads(out.read_text()) if out.exists() else {}
    doc["study"] = study
    out.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
