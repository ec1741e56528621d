"""Training data of the general guess models: scenarios of a dynamics class, solved by the refiner on Dask.

`generate(name, seeds, out_dir)` draws `distribution.sample_class(name, seed)` for each seed, refines it from a
cold start (at most SOLVE_LIMIT_S) on a Dask cluster (`planner.batch.cluster.connect`: a local one by default,
an existing one by address) and writes one file per scenario, `<out_dir>/<name>-<seed:08d>.npz`, through the
batch engine (`planner.batch.engine.map_to_files`): atomic writes, a progress bar, and a rerun skips the seeds
already on disk, so a killed run resumes where it stopped. Every solved scenario is written whatever its
outcome; `load` keeps those whose plan is feasible.

Record arrays (N agents, T steps):
    scenario () str (the scenario's JSON), seed () int, status () str, feasible () bool, fuel (), solve_s (),
    iterations () int, states (N, T+1, nx), controls (N, T, nu).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from planner.learning.distribution import CLASSES, sample_class

SOLVE_LIMIT_S = 20.0  # per scenario: the refiner's rare long tails stop here with their best feasible plan


def record_name(name: str, seed: int) -> str:
    return f"{name}-{seed:08d}"


def solve_record(name: str, seed: int) -> dict:
    """The record of one scenario of class `name`: its JSON, the refiner's cold-start plan and outcome."""
    from planner.refiner import RefinerSettings, refine

    scenario = sample_class(name, seed)
    res = refine(scenario, settings=RefinerSettings(time_limit_s=SOLVE_LIMIT_S))
    return {
        "scenario": np.array(scenario.model_dump_json()), "seed": np.array(seed), "status": np.array(res.status.value),
        "feasible": np.array(bool(res.metrics.feasible)), "fuel": np.array(res.metrics.fuel),
        "solve_s": np.array(res.timings["total_s"]), "iterations": np.array(res.iterations),
        "states": res.states, "controls": res.controls,
    }


def write_record(path: Path, record: dict) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **record)


def generate(name: str, seeds: Sequence[int], out_dir: str | Path, *, address: str | None = None,
             workers: int | None = None, progress: bool = True):
    """Solve and write every seed's record not yet in out_dir; returns the engine's Summary."""
    from planner.batch.cluster import connect
    from planner.batch.engine import Item, map_to_files

    if name not in CLASSES:
        raise ValueError(f"class: unknown {name!r}; choose one of {', '.join(CLASSES)}")
    items = [Item(record_name(name, int(s)), (name, int(s))) for s in seeds]
    with connect(address, workers) as client:
        return map_to_files(client, solve_record, items, out_dir, suffix=".npz", write=write_record,
                            progress=progress, desc=f"{name} scenarios")


def records(data_dir: str | Path, name: str, feasible_only: bool = True) -> Iterator[dict]:
    """The records of class `name` under data_dir, by seed; with feasible_only those with a feasible plan."""
    for path in sorted(Path(data_dir).glob(f"{name}-*.npz")):
        with np.load(path, allow_pickle=False) as z:
            rec = {k: z[k] for k in z.files}
        if feasible_only and not bool(rec["feasible"]):
            continue
        rec["scenario"] = str(rec["scenario"])
        yield rec


def summary(data_dir: str | Path, name: str) -> dict:
    """Counts and solve times of the records on disk."""
    recs = list(records(data_dir, name, feasible_only=False))
    if not recs:
        return {"records": 0}
    solve = np.array([float(r["solve_s"]) for r in recs])
    statuses: dict[str, int] = {}
    for r in recs:
        statuses[str(r["status"])] = statuses.get(str(r["status"]), 0) + 1
    agents = [len(json.loads(r["scenario"])["agents"]) for r in recs]
    return {"records": len(recs), "feasible": int(sum(bool(r["feasible"]) for r in recs)), "statuses": statuses,
            "solve_s": {"median": float(np.median(solve)), "mean": float(solve.mean()), "total": float(solve.sum())},
            "agents": [min(agents), max(agents)]}


def main(argv: list[str] | None = None) -> int:
    """`planner datagen-class CLASS --seeds A:B --out DIR [--address ADDR] [--workers W]`."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="planner datagen-class", description=__doc__.splitlines()[0])
    ap.add_argument("name", metavar="CLASS", choices=list(CLASSES), help="dynamics class: " + ", ".join(CLASSES))
    ap.add_argument("--seeds", required=True, help="seed range A:B (A included, B not)")
    ap.add_argument("--out", required=True, help="folder of the records (created; rerun to resume)")
    ap.add_argument("--address", default=None, help="an existing Dask scheduler (default: a local cluster)")
    ap.add_argument("--workers", type=int, default=None, help="local cluster's worker processes (default: cores)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    try:
        first, last = (int(x) for x in args.seeds.split(":"))
        if not 0 <= first < last:
            raise ValueError
    except ValueError:
        print(f"planner datagen-class: --seeds: expected A:B with 0 <= A < B, got {args.seeds!r}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print(f"planner datagen-class: --workers: expected at least 1, got {args.workers}", file=sys.stderr)
        return 2
    try:
        from planner.batch.cluster import ClusterUnavailable
    except ImportError as exc:  # distributed, from the batch extra
        print(f"planner datagen-class needs the batch extra (pip install 'swarm-planner[batch]'): {exc}",
              file=sys.stderr)
        return 2
    try:
        done = generate(args.name, range(first, last), args.out, address=args.address, workers=args.workers,
                        progress=not args.no_progress)
    except ClusterUnavailable as exc:
        print(f"planner datagen-class: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"done": len(done.done), "skipped": len(done.skipped), "failed": len(done.failed),
                      "wall_s": round(done.wall_s, 1), **summary(args.out, args.name)}, indent=2))
    return 0 if not done.failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
