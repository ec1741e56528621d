"""How a run begins: the cold start, the certificate of a given start, and a better first linearization point.

A warm start (a network's guess) is used as given, and first its vertex is tried: certified optimal for every
agent's collision-free LP and clear of everything, it is the global optimum; certified with obstacle
half-spaces held tight, a KKT point of the problem. Either way no QP runs. A start whose vertex or finished
plan is merely clear goes straight to the final phase: linearized at a clear plan, the hard half-spaces admit
it, so every final solve is feasible without a trust region. Otherwise the first linearization point is
improved: for long horizons by the plan on a coarser grid, else, for a cold start, by the collision-free
optimum.

A large cold double-integrator swarm can also begin with the sequential plan (`planner.refiner.sequential`):
feasible within seconds but with more fuel. Under a time limit it is built first, as the answer should the SCP
loop have none by the deadline; for the largest swarms it replaces the SCP loop (`sequential_mode`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from planner.guesses import controls_from_states, interpolation, min_energy
from planner.metrics import plan_rank
from planner.refiner.finish import rollout
from planner.refiner.pattern import Pattern
from planner.refiner.problem import Problem
from planner.refiner.result import Candidate, IterationRecord, RefineResult
from planner.refiner.sequential import sequential_plan
from planner.refiner.settings import RefinerSettings
from planner.refiner.state import RunState
from planner.scenario import CWH, Scenario

# The SCP route of a swarm takes about this many times as long as its sequential plan (swarm-2d, N = 100 and 200):
# with less time left after that plan, the LP rounds improve it instead.
SCP_PER_SEQUENTIAL = 8
COARSE_SHARE = 0.5  # of the time limit, for the coarse stage of a cold start: the fine solve needs the rest
PORTFOLIO_SHARE = 0.25  # ... for each of a warm start's two coarse solves, together that half

# refine(scenario, states, controls, settings): the coarse stage refines the coarse scenario with the whole method.
Refine = Callable[[Scenario, np.ndarray | None, np.ndarray | None, RefinerSettings], RefineResult]


def initial_plan(problem: Problem, states: np.ndarray | None, controls: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The plan a run starts from: the given one (its controls from its states when None), else the cold start.
    The cold start of a convex problem (one agent, no obstacles) is the minimum-energy transfer, which obeys
    the dynamics and both boundary states, so the first QP starts near its solution; with collision rows the
    straight line, whose local optima cost less fuel."""
    s = problem.scenario
    if states is None:
        return (min_energy if problem.convex else interpolation)(s)
    if controls is None:
        return states, controls_from_states(s, states)
    return states, controls


@dataclass
class StartCheck:
    """What a given start is: certified (the plan to return, with its message), or clear (a plan the final
    phase can start from), or neither."""

    certified: Candidate | None = None
    message: str = ""
    clear: Candidate | None = None


def check_start(state: RunState, z: np.ndarray) -> StartCheck:
    """The certificate of a warm start z: its vertex, certified and clear, is returned with no QP; a clear
    vertex or finished plan may go straight to the final phase (`clear_start_final`)."""
    clear = None
    vertex, certified, held = state.vertex(z)
    if vertex is not None and (plan := state.offer(Candidate.of(state.problem.scenario, *vertex))).feasible:
        if certified:
            # Each agent's LP is solved exactly, the plan is clear of everything, and the multipliers certify
            # it: with no obstacle half-space held tight, no constraint left out binds, so this is the global
            # optimum; with some, a KKT point (what SCP converges to).
            message = ("the initial iterate's vertex is a certified KKT point (a local optimum)"
                       if held else "the initial iterate's vertex is the certified optimum")
            return StartCheck(certified=plan, message=message)
        clear = plan
    # An uncertified vertex can cost more than the start itself: the final phase starts from the better one.
    if state.problem.settings.start.clear_start_final and (plan := state.candidate(z)).feasible and (
            clear is None or plan_rank(plan.metrics) < plan_rank(clear.metrics)):
        clear = plan
    return StartCheck(clear=clear)


