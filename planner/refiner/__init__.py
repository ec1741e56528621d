"""Sequential convex programming (SCP) for min-fuel swarm plans, each convex subproblem a QP solved by OSQP.

Formulation (all in non-dimensional units, see `scaling`):
    minimize   sum |u| dt  +  M * (slacks)  +  (1/2) sum_k rho_k (z_k - zbar_k)^2
    subject to exact discrete dynamics, x(0) = start, x(T) = goal (+ terminal slack),
               |u| <= u_max (u = u+ - u-, 0 <= u+-),
               nu_ijt . (p_i(t) - p_j(t)) + s_ijt >= d     for candidate close pairs (i, j, t),
               nu_imt . (p_i(t) - c_m)   + s_imt >= d_m    for candidate agent-obstacle pairs,
               |p - pbar| <= trust radius                  for positions in those rows (loop only),
with nu the unit vector between the two centres at the linearization point zbar (taken across the relative
motion when the centres nearly coincide). A half-space is an inner approximation of the keep-out ball, so a
subproblem solution with zero slack is feasible for the true problem. The slacks are exact penalties (weight
M), so an infeasible linearization still yields a step.

`groups` first splits a swarm into independent groups (reachable tubes that never meet), each refined apart.

Phases, one module each:
- `start`: the cold start (the straight line; the minimum-energy transfer for one agent without obstacles);
  a warm start's vertex, certified, is returned with no QP, and a clear start goes straight to the final
  phase; otherwise a better first linearization point: for long horizons the plan on a coarser grid (for a
  warm start, the better of its own coarse plan and the cold one), else the collision-free optimum.
- `loop`: the SCP loop at a loose OSQP tolerance, with proximal terms and a trust region.
- `final`: hard constraints, proximal-point solves at a tighter tolerance with polishing, vertex candidates,
  and the choice of the plan to return: feasible with least fuel, else least violation; swarms finish by the
  exact LP rounds of `polish` (HiGHS).
- `sequential`: a fast feasible plan for large cold double-integrator swarms (agents planned one at a time by
  small exact LPs, conflicts repaired in blocks), the first plan of a time-limited run and, for the largest
  swarms, the start of the LP rounds in place of the SCP loop.

The pieces they share: `settings` (grouped, each default with its reason), `result` (status, records,
candidates, the result), `problem` (everything fixed per scenario), `layout` (the decision vector and the
cached sparsity of the rows that never change), `pattern` (which pairs get collision rows, their normals,
growth), `qp` (OSQP's lifecycle: setup once per pattern, update, warm start, dual carry-over), `state` (the
mutable state of one run), `finish` (exact plans from QP iterates: finish, repair, rollout; pure functions)
and `vertex` (exact LP vertices and their certificates).

Every returned feasible plan has all relative violations <= 1e-6 (dynamics and boundary to the state scale,
collision to the required distance, control to u_max).
"""

from planner.refiner.finish import finish, repair, rollout
from planner.refiner.result import Candidate, IterationRecord, RefineResult, SolverStatus
from planner.refiner.run import Subproblem, refine, solve_subproblem
from planner.refiner.settings import (
    FinalSettings,
    LoopSettings,
    OsqpSettings,
    PatternSettings,
    RefinerSettings,
    StartSettings,
    VertexSettings,
)
from planner.refiner.vertex import VertexPlan, primer_optimal, vertex

__all__ = [
    "Candidate",
    "FinalSettings",
    "IterationRecord",
    "LoopSettings",
    "OsqpSettings",
    "PatternSettings",
    "RefineResult",
    "RefinerSettings",
    "SolverStatus",
    "StartSettings",
    "Subproblem",
    "VertexPlan",
    "VertexSettings",
    "finish",
    "primer_optimal",
    "refine",
    "repair",
    "rollout",
    "solve_subproblem",
    "vertex",
]
