"""Soak with faults (a script, not a test): a bounded mixed load on loopback against a real service, with
worker kills and one restart in the middle; every accepted plan must end, none may vanish.

    .venv/bin/python bench/soak.py [--duration 120] [--out bench/results/soak.json]

Starts `python -m service` on a free 127.0.0.1 port (its own temporary store and working directory), and
runs `--users` client threads for `--duration` seconds: guesses, plan submissions, long-polls of accepted
plans, samples and health checks. Meanwhile a fault thread SIGKILLs a worker process (the PIDs /readyz
reports, busy and idle ones in turn) every `--kill-every` seconds, and once, halfway, stops the server
with SIGTERM and starts it again on the same port and store. After the load every accepted plan is
long-polled until it ends (bounded by `--drain`); then an idle worker is killed and a few plans are
submitted at once, which must run on live workers. Written to `--out`:

- plans: accepted (202), rejected (429), succeeded, failed and cancelled with their reasons, failed
  without a reason, lost (accepted, then unknown to the server: 404) and stuck (not ended after the
  drain); lost and stuck must be 0 (the exit status is 1 otherwise);
- POST /v1/guess latency percentiles over the whole run and within `--fault-window` seconds after each
  fault, and every route's answers by status (connection errors while the server restarts included);
- the faults injected, the machine and the date.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.service import free_port, machine, summary_ms  # noqa: E402
from planner import sample  # noqa: E402
from service.core.status import TERMINAL, JobStatus  # noqa: E402

HOST = "127.0.0.1"  # loopback only
READY_WITHIN_S = 120.0  # bound on a start (models, worker processes); never an expected duration
STOP_WITHIN_S = 30.0  # bound on a SIGTERM shutdown before SIGKILL
REQUEST_TIMEOUT_S = 40.0  # bound on any one request (long-polls wait at most LONG_POLL_S)
LONG_POLL_S = 5.0
THINK_S = (0.05, 0.3)  # a user's pause between requests: a steady load, not a flood
SEEDS = 1000  # scenarios are family samples with seeds below this
PLAN_FAMILIES = ("di2d-1", "di2d-10", "pro-1", "pro-10")  # quick plans and heavier ones (busy workers to kill)
GUESS_FAMILIES = ("di2d-10", "pro-10")
PLAN_OPTIONS = {"max_iterations": 40, "timeout_s": 30}
ACTIONS = (("guess", 0.4), ("plan", 0.23), ("burst", 0.02), ("poll", 0.15), ("sample", 0.1), ("health", 0.1))
BURST = 24  # plans posted back to back by a "burst": more than the queue holds, so some answer 429
PROBES = 4  # plans submitted right after an idle worker is killed (one more than the workers by default)
SEARCH_S = 5.0  # how long a kill looks for a worker in the state it wants (busy or idle) before taking any
POLL_S = 0.05
NUMBER = re.compile(r"\d+(\.\d+)?(e[-+]?\d+)?")


# ---------- the service process ----------


class Service:
    """`python -m service` on one port and store; started again after a stop on the same ones."""

    def __init__(self, workdir: Path, workers: int, queue_size: int):
        self.port, self.workdir = free_port(), workdir
        self.env = {**os.environ, "PLANNER_HOST": HOST, "PLANNER_PORT": str(self.port),
                    "PLANNER_WORKERS": str(workers), "PLANNER_QUEUE_SIZE": str(queue_size),
                    "PLANNER_STORE_PATH": str(workdir / "jobs.sqlite"), "PLANNER_LOG_LEVEL": "warning"}
        self.proc: subprocess.Popen | None = None
        self.url = f"http://{HOST}:{self.port}"
        self.log = workdir / "service.log"

    def start(self) -> float:
        """Start and wait for /readyz; the seconds it took."""
        t0 = time.monotonic()
        with open(self.log, "ab") as log:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=self.workdir, env=self.env,
                                         stdout=log, stderr=subprocess.STDOUT)
        while time.monotonic() - t0 < READY_WITHIN_S:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return time.monotonic() - t0
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"the service did not become ready:\n{self.log_tail()}")

    def log_tail(self, chars: int = 2000) -> str:
        return self.log.read_text(errors="replace")[-chars:] if self.log.exists() else ""

    def stop(self) -> float:
        """SIGTERM and wait (SIGKILL past STOP_WITHIN_S); the seconds it took."""
        t0 = time.monotonic()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_WITHIN_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return time.monotonic() - t0

    def worker_pids(self) -> list[tuple[int, bool]]:
        """(pid, busy) of each live worker, as /readyz reports them; else the server's child processes."""
        try:
            slots = httpx.get(f"{self.url}/readyz", timeout=5).json()["workers"]["slots"]
            found = [(s["pid"], bool(s.get("busy"))) for s in slots if s.get("pid") and s.get("alive", True)]
        except (httpx.HTTPError, KeyError, ValueError):
            found = []
        if not found and self.proc is not None:
            found = [(pid, False) for pid in _children(self.proc.pid)]
        return found


