"""The mutable state of one refinement run, shared by its phases, and the steps they all take."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from planner.refiner.finish import finished_candidate
from planner.refiner.pattern import grown_pattern
from planner.refiner.problem import Problem
from planner.refiner.qp import QP
from planner.refiner.result import Candidate, IterationRecord
from planner.refiner.vertex import VertexPlan


@dataclass
class RunState:
    """One run's state. qp: the QP, with its pattern and counts; margin: the relative margin on required
    distances (the final phase widens it for its last repair); deadline: perf_counter time of the time limit;
    history: one record per solve; coarse_setups, coarse_iterations: what the coarse stage's own runs spent;
    late: whether the final phase stopped at the deadline."""

    problem: Problem
    qp: QP
    margin: float
    deadline: float | None
    history: list[IterationRecord] = field(default_factory=list)
    coarse_setups: int = 0
    coarse_iterations: int = 0
    late: bool = False

    @classmethod
    def begin(cls, problem: Problem, t_start: float) -> RunState:
        """The state at the start of a run begun at perf_counter time t_start: the one place it is reset."""
        limit = problem.settings.time_limit_s
        return cls(problem, QP(problem), problem.settings.pattern.collision_margin,
                   None if limit is None else t_start + limit)

    @property
    def setups(self) -> int:
        return self.qp.setups + self.coarse_setups

    @property
    def osqp_iterations(self) -> int:
        return self.qp.iterations + self.coarse_iterations

    def past_deadline(self) -> bool:
        """Whether the time limit has passed."""
        return self.deadline is not None and time.perf_counter() > self.deadline

    def candidate(self, z: np.ndarray) -> Candidate:
        """The finished (and, for a small overlap, repaired) plan of QP iterate z, scored."""
        p = self.problem
        _, controls = p.from_z(z)
        return finished_candidate(p.scenario, controls, p.settings.final.repair_limit, p.maps, p.scaling.state)

    def vertex(self, z: np.ndarray) -> VertexPlan:
        """The vertex plan near QP iterate z and its certificate (`VertexSearch.plan`)."""
        states, controls = self.problem.from_z(z)
        return self.problem.vertices.plan(states, controls, self.margin)

    def grow_if_close(self, z: np.ndarray) -> tuple[np.ndarray, bool]:
        """If pairs outside the pattern came close in z, the QP set up again with them (`grown_pattern`):
        (the iterate for the pattern now, whether it grew)."""
        pattern = grown_pattern(self.problem, self.qp.pattern, z)
        if pattern is None:
            return z, False
        return self.qp.repattern(z, pattern, self.margin), True
