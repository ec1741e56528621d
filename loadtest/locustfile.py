"""Locust load test for the planner service.

    loadtest/run.sh http://127.0.0.1:8000 20 2m loadtest/results/run1
    # or directly:
    .venv/bin/locust -f loadtest/locustfile.py --headless -H http://127.0.0.1:8000 -u 20 -r 20 --run-time 2m

Each simulated user fetches a few sample scenarios per family once at start
(GET /v1/scenarios/sample?family=F&seed=N, seeds vary across users), then loops over weighted tasks:

    plan di2d-1 (3), di2d-10 (3), pro-1 (2), pro-10 (1):  POST /v1/plans -> 202 with `guess`,
                                                          then long-poll GET /v1/plans/{id}?wait=10
    guess di2d-10 (1), pro-10 (1):                        POST /v1/guess (instant guess only)

Request names are per route ("/v1/plans/[id]"). 429 (queue full / rate limited) is an expected outcome:
it is marked as success and reported under its own name, e.g. "POST /v1/plans [429]", so the latency
percentiles of accepted requests stay clean. End-to-end time from POST to a succeeded refined plan is
reported as request type "E2E", name "refined <family>"; failed or timed-out refinements as E2E failures.

Knobs (environment): PLANNER_API_KEY, LOCUST_SEEDS_PER_FAMILY (3), LOCUST_POLL_WAIT_S (10),
LOCUST_POLL_ATTEMPTS (12), LOCUST_WAIT_MIN_S (0.2), LOCUST_WAIT_MAX_S (1.0).
Only loopback hosts are accepted.
"""

from __future__ import annotations

import itertools
import os
import random
import time
from urllib.parse import urlsplit

from locust import HttpUser, between, events, task
from locust.exception import StopUser

FAMILIES = ("di2d-1", "di2d-10", "pro-1", "pro-10")
API_KEY_HEADER = "X-API-Key"
SEEDS_PER_FAMILY = int(os.environ.get("LOCUST_SEEDS_PER_FAMILY", "3"))
POLL_WAIT_S = int(os.environ.get("LOCUST_POLL_WAIT_S", "10"))
POLL_ATTEMPTS = int(os.environ.get("LOCUST_POLL_ATTEMPTS", "12"))
WAIT_MIN_S = float(os.environ.get("LOCUST_WAIT_MIN_S", "0.2"))
WAIT_MAX_S = float(os.environ.get("LOCUST_WAIT_MAX_S", "1.0"))
LOOPBACK = {"127.0.0.1", "localhost", "::1"}
DONE_OK = "succeeded"
DONE_FAIL = {"failed", "error", "cancelled", "canceled", "expired"}

_user_counter = itertools.count()


def _is_loopback(url: str | None) -> bool:
    return bool(url) and urlsplit(url).hostname in LOOPBACK


@events.init.add_listener
def _only_loopback(environment, **_kwargs):
    host = environment.host or getattr(environment.parsed_options, "host", None)
    if host and not _is_loopback(host):
        raise SystemExit(f"locustfile: refusing non-loopback host {host!r}")


def _job_id(body: dict) -> str | None:
    for key in ("id", "job_id", "plan_id"):
        if isinstance(body.get(key), str | int):
            return str(body[key])
    return None