def _children(pid: int) -> list[int]:
    """Child PIDs from /proc (Linux), for when /readyz lists none."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        children = task / "children"
        if children.exists():
            out += [int(p) for p in children.read_text().split()]
    return out


# ---------- what the run records ----------


@dataclass
class Record:
    t0: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)
    answers: dict[str, collections.Counter] = field(default_factory=lambda: collections.defaultdict(collections.Counter))
    guess: list[tuple[float, float]] = field(default_factory=list)  # (time since start, latency s)
    accepted: dict[str, float] = field(default_factory=dict)  # plan id -> time accepted
    ended: dict[str, dict] = field(default_factory=dict)  # plan id -> last document seen, once terminal
    retry_after: list[float] = field(default_factory=list)
    faults: list[dict] = field(default_factory=list)

    def now(self) -> float:
        return time.monotonic() - self.t0

    def answer(self, route: str, status: int | str) -> None:
        with self.lock:
            self.answers[route][str(status)] += 1


def _request(rec: Record, client: httpx.Client, route: str, method: str, url: str, **kw) -> httpx.Response | None:
    try:
        r = client.request(method, url, timeout=REQUEST_TIMEOUT_S, **kw)
    except httpx.HTTPError as exc:
        rec.answer(route, type(exc).__name__)
        return None
    rec.answer(route, r.status_code)
    return r


def _poll(rec: Record, client: httpx.Client, plan_id: str) -> dict | None:
    r = _request(rec, client, "GET /v1/plans/{id}", "GET", f"/v1/plans/{plan_id}", params={"wait": LONG_POLL_S})
    if r is None:
        return None
    doc = r.json() if r.status_code in (200, 404) else None
    if doc is not None and (r.status_code == 404 or doc.get("status") in TERMINAL):
        with rec.lock:
            rec.ended[plan_id] = doc if r.status_code == 200 else {"status": "lost", "detail": doc}
    return doc


def _submit(rec: Record, client: httpx.Client, rng: random.Random) -> None:
    scenario = sample(rng.choice(PLAN_FAMILIES), rng.randrange(SEEDS)).model_dump(mode="json")
    r = _request(rec, client, "POST /v1/plans", "POST", "/v1/plans", json={"scenario": scenario, "options": PLAN_OPTIONS})
    if r is not None and r.status_code == 202:
        with rec.lock:
            rec.accepted[r.json()["id"]] = rec.now()
    elif r is not None and r.status_code == 429:
        with rec.lock:
            rec.retry_after.append(float(r.headers.get("retry-after", "nan")))


def _act(rec: Record, client: httpx.Client, rng: random.Random, action: str) -> None:
    if action == "guess":
        body = {"scenario": sample(rng.choice(GUESS_FAMILIES), rng.randrange(SEEDS)).model_dump(mode="json")}
        sent, t = rec.now(), time.monotonic()
        r = _request(rec, client, "POST /v1/guess", "POST", "/v1/guess", json=body)
        if r is not None and r.status_code == 200:
            with rec.lock:
                rec.guess.append((sent, time.monotonic() - t))
    elif action in ("plan", "burst"):
        for _ in range(BURST if action == "burst" else 1):
            _submit(rec, client, rng)
    elif action == "poll":
        with rec.lock:
            open_ids = [i for i in rec.accepted if i not in rec.ended]
        if open_ids:
            _poll(rec, client, rng.choice(open_ids))
    elif action == "sample":
        _request(rec, client, "GET /v1/scenarios/sample", "GET", "/v1/scenarios/sample",
                 params={"family": rng.choice(PLAN_FAMILIES), "seed": rng.randrange(SEEDS)})
    else:
        _request(rec, client, "GET /healthz", "GET", "/healthz")


def user(rec: Record, url: str, seed: int, until: float) -> None:
    """One client: weighted random actions with a pause between them, until `until` (monotonic)."""
    rng = random.Random(seed)
    names, weights = zip(*ACTIONS, strict=True)
    with httpx.Client(base_url=url) as client:
        while time.monotonic() < until:
            _act(rec, client, rng, rng.choices(names, weights)[0])
            time.sleep(rng.uniform(*THINK_S))


# ---------- faults ----------


def faults(rec: Record, svc: Service, args: argparse.Namespace, until: float, stop: threading.Event) -> None:
    """A worker SIGKILL every `kill_every` s (busy and idle workers in turn); the restart at half time."""
    restart_at = rec.t0 + args.duration / 2
    restarted, kills = False, 0
    next_kill = rec.t0 + args.kill_every
    while not stop.is_set() and time.monotonic() < until:
        if not restarted and time.monotonic() >= restart_at:
            t = rec.now()
            down = svc.stop()
            up = svc.start()
            rec.faults.append({"t_s": round(t, 2), "kind": "restart", "stop_s": round(down, 2), "start_s": round(up, 2)})
            restarted = True
            next_kill = time.monotonic() + args.kill_every
        elif time.monotonic() >= next_kill:
            chosen = _victim(svc, busy=kills % 2 == 0)
            if chosen:
                pid, busy = chosen
                try:
                    os.kill(pid, signal.SIGKILL)
                    rec.faults.append({"t_s": round(rec.now(), 2), "kind": "worker_kill", "pid": pid, "busy": busy})
                    kills += 1
                except ProcessLookupError:
                    pass
            next_kill = time.monotonic() + args.kill_every
        stop.wait(0.2)


def _victim(svc: Service, busy: bool) -> tuple[int, bool] | None:
    """A worker (pid, busy) to kill: one whose state is `busy` if one turns up within SEARCH_S, else any."""
    deadline = time.monotonic() + SEARCH_S
    while True:
        pids = svc.worker_pids()
        wanted = [p for p in pids if p[1] == busy]
        if wanted or time.monotonic() >= deadline:
            return (wanted or pids or [None])[0]
        time.sleep(POLL_S)


# ---------- the result ----------


def _reason(doc: dict) -> str:
    """A failure's reason with its numbers (PIDs, seconds) blanked, so equal reasons count together."""
    return NUMBER.sub("N", str(doc.get("error") or "")).strip()