def coarse_start(state: RunState, states: np.ndarray | None, share: float, refine: Refine) -> RefineResult | None:
    """The scenario refined on a grid coarse_factor times coarser (same start, goal and u_max), from the samples
    of `states` there (cold when None), when the horizon divides into at least coarse_min_steps such steps;
    None otherwise or when that plan failed. share: the part of time_limit_s it may use. Its controls, held
    over each coarse step, are an exact plan on the fine grid and a near-optimal start."""
    settings = state.problem.settings
    f, s = settings.start.coarse_factor, state.problem.scenario
    if f <= 1 or s.horizon % f or s.horizon // f < settings.start.coarse_min_steps:
        return None
    # A copy keeps the cached starts, goals and obstacle centres, which do not depend on horizon or dt.
    coarse = s.model_copy(update={"horizon": s.horizon // f, "dt": s.dt * f})
    limit = settings.time_limit_s  # the fine clock started before the coarse solve: its share, at most what is left
    left = None if state.deadline is None else max(state.deadline - time.perf_counter(), 0.0)
    coarse_settings = replace(settings, time_limit_s=None if limit is None else min(limit * share, left))
    # itself coarse-started where its horizon allows
    result = refine(coarse, None if states is None else states[:, ::f], None, coarse_settings)
    state.coarse_setups += result.setups
    return result if result.metrics.feasible else None


def first_iterate(state: RunState, z: np.ndarray, states: np.ndarray | None, refine: Refine) -> np.ndarray:
    """A better first linearization point than z (core variables): for long horizons the plan on a coarser
    grid, refined from the samples of `states` (a warm start) when given; else, for a cold start, the
    collision-free optimum; else z.

    The coarse portfolio: a guess can lead to a worse local optimum than the straight line, and the coarse
    plans' fuels rank the fine optima they lead to, so a warm start also solves the cold coarse problem and
    keeps the plan with less fuel."""
    cfg = state.problem.settings.start
    portfolio = states is not None and cfg.coarse_portfolio
    coarse = coarse_start(state, states, PORTFOLIO_SHARE if portfolio else COARSE_SHARE, refine)
    origin = "the start" if states is not None else "the straight line"
    paid = 0 if coarse is None else coarse.osqp_iterations  # ADMM iterations of every coarse solve
    if coarse is not None and portfolio:
        cold = coarse_start(state, None, PORTFOLIO_SHARE, refine)
        if cold is not None:
            paid += cold.osqp_iterations
            if cold.metrics.fuel < coarse.metrics.fuel:
                coarse, origin = cold, "the straight line (it beat the start's)"
    if coarse is not None:
        u = np.repeat(coarse.controls, cfg.coarse_factor, axis=1).reshape(state.problem.lay.n, -1)
        state.coarse_iterations += paid
        state.history.append(IterationRecord(0, coarse.metrics.fuel, float("nan"), float("nan"), paid,
                                             f"coarse start from {origin}: T={coarse.controls.shape[1]}, "
                                             f"{coarse.iterations} iterations, {coarse.status.value}"))
        plan = rollout(state.problem.scenario, u, state.problem.maps)  # exact on the fine grid
        state.coarse_plan = Candidate.of(state.problem.scenario, *plan)
        if state.watched:
            state.offer(state.coarse_plan)
        return state.problem.to_z(*plan)
    if states is not None or state.past_deadline():
        return z  # a warm start is a better point than the collision-free optimum; past the deadline, no solve
    return collision_free_optimum(state, z)


def collision_free_optimum(state: RunState, z: np.ndarray) -> np.ndarray:
    """The collision-free optimum from z (one loose QP without collision rows), or z when that solve failed:
    lines that cross each other linearize badly."""
    if not state.fits(state.qp.setup_estimate(Pattern.empty())):  # no setup that would end past the deadline
        return z
    state.qp.setup(z, Pattern.empty(), state.margin)
    res = state.solve()
    if res.x is not None and np.all(np.isfinite(res.x)):
        return res.x[: state.problem.lay.n_core]
    return z


def sequential_mode(problem: Problem, warm: bool, watched: bool) -> str | None:
    """How a run uses the sequential plan (`planner.refiner.sequential`): "only" (that plan, then the LP rounds),
    "first" (built first, as the fallback of the SCP loop) or None. Only cold double-integrator swarms: on CWH
    orbits its plans cost many times the loop's fuel."""
    s, cfg = problem.scenario, problem.settings.start
    if warm or problem.convex or isinstance(s.dynamics, CWH) or s.n_agents < min(cfg.sequential_first,
                                                                                    cfg.sequential_only):
        return None
    if s.n_agents >= cfg.sequential_only:
        return "only"
    return "first" if watched else None


def sequential_start(state: RunState, z: np.ndarray) -> Candidate | None:
    """The sequential plan from iterate z, offered as a candidate (for most runs their first feasible plan) and
    recorded in the history; None when the run's deadline passed first (it may take the whole time limit: at
    the sizes it serves, the SCP loop rarely has a feasible plan sooner)."""
    p = state.problem
    plan = sequential_plan(p.scenario, p.from_z(z)[1], state.past_deadline, state.deadline)
    if plan is None:
        return None
    state.history.append(IterationRecord(0, plan.metrics.fuel, float("nan"), float("nan"), 0,
                                         f"sequential plan: {plan.lps} LPs, {plan.priority_conflicts} agents in "
                                         f"conflict after the priority pass, {plan.sweeps} repair sweeps, "
                                         f"{'feasible' if plan.metrics.feasible else 'infeasible'}"))
    return state.offer(Candidate(plan.states, plan.controls, plan.metrics))
