#!/usr/bin/env python3
"""Summarize a loadtest/run.sh output folder (stdlib only).

    python loadtest/summarize.py OUTDIR

Reads OUTDIR/locust_stats.csv (client side: per-endpoint percentiles and failures),
OUTDIR/metrics_before.txt and metrics_after.txt (server side: Prometheus text format) and OUTDIR/run.json
(duration). Server-side guess latency percentiles come from the difference of the GUESS_HISTOGRAM buckets
between the two scrapes, linearly interpolated within a bucket (as PromQL's histogram_quantile does);
refine throughput is the JOBS_COUNTER{status="succeeded"} delta over the measured duration.
Also per route template: server-side request duration (HTTP_HISTOGRAM) and request counts by status
(HTTP_COUNTER), which give the 429s and latencies below Locust's rounding (2 significant digits above 100 ms).
Writes OUTDIR/summary.json and prints markdown tables.
"""

from __future__ import annotations

import csv
import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

# ---- metric names exposed by the service (change here if the service renames them)
GUESS_HISTOGRAM = "planner_guess_latency_seconds"
REFINE_HISTOGRAM = "planner_refine_latency_seconds"  # optional; summarized when present
JOBS_COUNTER = "planner_jobs_total"
JOBS_STATUS_LABEL = "status"
JOBS_SUCCEEDED = "succeeded"
JOBS_REJECTED = "rejected"  # refused with 429 (queue full)
HTTP_HISTOGRAM = "planner_http_request_duration_seconds"  # labels route, method
HTTP_COUNTER = "planner_http_requests_total"  # labels route, method, status
HTTP_SKIP_ROUTES = ("/metrics",)  # the scrapes themselves
SERVER_QUANTILES = (0.50, 0.90, 0.99)
CLIENT_PERCENTILES = ("50%", "90%", "95%", "99%")

_LINE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(.*)\})?\s+(\S+)(?:\s+\d+)?$")
_LABEL = re.compile(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\]|\\.)*)"')

Labels = tuple[tuple[str, str], ...]


def parse_prometheus(text: str) -> dict[str, dict[Labels, float]]:
    """name -> {sorted label tuple -> value}. Comments and malformed lines are skipped."""
    out: dict[str, dict[Labels, float]] = defaultdict(dict)
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = _LINE.match(line)
        if not m:
            continue
        name, labels, value = m.groups()
        try:
            v = float(value)
        except ValueError:
            continue
        lab = tuple(sorted(_LABEL.findall(labels or "")))
        out[name][lab] = v
    return out


def _delta(before: dict[Labels, float], after: dict[Labels, float]) -> dict[Labels, float]:
    d = {}
    for lab, v in after.items():
        dv = v - before.get(lab, 0.0)
        d[lab] = v if dv < 0 else dv  # counter reset (service restarted): take the after value
    return d


def histogram_delta(before, after, name: str) -> dict[Labels, dict]:
    """Per label set (without le): {"buckets": [(le, cumulative count)], "count": n, "sum": s}."""

    def new() -> dict:
        return {"buckets": defaultdict(float), "count": 0.0, "sum": 0.0}

    groups: dict[Labels, dict] = defaultdict(new)
    for lab, v in _delta(before.get(f"{name}_bucket", {}), after.get(f"{name}_bucket", {})).items():
        le = dict(lab).get("le")
        if le is None:
            continue
        key = tuple(kv for kv in lab if kv[0] != "le")
        groups[key]["buckets"][float(le)] += v
    for suffix in ("count", "sum"):
        for lab, v in _delta(before.get(f"{name}_{suffix}", {}), after.get(f"{name}_{suffix}", {})).items():
            groups[lab][suffix] += v
    result = {}
    for key, g in groups.items():
        result[key] = {"buckets": sorted(g["buckets"].items()), "count": g["count"], "sum": g["sum"]}
    return result


