"""The mutable state of one refinement run, shared by its phases, and the steps they all take."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from planner.metrics import Metrics
from planner.refiner.finish import finished_candidate
from planner.refiner.pattern import grown_pattern
from planner.refiner.problem import Problem
from planner.refiner.qp import QP
from planner.refiner.result import Candidate, IterationRecord
from planner.refiner.vertex import VertexPlan

# The promise of a time limit S: the run returns within max((1 + GRACE_SHARE) S, S + GRACE_MIN_S). Past S no new
# phase work begins; a repair that can turn the best plan feasible may still run until that promise, and every
# OSQP solve is bounded by it (OSQP's own time_limit), so one long ADMM solve cannot overrun it.
GRACE_SHARE = 0.2
GRACE_MIN_S = 0.1
RETURN_ROOM_S = 0.05  # work that may run until the promise stops this much sooner: room to score its plan and
#                      build the result (1000 agents: ~20 ms; more on a loaded machine)
OSQP_MIN_TIME_S = 1e-3  # OSQP reads a time_limit of 0 as none: a solve begun at the promise still gets a bound

StopCheck = Callable[[], bool]  # asked between solves: True when the caller wants the run to stop now
# Called once, with the run's first feasible plan (states (N, T+1, nx), controls (N, T, nu), its metrics).
FeasibleCallback = Callable[[np.ndarray, np.ndarray, Metrics], None]


@dataclass
class RunState:
    """One run's state. qp: the QP, with its pattern and counts; margin: the relative margin on required
    distances (the final phase widens it for its last repair); deadline: perf_counter time of the time limit;
    promise: perf_counter time the run must have returned by (`GRACE_SHARE`); should_stop: the caller's request
    to stop (checked where the deadline is); history: one record per solve; coarse_setups, coarse_iterations:
    what the coarse stage's own runs spent; late: whether the final phase stopped at the deadline;
    on_feasible: the caller's callback for the first feasible plan (`offer`); first_feasible_s: when the run
    found it (seconds from t_start); best: the feasible candidate with least fuel offered so far."""

    problem: Problem
    qp: QP
    margin: float
    deadline: float | None
    promise: float | None = None
    should_stop: StopCheck | None = None
    history: list[IterationRecord] = field(default_factory=list)
    coarse_setups: int = 0
    coarse_iterations: int = 0
    late: bool = False
    t_start: float = 0.0
    on_feasible: FeasibleCallback | None = None
    first_feasible_s: float | None = None
    best: Candidate | None = None
    candidate_s: float = 0.0  # how long finishing the last candidate took
    unsettled: bool = False  # the exact LP rounds ran out with the fuel still falling: not yet a local optimum
    unpolished: bool = False  # too many agents for the LP rounds over all of them: the plan of the block sweeps
    coarse_plan: Candidate | None = None  # the coarse stage's plan on the fine grid, scored

    @classmethod
    def begin(cls, problem: Problem, t_start: float, should_stop: StopCheck | None = None,
              on_feasible: FeasibleCallback | None = None) -> RunState:
        """The state at the start of a run begun at perf_counter time t_start: the one place it is reset."""
        limit = problem.settings.time_limit_s
        deadline = promise = None
        if limit is not None:
            deadline = t_start + limit
            promise = deadline + max(GRACE_SHARE * limit, GRACE_MIN_S)
        return cls(problem, QP(problem), problem.settings.pattern.collision_margin, deadline, promise, should_stop,
                   t_start=t_start, on_feasible=on_feasible)

    @property
    def watched(self) -> bool:
        """Whether early plans are worth finishing: someone waits for the first feasible plan, or the run may stop
        at a time limit (and should then return the best feasible plan found so far)."""
        return self.on_feasible is not None or self.deadline is not None or self.should_stop is not None

    def offer(self, candidate: Candidate) -> Candidate:
        """Note a finished candidate: the first feasible one goes to `on_feasible`, and the feasible one with least
        fuel is kept (`best`). Returns the candidate."""
        if candidate.feasible:
            if self.first_feasible_s is None:
                self.first_feasible_s = time.perf_counter() - self.t_start
                if self.on_feasible is not None:
                    self.on_feasible(candidate.states, candidate.controls, candidate.metrics)
            if self.best is None or candidate.metrics.fuel < self.best.metrics.fuel:
                self.best = candidate
        return candidate

    @property
    def setups(self) -> int:
        return self.qp.setups + self.coarse_setups

    @property
    def osqp_iterations(self) -> int:
        return self.qp.iterations + self.coarse_iterations

    def past_deadline(self) -> bool:
        """Whether the time limit has passed or the caller asked the run to stop."""
        if self.deadline is not None and time.perf_counter() > self.deadline:
            return True
        return self.stopped()

    def stopped(self) -> bool:
        """Whether the caller asked the run to stop (`should_stop`)."""
        return self.should_stop is not None and bool(self.should_stop())

    def fits(self, seconds: float, until_promise: bool = False) -> bool:
        """Whether work that cannot be interrupted (a setup, a refactorization, finishing a plan) and takes about
        `seconds` ends before the deadline (until_promise: before the promise); always true without a time
        limit, false once the caller asked the run to stop."""
        end = self.promise if until_promise else self.deadline
        if end is not None and time.perf_counter() + seconds > end:
            return False
        return not self.stopped()

    def return_by(self) -> float:
        """The time (`time.perf_counter()`) by which work allowed to run until the promise must stop: the promise,
        less twice the last candidate's time (to finish its plan) and RETURN_ROOM_S. Only under a time limit."""
        return self.promise - 2 * self.candidate_s - RETURN_ROOM_S

    def stop_message(self) -> str:
        """Why the run stopped early: the caller's request, or its time limit (reached, or too near for the next
        piece of work that cannot be interrupted)."""
        if self.stopped():
            return "stopped on request"
        return f"stopped after {round(self.problem.settings.time_limit_s, 3)} s"  # a group's share has many digits

    def solve(self, until_promise: bool = False):
        """One OSQP solve (`QP.solve`), bounded by OSQP's own time_limit at the deadline (until_promise: at the
        promise) when the run has a time limit; unlimited runs solve exactly as `QP.solve` does."""
        if self.deadline is not None:
            # A solve until the promise leaves room to finish its plan (twice the last candidate's time) and return.
            end = self.return_by() if until_promise else self.deadline
            self.qp.update_settings(time_limit=max(end - time.perf_counter(), OSQP_MIN_TIME_S))
        return self.qp.solve()

    def candidate(self, z: np.ndarray) -> Candidate:
        """The finished (and, for a small overlap, repaired) plan of QP iterate z, scored."""
        t0 = time.perf_counter()
        p = self.problem
        _, controls = p.from_z(z)
        try:
            return self.offer(finished_candidate(p.scenario, controls, p.settings.final.repair_limit, p.maps,
                                                 p.scaling.state))
        finally:
            self.candidate_s = time.perf_counter() - t0

    def vertex(self, z: np.ndarray) -> VertexPlan:
        """The vertex plan near QP iterate z and its certificate (`VertexSearch.plan`)."""
        states, controls = self.problem.from_z(z)
        return self.problem.vertices.plan(states, controls, self.problem.settings.vertex.margin)

    def grow_if_close(self, z: np.ndarray) -> tuple[np.ndarray, bool]:
        """If pairs outside the pattern came close in z, the QP set up again with them (`grown_pattern`):
        (the iterate for the pattern now, whether it grew)."""
        pattern = grown_pattern(self.problem, self.qp.pattern, z)
        if pattern is None or not self.fits(self.qp.refactor_s):  # no setup that would end past the deadline
            return z, False
        return self.qp.repattern(z, pattern, self.margin), True
