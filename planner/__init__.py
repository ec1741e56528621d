"""Hybrid warm-start planner for spacecraft swarms: a learned guess refined by sequential convex programming.

The public API, in the order of a plan's life:

    from planner import Scenario, sample, guess, refine_start, refine, RefinerSettings, evaluate

    scenario = sample("di2d-10", seed=0)          # or sample_swarm("swarm-2d", 500, seed=0), load_scenario(json)
    g = guess(scenario)                           # the network's instant plan (or the straight line)
    start = refine_start(g) or (None, None)       # refine from a network's guess, else the cold start
    result = refine(scenario, *start, RefinerSettings(time_limit_s=5.0))
    result.status, result.metrics.fuel, evaluate(scenario, result.states, result.controls).feasible

Modules inside the package import from each other's modules, never from this one.
"""

from planner.families import FAMILIES, sample
from planner.guesses import Guess, guess, refine_start
from planner.metrics import Metrics, evaluate
from planner.refiner import IterationRecord, RefineResult, RefinerSettings, SolverStatus, refine
from planner.scenario import Limits, Scenario, load_scenario
from planner.swarms import SWARM_FAMILIES, sample_swarm

__all__ = [
    "FAMILIES",
    "Guess",
    "IterationRecord",
    "Limits",
    "Metrics",
    "RefineResult",
    "RefinerSettings",
    "SWARM_FAMILIES",
    "Scenario",
    "SolverStatus",
    "evaluate",
    "guess",
    "load_scenario",
    "refine",
    "refine_start",
    "sample",
    "sample_swarm",
]
