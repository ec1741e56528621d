"""Datagen throughput: single process vs a process pool, and the projected time for 100k di2d-10 instances.

    .venv/bin/python bench/datagen.py [--family di2d-10] [--n 600] [--workers 2]

Writes bench/results/datagen.json. Targets (issue 3): pool rate >= 1.8x the single-process rate on 2
cores; 100k di2d-10 instances within 60 minutes. The machine is shared: the load average before and
after is recorded, and the numbers are only as good as the machine was idle.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner.learning import datagen  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--family", default="di2d-10")
    ap.add_argument("--n", type=int, default=600, help="instances per run; short runs measure the pool start-up")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=10_000_000, help="first scenario seed (outside the datasets)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "datagen.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, workers in (("single", 1), ("pool", args.workers)):
            t0 = time.perf_counter()
            res = datagen.run(args.family, args.n, args.seed, Path(tmp) / label, workers=workers,
                              shard_size=max(1, args.n // 4), progress=False)
            wall = time.perf_counter() - t0  # includes pool start-up and shard writes
            summary = datagen.summarize(Path(tmp) / label)
            runs[label] = {"workers": workers, "n": args.n, "wall_s": wall, "rate_per_s": args.n / wall,
                           "counts": res.counts, "solve_s_total": summary["solve_s"]["total"]}
    speedup = runs["pool"]["rate_per_s"] / runs["single"]["rate_per_s"]
    eta_100k_min = 100_000 / runs["pool"]["rate_per_s"] / 60
    result = {
        "family": args.family,
        "cores": os.cpu_count(),
        "runs": runs,
        "speedup": speedup,
        "target_speedup": 1.8,
        "speedup_met": speedup >= 1.8,
        "projected_100k_minutes": eta_100k_min if args.family == "di2d-10" else None,
        "target_100k_minutes": 60,
        "projected_100k_met": eta_100k_min <= 60 if args.family == "di2d-10" else None,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "refiner_hash": datagen.refiner_hash(),
        "commit": datagen.git_commit(),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
