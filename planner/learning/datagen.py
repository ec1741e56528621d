"""Training data from the refiner: `run(family, n, seed, out_dir)` solves n sampled scenarios from a cold start.

Instance k of a dataset is `families.sample(family, seed + k)`. Instances are solved in a process pool
(spawned workers, OSQP single-threaded, BLAS/torch threads pinned to 1) and written in shards of
`shard_size` consecutive instances, `shard_XXXXXXXX.npz`, each written atomically. A killed run loses only
the shards in flight; running the same command again skips the shards on disk, and a larger n extends
the dataset. Every instance is stored with its solver status and statistics, whatever the outcome;
`load` applies an acceptance policy and says how many instances it left out and why.

Shard arrays (K instances; N agents, T steps, F features):
    seed (K,) int64, status (K,) str, iterations, osqp_iterations, setups (K,) int, solve_s (K,),
    fuel (K,), feasible (K,) bool, max_rel_violation (K,), rel_violations (K, 5) [dynamics, control,
    boundary, collision, obstacle], features (K, F), states (K, N, T+1, nx), controls (K, N, T, nu).
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import subprocess
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.families import FAMILIES, sample
from planner.learning.extras import require_train_extra

log = logging.getLogger(__name__)

VIOLATION_KEYS = ("dynamics", "control", "boundary", "collision", "obstacle")
REPO = Path(__file__).resolve().parents[2]
# Acceptance policies: which solved instances count as ground truth (status "error" never does).
#   converged: SCP reported converged and the final plan is feasible (every relative violation <= 1e-6);
#   feasible:  the final plan is feasible, whatever the status (the refiner's finishing step makes plans
#              exactly dynamics- and boundary-consistent even when it reports max_iterations/infeasible);
#   near:      every relative violation of the final plan <= NEAR_TOL (1e-2: collision shortfalls of at
#              most 1 % of the required distance), whatever the status.
POLICIES = ("converged", "feasible", "near")
NEAR_TOL = 1e-2
DEFAULT_SHARD_SIZE = {"di2d-1": 500, "di2d-10": 200, "pro-1": 250, "pro-10": 4}


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5)
        head = out.stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "planner"], cwd=REPO,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def refiner_sources() -> list[Path]:
    """The refiner's source files (the planner/refiner package), in a fixed order."""
    return sorted((Path(__file__).resolve().parents[1] / "refiner").glob("**/*.py"))


def refiner_hash() -> str:
    """Short hash of the refiner's source, so data can be traced to the solver version that made it."""
    digest = hashlib.sha256()
    for path in refiner_sources():
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def _pin_threads() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


def _worker_init() -> None:
    _pin_threads()
    try:
        import threadpoolctl  # noqa: F401  (optional)

        threadpoolctl.threadpool_limits(1)
    except ImportError:
        pass


def solve_one(family: str, seed: int) -> dict:
    """Cold-start refinement of `sample(family, seed)`; never raises (errors become status 'error')."""
    from planner.learning.features import features

    scenario = sample(family, seed)
    n, t, nx, nu = scenario.n_agents, scenario.horizon, scenario.nx, scenario.nu
    rec = {"seed": seed, "features": features(scenario)}
    try:
        from planner.refiner import refine

        res = refine(scenario)
        rel = res.metrics.relative_violations
        rec.update(
            status=str(res.status.value), iterations=res.iterations, osqp_iterations=res.osqp_iterations,
            setups=res.setups, solve_s=res.timings["total_s"], fuel=res.metrics.fuel,
            feasible=bool(res.metrics.feasible), rel_violations=[getattr(rel, k) for k in VIOLATION_KEYS],
            states=res.states, controls=res.controls,
        )
    except Exception as exc:  # noqa: BLE001 - recorded, counted and reported
        log.warning("seed %d: refine raised %r", seed, exc)
        rec.update(
            status="error", iterations=0, osqp_iterations=0, setups=0, solve_s=float("nan"), fuel=float("nan"),
            feasible=False, rel_violations=[float("nan")] * 5,
            states=np.full((n, t + 1, nx), np.nan), controls=np.full((n, t, nu), np.nan),
        )
    return rec


def _solve_star(args: tuple[str, int]) -> dict:
    return solve_one(*args)


