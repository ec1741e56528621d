"""Functions run inside the refinement worker processes (spawned; one job at a time per process).

They only call the library: validate the scenario, run `planner.refiner`, and return a
JSON-ready result with numpy arrays (pickled back to the service). While a job runs, its first feasible plan
goes to the service at once (`report_feasible`), ahead of the answer.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import threading
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from planner import RefineResult

# Single-threaded numerical libraries in the workers: parallelism comes from the process pool.
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}


SOLVER_FIELDS = ("status", "iterations", "osqp_iterations", "solve_ms", "warm_started")  # the answer's solver section
PR_SET_PDEATHSIG = 1  # prctl option: the signal this process gets when its parent dies
WATCHDOG_PERIOD_S = 1.0  # without prctl, how often the worker checks that its parent is alive


def _die_with_parent() -> None:
    """Never outlive the service (e.g. after it was SIGKILLed): Linux's parent-death signal, else a watchdog."""
    parent = os.getppid()
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
            if os.getppid() != parent:  # the parent died before prctl took effect
                os._exit(1)
            return
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            time.sleep(WATCHDOG_PERIOD_S)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def initialize(nice: int = 0) -> None:
    """Worker initializer: single-threaded BLAS, Ctrl-C left to the parent, no orphans, and a lower CPU
    priority than the event loop (`nice`), so that refinements never slow the instant answers."""
    for key, value in THREAD_ENV.items():
        os.environ.setdefault(key, value)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    with contextlib.suppress(ImportError):  # the environment above already does it when numpy is not loaded yet
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)
    if nice > 0:
        with contextlib.suppress(OSError):
            os.nice(nice)
    import planner  # noqa: F401  (import cost paid at warm-up, not by the first job)


_stop_flag: Any = None  # this process's stop flag (`serve`), raised by the service to stop the running job
_answers: Any = None  # this process's answer pipe (`serve`), for the running job's first feasible plan
_feasible_sent = False  # whether the running job has reported its first feasible plan (one message per job)


def stop_requested() -> bool:
    """Whether the service asked the running job to stop (a cancel, or its timeout): jobs check it where they
    can stop with what they have (the refiner: where it checks its time limit)."""
    return _stop_flag is not None and bool(_stop_flag.value)


def report_feasible(section: dict[str, Any]) -> None:
    """Send the running job's first feasible plan to the service now, as ("feasible", section) ahead of its
    answer; later calls during the same job send nothing, so a job sends at most one such message."""
    global _feasible_sent
    if _answers is None or _feasible_sent:
        return
    _feasible_sent = True
    try:
        data = pickle.dumps(("feasible", section))
    except Exception:  # the service then learns of the plan with the answer
        return
    with contextlib.suppress(EOFError, OSError):  # the service has gone: the answer's send ends the loop
        _answers.send_bytes(data)


def serve(jobs: Any, answers: Any, nice: int = 0, stop_flag: Any = None) -> None:
    """Worker main loop: announce ("ready", pid) on `answers`, then for each (fn, args) read from `jobs`
    acknowledge ("started", None), send at most one ("feasible", section) (`report_feasible`) and answer
    ("ok", result) or ("error", message), until the job pipe closes. stop_flag: a shared byte the service sets
    to ask the running job to stop (`stop_requested`)."""
    global _stop_flag, _answers, _feasible_sent
    _stop_flag, _answers = stop_flag, answers
    initialize(nice)
    answers.send(("ready", os.getpid()))
    while True:
        try:
            job = jobs.recv()
        except (EOFError, OSError):
            return
        except Exception as exc:  # a job that does not unpickle here
            job = exc
        try:
            answers.send(("started", None))
        except (EOFError, OSError):
            return
        _feasible_sent = False
        try:
            if isinstance(job, Exception):
                raise job
            fn, args = job
            answer = ("ok", fn(*args))
        except Exception as exc:
            answer = ("error", f"{type(exc).__name__}: {exc}")
        try:
            data = pickle.dumps(answer)
        except Exception as exc:  # the result did not pickle
            data = pickle.dumps(("error", f"could not return the result: {type(exc).__name__}: {exc}"))
        try:
            answers.send_bytes(data)
        except (EOFError, OSError):
            return


def refine_job(
    scenario: dict[str, Any],
    states: Any,
    controls: Any,
    max_iterations: int,
    time_limit_s: float | None,
) -> dict[str, Any]:
    """Refine `scenario` from (states, controls), or from the refiner's cold start when states is None; the
    refinement stops at time_limit_s or when the service asks (`stop_requested`), with its best plan. Its first
    feasible plan goes to the service as soon as the refiner has it (`report_feasible`)."""
    from planner import RefinerSettings, refine
    from service.core.config import admitted

    sc = admitted(scenario)
    settings = RefinerSettings(max_iterations=max_iterations, time_limit_s=time_limit_s)
    return refined_answer(refine(sc, states, controls, settings, should_stop=stop_requested,
                                 on_feasible=feasible_reporter))


def feasible_reporter(states: Any, controls: Any, metrics: Any) -> None:
    """The refiner's `on_feasible`: the plan (states (N, T+1, nx), controls (N, T, nu), its `planner.Metrics`)
    reported to the service (`report_feasible`)."""
    report_feasible({"states": states, "controls": controls, "metrics": metrics.to_dict()})


def refined_answer(res: RefineResult) -> dict[str, Any]:
    """The JSON-ready refined section of a plan: states, controls, metrics and the solver's report."""
    report = res.solver_report()
    solver = {k: report[k] for k in SOLVER_FIELDS}
    solver["message"] = report.get("message", "")
    return {
        "states": res.states,
        "controls": res.controls,
        "metrics": res.metrics.to_dict(),
        "solver": solver,
    }
