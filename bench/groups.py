"""Independent-groups benchmark: swarms of K far-apart clusters, refined group by group against as one swarm.

Each instance is K clusters, each a `swarm-2d` swarm of n agents (`planner.swarms.sample_swarm`, its own seed),
placed on a square grid at a pitch where no two clusters' reachable tubes meet (`planner.refiner.groups`), so
the swarm is K independent groups. It is refined cold twice, with the groups split apart (the default) and as
one swarm (`StartSettings(split_groups=False)`), the two runs next to each other and their order alternating
by seed, BLAS held to one thread. Writes bench/results/groups.json: per case the medians of wall time and
fuel, statuses, feasibility by `evaluate`, and the medians of the per-instance time and fuel ratios.

    python bench/groups.py [--cases 20x2 20x5 20x10 50x2 50x5] [--seeds 3] [--out FILE]

A case is NxK: K clusters of N agents. The default run takes about 7 minutes on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from planner import Limits, RefinerSettings, Scenario, evaluate, refine, sample, sample_swarm
from planner.guesses import single_thread
from planner.refiner import StartSettings
from planner.refiner.groups import groups, reach_tubes
from planner.sysinfo import cpu_model, load_average

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "groups.json"
CASES = ("20x2", "20x5", "20x10", "50x2", "50x5")
SEEDS = 3
PITCH_MARGIN = 1.25  # the clusters' pitch over the least one at which their tubes cannot meet: apart, not remote
SEED_STRIDE = 1000  # cluster c of instance s is drawn with seed s * SEED_STRIDE + c: distinct clusters throughout
VARIANTS = {"split": RefinerSettings(), "whole": RefinerSettings(start=StartSettings(split_groups=False))}


def clustered(n: int, k: int, seed: int) -> Scenario:
    """K clusters of n agents (swarm-2d, each in a square of side sqrt(n/10)) on a square grid of pitch
    PITCH_MARGIN * (side + 2 * widest tube radius + required distance)."""
    clusters = [sample_swarm("swarm-2d", n, seed * SEED_STRIDE + c) for c in range(k)]
    side = math.sqrt(n / 10)
    radius = max(float(reach_tubes(c)[1].max()) for c in clusters)
    pitch = PITCH_MARGIN * (side + 2 * radius + clusters[0].agent_separation)
    columns = math.ceil(math.sqrt(k))
    agents = []
    for c, cluster in enumerate(clusters):
        shift = np.array([c % columns, c // columns]) * pitch
        for a in cluster.agents:
            agents.append(
                {
                    "start": [*(np.array(a.start[:2]) + shift).tolist(), *a.start[2:]],
                    "goal": [*(np.array(a.goal[:2]) + shift).tolist(), *a.goal[2:]],
                }
            )
    data = {**clusters[0].model_dump(), "agents": agents}
    return Scenario.model_validate(data, context={"limits": Limits.unlimited()})


def run(scenario: Scenario, settings: RefinerSettings) -> dict:
    t0 = time.perf_counter()
    result = refine(scenario, settings=settings)
    wall = time.perf_counter() - t0
    metrics = evaluate(scenario, result.states, result.controls)
    return {
        "wall_s": wall,
        "status": result.status.value,
        "feasible": bool(metrics.feasible),
        "max_rel_violation": float(metrics.relative_violations.max()),
        "fuel": float(metrics.fuel),
        "iterations": result.iterations,
        "osqp_iterations": result.osqp_iterations,
    }


def summary(runs: list[dict]) -> dict:
    return {
        "wall_s": float(np.median([r["wall_s"] for r in runs])),
        "fuel": float(np.median([r["fuel"] for r in runs])),
        "feasible": sum(r["feasible"] for r in runs),
        "runs": len(runs),
        "statuses": sorted({r["status"] for r in runs}),
    }


def case(n: int, k: int, seeds: int) -> dict:
    instances = []
    for seed in range(seeds):
        scenario = clustered(n, k, seed)
        found = len(groups(scenario))
        order = list(VARIANTS) if seed % 2 == 0 else list(VARIANTS)[::-1]  # alternate which runs first
        runs = {name: run(scenario, VARIANTS[name]) for name in order}
        instances.append({"seed": seed, "groups": found, **runs})
        print(
            f"{n}x{k} seed {seed}: {found} groups; "
            + "; ".join(
                f"{name} {r['wall_s']:.2f} s {r['status']} fuel {r['fuel']:.4f} feasible {r['feasible']}"
                for name, r in runs.items()
            ),
            flush=True,
        )
    ratio = lambda key: float(np.median([i["split"][key] / i["whole"][key] for i in instances]))  # noqa: E731
    return {
        "n": n,
        "clusters": k,
        "agents": n * k,
        "groups": sorted({i["groups"] for i in instances}),
        **{name: summary([i[name] for i in instances]) for name in VARIANTS},
        "time_ratio_median": ratio("wall_s"),
        "fuel_ratio_median": ratio("fuel"),
        "instances": instances,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), help="NxK: K clusters of N agents")
    ap.add_argument("--seeds", type=int, default=SEEDS)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    git = lambda *cmd: subprocess.run(["git", "-C", str(ROOT), *cmd], capture_output=True, text=True).stdout.strip()  # noqa: E731
    doc = {
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "commit": git("rev-parse", "HEAD"),
        "working_tree_changed": bool(git("status", "--porcelain", "--untracked-files=no")),
        "load_average_start": load_average(),
        "seeds": args.seeds,
        "pitch_margin": PITCH_MARGIN,
        "cases": [],
    }
    with single_thread():
        refine(sample("di2d-10", 0))  # untimed: the process's one-time costs
        for spec in args.cases:
            n, k = (int(v) for v in spec.split("x"))
            doc["cases"].append(case(n, k, args.seeds))
            doc["load_average_end"] = load_average()
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