def _pack(records: list[dict]) -> dict[str, np.ndarray]:
    rel = np.array([r["rel_violations"] for r in records], dtype=float)
    return {
        "seed": np.array([r["seed"] for r in records], dtype=np.int64),
        "status": np.array([r["status"] for r in records], dtype="<U16"),
        "iterations": np.array([r["iterations"] for r in records], dtype=np.int32),
        "osqp_iterations": np.array([r["osqp_iterations"] for r in records], dtype=np.int64),
        "setups": np.array([r["setups"] for r in records], dtype=np.int32),
        "solve_s": np.array([r["solve_s"] for r in records], dtype=float),
        "fuel": np.array([r["fuel"] for r in records], dtype=float),
        "feasible": np.array([r["feasible"] for r in records], dtype=bool),
        "rel_violations": rel,
        "max_rel_violation": np.nanmax(rel, axis=1) if len(rel) else np.zeros(0),
        "features": np.stack([r["features"] for r in records]),
        "states": np.stack([r["states"] for r in records]),
        "controls": np.stack([r["controls"] for r in records]),
    }


def _shard_path(out: Path, index: int) -> Path:
    return out / f"shard_{index:08d}.npz"


def _write_shard(out: Path, index: int, records: list[dict], meta: dict) -> None:
    arrays = _pack(records)
    arrays["commit"] = np.array(meta["commit"])
    arrays["refiner_hash"] = np.array(meta["refiner_hash"])
    path = _shard_path(out, index)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


