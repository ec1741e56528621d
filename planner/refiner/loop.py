"""The SCP loop: relinearize, recentre the proximal terms and the trust region, solve, at a loose tolerance.

Converged when the slacks are below slack_tol and either the largest position step is below step_tol or the
relative fuel change is below fuel_tol; after stall_iterations the tolerance tightens; a loop that stops
moving with a slack left (a stationary point of the penalized problem) hands over to the final phase, whose
hard constraints decide feasibility, and so does one whose fuel settles with small slacks left where the final
phase is exact LP rounds (ADMM's jitter, not progress, then keeps the loop going); max_iterations otherwise.
Without collision rows there is no loop.
"""

from __future__ import annotations

import numpy as np

from planner.refiner.result import IterationRecord, SolverStatus
from planner.refiner.state import RunState

STUCK_SHARE = 0.1  # a step below this share of step_tol counts as not moving
FUEL_FLOOR = 1e-12  # the relative fuel change is taken against at least this fuel


def scp_loop(state: RunState, z: np.ndarray) -> tuple[SolverStatus, str, np.ndarray]:
    """The SCP loop from iterate z, the QP set up at it: (status, message, last iterate)."""
    p, qp = state.problem, state.qp
    cfg = p.settings.loop
    fuel_prev = np.inf
    stuck = 0  # consecutive loop iterations that did not move
    settled = 0  # consecutive loop iterations whose fuel barely changed, slacks small, before exact LP rounds
    for it in range(1, p.settings.max_iterations + 1 if qp.k_rows else 1):
        if state.past_deadline():
            return SolverStatus.TIME_LIMIT, state.stop_message(), z
        res = state.solve()
        if res.x is None or not np.all(np.isfinite(res.x)):
            return SolverStatus.ERROR, f"OSQP returned no solution ({res.info.status})", z
        step = float(np.abs(p.positions(res.x) - p.positions(z)).max())
        z = res.x
        fuel, slack = p.fuel(z), p.max_slack(z)
        state.history.append(IterationRecord(it, fuel, slack, step, res.info.iter, res.info.status))
        if state.watched and slack <= cfg.slack_tol:
            state.candidate(z)  # a nearly feasible iterate: its finished plan may be the run's first feasible one
        if not state.fits(qp.refactor_s):  # no refactorization (it cannot be interrupted) past the deadline
            return SolverStatus.TIME_LIMIT, state.stop_message(), z
        fuel_still = abs(fuel - fuel_prev) <= cfg.fuel_tol * max(abs(fuel), FUEL_FLOOR)
        converged = slack <= cfg.slack_tol and (step <= cfg.step_tol or fuel_still)
        settled = settled + 1 if fuel_still and slack <= cfg.settle_slack and p.exact_final else 0
        fuel_prev = fuel
        stuck = stuck + 1 if step <= STUCK_SHARE * cfg.step_tol else 0
        z, grown = state.grow_if_close(z)  # pairs that came close outside the pattern force a new setup
        if not grown:
            if converged:
                return SolverStatus.CONVERGED, "", z
            if stuck >= cfg.stuck_iterations:
                return SolverStatus.CONVERGED, f"SCP loop stalled at slack {slack:.2g}; the final phase took over", z
            if settled >= cfg.settle_iterations:
                return SolverStatus.CONVERGED, f"SCP loop's fuel settled at slack {slack:.2g}; the LP rounds took over", z
            qp.relinearize(z, state.margin)
        if it == cfg.stall_iterations:
            # ADMM jitter at the loose tolerance keeps this loop from settling: tighten it.
            qp.update_settings(eps_abs=cfg.eps_stalled, eps_rel=cfg.eps_stalled)
    return (SolverStatus.MAX_ITERATIONS if qp.k_rows else SolverStatus.CONVERGED), "", z