def merge_groups(groups: dict[Labels, dict]) -> dict:
    buckets: dict[float, float] = defaultdict(float)
    count = total = 0.0
    for g in groups.values():
        for le, c in g["buckets"]:
            buckets[le] += c
        count += g["count"]
        total += g["sum"]
    return {"buckets": sorted(buckets.items()), "count": count, "sum": total}


def quantile(q: float, buckets: list[tuple[float, float]]) -> float | None:
    """histogram_quantile over cumulative (le, count) pairs, sorted by le, +Inf last."""
    if not buckets:
        return None
    total = buckets[-1][1]
    if total <= 0:
        return None
    rank = q * total
    prev_le, prev_c = 0.0, 0.0
    for le, c in buckets:
        if c >= rank:
            if math.isinf(le):
                return prev_le  # in the +Inf bucket: the highest finite bound is all we know
            if c == prev_c:
                return le
            lower = prev_le if prev_le < le else 0.0
            return lower + (le - lower) * (rank - prev_c) / (c - prev_c)
        prev_le, prev_c = le, c
    return prev_le


def histogram_summary(h: dict) -> dict:
    out = {"count": int(round(h["count"] or (h["buckets"][-1][1] if h["buckets"] else 0)))}
    out["mean_ms"] = (h["sum"] / h["count"] * 1000) if h["count"] else None
    for q in SERVER_QUANTILES:
        v = quantile(q, h["buckets"])
        out[f"p{int(q * 100)}_ms"] = None if v is None else v * 1000
    return out


def _int(v: float) -> int:
    return 0 if math.isnan(v) else int(v)


def read_locust(path: Path) -> list[dict]:
    rows = []
    with path.open(newline="") as f:
        for r in csv.DictReader(f):

            def num(k, r=r):
                try:
                    return float(r.get(k) or "nan")
                except ValueError:
                    return float("nan")

            row = {
                "type": r.get("Type") or "",
                "name": r.get("Name") or "",
                "requests": _int(num("Request Count")),
                "failures": _int(num("Failure Count")),
                "rps": num("Requests/s"),
                "avg_ms": num("Average Response Time"),
                "max_ms": num("Max Response Time"),
            }
            for p in CLIENT_PERCENTILES:
                row[f"p{p.rstrip('%')}_ms"] = num(p)
            rows.append(row)
    return rows


def _fmt(v, digits: int = 0) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}"


