"""Refiner settings: grouped, frozen, the callers' top-level fields, and each group honoured."""

import dataclasses

import pytest

from planner import RefinerSettings, SolverStatus, refine, sample
from planner.refiner import (
    FinalSettings,
    LoopSettings,
    OsqpSettings,
    PatternSettings,
    StartSettings,
    VertexSettings,
)

GROUPS = {"start": StartSettings, "loop": LoopSettings, "final": FinalSettings, "pattern": PatternSettings,
          "vertex": VertexSettings, "osqp": OsqpSettings}


def test_callers_set_the_iteration_and_time_limits_at_the_top():
    cfg = RefinerSettings(max_iterations=7, time_limit_s=2.5)
    assert cfg.max_iterations == 7 and cfg.time_limit_s == 2.5
    assert RefinerSettings().time_limit_s is None


def test_settings_are_frozen_groups_with_their_own_defaults():
    cfg = RefinerSettings()
    for name, group in GROUPS.items():
        assert isinstance(getattr(cfg, name), group)
        assert getattr(cfg, name) == group()
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(getattr(cfg, name), dataclasses.fields(group)[0].name, None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.max_iterations = 3  # type: ignore[misc]
    # Groups are values: two default settings are equal and share nothing mutable.
    assert RefinerSettings() == RefinerSettings()


def test_the_top_level_holds_only_the_limits_and_the_groups():
    names = {f.name for f in dataclasses.fields(RefinerSettings)}
    assert names == {"max_iterations", "time_limit_s", *GROUPS}


def test_a_group_is_replaced_as_a_whole():
    cfg = dataclasses.replace(RefinerSettings(), loop=LoopSettings(eps=1e-4))
    assert cfg.loop.eps == 1e-4 and cfg.loop.penalty == LoopSettings().penalty
    assert cfg.final == FinalSettings()


def test_tolerances_are_ordered_as_the_phases_need():
    cfg = RefinerSettings()
    assert cfg.loop.eps_stalled < cfg.loop.eps  # a stalled loop tightens
    assert max(cfg.final.eps) < cfg.loop.eps  # the final phase is tighter than the loop
    assert cfg.final.convex_eps[0] >= cfg.final.convex_eps[-1]
    assert cfg.pattern.growth_buffer > cfg.pattern.candidate_buffer > 0


def test_max_iterations_bounds_the_loop():
    s = sample("di2d-10", 0)
    r = refine(s, settings=RefinerSettings(max_iterations=1))
    loop = [h for h in r.history if not any(w in h.osqp_status for w in ("final", "repair", "LP rounds"))]
    assert len(loop) == 1
    assert r.status in (SolverStatus.MAX_ITERATIONS, SolverStatus.CONVERGED, SolverStatus.INFEASIBLE)
    assert refine(s).status == SolverStatus.CONVERGED


def test_the_final_phase_runs_at_most_as_many_solves_as_it_has_tolerances():
    s = sample("di2d-10", 0)
    short = RefinerSettings(final=FinalSettings(eps=(1e-4,) * 2, lp_above=s.n_agents))  # the ADMM final phase
    r = refine(s, settings=short)
    final = [h for h in r.history if "(final" in h.osqp_status]
    assert 1 <= len(final) <= 2
    assert r.metrics.feasible


def test_without_the_clear_start_rule_a_clear_start_runs_the_loop():
    s = sample("di2d-10", 3)
    cold = refine(s)
    r = refine(s, cold.states, cold.controls, settings=RefinerSettings(start=StartSettings(clear_start_final=False)))
    assert r.message != "the start was clear: final phase only"
    assert any("final" not in h.osqp_status for h in r.history)
    assert r.metrics.feasible
