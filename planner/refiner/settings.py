"""The refiner's settings: one frozen group per part of the method, each default with its reason.

All tolerances are in the refiner's non-dimensional units (`planner.refiner.scaling`), so one set of settings
serves unit-square and tens-of-metres scenarios alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class StartSettings:
    """How a run begins: what is done with a given start, and the coarse grid of long horizons."""

    clear_start_final: bool = True  # a start whose exact plan is clear admits hard half-spaces: final phase only
    coarse_factor: int = 5  # long horizons start from the plan on a grid this many times coarser ...
    coarse_min_steps: int = 10  # ... when that grid still has this many steps (fewer say little about the fine plan)
    coarse_portfolio: bool = True  # a warm start also solves the cold coarse problem: a guess can lead to a worse optimum
    # A swarm started on the coarse grid goes from the coarse plan (on the fine grid) straight to the exact LP rounds,
    # when they find a feasible plan: the fine SCP loop and its setups only repeat the coarse one's work.
    coarse_lp: bool = True
    # A cold double-integrator swarm of at least this many agents under a time limit (or watched) first builds the
    # sequential plan (`planner.refiner.sequential`): feasible within seconds, the run's answer if the SCP loop
    # has none by the deadline. Its fuel is well above the loop's, so unwatched runs skip it; below 100 agents
    # the loop itself is feasible within about a second, and the plan's cost (half a cold run at 50) buys little.
    sequential_first: int = 100
    # ... and from this many agents on, the run is that plan improved without the SCP loop, whose setups and ADMM
    # solves there take minutes (at 300 agents the SCP route still wins: less time and 4 % less fuel).
    sequential_only: int = 400
    split_groups: bool = True  # agents whose reachable tubes never meet are refined apart: smaller, independent problems


@dataclass(frozen=True)
class LoopSettings:
    """The SCP loop: its QP objective, trust region and stopping rules."""

    penalty: float = 1e2  # M, the exact-penalty weight on slacks: large enough that slacks vanish where they can
    prox_weight: float = 1.0  # proximal weight on the positions in collision rows: keeps the linearization valid
    prox_min: float = 1e-3  # proximal weight on every variable: a strongly convex QP, so ADMM settles
    prox_control: float = 0.05  # proximal weight on the controls (non-dimensional): damps burns hopping between steps
    trust_radius: float = 1.0  # box trust region, in units of the smallest required distance: one distance per step
    eps: float = 1e-3  # OSQP tolerance in the loop: the final phase, not the loop, decides the plan's accuracy
    slack_tol: float = 3e-3  # largest slack tolerated: at eps, ADMM's residuals alone leave slacks of that order
    step_tol: float = 1e-2  # largest position change (units of L) that counts as converged
    fuel_tol: float = 3e-3  # relative fuel change that counts as converged
    stall_iterations: int = 15  # a loop still running after this many iterations ...
    eps_stalled: float = 1e-4  # ... continues at this tolerance: ADMM jitter at eps keeps it from settling
    stuck_iterations: int = 3  # a loop that barely moved this many times in a row sits at a stationary point: stop
    # Before exact LP rounds (which need no feasible start), a loop whose fuel changed by less than fuel_tol this
    # many times in a row with slacks below settle_slack hands over: ADMM's jitter, not progress, keeps it going.
    settle_iterations: int = 2
    settle_slack: float = 3e-2  # ten times slack_tol: the LP's half-spaces, not the loop, remove overlaps this small


@dataclass(frozen=True)
class FinalSettings:
    """The final phase: hard constraints, proximal-point solves, and when they stop."""

    prox: float = 1e-3  # proximal weight on states and slacks: light, so the solves reach the optimum
    prox_control: float = 1.0  # ... on the controls after an SCP loop: its centre is near-optimal, so hold it
    prox_convex_control: float = 0.05  # ... on the controls without collision rows: the centre is the cold start
    # With collision rows the limit is a local optimum: many cheap inexact steps reach it sooner than few exact.
    eps: tuple[float, ...] = (1e-4,) * 12
    # Without collision rows the limit is the LP optimum: a loose first solve shows its support, then tight ones.
    convex_eps: tuple[float, ...] = (1e-3, 1e-4) + (1e-5,) * 8
    step_tol: float = 1e-7  # a polished solve that moves the controls less than this (relative to w_max) is final
    fuel_tol: float = 1e-4  # with collision rows: relative fuel change of consecutive feasible plans that is final
    convex_fuel_tol: float = 1e-6  # ... without them, where the limit is an LP optimum worth getting exactly
    eps_exact: float = 1e-5  # OSQP tolerance of the wider-margin repair solve and of `solve_subproblem`
    repair_limit: float = 1e-2  # finished plans that overlap by at most this (relative) are repaired (`finish.repair`)
    # Swarms larger than this finish by exact LP rounds (HiGHS) instead of proximal ADMM solves: each LP's plan is
    # exactly feasible and the rounds reach the local optimum with less fuel, sooner; one agent's final phase
    # ends at a certified vertex, which is cheaper than an LP.
    lp_above: int = 1
    lp_rounds: int = 50  # exact LP rounds at most: small swarms settle in a few, crowded ones in tens
    # The LP rounds over all agents at once, from the sequential plan's block sweeps: above this many agents each
    # round costs tens of seconds (15 s at 500 agents), so such a run ends after the sweeps, not converged.
    lp_max_agents: int = 300


@dataclass(frozen=True)
class PatternSettings:
    """Which pairs get collision rows, and how the rows are placed."""

    candidate_buffer: float = 0.25  # pairs closer than (1 + this) * d get rows: fewer rows, cheaper ADMM iterations
    growth_buffer: float = 0.5  # when the pattern must grow, pairs closer than (1 + this) * d join: few regrowths
    deep_fraction: float = 0.5  # centres closer than this * d: the normal is taken across the relative motion
    collision_margin: float = 1e-3  # relative margin on required distances: finishing rarely creates overlap


@dataclass(frozen=True)
class VertexSettings:
    """The vertex search of finishing (`planner.refiner.vertex`)."""

    tol: float = 1e-6  # controls within this (relative to u_max) of 0 or the bound are at it
    support: int = 8  # vertices on subsets of this many largest other controls are tried: small, as subsets grow fast
    pivots: int = 8  # up to this many times, the burns the primer vector asks for join the support
    near: float = 0.05  # half-spaces and controls this close (relative) to tight count as tight: iterates are inexact
    margin: float = 1e-8  # relative margin on obstacle distances: a vertex is solved and rolled out exactly, unlike ADMM


@dataclass(frozen=True)
class OsqpSettings:
    """OSQP's own settings that the refiner sets (the tolerances are the phases')."""

    max_iter: int = 4000  # enough for a loose solve of the largest families; a solve that needs more is stuck
    alpha: float = 1.6  # ADMM over-relaxation, OSQP's default
    rho: float | None = None  # ADMM's initial step size; None: by the dynamics (`planner.refiner.qp.admm_rho`)
    check_termination: int = 10  # check convergence every this many iterations: warm-started solves end early


@dataclass(frozen=True)
class RefinerSettings:
    """Everything the refiner can be told. `RefinerSettings(max_iterations=..., time_limit_s=...)` covers what
    callers usually set; the groups hold the method's tuning."""

    max_iterations: int = 40  # SCP loop iterations at most: the loop usually converges in far fewer
    time_limit_s: float | None = None  # wall-clock limit of the whole refinement; None: no limit
    start: StartSettings = field(default_factory=StartSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    final: FinalSettings = field(default_factory=FinalSettings)
    pattern: PatternSettings = field(default_factory=PatternSettings)
    vertex: VertexSettings = field(default_factory=VertexSettings)
    osqp: OsqpSettings = field(default_factory=OsqpSettings)