@dataclass
class DatagenResult:
    family: str
    out_dir: str
    n: int
    solved_now: int
    wall_s: float
    rate_per_s: float
    counts: dict

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def run(
    family: str,
    n: int,
    seed: int = 0,
    out_dir: str | Path = "data",
    workers: int | None = None,
    shard_size: int | None = None,
    progress: bool = True,
) -> DatagenResult:
    """Solve instances seed .. seed+n-1 of `family` into `out_dir` (resumable; see the module docstring)."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown {family!r}; choose one of {', '.join(FAMILIES)}")
    if n < 1:
        raise ValueError("n: must be at least 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shard_size = shard_size or DEFAULT_SHARD_SIZE[family]
    meta_path = out / "meta.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if meta["family"] != family or meta["seed"] != seed or meta["shard_size"] != shard_size:
            raise ValueError(
                f"out: {out} holds family={meta['family']} seed={meta['seed']} shard_size={meta['shard_size']}; "
                f"asked for family={family} seed={seed} shard_size={shard_size} (use another directory)"
            )
    else:
        meta = {"family": family, "seed": seed, "shard_size": shard_size, "runs": []}
    run_meta = {"commit": git_commit(), "refiner_hash": refiner_hash(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    meta["n"] = max(int(meta.get("n", 0)), n)
    meta["runs"].append({**run_meta, "n": n, "workers": workers or os.cpu_count()})
    meta_path.write_text(json.dumps(meta, indent=2))

    n_shards = (n + shard_size - 1) // shard_size
    todo = [i for i in range(n_shards) if not _shard_path(out, i).exists()]
    done_instances = n - sum(min(shard_size, n - i * shard_size) for i in todo)
    tasks = [(family, seed + k) for i in todo for k in range(i * shard_size, min((i + 1) * shard_size, n))]
    _pin_threads()
    workers = max(1, workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    counts: Counter = Counter()
    from tqdm import tqdm

    bar = tqdm(total=n, initial=done_instances, desc=f"datagen {family}", unit="inst", disable=not progress,
               smoothing=0.05, mininterval=2.0)
    buffers: dict[int, list[dict]] = {}
    try:
        if workers == 1:
            results = map(_solve_star, tasks)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init)
            results = pool.imap(_solve_star, tasks, chunksize=1)
        for rec in results:
            k = rec["seed"] - seed
            shard = k // shard_size
            buffers.setdefault(shard, []).append(rec)
            counts[rec["status"] + ("" if rec["feasible"] else "/infeasible-plan")] += 1
            expected = min(shard_size, n - shard * shard_size)
            if len(buffers[shard]) == expected:
                _write_shard(out, shard, sorted(buffers.pop(shard), key=lambda r: r["seed"]), run_meta)
            bar.update(1)
            bar.set_postfix_str(" ".join(f"{s}={c}" for s, c in sorted(counts.items())), refresh=False)
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        bar.close()
        if "pool" in locals() and pool is not None:
            pool.terminate()
    wall = time.perf_counter() - t0
    summary = summarize(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    result = DatagenResult(family, str(out), n, len(tasks), wall, len(tasks) / wall if wall > 0 else 0.0,
                           summary["counts"])
    log.info("datagen %s: %s", family, json.dumps(result.to_dict()))
    return result


def shard_files(data_dir: str | Path) -> list[Path]:
    return sorted(p for p in Path(data_dir).glob("shard_*.npz") if not p.name.endswith(".tmp.npz"))


def accept_mask(arrays: dict, policy: str) -> np.ndarray:
    """Which instances of a packed array dict count as ground truth under `policy` (see POLICIES)."""
    status = arrays["status"]
    finite = np.isfinite(arrays["states"]).all(axis=tuple(range(1, arrays["states"].ndim)))
    if policy == "converged":
        return (status == "converged") & arrays["feasible"] & finite
    if policy == "feasible":
        return arrays["feasible"] & (status != "error") & finite
    if policy == "near":
        return (status != "error") & (arrays["max_rel_violation"] <= NEAR_TOL) & finite
    raise ValueError(f"policy: unknown {policy!r}; choose one of {', '.join(POLICIES)}")


def load(data_dir: str | Path, policy: str = "feasible", limit: int | None = None) -> tuple[dict, dict]:
    """All shards of a dataset, concatenated and filtered by `policy`, in seed order.

    `limit` keeps only the first `limit` attempted instances (seed order) before filtering, so that a
    1k model of a 100k dataset uses instances 0..999. Returns (arrays, report) where report counts every
    status and how many were left out.
    """
    files = shard_files(data_dir)
    if not files:
        raise FileNotFoundError(f"data: no shards in {data_dir}")
    parts = [dict(np.load(f)) for f in files]
    keys = [k for k in parts[0] if k not in ("commit", "refiner_hash")]
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    order = np.argsort(arrays["seed"], kind="stable")
    arrays = {k: v[order] for k, v in arrays.items()}
    if limit is not None:
        arrays = {k: v[:limit] for k, v in arrays.items()}
    mask = accept_mask(arrays, policy)
    report = {
        "attempted": int(len(mask)),
        "accepted": int(mask.sum()),
        "left_out": int((~mask).sum()),
        "policy": policy,
        "status_counts": dict(Counter(arrays["status"].tolist())),
        "feasible_plans": int(arrays["feasible"].sum()),
        "commits": sorted({str(p["commit"]) for p in parts}),
        "refiner_hashes": sorted({str(p["refiner_hash"]) for p in parts}),
        "median_solve_s": float(np.nanmedian(arrays["solve_s"])),
        "mean_solve_s": float(np.nanmean(arrays["solve_s"])),
    }
    return {k: v[mask] for k, v in arrays.items()}, report


def summarize(data_dir: str | Path) -> dict:
    files = shard_files(data_dir)
    if not files:
        return {"instances": 0, "counts": {}}
    parts = [np.load(f) for f in files]
    status = np.concatenate([p["status"] for p in parts])
    feasible = np.concatenate([p["feasible"] for p in parts])
    maxrel = np.concatenate([p["max_rel_violation"] for p in parts])
    solve = np.concatenate([p["solve_s"] for p in parts])
    iters = np.concatenate([p["iterations"] for p in parts])
    arrays = {"status": status, "feasible": feasible, "max_rel_violation": maxrel,
              "states": np.zeros((len(status), 1))}
    return {
        "instances": int(len(status)),
        "shards": len(files),
        "counts": dict(Counter(status.tolist())),
        "feasible_plans": int(feasible.sum()),
        "accepted": {p: int(accept_mask(arrays, p).sum()) for p in POLICIES},
        "solve_s": {"mean": float(np.nanmean(solve)), "median": float(np.nanmedian(solve)),
                    "total": float(np.nansum(solve))},
        "iterations_median": float(np.median(iters)),
        "refiner_hashes": sorted({str(p["refiner_hash"]) for p in parts}),
    }


def main(argv: list[str] | None = None) -> int:
    """`planner datagen FAMILY --n N --seed S --out DIR [--workers W] [--shard-size K]`."""
    import argparse

    ap = argparse.ArgumentParser(prog="planner datagen", description=__doc__.splitlines()[0])
    ap.add_argument("family", choices=list(FAMILIES))
    ap.add_argument("--n", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--shard-size", type=int, default=None)
    args = ap.parse_args(argv)
    require_train_extra("datagen")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    res = run(args.family, args.n, args.seed, args.out, args.workers, args.shard_size)
    print(json.dumps(res.to_dict(), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