def drain(rec: Record, url: str, limit_s: float) -> None:
    """Long-poll every accepted plan not yet ended, until each ends or `limit_s` passes."""
    deadline = time.monotonic() + limit_s
    with httpx.Client(base_url=url) as client:
        while time.monotonic() < deadline:
            with rec.lock:
                open_ids = [i for i in rec.accepted if i not in rec.ended]
            if not open_ids:
                return
            for plan_id in open_ids:
                if time.monotonic() >= deadline:
                    return
                _poll(rec, client, plan_id)


def idle_kill_probe(rec: Record, svc: Service, args: argparse.Namespace) -> None:
    """Once the load has drained: SIGKILL an idle worker, then submit PROBES plans at once; the service must
    notice the dead worker and run them on live ones (they join the counts)."""
    chosen = _victim(svc, busy=False)
    if chosen is None or chosen[1]:
        return
    os.kill(chosen[0], signal.SIGKILL)
    rec.faults.append({"t_s": round(rec.now(), 2), "kind": "worker_kill", "pid": chosen[0], "busy": False})
    rng = random.Random(args.seed)
    with httpx.Client(base_url=svc.url) as client:
        for _ in range(PROBES):
            _submit(rec, client, rng)
    drain(rec, svc.url, args.drain)


def plan_counts(rec: Record) -> dict:
    by_status = collections.Counter(doc["status"] for doc in rec.ended.values())
    reasons: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for doc in rec.ended.values():
        if doc["status"] in (JobStatus.FAILED, JobStatus.CANCELLED):
            reasons[doc["status"]][_reason(doc)] += 1
    return {
        "accepted": len(rec.accepted),
        "rejected_429": sum(c.get("429", 0) for route, c in rec.answers.items() if route == "POST /v1/plans"),
        "succeeded": by_status.get(JobStatus.SUCCEEDED, 0),
        "failed": by_status.get(JobStatus.FAILED, 0),
        "cancelled": by_status.get(JobStatus.CANCELLED, 0),
        "failed_reasons": dict(reasons.get(JobStatus.FAILED, {})),
        "cancelled_reasons": dict(reasons.get(JobStatus.CANCELLED, {})),
        "failed_without_reason": reasons.get(JobStatus.FAILED, {}).get("", 0),
        "lost": by_status.get("lost", 0),
        "stuck": len(rec.accepted) - len(rec.ended),
    }


