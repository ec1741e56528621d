"""Service benchmark (a script, not a test): latency and throughput of a real server on loopback.

    .venv/bin/python bench/service.py [--quick] [--out bench/results/service.json]

Starts `python -m service` on a free 127.0.0.1 port with its own temporary store, drives it with a
small keep-alive HTTP/1.1 load generator (asyncio, one process, bounded request counts), and writes
bench/results/service.json:

- POST /v1/guess, di2d-10 and pro-10: open loop at a fixed rate (latency measured from the scheduled send
  time, so queueing in the server counts), and the closed-loop maximum rate;
- POST /v1/plans: latency of accepting a plan (open loop; the refinements run in the workers meanwhile);
- sustained refinement throughput per family with the queue bounded: a second server with queue_size 16,
  the generator keeping 32 plans in flight (each long-polled to its end); refused posts (429) wait for
  Retry-After and are counted;
- where the time of a guess request goes, measured in-process on the same code paths: body validation,
  inference (the library's guess), metrics of the guess, JSON encoding; the rest is HTTP and framework.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner.families import sample  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def machine() -> dict:
    import importlib.util

    from planner.sysinfo import cpu_model

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "uvloop": importlib.util.find_spec("uvloop") is not None,
            "httptools": importlib.util.find_spec("httptools") is not None,
            "orjson": importlib.util.find_spec("orjson") is not None,
            "load_avg_at_start": os.getloadavg()}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def summary_ms(lat_s: list[float]) -> dict:
    ms = [v * 1e3 for v in lat_s]
    return {"n": len(ms), "p50_ms": pct(ms, 50), "p90_ms": pct(ms, 90), "p99_ms": pct(ms, 99),
            "max_ms": max(ms) if ms else None, "mean_ms": statistics.fmean(ms) if ms else None}


# ---------- a minimal keep-alive HTTP/1.1 client ----------


class Conn:
    def __init__(self, host: str, port: int):
        self.host, self.port = host, port

    async def open(self) -> Conn:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, dict, bytes]:
        head = (f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\n\r\n").encode()
        for attempt in (1, 2):
            try:
                self.writer.write(head + body)
                await self.writer.drain()
                status_line = await self.reader.readline()
            except ConnectionError:
                status_line = b""
            if status_line or attempt == 2:
                break
            # the server closed an idle keep-alive connection: reconnect and send again
            self.close()
            await self.open()
        status = int(status_line.split()[1])
        headers = {}
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            k, v = line.decode().split(":", 1)
            headers[k.strip().lower()] = v.strip()
        n = int(headers.get("content-length", 0))
        data = await self.reader.readexactly(n) if n else b""
        return status, headers, data

    def close(self) -> None:
        self.writer.close()


async def open_loop(host: str, port: int, path: str, body: bytes, rate: float, n: int, conns: int = 16) -> dict:
    """n requests at `rate` per second; latency from the scheduled send time."""
    pool: asyncio.Queue[Conn] = asyncio.Queue()
    for _ in range(conns):
        pool.put_nowait(await Conn(host, port).open())
    lat, ok_lat, statuses = [], [], {}
    t0 = time.perf_counter() + 0.05

    async def one(i: int) -> None:
        scheduled = t0 + i / rate
        c = await pool.get()
        try:
            status, _, _ = await c.request("POST", path, body)
        finally:
            pool.put_nowait(c)
        lat.append(time.perf_counter() - scheduled)
        if status < 300:
            ok_lat.append(lat[-1])
        statuses[status] = statuses.get(status, 0) + 1

    tasks = []
    for i in range(n):
        delay = t0 + i / rate - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(i)))
    await asyncio.gather(*tasks)
    elapsed = time.perf_counter() - t0
    while not pool.empty():
        pool.get_nowait().close()
    return {"target_rate": rate, "achieved_rate": n / elapsed, "statuses": statuses, **summary_ms(lat),
            "accepted_only": summary_ms(ok_lat)}


async def closed_loop(host: str, port: int, path: str, body: bytes, conns: int, n: int) -> dict:
    """n requests over `conns` connections, each sending as soon as its previous answer came."""
    lat, statuses = [], {}
    left = [n]

    async def loop() -> None:
        c = await Conn(host, port).open()
        while left[0] > 0:
            left[0] -= 1
            t = time.perf_counter()
            status, _, _ = await c.request("POST", path, body)
            lat.append(time.perf_counter() - t)
            statuses[status] = statuses.get(status, 0) + 1
        c.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(loop() for _ in range(conns)))
    elapsed = time.perf_counter() - t0
    return {"connections": conns, "rate": n / elapsed, "statuses": statuses, **summary_ms(lat)}


async def refinement_throughput(host: str, port: int, family: str, count: int, inflight: int) -> dict:
    """`count` plans of `family` (seeds 0..), at most `inflight` at once; plans/s from first post to last end."""
    seeds = iter(range(count))
    statuses: dict[str, int] = {}
    rejected = [0]
    solver: dict[str, int] = {}
    feasible = [0]
    refine_ms: list[float] = []
    errors: list[str] = []

    async def loop() -> None:
        c = await Conn(host, port).open()
        for seed in seeds:
            body = json.dumps({"scenario": sample(family, seed).model_dump(mode="json")}).encode()
            while True:
                status, headers, data = await c.request("POST", "/v1/plans", body)
                if status != 429:
                    break
                rejected[0] += 1
                await asyncio.sleep(float(headers.get("retry-after", 1)))
            plan_id = json.loads(data)["id"]
            while True:
                _, _, data = await c.request("GET", f"/v1/plans/{plan_id}?wait=30")
                doc = json.loads(data)
                if doc["status"] in ("succeeded", "failed", "cancelled"):
                    break
            statuses[doc["status"]] = statuses.get(doc["status"], 0) + 1
            if doc["error"]:
                errors.append(doc["error"])
            if doc["refined"]:
                s = doc["refined"]["solver"]["status"]
                solver[s] = solver.get(s, 0) + 1
                feasible[0] += bool(doc["refined"]["metrics"]["feasible"])
                refine_ms.append(doc["timings"]["refine_ms"])
        c.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(loop() for _ in range(inflight)))
    elapsed = time.perf_counter() - t0
    return {"family": family, "plans": count, "in_flight": inflight, "seconds": elapsed,
            "plans_per_s": count / elapsed, "statuses": statuses, "solver_status": solver,
            "feasible": feasible[0], "rejected_429": rejected[0], "errors": errors[:5],
            "refine_ms_median": statistics.median(refine_ms) if refine_ms else None}


# ---------- in-process breakdown ----------


def breakdown(family: str, reps: int) -> dict:
    from service import jsonio
    from service.api.schemas import GuessRequest
    from service.app import limit_blas_threads
    from service.core.config import Settings
    from service.guess_adapter import guess_document, load_models, make_guess

    s = Settings()
    limit_blas_threads(s.blas_threads)  # as the server does
    ctx = {"limits": s.limits, "job_timeout_s": s.job_timeout_s}
    models = load_models(s.model_dir)
    body = json.dumps({"scenario": sample(family, 0).model_dump(mode="json")}).encode()
    times: dict[str, list[float]] = {"validate": [], "guess_total": [], "inference": [], "encode": []}
    source = None
    for _ in range(reps):
        t0 = time.perf_counter()
        req = GuessRequest.model_validate_json(body, context=ctx)
        t1 = time.perf_counter()
        g = guess_document(make_guess(req.scenario, models))
        t2 = time.perf_counter()
        out = jsonio.dumps({"guess": g})
        t3 = time.perf_counter()
        times["validate"].append(t1 - t0)
        times["guess_total"].append(t2 - t1)
        times["inference"].append(g["latency_ms"] / 1e3)
        times["encode"].append(t3 - t2)
        source = g["source"]
    # the extra work of POST /v1/plans: scenario document, store insert, resource encoding
    from service.api.encoding import resource
    from service.store import JobStore

    plan_extra: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        store = JobStore(Path(tmp) / "jobs.sqlite")
        for i in range(reps):
            t0 = time.perf_counter()
            scenario_json = jsonio.dumps(req.scenario.model_dump(mode="json"))
            guess_json = jsonio.dumps(g)
            row = {"id": str(i), "status": "queued", "created": time.time(), "updated": time.time(),
                   "scenario": scenario_json.decode(), "options": "{}", "guess": guess_json.decode(),
                   "refined": None, "timings": "{}", "error": None}
            store.insert(row)
            resource(row)
            plan_extra.append(time.perf_counter() - t0)
        store.close()
    times["plan_store_and_resource"] = plan_extra
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    return {
        "family": family,
        "source": source,
        "request_bytes": len(body),
        "response_bytes": len(out),
        "median_ms": {
            "validation": med["validate"],
            "inference": med["inference"],
            "guess_metrics": med["guess_total"] - med["inference"],
            "serialization": med["encode"],
            "total_in_process": med["validate"] + med["guess_total"] + med["encode"],
            "plans_extra_store_and_resource": med["plan_store_and_resource"],
        },
    }


# ---------- driver ----------


class Server:
    def __init__(self, workers: int, queue_size: int, store: Path):
        self.port = free_port()
        env = {**os.environ, "PLANNER_HOST": "127.0.0.1", "PLANNER_PORT": str(self.port),
               "PLANNER_WORKERS": str(workers), "PLANNER_QUEUE_SIZE": str(queue_size),
               "PLANNER_STORE_PATH": str(store), "PLANNER_LOG_LEVEL": "warning", "PLANNER_JOB_TIMEOUT_S": "300"}
        self.proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=env)
        import urllib.request

        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/readyz", timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                time.sleep(0.2)
        self.stop()
        raise RuntimeError("server did not become ready")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def guess_body(family: str) -> bytes:
    return json.dumps({"scenario": sample(family, 0).model_dump(mode="json")}).encode()


async def latency_runs(args: argparse.Namespace, host: str, port: int) -> dict:
    q = args.quick
    res: dict = {}
    # warm-up (first-call costs, connection setup)
    await closed_loop(host, port, "/v1/guess", guess_body("di2d-10"), 2, 50)
    await closed_loop(host, port, "/v1/guess", guess_body("pro-10"), 2, 20)
    n = 400 if q else 3000
    if "guess" in args.parts:
        await guess_runs(res, host, port, q, n)
    if "plans" in args.parts:
        await plan_runs(res, host, port, q)
    return res


async def throughput_runs(args: argparse.Namespace, host: str, port: int) -> dict:
    q = args.quick
    counts = {"di2d-1": 40 if q else 200, "di2d-10": 10 if q else 40, "pro-1": 20 if q else 100, "pro-10": 2 if q else 12}
    return {"refinement_throughput": [
        await refinement_throughput(host, port, fam, cnt, args.in_flight) for fam, cnt in counts.items()
    ]}


async def server_time(host: str, port: int, route: str, method: str = "POST") -> tuple[float, float]:
    """(sum of seconds, count) of the server's own request-duration histogram for a route."""
    c = await Conn(host, port).open()
    _, _, data = await c.request("GET", "/metrics")
    c.close()
    total = count = 0.0
    for line in data.decode().splitlines():
        if f'method="{method}",route="{route}"' not in line:
            continue
        if line.startswith("planner_http_request_duration_seconds_sum"):
            total = float(line.rsplit(" ", 1)[1])
        elif line.startswith("planner_http_request_duration_seconds_count"):
            count = float(line.rsplit(" ", 1)[1])
    return total, count


