"""`refine`: the phases in order (`start`, `loop`, `final`), and `solve_subproblem`, one convex subproblem."""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import numpy as np

from planner.refiner.final import best_candidate, coarse_finish, final_phase, sequential_finish
from planner.refiner.groups import refine_groups, unsplit
from planner.refiner.loop import scp_loop
from planner.refiner.pattern import initial_pattern
from planner.refiner.problem import Problem
from planner.refiner.result import Candidate, RefineResult, SolverStatus
from planner.refiner.settings import RefinerSettings
from planner.refiner.start import (
    SCP_PER_SEQUENTIAL,
    check_start,
    first_iterate,
    initial_plan,
    sequential_mode,
    sequential_start,
)
from planner.refiner.state import FeasibleCallback, RunState, StopCheck
from planner.scenario import Scenario

# `solve_subproblem` tightens OSQP's tolerance beyond eps_exact until polishing succeeds, within these steps ...
SUBPROBLEM_TIGHTENING = (1e-7, 1e-9)
SUBPROBLEM_MAX_ITER = 20000  # ... and this many ADMM iterations per solve: a reference solve, not a fast one


def refine(
    scenario: Scenario,
    states: np.ndarray | None = None,
    controls: np.ndarray | None = None,
    settings: RefinerSettings | None = None,
    *,
    should_stop: StopCheck | None = None,
    on_feasible: FeasibleCallback | None = None,
) -> RefineResult:
    """Refine a plan for `scenario` from the initial iterate (states (N, T+1, nx), controls (N, T, nu)); the
    controls from the states when only states are given; the cold start when None.

    should_stop: asked where the time limit is checked (between solves); when it answers True the run stops
    as at its time limit (status time_limit, the best plan so far). A caller's cooperative cancel.
    on_feasible: called once with the run's first feasible plan (states, controls, metrics), as soon as it is
    found; its time is `timings["first_feasible_s"]`.

    A swarm whose agents fall into independent groups (`planner.refiner.groups`: reachable tubes that never
    meet) is refined group by group and the plans merged (`refine_groups`), unless `settings.start.split_groups`
    is off; a swarm of one group is refined as a whole."""
    settings = settings or RefinerSettings()
    if settings.start.split_groups:
        settings = unsplit(settings)  # the groups' runs and every coarse stage split no further
        grouped = refine_groups(scenario, states, controls, settings, refine, should_stop, on_feasible)
        if grouped is not None:
            return grouped
    return _run(Problem.of(scenario, settings), states, controls, should_stop, on_feasible)


def _run(problem: Problem, states: np.ndarray | None, controls: np.ndarray | None,
         should_stop: StopCheck | None, on_feasible: FeasibleCallback | None = None) -> RefineResult:
    t_start = time.perf_counter()
    cfg = problem.settings
    warm = states is not None
    states, controls = initial_plan(problem, states, controls)
    z = problem.to_z(np.asarray(states, float), np.asarray(controls, float))
    state = RunState.begin(problem, t_start, should_stop, on_feasible)
    clear = None  # a warm start's exact plan, clear of every keep-out zone
    if warm:
        check = check_start(state, z)
        if check.certified is not None:
            return _result(state, SolverStatus.CONVERGED, check.message, [check.certified], t_start, 0.0, 0.0, warm)
        clear = check.clear
    final_only = clear is not None and cfg.start.clear_start_final
    sequential = sequential_mode(problem, warm, state.watched)
    if sequential is not None:
        t_plan = time.perf_counter()
        fallback = sequential_start(state, z)
        # The SCP loop takes several times the sequential plan's time: where the time left is too short for it,
        # the LP rounds improve that plan instead.
        if fallback is not None and fallback.feasible and (
                sequential == "only" or not state.fits(SCP_PER_SEQUENTIAL * (time.perf_counter() - t_plan))):
            candidates = sequential_finish(state, fallback)
            status, message = _settled(state, SolverStatus.CONVERGED, "sequential plan and exact LP rounds")
            return _result(state, status, message, candidates, t_start, time.perf_counter() - t_start, 0.0, warm)
    if final_only:
        z = problem.to_z(clear.states, clear.controls)
    elif not problem.convex:
        coarse_refine = refine if should_stop is None else partial(refine, should_stop=should_stop)
        z = first_iterate(state, z, np.asarray(states, float) if warm else None, coarse_refine)
        if state.coarse_plan is not None and problem.exact_final and cfg.start.coarse_lp:
            candidates = coarse_finish(state)
            if candidates:
                status, message = _settled(state, SolverStatus.CONVERGED, "coarse plan and exact LP rounds")
                return _result(state, status, message, candidates, t_start, time.perf_counter() - t_start, 0.0, warm)
        if not state.fits(state.qp.setup_estimate(initial_pattern(problem, z))):  # no setup that would end late
            t_setup = time.perf_counter() - t_start
            return _result(state, SolverStatus.TIME_LIMIT, state.stop_message(), [state.candidate(z)], t_start,
                           t_setup, 0.0, warm)
    z = state.qp.start(z, initial_pattern(problem, z), state.margin)
    t_setup = time.perf_counter() - t_start
    if final_only:
        status, message = SolverStatus.CONVERGED, "the start was clear: final phase only"
    else:
        status, message, z = scp_loop(state, z)
    candidates = final_phase(state, z, warm) if status != SolverStatus.ERROR else [state.candidate(z)]
    status, message = _settled(state, status, message, prefix="final phase ")
    t_solve = time.perf_counter() - t_start - t_setup
    return _result(state, status, message, candidates, t_start, t_setup, t_solve, warm)


