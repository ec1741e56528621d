"""The refinement worker pool: `workers` slots, each one spawned process and two one-way pipes.

No threads in the service process: a job is pickled onto the slot's job pipe, and the event loop is woken
by `loop.add_reader` when the answer pipe (read without blocking, frame by frame) or the process's exit
sentinel becomes readable, so it only awaits, it never runs a solve. (Not a `ProcessPoolExecutor`: its
manager and feeder threads take the GIL from the event loop for every job.)

A job is stopped (cancel, timeout) cooperatively: the slot raises its process's stop flag, which the
refinement reads where it checks its time limit, and the process answers with its best plan so far and
stays up, so the pool stays ready. Only a job that has not answered a grace period after it was asked to
stop has its process killed (a backstop), and a crashed process fails only its own job; the slot then starts
a fresh process. An idle process that dies is noticed (its exit sentinel is watched) and started again, and
a job whose process died before acknowledging it is reported as never started (`WorkerLost`), so that it
can run on another worker.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import os
import pickle
import struct
from collections.abc import Callable, Iterator
from typing import Any

from service import worker
from service.core.timeouts import within

log = logging.getLogger("service.pool")

READ_CHUNK_BYTES = 1 << 20  # one os.read of the answer pipe: large answers arrive in few wake-ups
START_TIMEOUT_S = 120.0  # a spawned worker imports numpy, scipy, OSQP and the library before it is ready
RETRY_FIRST_S, RETRY_MAX_S = 0.5, 10.0  # backoff between failed worker starts, doubling
JOIN_S = 1.0  # how long a discarded process may take to exit after SIGKILL
EXIT_CODE_WAIT_S = 0.2  # how long to wait for a dead worker's exit code, for the failure message


class WorkerDied(RuntimeError):
    """The worker process ended while running the job (crash, out of memory, killed)."""


class WorkerLost(WorkerDied):
    """The worker process ended (or was not ready) before it started the job: the job may run elsewhere."""


class WorkerTimeout(TimeoutError):
    """The job overran its wall-clock timeout and did not stop when asked; its process was killed."""


class WorkerError(RuntimeError):
    """The job raised inside the worker; the message carries the exception."""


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


_PENDING = object()


class _FrameReader:
    """Non-blocking reader of `multiprocessing.Connection` frames (a big-endian int32 length, or -1 and a
    uint64 length, then a pickle), so that an answer larger than the pipe buffer is assembled across
    several wake-ups instead of blocking the event loop."""

    def __init__(self, conn: Any):
        self._conn = conn  # kept open for its file descriptor
        self._fd = conn.fileno()
        os.set_blocking(self._fd, False)
        self._buf = bytearray()

    def fileno(self) -> int:
        return self._fd

    def read(self) -> Any:
        """The next message, _PENDING if it is not complete yet; EOFError when the writer has gone."""
        eof = False
        while True:
            try:
                chunk = os.read(self._fd, READ_CHUNK_BYTES)
            except BlockingIOError:
                break
            if not chunk:
                eof = True
                break
            self._buf += chunk
        message = self._take()
        if message is _PENDING and eof:
            raise EOFError("worker pipe closed")
        return message

    def _take(self) -> Any:
        buf = self._buf
        if len(buf) < 4:
            return _PENDING
        (size,) = struct.unpack("!i", buf[:4])
        start = 4
        if size == -1:
            if len(buf) < 12:
                return _PENDING
            (size,) = struct.unpack("!Q", buf[4:12])
            start = 12
        if len(buf) < start + size:
            return _PENDING
        payload = bytes(buf[start:start + size])
        del buf[:start + size]
        return pickle.loads(payload)

    def close(self) -> None:
        self._conn.close()


class WorkerSlot:
    def __init__(self, index: int, context: multiprocessing.context.BaseContext, nice: int = 0):
        self.index = index
        self._ctx = context
        self._nice = nice
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Any = None  # the job pipe's writing end
        self._answers: _FrameReader | None = None
        self.pid: int | None = None
        self.ready = asyncio.Event()
        self.busy = False
        self.restarts = 0
        self.last_error: str | None = None
        self._starting: asyncio.Task | None = None
        self._closed = False
        self._started_once = False
        self._watched: tuple[int, ...] = ()
        self._watcher: object = None  # whose readers those are: a later wait reuses the same fd numbers
        self._stop: Any = None  # the process's stop flag (a lock-free shared byte: a killed reader holds no lock)
        self._jobs_sent = 0  # identifies the running job for a delayed backstop kill
        self._backstop: asyncio.TimerHandle | None = None

    # ----- lifecycle -----

    def start(self) -> asyncio.Task:
        """Start (or restart) the process in the background; the returned task ends when it is ready."""
        if self._starting is None or self._starting.done():
            self.ready.clear()
            self._starting = asyncio.get_running_loop().create_task(self._start())
        return self._starting

    async def _start(self) -> None:
        delay = RETRY_FIRST_S
        if self._started_once:
            self.restarts += 1
        while not self._closed:
            self._discard()
            try:
                job_r, job_w = self._ctx.Pipe(duplex=False)  # jobs: service -> worker (blocking writes)
                res_r, res_w = self._ctx.Pipe(duplex=False)  # answers: worker -> service (read by the loop)
                self._stop = self._ctx.RawValue("b", 0)
                proc = self._ctx.Process(target=worker.serve, args=(job_r, res_w, self._nice, self._stop), daemon=True,
                                         name=f"planner-worker-{self.index}")
                with _thread_env():
                    proc.start()
                job_r.close()
                res_w.close()
                self._proc, self._conn, self._answers = proc, job_w, _FrameReader(res_r)
                kind, pid = await within(self._receive(), START_TIMEOUT_S)
                if kind != "ready":
                    raise RuntimeError(f"unexpected first message {kind!r}")
                self.pid = pid
                self._started_once = True
                self.ready.set()
                self._watch_idle()
                log.info("worker %d up (pid %s)", self.index, pid)
                return
            except asyncio.CancelledError:
                self._discard()
                raise
            except Exception as exc:  # spawn failed: retry with backoff, /readyz says why
                self.last_error = f"worker start failed: {exc!r}"
                log.warning("worker %d: %s; retrying in %.1f s", self.index, self.last_error, delay)
                self._discard()
                await asyncio.sleep(delay)
                delay = min(delay * 2, RETRY_MAX_S)

    def _unwatch(self) -> None:
        loop = asyncio.get_running_loop()
        for fd in self._watched:
            loop.remove_reader(fd)
        self._watched = ()
        self._watcher = None

    def _discard(self) -> None:
        self.ready.clear()
        self._unwatch()  # before closing: a closed fd number can be reused at once
        proc, conn, answers = self._proc, self._conn, self._answers
        self._proc = self._conn = self._answers = None
        self.pid = None
        for c in (conn, answers):
            if c is not None:
                with contextlib.suppress(Exception):
                    c.close()
        if proc is not None:
            with contextlib.suppress(Exception):
                if proc.is_alive():  # is_alive reaps a dead child, so a recycled pid is never killed
                    proc.kill()
                proc.join(JOIN_S)

    def _watch_idle(self) -> None:
        """Between jobs, watch the process's exit sentinel: an idle process that dies is started again at once,
        so that /readyz tells the truth and no job is sent to it."""
        proc = self._proc
        if proc is None or self._closed or not self.ready.is_set():
            return
        self._unwatch()
        asyncio.get_running_loop().add_reader(proc.sentinel, self._on_idle_exit)
        self._watched = (proc.sentinel,)

    def _on_idle_exit(self) -> None:
        self._unwatch()  # the sentinel stays readable: one restart
        if self.busy or self._closed:
            return
        code = self._proc.exitcode if self._proc is not None else None
        self.last_error = f"worker process {self.pid} died while idle ({_how(code)}); restarted"
        log.warning("worker %d: %s", self.index, self.last_error)
        self.start()

    def request_stop(self, grace_s: float | None = None) -> None:
        """Ask the running job to stop (its stop flag); with grace_s, kill the process if that job is still
        running grace_s later (the backstop)."""
        if self._stop is not None:
            self._stop.value = 1
        if grace_s is not None and self.busy and self._backstop is None:
            job = self._jobs_sent
            self._backstop = asyncio.get_running_loop().call_later(grace_s, self._backstop_kill, job)

    def _backstop_kill(self, job: int) -> None:
        self._backstop = None
        if self.busy and self._jobs_sent == job:
            log.warning("worker %d: the job did not stop when asked; killing pid %s", self.index, self.pid)
            self.kill()

    def kill(self) -> None:
        """SIGKILL the slot's process (a no-op when it has none or it has ended)."""
        proc = self._proc
        if proc is not None:
            with contextlib.suppress(Exception):
                if proc.is_alive():
                    proc.kill()

    async def close(self) -> None:
        self._closed = True
        if self._starting is not None and not self._starting.done():
            self._starting.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._starting
        self._discard()

    @property
    def alive(self) -> bool:
        return self.ready.is_set() and self._proc is not None

    # ----- messages -----

    def _receive(self) -> asyncio.Future:
        """A future for the next message from the worker; WorkerDied if the process ends first."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()
        answers, proc = self._answers, self._proc
        assert answers is not None and proc is not None
        fds = (answers.fileno(), proc.sentinel)

        def done() -> None:
            if self._watcher is fut:
                self._unwatch()

        def on_message() -> None:
            if fut.done():
                return
            try:
                message = answers.read()
            except EOFError:
                done()
                fut.set_exception(self._died())
                return
            except Exception as exc:  # a frame that does not unpickle
                done()
                fut.set_exception(WorkerDied(f"unreadable answer from worker process {self.pid}: {exc!r}"))
                return
            if message is not _PENDING:
                done()
                fut.set_result(message)

        def on_exit() -> None:
            if fut.done():
                return
            on_message()  # an answer written just before the exit is still read
            if not fut.done():
                done()
                fut.set_exception(self._died())

        self._unwatch()
        loop.add_reader(fds[0], on_message)
        loop.add_reader(fds[1], on_exit)
        self._watched, self._watcher = fds, fut
        fut.add_done_callback(lambda _: done())
        on_message()  # a message already buffered by an earlier read wakes no reader
        return fut

    def _died(self) -> WorkerDied:
        proc = self._proc
        code = None
        if proc is not None:
            proc.join(EXIT_CODE_WAIT_S)
            code = proc.exitcode
        return WorkerDied(f"worker process {self.pid} died while refining ({_how(code)})")

    # ----- running -----

    async def run(self, fn: Callable[..., Any], *args: Any, timeout: float, grace: float = 0.0,
                  on_feasible: Callable[[Any], None] | None = None) -> Any:
        """Run fn(*args) in this slot's process. At `timeout` the job is asked to stop (`request_stop`); its
        process is killed if it has not answered `grace` seconds later (WorkerTimeout). on_feasible: called on
        the event loop with the job's first feasible plan when the job reports one (`worker.report_feasible`)
        before its answer. WorkerLost: the job never started (the process was gone); WorkerDied: it died
        during the job. Both restart it."""
        if not self.alive:
            raise WorkerLost("worker process not ready")
        self.busy = True
        self._jobs_sent += 1
        self._stop.value = 0
        try:
            await self._hand_over(fn, args)
            return await self._answer(timeout, grace, on_feasible)
        finally:
            self.busy = False
            if self._backstop is not None:
                self._backstop.cancel()
                self._backstop = None
            self._watch_idle()

    async def _hand_over(self, fn: Callable[..., Any], args: tuple) -> None:
        """Send the job and wait for the process to acknowledge it; WorkerLost when it cannot."""
        try:
            self._conn.send((fn, args))
            kind, _ = await self._receive()
        except (OSError, ValueError, WorkerDied) as exc:
            self.start()
            raise WorkerLost(f"worker process {self.pid} was gone before it started the plan ({exc})") from exc
        except asyncio.CancelledError:  # shutdown: the process may hold the job, do not reuse it
            self.kill()
            raise
        if kind != "started":
            self.start()
            raise WorkerLost(f"unexpected message {kind!r} instead of the job's acknowledgement")

    async def _answer(self, timeout: float, grace: float, on_feasible: Callable[[Any], None] | None) -> Any:
        """The job's answer; a ("feasible", section) message before it goes to on_feasible."""
        loop = asyncio.get_running_loop()
        stop_at = loop.time() + timeout
        try:
            while True:
                kind, payload = await self._next(stop_at, stop_at + grace)
                if kind != "feasible":
                    break
                if on_feasible is not None:
                    try:
                        on_feasible(payload)
                    except Exception:  # the job still runs in the process: keep waiting for its answer
                        log.exception("worker %d: the first feasible plan's handler failed", self.index)
        except TimeoutError as exc:
            self.kill()
            self.start()
            raise WorkerTimeout(f"refinement ran past its timeout of {timeout:g} s and did not stop within "
                                f"{grace:g} s more; worker stopped") from exc
        except WorkerDied:
            self.start()
            raise
        except asyncio.CancelledError:  # shutdown: the process is mid-job, do not reuse it
            self.kill()
            raise
        asked = loop.time() >= stop_at  # whether the job was asked to stop at its timeout
        if kind == "error" and asked:
            raise WorkerTimeout(f"refinement ran past its timeout of {timeout:g} s and, asked to stop, ended with "
                                f"an error: {payload}")
        if kind == "error":
            raise WorkerError(payload)
        return payload

    async def _next(self, stop_at: float, kill_at: float) -> tuple[str, Any]:
        """The job's next message; at stop_at (event-loop time) the job is asked to stop, and past kill_at
        TimeoutError (the backstop)."""
        loop = asyncio.get_running_loop()
        fut = self._receive()
        try:
            if loop.time() < stop_at:
                with contextlib.suppress(TimeoutError):
                    return await within(asyncio.shield(fut), stop_at - loop.time())
            self.request_stop()  # the refinement stops itself at its time limit; this is for jobs that did not
            return await within(fut, kill_at - loop.time())
        finally:
            fut.cancel()  # a no-op once it has its message


def _how(code: int | None) -> str:
    """A process's end, from its exit code."""
    return f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"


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