async def measured(host: str, port: int, route: str, run) -> dict:
    """Run a load phase; add the server-side mean time per request (handler + framework, no network)."""
    s0, c0 = await server_time(host, port, route)
    out = await run
    s1, c1 = await server_time(host, port, route)
    out["server_mean_ms"] = (s1 - s0) / (c1 - c0) * 1e3 if c1 > c0 else None
    return out


async def guess_runs(res: dict, host: str, port: int, q: bool, n: int) -> None:
    g = "/v1/guess"
    di, pro = guess_body("di2d-10"), guess_body("pro-10")
    m = 200 if q else 1000
    res["guess_di2d-10_open_loop_200rps"] = await measured(host, port, g, open_loop(host, port, g, di, 200, n))
    res["guess_di2d-10_open_loop_4rps"] = await measured(host, port, g, open_loop(host, port, g, di, 4, 40, conns=4))
    res["guess_di2d-10_closed_loop_max"] = await measured(host, port, g, closed_loop(host, port, g, di, 8, n))
    res["guess_pro-10_open_loop_50rps"] = await measured(host, port, g, open_loop(host, port, g, pro, 50, m))
    res["guess_pro-10_closed_loop_max"] = await measured(host, port, g, closed_loop(host, port, g, pro, 8, m))


async def plan_runs(res: dict, host: str, port: int, q: bool) -> None:
    # accepting plans: di2d-10 (the refinements run in the workers meanwhile, on the same 2 cores)
    p = "/v1/plans"
    # a busy server (200 and 50 plans/s of di2d-1, which the workers refine in ~25 ms each) and a mostly
    # idle one (4 plans/s of di2d-10): at low rates each request meets a cold, descheduled process
    for rate in (200, 50):
        res[f"plans_di2d-1_open_loop_{rate}rps"] = await measured(
            host, port, p, open_loop(host, port, p, guess_body("di2d-1"), rate, 200 if q else 1000, conns=8))
        await drain(host, port)
    res["plans_di2d-10_open_loop_4rps"] = await measured(
        host, port, p, open_loop(host, port, p, guess_body("di2d-10"), 4, 20 if q else 60, conns=4))
    await drain(host, port)