def _ms(v) -> str:
    """Server-side milliseconds: two decimals below 10 ms (guesses are sub-millisecond), one above."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return _fmt(v, 2 if v < 10 else 1)


def _clean(obj):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    outdir = Path(argv[0])
    run = json.loads((outdir / "run.json").read_text()) if (outdir / "run.json").exists() else {}
    duration = (run["t_end"] - run["t_start"]) if "t_end" in run else None

    summary: dict = {"run": run, "duration_s": duration, "client": [], "server": {}}
    stats = outdir / "locust_stats.csv"
    if stats.exists():
        summary["client"] = read_locust(stats)
    else:
        print(f"summarize: {stats} missing", file=sys.stderr)

    mb, ma = outdir / "metrics_before.txt", outdir / "metrics_after.txt"
    if mb.exists() and ma.exists():
        before, after = parse_prometheus(mb.read_text()), parse_prometheus(ma.read_text())
        server = summary["server"]
        for label, name in (("guess_latency", GUESS_HISTOGRAM), ("refine_latency", REFINE_HISTOGRAM)):
            groups = histogram_delta(before, after, name)
            if not groups:
                if name == GUESS_HISTOGRAM:
                    print(f"summarize: no {name} histogram in /metrics", file=sys.stderr)
                continue
            server[label] = {"metric": name, "all": histogram_summary(merge_groups(groups))}
            if len(groups) > 1:
                server[label]["by_labels"] = {
                    ",".join(f"{k}={v}" for k, v in key) or "-": histogram_summary(g)
                    for key, g in sorted(groups.items())
                }
        http = histogram_delta(before, after, HTTP_HISTOGRAM)
        counts = _delta(before.get(HTTP_COUNTER, {}), after.get(HTTP_COUNTER, {}))
        if http:
            routes = {}
            for key, g in sorted(http.items()):
                lab = dict(key)
                route, method = lab.get("route", "-"), lab.get("method", "-")
                if route in HTTP_SKIP_ROUTES or not g["count"]:
                    continue
                by_status = {
                    dict(k).get("status", "-"): int(v)
                    for k, v in sorted(counts.items())
                    if v and dict(k).get("route") == route and dict(k).get("method") == method
                }
                routes[f"{method} {route}"] = {**histogram_summary(g), "by_status": by_status}
            server["http"] = {"metric": HTTP_HISTOGRAM, "routes": routes}
        jobs = _delta(before.get(JOBS_COUNTER, {}), after.get(JOBS_COUNTER, {}))
        by_status: dict[str, float] = defaultdict(float)
        for lab, v in jobs.items():
            by_status[dict(lab).get(JOBS_STATUS_LABEL, "-")] += v
        if jobs:
            ok = by_status.get(JOBS_SUCCEEDED, 0.0)
            server["jobs"] = {
                "metric": JOBS_COUNTER,
                "delta_by_status": {k: int(v) for k, v in sorted(by_status.items())},
                "refine_throughput_per_s": (ok / duration) if duration else None,
                "rejected_429": int(by_status.get(JOBS_REJECTED, 0.0)),
            }
        else:
            print(f"summarize: no {JOBS_COUNTER} counter in /metrics", file=sys.stderr)

    summary = _clean(summary)
    (outdir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    # ---- markdown
    print(f"\n### Load test: {run.get('url', '?')}, {run.get('users', '?')} users, {_fmt(duration, 1)} s\n")
    print("| type | endpoint | requests | failures | req/s | p50 ms | p90 ms | p95 ms | p99 ms | max ms |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in summary["client"]:
        print(
            f"| {r['type']} | {r['name']} | {r['requests']} | {r['failures']} | {_fmt(r['rps'], 2)} | "
            f"{_fmt(r['p50_ms'])} | {_fmt(r['p90_ms'])} | {_fmt(r['p95_ms'])} | {_fmt(r['p99_ms'])} | "
            f"{_fmt(r['max_ms'])} |"
        )
    srv = summary["server"]
    if srv.get("guess_latency") or srv.get("refine_latency"):
        print("\n| server metric | labels | count | mean ms | p50 ms | p90 ms | p99 ms |")
        print("|---|---|---:|---:|---:|---:|---:|")
        for key in ("guess_latency", "refine_latency"):
            h = srv.get(key)
            if not h:
                continue
            rows = [("all", h["all"])] + sorted((h.get("by_labels") or {}).items())
            for lab, s in rows:
                print(
                    f"| {h['metric']} | {lab} | {s['count']} | {_ms(s['mean_ms'])} | "
                    f"{_ms(s['p50_ms'])} | {_ms(s['p90_ms'])} | {_ms(s['p99_ms'])} |"
                )
    if srv.get("http", {}).get("routes"):
        print(f"\n| server route ({srv['http']['metric']}) | requests by status | mean ms | p50 ms | p90 ms | p99 ms |")
        print("|---|---|---:|---:|---:|---:|")
        for route, s in srv["http"]["routes"].items():
            st = ", ".join(f"{k}: {v}" for k, v in s["by_status"].items()) or str(s["count"])
            print(
                f"| {route} | {st} | {_ms(s['mean_ms'])} | {_ms(s['p50_ms'])} | "
                f"{_ms(s['p90_ms'])} | {_ms(s['p99_ms'])} |"
            )
    if srv.get("jobs"):
        j = srv["jobs"]
        print(
            f"\nJobs ({j['metric']} delta): {j['delta_by_status']}; refine throughput "
            f"{_fmt(j['refine_throughput_per_s'], 2)} succeeded jobs/s"
        )
    print(f"\nsummary: {outdir / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
