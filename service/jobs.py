"""Plan jobs: admission to the bounded queue, dispatch to the worker slots, cancel, timeout, restart recovery.

A job is written to the store as ``queued`` before the 202 answer leaves, so an accepted plan is never
lost: on startup, jobs left ``queued`` are run again (from the start `planner.guesses.refine_start` picks for
their stored guess, as for a new plan) and jobs left ``running`` (the service died under them) are marked
``failed`` with the reason. On a graceful shutdown running jobs go back to ``queued``.

A job's timeout is a promise kept cooperatively: the refinement gets a time limit inside the timeout, and
stops there with its best plan; at the timeout the worker is asked to stop, and it is killed only a grace
period later (`backstop_grace`). A job stopped at its time limit ends ``succeeded`` (solver status
``time_limit``) when its best plan is feasible, else ``failed`` with that plan and its largest violation.
Cancelling a running job asks its worker to stop the same way. A job whose worker was gone before it started
(`WorkerLost`) goes back to the head of the queue for the next worker.

A running job's first feasible plan arrives from its worker ahead of the answer: it is kept on the live job
(`Job.first_feasible`, shown by the plan resource and its event stream while the job runs), and its time,
from the job's start to the plan's arrival (the clock of `refine_ms`), goes into the job's timings as
``first_feasible_ms``.

What a worker runs is `refine_job` (default `service.worker.refine_job`); tests inject a deliberately slow
one, so that no test depends on how long a real refinement takes.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import itertools
import logging
import math
import statistics
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from planner import SolverStatus, refine_start
from service import jsonio, worker
from service.core.config import admitted
from service.core.status import REJECTED, TERMINAL, JobStatus
from service.guess_adapter import guess_from_document
from service.metrics import ServiceMetrics
from service.pool import RefinePool, WorkerDied, WorkerError, WorkerLost, WorkerSlot, WorkerTimeout
from service.store import JobStore

log = logging.getLogger("service.jobs")

# Refinement stops itself (solver status time_limit, best plan kept) at this share of the job timeout, so that
# its answer, returned within the refiner's promise, still arrives by the timeout.
SOFT_LIMIT_SHARE = 0.75
# Past its timeout a job that has not answered is killed after max(BACKSTOP_SHARE * timeout, BACKSTOP_MIN_S)
# more: room for one long solve to end, while a job that ignores the request cannot hold its worker for long.
BACKSTOP_SHARE = 0.5
BACKSTOP_MIN_S = 5.0
MAX_DISPATCHES = 3  # a job whose worker was gone before it started is tried on this many workers at most
RESTART_REASON = "interrupted by restart: the service stopped while this plan was being refined"
RETRY_AFTER_MAX_S = 60  # Retry-After never asks a client to wait longer than this
REFINE_S_PRIOR = 0.1  # refine-time guess before any plan ends: an early retry costs one 429, a late one idles workers
RECENT_REFINES = 16  # Retry-After uses the median of this many most recent refine times: robust to one outlier
FIRST, NEXT = 0, 1  # queue priorities: a job that never started goes before new ones
TASK_STOP_S = 5.0  # how long the stop waits for its cancelled tasks: each only has to unwind, never to finish a job
SWEEP_PERIOD_S = (0.5, 60.0)  # bounds of the TTL sweeper's period (a quarter of the TTL)

TIME_LIMIT = SolverStatus.TIME_LIMIT.value  # the solver status of a refinement stopped early
Start = tuple[np.ndarray, np.ndarray]  # (states (N, T+1, nx), controls (N, T, nu)) to refine from
RefineJob = Callable[..., dict[str, Any]]  # (scenario, states, controls, max_iterations, time_limit_s) -> refined


class Failure(StrEnum):
    """Why a job failed; the synchronous route maps it to its HTTP status."""

    TIMEOUT = "timeout"
    WORKER = "worker"
    ERROR = "error"
    SHUTDOWN = "shutdown"


class QueueFull(Exception):
    def __init__(self, inflight: int, capacity: int, retry_after: int):
        super().__init__(f"queue full: {inflight} plans in flight (limit {capacity}); retry after {retry_after} s")
        self.retry_after = retry_after


@dataclass(eq=False)
class Job:
    id: str
    scenario: dict[str, Any]  # JSON-ready, defaults resolved
    options: dict[str, Any]  # warm_start, max_iterations, timeout_s (resolved)
    start: Start | None  # None: the refiner's own cold start
    guess_ms: float
    persist: bool = True
    created: float = field(default_factory=time.time)
    status: JobStatus = JobStatus.QUEUED
    started: float | None = None
    finished: float | None = None
    refined: bytes | None = None  # encoded refined section once succeeded
    error: str | None = None
    failure: Failure | None = None
    cancel_requested: bool = False
    dispatches: int = 0  # workers it was handed to
    slot: WorkerSlot | None = None
    done: asyncio.Event = field(default_factory=asyncio.Event)
    first_feasible: bytes | None = None  # encoded section {states, controls, metrics, first_feasible_ms}
    first_feasible_ms: float | None = None
    settled: asyncio.Event = field(default_factory=asyncio.Event)  # set at the first feasible plan or the end

    def timings(self) -> dict[str, float | None]:
        end = self.finished
        queue_ms = ((self.started or end) - self.created) * 1e3 if (self.started or end) else None
        refine_ms = (end - self.started) * 1e3 if end and self.started else None
        total_ms = self.guess_ms + (end - self.created) * 1e3 if end else None
        return {"guess_ms": self.guess_ms, "queue_ms": queue_ms, "refine_ms": refine_ms, "total_ms": total_ms,
                "first_feasible_ms": self.first_feasible_ms}

    def running_feasible(self) -> bytes | None:
        """The encoded first feasible plan while the job runs; None before it has one and once it has ended."""
        return self.first_feasible if self.status == JobStatus.RUNNING else None


def backstop_grace(timeout_s: float) -> float:
    """How long after its timeout (or a cancel) a job that has not stopped keeps its worker before the kill."""
    return max(BACKSTOP_SHARE * timeout_s, BACKSTOP_MIN_S)


def new_id() -> str:
    return uuid.uuid4().hex


def recovered_job(row: dict[str, Any]) -> Job:
    """The job of a stored row left ``queued``, started as a new plan is: from the stored guess only where
    `refine_start` says so (a network's guess, and warm_start asked for), else from the cold start."""
    options = jsonio.loads(row["options"])
    scenario = jsonio.loads(row["scenario"])
    timings = jsonio.loads(row["timings"]) if row["timings"] else {}
    start = None
    if row["guess"]:
        g = guess_from_document(admitted(scenario), jsonio.loads(row["guess"]))
        start = refine_start(g, options.get("warm_start", True))
    return Job(id=row["id"], scenario=scenario, options=options, start=start,
               guess_ms=float(timings.get("guess_ms") or 0.0), created=row["created"])


class JobManager:
    def __init__(self, store: JobStore, pool: RefinePool, metrics: ServiceMetrics, queue_size: int,
                 result_ttl_s: float, refine_job: RefineJob = worker.refine_job):
        self.store = store
        self.pool = pool
        self.metrics = metrics
        self.capacity = queue_size
        self.ttl_s = result_ttl_s
        self.refine_job = refine_job
        self._live: dict[str, Job] = {}  # queued or running
        self._queue: asyncio.PriorityQueue[tuple[int, int, Job]] = asyncio.PriorityQueue()  # (priority, seq, job)
        self._seq = itertools.count()
        self._tasks: list[asyncio.Task] = []
        self._refine_times: deque[float] = deque(maxlen=RECENT_REFINES)  # seconds, for Retry-After
        self._promised: list[float] = []  # sorted monotonic times rejected clients were told to retry at
        metrics.queue_capacity.set(queue_size)

    # ----- admission -----

    @property
    def inflight(self) -> int:
        return len(self._live)

    def check_capacity(self) -> None:
        """Raise QueueFull when queued + running plans reach queue_size."""
        n = len(self._live)
        if n >= self.capacity:
            self.metrics.jobs.labels(REJECTED).inc()
            raise QueueFull(n, self.capacity, self.retry_after())

    def retry_after(self) -> int:
        """Seconds a rejected client should wait: the queue frees one place per (recent median refine time /
        workers), and each client told to retry before this one, and not yet due, takes one of those places;
        so clients rejected together are spread over the backlog's drain instead of all retrying into a 429."""
        now = time.monotonic()
        del self._promised[:bisect.bisect_right(self._promised, now)]
        refine_s = statistics.median(self._refine_times) if self._refine_times else REFINE_S_PRIOR
        per_place = refine_s / max(len(self.pool.slots), 1)
        retry = min(max(math.ceil(per_place * (len(self._promised) + 1)), 1), RETRY_AFTER_MAX_S)
        bisect.insort(self._promised, now + retry)
        return retry

    def submit(self, job: Job, guess_json: bytes | None, scenario_json: bytes) -> dict[str, Any]:
        """Accept a job (call check_capacity first); returns the stored row. Nothing awaits in between."""
        row = None
        if job.persist:
            row = {
                "id": job.id,
                "status": JobStatus.QUEUED,
                "created": job.created,
                "updated": job.created,
                "scenario": scenario_json.decode(),
                "options": jsonio.dumps(job.options).decode(),
                "guess": guess_json.decode() if guess_json is not None else None,
                "refined": None,
                "timings": jsonio.dumps(job.timings()).decode(),
                "error": None,
            }
            self.store.insert(row)
        self._enqueue(job)
        return row or {}

    def _enqueue(self, job: Job, priority: int = NEXT) -> None:
        self._live[job.id] = job
        self._queue.put_nowait((priority, next(self._seq), job))
        self.metrics.jobs.labels(JobStatus.QUEUED).inc()
        self.metrics.queue_depth.set(len(self._live))

    def live(self, job_id: str) -> Job | None:
        return self._live.get(job_id)

    # ----- lifecycle -----

    async def start(self) -> None:
        self._recover()
        self.pool.start()
        for slot in self.pool.slots:
            self._tasks.append(asyncio.create_task(self._slot_loop(slot), name=f"slot-{slot.index}"))
        self._tasks.append(asyncio.create_task(self._sweep_loop(), name="ttl-sweeper"))

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        if self._tasks:  # bounded: a task that swallowed its cancellation must not hold up the stop forever
            done, pending = await asyncio.wait(self._tasks, timeout=TASK_STOP_S)
            for t in done:
                if not t.cancelled() and t.exception() is not None:
                    log.error("task %s ended with %r", t.get_name(), t.exception())
            for t in pending:
                log.error("task %s did not stop within %g s of its cancellation", t.get_name(), TASK_STOP_S)
        self._tasks.clear()
        for job in list(self._live.values()):
            if job.status == JobStatus.RUNNING and job.persist:
                # Run again on the next start rather than lose it.
                self.store.update(job.id, status=JobStatus.QUEUED)
            elif not job.persist:
                self._finish(job, JobStatus.FAILED, error="the service is shutting down", failure=Failure.SHUTDOWN)
        await self.pool.close()

    def _recover(self) -> None:
        for row in self.store.unfinished():
            if row["status"] == JobStatus.RUNNING:
                self.store.update(row["id"], status=JobStatus.FAILED, error=RESTART_REASON)
                self.metrics.jobs.labels(JobStatus.FAILED).inc()
                log.warning("plan %s: %s", row["id"], RESTART_REASON)
                continue
            try:
                job = recovered_job(row)
            except Exception as exc:  # a row this version cannot read: fail it, with the reason
                self.store.update(row["id"], status=JobStatus.FAILED,
                                  error=f"could not be re-queued after restart: {exc}")
                continue
            log.info("plan %s re-queued after restart", job.id)
            self._enqueue(job)

    async def _sweep_loop(self) -> None:
        low, high = SWEEP_PERIOD_S
        period = min(high, max(low, self.ttl_s / 4))
        while True:
            with contextlib.suppress(Exception):
                n = self.store.expire(self.ttl_s)
                if n:
                    log.info("expired %d finished plans", n)
            await asyncio.sleep(period)

    # ----- dispatch -----

    async def _slot_loop(self, slot: WorkerSlot) -> None:
        while True:
            await slot.ready.wait()
            self.metrics.workers_alive.set(self.pool.alive)
            _, _, job = await self._queue.get()
            if job.status != JobStatus.QUEUED:  # cancelled while queued
                continue
            if not slot.alive:  # the slot died between ready and get: give the job to the next free slot
                self._queue.put_nowait((FIRST, next(self._seq), job))
                continue
            try:
                await self._run(job, slot)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # e.g. the store failed: fail this job, keep the slot serving
                log.exception("plan %s: dispatch failed", job.id)
                with contextlib.suppress(Exception):
                    self._finish(job, JobStatus.FAILED, error=f"internal error while running the plan: {exc}",
                                 failure=Failure.ERROR)
            self.metrics.workers_alive.set(self.pool.alive)

    async def _run(self, job: Job, slot: WorkerSlot) -> None:
        job.status = JobStatus.RUNNING
        job.started = time.time()
        job.slot = slot
        job.dispatches += 1
        if job.persist:
            self.store.update(job.id, status=JobStatus.RUNNING, timings=jsonio.dumps(job.timings()).decode())
        self.metrics.jobs.labels(JobStatus.RUNNING).inc()
        self.metrics.jobs_running.inc()
        timeout = float(job.options["timeout_s"])
        states, controls = job.start if job.start is not None else (None, None)
        try:
            out = await slot.run(self.refine_job, job.scenario, states, controls, int(job.options["max_iterations"]),
                                 timeout * SOFT_LIMIT_SHARE, timeout=timeout, grace=backstop_grace(timeout),
                                 on_feasible=lambda section: self._feasible(job, section))
        except asyncio.CancelledError:
            raise
        except WorkerLost as exc:
            self._requeue(job, exc)
        except WorkerTimeout as exc:
            self._finish(job, JobStatus.FAILED, error=str(exc), failure=Failure.TIMEOUT)
        except WorkerDied as exc:
            self._finish(job, JobStatus.FAILED, error=str(exc), failure=Failure.WORKER)
        except WorkerError as exc:
            self._finish(job, JobStatus.FAILED, error=f"refinement error: {exc}", failure=Failure.ERROR)
        except Exception as exc:
            log.exception("plan %s: refinement raised", job.id)
            self._finish(job, JobStatus.FAILED, error=f"refinement error: {type(exc).__name__}: {exc}",
                         failure=Failure.ERROR)
        else:
            self._answered(job, out, timeout)
        finally:
            self.metrics.jobs_running.dec()
            job.slot = None

    def _feasible(self, job: Job, section: dict[str, Any]) -> None:
        """The running job's first feasible plan (states, controls, metrics), as its worker reported it: kept on
        the job with its time, which also goes into the stored timings. Late news of an ended job is dropped."""
        if job.status != JobStatus.RUNNING or job.first_feasible is not None:
            return
        job.first_feasible_ms = (time.time() - job.started) * 1e3
        job.first_feasible = jsonio.dumps({**section, "first_feasible_ms": job.first_feasible_ms})
        job.settled.set()
        if job.persist:
            self.store.update(job.id, timings=jsonio.dumps(job.timings()).decode())

    def _answered(self, job: Job, out: dict[str, Any], timeout: float) -> None:
        """A worker's answer: succeeded, unless the refinement stopped at its time limit with no feasible plan
        (then failed with that plan and its violation). A cancelled job's late answer is dropped."""
        if job.status in TERMINAL:
            return
        elapsed = time.time() - job.started
        self._refine_times.append(elapsed)
        self.metrics.refine_latency.observe(elapsed)
        self.metrics.refine_iterations.observe(out["solver"]["iterations"])
        refined = jsonio.dumps(out)
        metrics = out["metrics"]
        if out["solver"]["status"] == TIME_LIMIT and not metrics["feasible"]:
            worst = max(metrics["relative_violations"].values())
            self._finish(job, JobStatus.FAILED, refined=refined, failure=Failure.TIMEOUT,
                         error=f"no feasible plan within the timeout of {timeout:g} s: the best plan's largest "
                               f"relative violation is {worst:.3g}")
        else:
            self._finish(job, JobStatus.SUCCEEDED, refined=refined)

    def _requeue(self, job: Job, exc: WorkerLost) -> None:
        """A job whose worker was gone before it started: first in the queue again, for the next worker."""
        if job.status in TERMINAL:
            return
        if job.dispatches >= MAX_DISPATCHES:
            self._finish(job, JobStatus.FAILED, error=f"no worker could start the plan: {exc}", failure=Failure.WORKER)
            return
        log.warning("plan %s: %s; queued again", job.id, exc)
        job.status = JobStatus.QUEUED
        job.started = None
        if job.persist:
            self.store.update(job.id, status=JobStatus.QUEUED)
        self._queue.put_nowait((FIRST, next(self._seq), job))

    def _finish(self, job: Job, status: JobStatus, refined: bytes | None = None, error: str | None = None,
                failure: Failure | None = None) -> None:
        if job.status in TERMINAL:  # e.g. cancelled while running: the worker's death is expected
            return
        job.status = status
        job.failure = failure
        job.finished = time.time()
        job.refined = refined
        job.error = error
        self._live.pop(job.id, None)
        if job.persist:
            try:
                self.store.update(
                    job.id,
                    status=status,
                    refined=refined.decode() if refined is not None else None,
                    timings=jsonio.dumps(job.timings()).decode(),
                    error=error,
                    updated=job.finished,
                )
            except Exception:
                log.exception("plan %s: could not store its %s status", job.id, status)
        self.metrics.jobs.labels(status).inc()
        self.metrics.queue_depth.set(len(self._live))
        job.done.set()
        job.settled.set()

    def cancel(self, job: Job, reason: str = "cancelled by client") -> None:
        """Cancel a queued or running job; a running job's worker is asked to stop (and killed only if it has
        not stopped `backstop_grace` later), so that it stays up for the next job."""
        if job.status in TERMINAL:
            return
        slot = job.slot if job.status == JobStatus.RUNNING else None
        job.cancel_requested = True
        self._finish(job, JobStatus.CANCELLED, error=reason)
        if slot is not None:
            slot.request_stop(backstop_grace(float(job.options["timeout_s"])))