async def drain(host: str, port: int) -> None:
    """Wait (bounded) until the server has no plan in flight."""
    c = await Conn(host, port).open()
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        _, _, data = await c.request("GET", "/readyz")
        if json.loads(data)["queue"]["in_flight"] == 0:
            break
        await asyncio.sleep(0.5)
    c.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer requests (smoke run)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--queue-size", type=int, default=16,
                    help="the throughput server's queue bound (queued + running)")
    ap.add_argument("--in-flight", type=int, default=32,
                    help="plans the generator tries to keep in flight in the throughput runs (429s back off)")
    ap.add_argument("--parts", default="guess,plans,throughput", help="comma list of guess, plans, throughput")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "service.json"))
    args = ap.parse_args()

    info = machine()
    args.parts = set(args.parts.split(","))
    result = {"machine": info, "settings": {"workers": args.workers, "queue_size": args.queue_size,
                                            "in_flight": args.in_flight, "quick": args.quick,
                                            "parts": sorted(args.parts)}}
    result["breakdown_in_process"] = [breakdown(f, 200 if args.quick else 1000) for f in ("di2d-10", "pro-10")]
    with tempfile.TemporaryDirectory() as tmp:
        if args.parts & {"guess", "plans"}:  # a queue large enough that latency runs are never refused
            srv = Server(args.workers, 4096, Path(tmp) / "latency.sqlite")
            try:
                result.update(asyncio.run(latency_runs(args, "127.0.0.1", srv.port)))
            finally:
                srv.stop()
        if "throughput" in args.parts:  # the bound in force: the generator keeps more plans in flight
            srv = Server(args.workers, args.queue_size, Path(tmp) / "throughput.sqlite")
            try:
                result.update(asyncio.run(throughput_runs(args, "127.0.0.1", srv.port)))
            finally:
                srv.stop()
    result["machine"]["load_avg_at_end"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