def guess_latency(rec: Record, window_s: float) -> dict:
    marks = [f["t_s"] for f in rec.faults]
    during = [lat for t, lat in rec.guess if any(0 <= t - m <= window_s for m in marks)]
    return {"all": summary_ms([lat for _, lat in rec.guess]), "during_faults": summary_ms(during),
            "fault_window_s": window_s}


def run(args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        svc = Service(Path(tmp), args.workers, args.queue_size)
        started = svc.start()
        rec = Record()
        until = rec.t0 + args.duration
        stop = threading.Event()
        threads = [threading.Thread(target=user, args=(rec, svc.url, args.seed + i, until)) for i in range(args.users)]
        threads.append(threading.Thread(target=faults, args=(rec, svc, args, until, stop)))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        load_s = rec.now()
        drain(rec, svc.url, args.drain)
        drained_s = rec.now() - load_s
        idle_kill_probe(rec, svc, args)
        svc.stop()
    ra = sorted(v for v in rec.retry_after if v == v)
    return {
        "machine": machine(), "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "config": {"duration_s": args.duration, "users": args.users, "workers": args.workers,
                   "queue_size": args.queue_size, "kill_every_s": args.kill_every, "drain_limit_s": args.drain,
                   "seed": args.seed, "plan_families": list(PLAN_FAMILIES), "guess_families": list(GUESS_FAMILIES),
                   "plan_options": PLAN_OPTIONS},
        "first_start_s": round(started, 2), "load_s": round(load_s, 1), "drain_s": round(drained_s, 1),
        "faults": rec.faults,
        "plans": plan_counts(rec),
        "guess_latency": guess_latency(rec, args.fault_window),
        "retry_after_s": {"n": len(ra), "min": ra[0] if ra else None, "max": ra[-1] if ra else None},
        "answers": {route: dict(sorted(c.items())) for route, c in sorted(rec.answers.items())},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=120.0, help="seconds of load (default 120)")
    ap.add_argument("--users", type=int, default=4, help="client threads (default 4)")
    ap.add_argument("--workers", type=int, default=2, help="the service's worker processes (default 2)")
    ap.add_argument("--queue-size", type=int, default=16, help="the service's plans in flight (default 16)")
    ap.add_argument("--kill-every", type=float, default=15.0, help="seconds between worker kills (default 15)")
    ap.add_argument("--fault-window", type=float, default=5.0, help="seconds after a fault counted as during it")
    ap.add_argument("--drain", type=float, default=180.0, help="bound on waiting for accepted plans to end")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = ap.parse_args(argv)
    result = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    plans = result["plans"]
    print(json.dumps({"plans": plans, "guess_latency": result["guess_latency"], "faults": len(result["faults"])}, indent=1))
    return 0 if plans["lost"] == 0 and plans["stuck"] == 0 and plans["failed_without_reason"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
