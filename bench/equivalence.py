"""Behaviour check for refactors: per-instance refinement records on fixed seeds, written as JSON, and a
comparison of two such files.

Records, per family and seed, the cold start and the warm start from the shipped network's guess: status,
SCP iterations, OSQP iterations, setups, fuel, largest relative violation and a digest of the plan, plus a
few scenarios outside the four families (3-D double integrator, obstacles, several agents).

    python bench/equivalence.py record OUT.json [--n 20]
    python bench/equivalence.py compare BEFORE.json AFTER.json [--rtol 1e-9] [--out SUMMARY.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from planner import guess, load_scenario, refine, sample
from planner.sysinfo import cpu_model


def machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}"


FAMILIES = ("di2d-1", "di2d-10", "pro-1", "pro-10")
SEED0 = 10_000


def extra_scenarios() -> dict:
    """Scenarios outside the four families: 3-D double integrator with obstacles, a crossing swap."""
    rng = np.random.default_rng(7)
    out = {}
    agents = []
    for _ in range(4):
        a, b = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
        agents.append({"start": [*a, 0, 0, 0], "goal": [*b, 0, 0, 0]})
    out["di3d-4-obs"] = load_scenario({"dynamics": {"model": "double_integrator", "dim": 3}, "dt": 1.0, "horizon": 12,
                                       "u_max": 0.2, "agent_radius": 0.05, "clearance": 0.05, "agents": agents,
                                       "obstacles": [{"center": [0.5, 0.5, 0.5], "radius": 0.15}]})
    n = 8
    ang = 2 * np.pi * np.arange(n) / n
    swap = [{"start": [np.cos(a), np.sin(a), 0, 0], "goal": [-np.cos(a), -np.sin(a), 0, 0]} for a in ang]
    out["swap-8"] = load_scenario({"horizon": 30, "dt": 0.5, "u_max": 0.5, "agent_radius": 0.05, "clearance": 0.05,
                                   "agents": swap})
    return out


def digest(states: np.ndarray, controls: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(states, dtype=float).tobytes())
    h.update(np.ascontiguousarray(controls, dtype=float).tobytes())
    return h.hexdigest()[:16]


def record_one(scenario, states=None, controls=None) -> dict:
    r = refine(scenario, states, controls)
    return {"status": str(r.status.value), "iterations": r.iterations, "osqp_iterations": r.osqp_iterations,
            "setups": r.setups, "fuel": r.metrics.fuel, "max_rel_violation": float(r.metrics.relative_violations.max()),
            "feasible": bool(r.metrics.feasible), "digest": digest(r.states, r.controls)}


def record(out: Path, n: int) -> None:
    rows = {}
    for family in FAMILIES:
        for k in range(n):
            s = sample(family, SEED0 + k)
            rows[f"{family}/{SEED0 + k}/cold"] = record_one(s)
            g = guess(s)
            if g.source != "interpolation":
                rows[f"{family}/{SEED0 + k}/warm"] = record_one(s, g.states, g.controls)
        print(family, "done", flush=True)
    for name, s in extra_scenarios().items():
        rows[f"{name}/cold"] = record_one(s)
    out.write_text(json.dumps(rows, indent=1))


def compare(before: Path, after: Path, rtol: float, out: Path | None = None) -> int:
    a, b = json.loads(before.read_text()), json.loads(after.read_text())
    bad = 0
    if set(a) != set(b):
        print("different instances:", sorted(set(a) ^ set(b)))
        bad += 1
    same_digest = 0
    for key in sorted(set(a) & set(b)):
        x, y = a[key], b[key]
        for field in ("status", "iterations", "osqp_iterations", "setups", "feasible"):
            if x[field] != y[field]:
                print(f"{key}: {field} {x[field]} -> {y[field]}")
                bad += 1
        if abs(x["fuel"] - y["fuel"]) > rtol * abs(x["fuel"]):
            print(f"{key}: fuel {x['fuel']!r} -> {y['fuel']!r}")
            bad += 1
        same_digest += x["digest"] == y["digest"]
    print(f"{len(a)} records; {bad} differences; identical plans (bit for bit): {same_digest}")
    if out is not None:
        out.write_text(json.dumps({"before": str(before), "after": str(after), "records": len(a), "differences": bad,
                                   "identical_plans": same_digest, "fuel_rtol": rtol, "machine": machine(),
                                   "date": time.strftime("%Y-%m-%d")}, indent=1))
    return 1 if bad else 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--n", type=int, default=20)
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    c.add_argument("--rtol", type=float, default=1e-9)
    c.add_argument("--out", type=Path, help="also write the summary as JSON")
    args = p.parse_args()
    if args.cmd == "record":
        record(args.out, args.n)
    else:
        sys.exit(compare(args.before, args.after, args.rtol, args.out))


if __name__ == "__main__":
    main()
