"""The 3-D panel of a CWH plan: one scale on every axis, so a planar plan's flat axis is not blown up."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from planner import Scenario
from planner.plotting import equal_limits, plot_plan

ROUNDING = 1e-15  # what a solver leaves on an axis a planar plan never leaves


def _planar_cwh() -> tuple[Scenario, np.ndarray]:
    """Two deputies moving in the orbital plane (z = 0), and their straight-line paths with rounding noise on z."""
    starts = np.array([[40.0, 0.0, 0.0, 0.0, 0.0, 0.0], [-30.0, 20.0, 0.0, 0.0, 0.0, 0.0]])
    goals = np.array([[0.0, 60.0, 0.0, 0.0, 0.0, 0.0], [10.0, -50.0, 0.0, 0.0, 0.0, 0.0]])
    scenario = Scenario.model_validate({
        "dynamics": {"model": "cwh", "mean_motion": 0.001}, "dt": 60.0, "horizon": 20, "u_max": 0.01,
        "agent_radius": 2.0, "agents": [{"start": s.tolist(), "goal": g.tolist()} for s, g in zip(starts, goals, strict=True)],
    })
    t = np.linspace(0.0, 1.0, scenario.horizon + 1)[None, :, None]
    states = starts[:, None, :] + t * (goals - starts)[:, None, :]
    states[..., 2] += ROUNDING * np.sin(np.arange(scenario.horizon + 1))
    return scenario, states


def test_a_planar_cwh_plan_has_equal_axes_spanning_the_plan_not_its_rounding_noise():
    scenario, states = _planar_cwh()
    fig = plot_plan(scenario, states)
    try:
        ax3 = next(ax for ax in fig.axes if ax.name == "3d")
        spans = [np.ptp(lim) for lim in (ax3.get_xlim(), ax3.get_ylim(), ax3.get_zlim())]
    finally:
        plt.close(fig)
    extent = np.ptp(states[..., :3].reshape(-1, 3), axis=0).max()  # the plan's largest extent (along-track)
    np.testing.assert_allclose(spans, spans[0])  # one scale on x, y and z
    assert spans[0] >= extent  # the whole plan fits, and the flat z axis spans as much as the others


def test_equal_limits_are_a_cube_around_the_points_with_the_margin():
    points = np.array([[0.0, 0.0, 0.0], [10.0, 4.0, 0.0]])
    lims = equal_limits(points, margin=1.0)
    np.testing.assert_allclose(lims, [[-1.0, 11.0], [-4.0, 8.0], [-6.0, 6.0]])