def _settled(state: RunState, status: SolverStatus, message: str, prefix: str = "") -> tuple[SolverStatus, str]:
    """A converged run's status and message as its final work left them: time_limit when it stopped at the
    deadline, max_iterations when the exact LP rounds ran out before the fuel settled."""
    if status != SolverStatus.CONVERGED:
        return status, message
    if state.late:
        return SolverStatus.TIME_LIMIT, prefix + state.stop_message()
    if state.unpolished:
        limit = state.problem.settings.final.lp_max_agents
        return SolverStatus.MAX_ITERATIONS, (f"sequential plan and block sweeps; no exact LP rounds over more than "
                                             f"{limit} agents (final.lp_max_agents)")
    if state.unsettled:
        rounds = state.problem.settings.final.lp_rounds
        return SolverStatus.MAX_ITERATIONS, f"the exact LP rounds ran out ({rounds}) before the fuel settled"
    return status, message


def _result(state: RunState, status: SolverStatus, message: str, candidates: list[Candidate], t_start: float,
            t_setup: float, t_solve: float, warm: bool) -> RefineResult:
    """The result of the best candidate (`best_candidate`); infeasible when even that one is, except that a run
    stopped early keeps status time_limit (the best plan so far, with its violations). A watched run
    (`RunState.watched`) also weighs the best feasible plan it met on the way, e.g. in the loop."""
    if state.watched and state.best is not None:
        candidates = [*candidates, state.best]
    best = best_candidate(candidates)
    metrics = best.metrics
    if status != SolverStatus.ERROR and not metrics.feasible:
        if status != SolverStatus.TIME_LIMIT:
            status = SolverStatus.INFEASIBLE
        message = "; ".join(
            filter(None, [message, f"no feasible plan found: largest relative violation "
                                   f"{metrics.relative_violations.max():.3g}"])
        )
    total = time.perf_counter() - t_start
    timings = {"setup_s": t_setup, "solve_s": t_solve, "finish_s": total - t_setup - t_solve, "total_s": total}
    if state.first_feasible_s is not None:
        timings["first_feasible_s"] = state.first_feasible_s
    return RefineResult(
        status=status,
        states=best.states,
        controls=best.controls,
        metrics=metrics,
        iterations=len(state.history),
        osqp_iterations=state.osqp_iterations,
        history=state.history,
        timings=timings,
        warm_started=warm,
        message=message,
        setups=state.setups,
    )


@dataclass
class Subproblem:
    """A convex subproblem's solution: fuel, states (N, T+1, nx), controls (N, T, nu), and its collision rows:
    pairs (K, 3) of (i, j, t), obstacle_pairs (K', 3) of (i, m, t)."""

    fuel: float
    states: np.ndarray
    controls: np.ndarray
    pairs: np.ndarray
    obstacle_pairs: np.ndarray


def solve_subproblem(scenario: Scenario, states: np.ndarray, controls: np.ndarray,
                     settings: RefinerSettings | None = None) -> Subproblem:
    """The convex subproblem linearized at (states, controls), with hard constraints and the final phase's
    proximal weights, solved once by OSQP (polished). For cross-checks against a reference formulation."""
    problem = Problem.of(scenario, settings)
    state = RunState.begin(problem, time.perf_counter())
    qp = state.qp
    z = problem.to_z(np.asarray(states, float), np.asarray(controls, float))
    z = qp.start(z, initial_pattern(problem, z), state.margin)
    qp.relinearize(z, state.margin, final=True, rho=qp.final_rho())
    for eps in (problem.settings.final.eps_exact, *SUBPROBLEM_TIGHTENING):  # tighten until polishing succeeds
        qp.update_settings(eps_abs=eps, eps_rel=eps, polishing=True, max_iter=SUBPROBLEM_MAX_ITER)
        res = qp.solve()
        if res.info.status_polish == 1:
            break
    x, u = problem.from_z(res.x)
    return Subproblem(problem.fuel(res.x), x, u, qp.pattern.pairs, qp.pattern.obs)
