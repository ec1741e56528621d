"""Prometheus metrics, one CollectorRegistry per app; base unit seconds.

Names are relied on by the load-test helpers: keep them stable.
"""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.types import ASGIApp, Message, Receive, Scope, Send

HTTP_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5,
                10, 30)
GUESS_BUCKETS = (0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.1,
                 0.25, 1)
REFINE_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 20, 40, 80, 160, 320)
ITERATION_BUCKETS = (1, 2, 3, 5, 8, 12, 20, 30, 40, 60, 100, 200, 500, 1000)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter("planner_http_requests_total", "HTTP requests by route template, method and status",
                                ["route", "method", "status"], registry=r)
        self.request_duration = Histogram("planner_http_request_duration_seconds",
                                          "HTTP request duration by route template and method",
                                          ["route", "method"], buckets=HTTP_BUCKETS, registry=r)
        self.guess_latency = Histogram("planner_guess_latency_seconds", "time to compute the instant guess",
                                       buckets=GUESS_BUCKETS, registry=r)
        self.refine_latency = Histogram("planner_refine_latency_seconds",
                                        "wall-clock refinement time of finished jobs (worker round trip)",
                                        buckets=REFINE_BUCKETS, registry=r)
        self.refine_iterations = Histogram("planner_refine_iterations", "SCP iterations of finished refinements",
                                           buckets=ITERATION_BUCKETS, registry=r)
        self.queue_depth = Gauge("planner_queue_depth", "plans in flight (queued + running); bounded by queue_size",
                                 registry=r)
        self.queue_capacity = Gauge("planner_queue_capacity", "the queue_size setting", registry=r)
        self.jobs_running = Gauge("planner_jobs_running", "plans being refined now", registry=r)
        self.workers_alive = Gauge("planner_workers_alive", "refinement worker processes ready", registry=r)
        self.jobs = Counter("planner_jobs_total", "plan jobs entering each status (rejected: refused with 429)",
                            ["status"], registry=r)


class MetricsMiddleware:
    """Pure ASGI middleware counting requests and timing them per route template (never the raw path)."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(template, method, str(status)).inc()
            self.metrics.request_duration.labels(template, method).observe(time.perf_counter() - start)
