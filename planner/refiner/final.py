"""The final phase, and the choice of the plan to return.

Slacks pinned to zero (hard constraints), no trust region, a lighter proximal term, a tighter tolerance and
polishing; each solve is relinearized at the one before (proximal-point steps), until a polished solution
stops moving or the fuel of consecutive feasible plans settles. Without collision rows its limit is the LP
optimum; with them, many cheap steps reach the local optimum sooner. After the first failed polish the phase
stops polishing: where polishing fails it fails every time, and each try costs a factorization.

Each solution gives a finished candidate and, where no two agents nearly touch, a vertex candidate; a clear
vertex whose multipliers meet the optimality conditions ends the phase (the LP optimum without collision
rows, else a KKT point). Where no candidate is feasible (ADMM residuals beyond the margin), one more solve
about the best one with a wider margin (under a time limit: while its promise holds, and bounded by it).
The best candidate is feasible with least fuel, else least violation.
"""

from __future__ import annotations

import numpy as np

from planner.metrics import plan_rank
from planner.refiner.polish import polish_plan
from planner.refiner.result import Candidate, IterationRecord
from planner.refiner.sequential import BLOCKS_ABOVE, improve_in_blocks
from planner.refiner.state import RunState

POLISH_BELOW = 1e-3  # polish only solves tighter than this: a loose first convex solve only shows the support
WIDE_MARGIN = 10  # the last repair solve's margin, in collision margins: room for ADMM's residuals
LP_PER_FACTORIZATION = 3  # a run's first exact LP takes up to about this many of its QP factorizations


def best_candidate(candidates: list[Candidate]) -> Candidate:
    """The candidate to return: feasible with least fuel, else the least largest relative violation."""
    return min(candidates, key=lambda c: plan_rank(c.metrics))


def final_phase(state: RunState, z: np.ndarray, warm: bool) -> list[Candidate]:
    """The final phase from iterate z (`_proximal_solves`), then a vertex of the last iterate and, when no
    candidate is feasible, the wider-margin repair solve. Returns every finished candidate. A swarm larger than
    `FinalSettings.lp_above` with collision rows finishes by exact LP rounds instead (`_lp_rounds`) when they
    give a feasible plan."""
    qp = state.qp
    if qp.k_rows and state.problem.exact_final:
        lp = _lp_rounds(state, z)
        if lp:
            return lp
    candidates, extra, z, vertex_of = _proximal_solves(state, z, warm)
    if qp.k_rows and vertex_of is not z and not state.past_deadline():
        vertex = state.vertex(z).plan
        if vertex is not None:
            extra.append(state.offer(Candidate.of(state.problem.scenario, *vertex)))
    candidates = candidates + extra or [state.candidate(z)]
    if qp.k_rows and not any(c.feasible for c in candidates) and state.fits(qp.refactor_s + state.candidate_s,
                                                                            until_promise=True):
        _wider_margin_solve(state, candidates)
    return candidates


def _proximal_solves(state: RunState, z: np.ndarray, warm: bool
                     ) -> tuple[list[Candidate], list[Candidate], np.ndarray, np.ndarray | None]:
    """The proximal-point solves: (finished candidates, vertex candidates (which never steer the stopping
    rules), the last iterate, the iterate whose vertex was last tried). A convex cold start is no candidate:
    the final solves start from it."""
    p, qp = state.problem, state.qp
    cfg = p.settings.final
    w_cols = p.core.w_cols
    candidates = [state.candidate(z)] if qp.k_rows or warm else []
    extra = []
    final_eps = cfg.eps if qp.k_rows else cfg.convex_eps
    grown = True  # the final weights go in at the first solve and after every new setup
    vertex_of = None
    polish_ok = True  # until a polish fails
    for eps in final_eps:
        if not state.fits(qp.refactor_s) and (candidates or extra):
            state.late = True  # the time limit binds here too, once there is a plan to return
            break
        qp.update_settings(eps_abs=eps, eps_rel=eps, polishing=eps < POLISH_BELOW and polish_ok)
        qp.relinearize(z, state.margin, final=True, rho=qp.final_rho() if grown else None)
        res = state.solve()
        if res.x is None or not np.all(np.isfinite(res.x)):
            break
        step = float(np.abs(res.x[w_cols] - z[w_cols]).max())
        polish_ok = polish_ok and res.info.status_polish != -1
        if state.past_deadline():  # the solve ran into the deadline: its plan, and no new setup or vertex search
            state.late = True
            candidates.append(state.candidate(res.x))
            z = res.x
            break
        # Free of the trust region, a pair outside the pattern can come close: give it rows too.
        z, grown = state.grow_if_close(res.x)
        state.history.append(IterationRecord(len(state.history) + 1, p.fuel(z), p.max_slack(z), step, res.info.iter,
                                             f"{res.info.status} (final, polish {res.info.status_polish})"))
        if p.vertices.may_certify(p.positions(z)):
            vertex, certified, _ = state.vertex(z)
            vertex_of = z
            if vertex is not None:
                extra.append(state.offer(Candidate.of(p.scenario, *vertex)))
                if certified and extra[-1].feasible:
                    # Certified by its multipliers: the LP optimum without collision rows (no candidate can
                    # beat it), else a KKT point of the problem, the fixed point of these solves.
                    break
        candidates.append(state.candidate(z))
        if grown:
            continue  # the new rows have not been solved with yet
        if _settled(state, res, step, candidates):
            break
    return candidates, extra, z, vertex_of