class PlannerUser(HttpUser):
    wait_time = between(WAIT_MIN_S, WAIT_MAX_S)

    def on_start(self) -> None:
        if not _is_loopback(self.host):
            raise StopUser()
        key = os.environ.get("PLANNER_API_KEY")
        if key:
            self.client.headers[API_KEY_HEADER] = key
        n = next(_user_counter)
        self.scenarios: dict[str, list[dict]] = {}
        for family in FAMILIES:
            got = []
            for k in range(SEEDS_PER_FAMILY):
                seed = 1 + n * SEEDS_PER_FAMILY + k
                with self.client.get(
                    "/v1/scenarios/sample",
                    params={"family": family, "seed": seed},
                    name="/v1/scenarios/sample",
                    catch_response=True,
                ) as resp:
                    if resp.status_code != 200:
                        resp.failure(f"HTTP {resp.status_code}")
                        continue
                    try:
                        body = resp.json()
                    except ValueError:
                        resp.failure("response is not JSON")
                        continue
                    got.append(body.get("scenario", body) if isinstance(body, dict) else body)
            self.scenarios[family] = got

    # ---------------------------------------------------------------- helpers
    def _scenario(self, family: str) -> dict | None:
        options = self.scenarios.get(family) or []
        return random.choice(options) if options else None

    def _fire(self, request_type: str, name: str, t0: float, exc: Exception | None = None) -> None:
        self.environment.events.request.fire(
            request_type=request_type,
            name=name,
            response_time=(time.perf_counter() - t0) * 1000,
            response_length=0,
            exception=exc,
            context={},
        )

    def _plan(self, family: str) -> None:
        scenario = self._scenario(family)
        if scenario is None:
            return
        t0 = time.perf_counter()
        job = None
        with self.client.post(
            "/v1/plans", json={"scenario": scenario}, name="/v1/plans", catch_response=True
        ) as resp:
            if resp.status_code == 429:
                resp.request_meta["name"] = "/v1/plans [429]"
                resp.success()
                return
            if resp.status_code != 202:
                resp.failure(f"expected 202, got {resp.status_code}")
                return
            try:
                body = resp.json()
            except ValueError:
                resp.failure("202 body is not JSON")
                return
            job = _job_id(body)
            if not body.get("guess"):
                resp.failure("202 without guess")
                return
            if job is None:
                resp.failure("202 without job id")
                return
            resp.success()
        self._await_refined(family, job, t0)

    def _await_refined(self, family: str, job: str, t0: float) -> None:
        name = f"refined {family}"
        for _ in range(POLL_ATTEMPTS):
            with self.client.get(
                f"/v1/plans/{job}",
                params={"wait": POLL_WAIT_S},
                name="/v1/plans/[id]",
                catch_response=True,
                timeout=POLL_WAIT_S + 30,
            ) as resp:
                if resp.status_code == 429:
                    resp.request_meta["name"] = "/v1/plans/[id] [429]"
                    resp.success()
                    time.sleep(1.0)
                    continue
                if resp.status_code != 200:
                    resp.failure(f"HTTP {resp.status_code}")
                    self._fire("E2E", name, t0, RuntimeError(f"poll HTTP {resp.status_code}"))
                    return
                try:
                    body = resp.json()
                except ValueError:
                    resp.failure("body is not JSON")
                    self._fire("E2E", name, t0, RuntimeError("poll body is not JSON"))
                    return
                resp.success()
            status = str(body.get("status", "")).lower()
            if status == DONE_OK:
                refined = body.get("refined") or {}
                metrics = refined.get("metrics") if isinstance(refined, dict) else None
                feasible = isinstance(metrics, dict) and metrics.get("feasible") is True
                self._fire("E2E", name, t0, None if feasible else RuntimeError("refined plan not feasible"))
                return
            if status in DONE_FAIL:
                self._fire("E2E", name, t0, RuntimeError(f"job {status}"))
                return
        self._fire("E2E", name, t0, RuntimeError(f"not refined after {POLL_ATTEMPTS} polls"))

    def _guess(self, family: str) -> None:
        scenario = self._scenario(family)
        if scenario is None:
            return
        with self.client.post(
            "/v1/guess", json={"scenario": scenario}, name="/v1/guess", catch_response=True
        ) as resp:
            if resp.status_code == 429:
                resp.request_meta["name"] = "/v1/guess [429]"
                resp.success()
            elif resp.status_code != 200:
                resp.failure(f"expected 200, got {resp.status_code}")
            else:
                try:
                    body = resp.json()
                except ValueError:
                    body = None
                # either {"guess": {...}, ...} or the guess itself
                ok = isinstance(body, dict) and bool(body.get("guess", body))
                if ok:
                    resp.success()
                else:
                    resp.failure("no guess in response")

    # ---------------------------------------------------------------- tasks
    @task(3)
    def plan_di2d_1(self) -> None:
        self._plan("di2d-1")

    @task(3)
    def plan_di2d_10(self) -> None:
        self._plan("di2d-10")

    @task(2)
    def plan_pro_1(self) -> None:
        self._plan("pro-1")

    @task(1)
    def plan_pro_10(self) -> None:
        self._plan("pro-10")

    @task(1)
    def guess_di2d_10(self) -> None:
        self._guess("di2d-10")

    @task(1)
    def guess_pro_10(self) -> None:
        self._guess("pro-10")
