#!/usr/bin/env python3
"""End-to-end smoke checks against a running planner service (stdlib only).

    python3 docker/smoke.py http://127.0.0.1:8001 [--families di2d-1 pro-1] [--api-key KEY]

For each family: GET /v1/scenarios/sample?family=F&seed=1, POST /v1/plans {"scenario": ...}
(expects 202 with an instant `guess` from a shipped network, unless --allow-fallback), then long-polls
GET /v1/plans/{id}?wait=30 until the job succeeded and checks refined.metrics.feasible is true.
Also checks /healthz, /readyz and /metrics.
Exit status 0 when everything passed, 1 otherwise (with a message per failure).
Only loopback URLs are accepted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.error
import urllib.parse
import urllib.request

FAMILIES = ["di2d-1", "di2d-10", "pro-1", "pro-10"]
API_KEY_HEADER = "X-API-Key"
WAIT_S = 30  # server-side long-poll per request
JOB_DEADLINE_S = 240  # per job, total
TERMINAL_FAIL = {"failed", "error", "cancelled", "canceled", "expired"}


class CheckError(Exception):
    pass


class Client:
    def __init__(self, base: str, api_key: str | None) -> None:
        host = urllib.parse.urlsplit(base).hostname
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise SystemExit(f"smoke: refusing non-loopback URL {base!r}")
        self.base = base.rstrip("/")
        self.headers = {"Accept": "application/json"}
        if api_key:
            self.headers[API_KEY_HEADER] = api_key

    def request(self, method: str, path: str, body: object = None, timeout: float = 60) -> tuple[int, object]:
        data = None
        headers = dict(self.headers)
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                status, raw = resp.status, resp.read()
        except urllib.error.HTTPError as e:
            status, raw = e.code, e.read()
        except (urllib.error.URLError, TimeoutError, ConnectionError) as e:
            raise CheckError(f"{method} {path}: {e}") from None
        try:
            payload = json.loads(raw) if raw else None
        except ValueError:
            payload = raw.decode(errors="replace")
        return status, payload


def _short(obj: object, n: int = 300) -> str:
    s = obj if isinstance(obj, str) else json.dumps(obj)
    return s if len(s) <= n else s[:n] + "..."


def _job_id(body: dict) -> str:
    for key in ("id", "job_id", "plan_id"):
        if isinstance(body.get(key), str | int):
            return str(body[key])
    raise CheckError(f"202 body has no job id: {_short(body)}")


def check_family(c: Client, family: str, seed: int, need_network: bool = True) -> dict:
    t0 = time.monotonic()
    q = urllib.parse.urlencode({"family": family, "seed": seed})
    status, body = c.request("GET", f"/v1/scenarios/sample?{q}")
    if status != 200 or not isinstance(body, dict):
        raise CheckError(f"sample {family}: HTTP {status}: {_short(body)}")
    scenario = body.get("scenario", body)

    t_post = time.monotonic()
    status, body = c.request("POST", "/v1/plans", {"scenario": scenario})
    post_ms = (time.monotonic() - t_post) * 1000
    if status != 202 or not isinstance(body, dict):
        raise CheckError(f"POST /v1/plans {family}: expected 202, got {status}: {_short(body)}")
    if not body.get("guess"):
        raise CheckError(f"POST /v1/plans {family}: 202 without `guess`: {_short(body)}")
    source = body["guess"].get("source") if isinstance(body["guess"], dict) else None
    if need_network and source != "mlp":
        raise CheckError(f"POST /v1/plans {family}: guess source {source!r}, not a shipped network's ('mlp')")
    job = _job_id(body)

    deadline = time.monotonic() + JOB_DEADLINE_S
    polls = 0
    while True:
        polls += 1
        status, body = c.request("GET", f"/v1/plans/{job}?wait={WAIT_S}", timeout=WAIT_S + 30)
        if status != 200 or not isinstance(body, dict):
            raise CheckError(f"GET /v1/plans/{job} ({family}): HTTP {status}: {_short(body)}")
        st = str(body.get("status", "")).lower()
        if st == "succeeded":
            break
        if st in TERMINAL_FAIL:
            raise CheckError(f"job {job} ({family}) ended {st!r}: {_short(body)}")
        if time.monotonic() > deadline:
            raise CheckError(f"job {job} ({family}) still {st!r} after {JOB_DEADLINE_S} s")

    refined = body.get("refined") or {}
    metrics = refined.get("metrics") if isinstance(refined, dict) else None
    if not isinstance(metrics, dict) or metrics.get("feasible") is not True:
        raise CheckError(f"job {job} ({family}): refined.metrics.feasible is not true: {_short(refined)}")
    return {
        "family": family,
        "job": job,
        "post_ms": post_ms,
        "polls": polls,
        "total_s": time.monotonic() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("base_url")
    ap.add_argument("--families", nargs="+", default=FAMILIES)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--api-key", default=os.environ.get("PLANNER_API_KEY"))
    ap.add_argument("--allow-fallback", action="store_true",
                    help="accept a straight-line guess (a service without models); by default the guess must be a network's")
    args = ap.parse_args(argv)
    c = Client(args.base_url, args.api_key)

    failures: list[str] = []
    for path in ("/healthz", "/readyz"):
        try:
            status, body = c.request("GET", path, timeout=10)
            if status != 200:
                failures.append(f"GET {path}: HTTP {status}: {_short(body)}")
        except CheckError as e:
            failures.append(str(e))

    for family in args.families:
        try:
            r = check_family(c, family, args.seed, need_network=not args.allow_fallback)
            print(
                f"smoke: ok   {family:8s} job={r['job']} POST {r['post_ms']:.0f} ms, "
                f"refined after {r['total_s']:.1f} s ({r['polls']} poll(s))"
            )
        except CheckError as e:
            print(f"smoke: FAIL {family:8s} {e}", file=sys.stderr)
            failures.append(str(e))

    try:
        req = urllib.request.Request(c.base + "/metrics", headers=c.headers)
        with urllib.request.urlopen(req, timeout=10) as resp:
            text = resp.read().decode()
        if "planner_" not in text:
            print("smoke: warning: /metrics has no planner_* series", file=sys.stderr)
    except (urllib.error.URLError, TimeoutError, ConnectionError) as e:
        failures.append(f"GET /metrics: {e}")

    if failures:
        print(f"smoke: {len(failures)} failure(s):", file=sys.stderr)
        for f in failures:
            print(f"  - {f}", file=sys.stderr)
        return 1
    print(f"smoke: all checks passed ({len(args.families)} families)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