def _settled(state: RunState, res, step: float, candidates: list[Candidate]) -> bool:
    """Whether the final phase ends after a solve that moved the controls by step: a polished solution that
    stopped moving, or a feasible plan whose fuel has stopped moving."""
    p, cfg = state.problem, state.problem.settings.final
    if res.info.status_polish == 1 and step <= cfg.step_tol * p.scaling.w_max:
        return True
    prev, last = candidates[-2].metrics if len(candidates) > 1 else None, candidates[-1].metrics
    fuel_tol = cfg.fuel_tol if state.qp.k_rows else cfg.convex_fuel_tol
    return bool(prev and prev.feasible and last.feasible and abs(prev.fuel - last.fuel) <= fuel_tol * last.fuel)


def _wider_margin_solve(state: RunState, candidates: list[Candidate]) -> None:
    """ADMM residuals exceeded the margin: one more solve about the least-violating candidate with a wider
    margin; its finished plan joins the candidates."""
    p, qp = state.problem, state.qp
    best = min(candidates, key=lambda c: c.metrics.relative_violations.max())
    zb = np.concatenate([p.to_z(best.states, best.controls), np.zeros(qp.k_rows)])
    state.margin = WIDE_MARGIN * p.settings.pattern.collision_margin
    qp.update_settings(eps_abs=p.settings.final.eps_exact, eps_rel=p.settings.final.eps_exact, polishing=True)
    qp.relinearize(zb, state.margin, final=True)
    res = state.solve(until_promise=True)  # past the deadline it may still make the plan feasible
    if res.x is not None and np.all(np.isfinite(res.x)):
        candidates.append(state.candidate(res.x))
        state.history.append(IterationRecord(len(state.history) + 1, p.fuel(res.x), p.max_slack(res.x), float("nan"),
                                             res.info.iter, f"{res.info.status} (repair, wider margin)"))


def _lp_rounds(state: RunState, z: np.ndarray) -> list[Candidate]:
    """`polish_rounds` from the loop's finished plan of z. Under a time limit the rounds must end by the deadline
    (the grace is for finishing the answer); the first LP costs a few of the QP's factorizations."""
    return polish_rounds(state, state.candidate(z), LP_PER_FACTORIZATION * state.qp.refactor_s)


def polish_rounds(state: RunState, start: Candidate, first_round_s: float = 0.0) -> list[Candidate]:
    """The plan start, then the plan of `polish_plan` from it: the fuel LP linearized at the plan and solved
    exactly (HiGHS), relinearized until the fuel settles. Each LP's solution is feasible by construction, and
    the last one is a KKT point of the problem. Empty when no feasible plan came of it. first_round_s: an
    estimate of the first LP's time (no round starts that would end past the deadline)."""
    p = state.problem
    # An LP that outlasts its estimate is cut at the promise, less room to score its plan.
    lp_deadline = None if state.promise is None else state.return_by()
    # Watched, each round's better plan is offered as it is found: the first feasible one may be the first round's.
    offer = (lambda states, controls, metrics: state.offer(Candidate(states, controls, metrics))) if state.watched else None
    result = polish_plan(p.scenario, start.states, start.controls, rounds=p.settings.final.lp_rounds,
                         deadline=state.deadline, first_round_s=first_round_s, lp_deadline=lp_deadline, on_plan=offer)
    if result.cut or state.past_deadline():
        state.late = True  # the rounds stopped at the deadline
    state.unsettled = state.unsettled or result.capped
    state.history.append(IterationRecord(len(state.history) + 1, result.fuel, 0.0, float("nan"), 0,
                                         f"exact LP rounds: {result.rounds} ({result.status})"))
    candidates = [start]
    if result.states is not None:
        candidates.append(state.offer(Candidate.of(p.scenario, result.states, result.controls)))
    return candidates if any(c.feasible for c in candidates) else []


def coarse_finish(state: RunState) -> list[Candidate]:
    """A swarm started on the coarse grid (`RunState.coarse_plan`), finished by the exact LP rounds from that plan
    without a fine SCP loop (`StartSettings.coarse_lp`): the coarse plan is exact on the fine grid but crosses
    pairs between its knots, which the first LP's half-spaces separate. Returns the candidates (the coarse plan
    first), empty when the rounds found no feasible plan."""
    return polish_rounds(state, state.offer(state.coarse_plan))


def sequential_finish(state: RunState, plan: Candidate) -> list[Candidate]:
    """The sequential plan, improved: for swarms larger than BLOCKS_ABOVE block sweeps (`improve_in_blocks`: small
    exact LPs, each keeping the plan feasible), then the exact LP rounds over all agents (up to
    `final.lp_max_agents`), all within the time limit. Returns the candidates (the plan first)."""
    p = state.problem
    if p.scenario.n_agents <= BLOCKS_ABOVE:
        return [plan, *(polish_rounds(state, plan) or [plan])]
    swept = improve_in_blocks(p.scenario, plan.controls, state.past_deadline, deadline=state.deadline)
    state.history.append(IterationRecord(len(state.history) + 1, swept.metrics.fuel, 0.0, float("nan"), 0,
                                         f"block sweeps: {swept.sweeps} ({swept.lps} LPs)"))
    start = state.offer(Candidate(swept.states, swept.controls, swept.metrics)) if swept.metrics.feasible else plan
    if p.scenario.n_agents > p.settings.final.lp_max_agents and state.deadline is None:
        state.unpolished = True  # no time limit to bound rounds of tens of seconds each
        return [plan, start]
    return [plan, *(polish_rounds(state, start) or [start])]
