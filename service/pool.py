"""The refinement worker pool: `workers` slots, each a one-process `ProcessPoolExecutor` (spawn).

One process per slot means a job can be stopped (cancel, timeout) by killing exactly its process, and a
crashed process fails only its own job; the slot then starts a fresh process. The event loop only
awaits futures (`asyncio.wrap_future`), it never runs a solve.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from service import worker

log = logging.getLogger("service.pool")


class WorkerDied(RuntimeError):
    """The worker process ended while running the job (crash, out of memory, killed)."""


class WorkerTimeout(TimeoutError):
    """The job overran its wall-clock timeout; its process was killed."""


@contextlib.contextmanager
def _thread_env() -> Iterator[None]:
    """Spawned processes inherit the environment at start: make them single-threaded, restore ours."""
    saved = {k: os.environ.get(k) for k in worker.THREAD_ENV}
    for k, v in worker.THREAD_ENV.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _is_our_child(pid: int) -> bool:
    """Guards against killing a recycled pid: true if pid is (still) a child of this process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: trust the pid
        return True
    return int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid()


class WorkerSlot:
    def __init__(self, index: int, context: multiprocessing.context.BaseContext, nice: int = 0):
        self.index = index
        self._nice = nice
        self._ctx = context
        self._executor: ProcessPoolExecutor | None = None
        self.pid: int | None = None
        self.ready = asyncio.Event()
        self.busy = False
        self.restarts = 0
        self.last_error: str | None = None
        self._starting: asyncio.Task | None = None
        self._closed = False

    # ----- lifecycle -----

    def start(self) -> asyncio.Task:
        """Start (or restart) the process in the background; the returned task ends when it is ready."""
        if self._starting is None or self._starting.done():
            self.ready.clear()
            self._starting = asyncio.get_running_loop().create_task(self._start())
        return self._starting

    async def _start(self) -> None:
        delay = 0.5
        if self._executor is not None:
            self.restarts += 1
        while not self._closed:
            self._discard()
            try:
                with _thread_env():
                    self._executor = ProcessPoolExecutor(
                        max_workers=1, mp_context=self._ctx, initializer=worker.initialize,
                        initargs=(self._nice,),
                    )
                    fut = self._executor.submit(worker.warmup)
                self.pid = await asyncio.wrap_future(fut)
                self.ready.set()
                log.info("worker %d up (pid %s)", self.index, self.pid)
                return
            except Exception as exc:  # spawn failed: retry with backoff, /readyz says why
                self.last_error = f"worker start failed: {exc!r}"
                log.warning("worker %d: %s; retrying in %.1f s", self.index, self.last_error, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 10.0)

    def _discard(self) -> None:
        ex, self._executor = self._executor, None
        self.ready.clear()
        if ex is not None:
            self.kill()
            ex.shutdown(wait=False, cancel_futures=True)
        self.pid = None

    def kill(self) -> None:
        """SIGKILL the slot's process (a no-op when it has none or it is gone)."""
        if self.pid is not None and _is_our_child(self.pid):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(self.pid, signal.SIGKILL)

    async def close(self) -> None:
        self._closed = True
        if self._starting is not None and not self._starting.done():
            self._starting.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._starting
        self._discard()

    @property
    def alive(self) -> bool:
        return self.ready.is_set() and self._executor is not None

    # ----- running -----

    async def run(self, fn: Callable[..., Any], *args: Any, timeout: float) -> Any:
        """Run fn(*args) in this slot's process; WorkerTimeout or WorkerDied restart the process."""
        if not self.alive:
            raise WorkerDied("worker process not ready")
        assert self._executor is not None
        self.busy = True
        try:
            try:
                fut = self._executor.submit(fn, *args)
            except (BrokenProcessPool, RuntimeError) as exc:
                self.start()
                raise WorkerDied(f"worker process unavailable ({exc})") from exc
            try:
                return await asyncio.wait_for(asyncio.wrap_future(fut), timeout)
            except TimeoutError as exc:
                self.kill()
                self.start()
                raise WorkerTimeout(f"refinement ran past its timeout of {timeout:g} s; worker stopped") from exc
            except BrokenProcessPool as exc:
                pid = self.pid
                self.start()
                raise WorkerDied(f"worker process {pid} died while refining (crashed or killed)") from exc
        finally:
            self.busy = False


class RefinePool:
    def __init__(self, workers: int, nice: int = 0, start_method: str = "spawn"):
        ctx = multiprocessing.get_context(start_method)
        self.slots = [WorkerSlot(i, ctx, nice) for i in range(workers)]

    def start(self) -> list[asyncio.Task]:
        return [s.start() for s in self.slots]

    async def close(self) -> None:
        await asyncio.gather(*(s.close() for s in self.slots))

    @property
    def alive(self) -> int:
        return sum(s.alive for s in self.slots)

    def describe(self) -> list[dict[str, Any]]:
        return [
            {"index": s.index, "pid": s.pid, "alive": s.alive, "busy": s.busy, "restarts": s.restarts,
             "last_error": s.last_error}
            for s in self.slots
        ]
