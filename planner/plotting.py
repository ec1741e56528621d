"""Plan figures in the style of the paper: 2-D paths with safety circles (Fig. 3, 4); CWH x-y and 3-D (Fig. 1, 6)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from planner.scenario import Scenario  # noqa: E402


def _paths_2d(ax, scenario: Scenario, states: np.ndarray, style: str, label: str, circles: bool) -> None:
    colors = plt.cm.tab10(np.arange(scenario.n_agents) % 10)
    for i in range(scenario.n_agents):
        p = states[i, :, :2]
        ax.plot(p[:, 0], p[:, 1], style, color=colors[i], lw=1.2, label=label if i == 0 else None)
        if circles:
            for pt in p:
                ax.add_patch(plt.Circle(pt, scenario.agent_radius, fill=False, color=colors[i], lw=0.4, alpha=0.5))
    if circles:
        for i in range(scenario.n_agents):
            ax.text(*states[i, 0, :2], "S", fontsize=7, ha="center", va="center")
            ax.text(*states[i, -1, :2], "F", fontsize=7, ha="center", va="center")


def _obstacles(ax, scenario: Scenario) -> None:
    for c, r, need in zip(scenario.obstacle_centers, scenario.obstacle_radii, scenario.obstacle_separation, strict=True):
        ax.add_patch(plt.Circle(c[:2], r, color="red", alpha=0.6))
        ax.add_patch(plt.Circle(c[:2], need - scenario.agent_radius, fill=False, color="red", ls="--", lw=0.8))


def equal_limits(points: np.ndarray, margin: float) -> np.ndarray:
    """Axis limits (3, 2) of one cube holding `points` (..., 3) with `margin` around them: equal scales on
    every axis, so a planar plan's flat axis spans the plan's own extent rather than its rounding noise."""
    pts = points.reshape(-1, 3)
    low, high = pts.min(axis=0), pts.max(axis=0)
    half = (high - low).max() / 2 + margin
    center = (low + high) / 2
    return np.stack([center - half, center + half], axis=1)


def _paths_3d(ax3, scenario: Scenario, states: np.ndarray, guess_states: np.ndarray | None) -> None:
    colors = plt.cm.tab10(np.arange(scenario.n_agents) % 10)
    for i in range(scenario.n_agents):
        p = states[i, :, :3]
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], color=colors[i])
        ax3.scatter(*p[0], color=colors[i], marker="o", s=12)
        ax3.scatter(*p[-1], color=colors[i], marker="s", s=12)
        if guess_states is not None:
            g = guess_states[i, :, :3]
            ax3.plot(g[:, 0], g[:, 1], g[:, 2], "--", color=colors[i], lw=0.8)
    shown = states[..., :3] if guess_states is None else np.concatenate([states[..., :3], guess_states[..., :3]])
    lims = equal_limits(shown, scenario.agent_radius)  # a safety radius around the paths, as in the x-y panel
    ax3.set_xlim(*lims[0])
    ax3.set_ylim(*lims[1])
    ax3.set_zlim(*lims[2])
    ax3.set_box_aspect((1, 1, 1))
    ax3.set_xlabel("x")
    ax3.set_ylabel("y")
    ax3.set_zlabel("z")


def plot_plan(scenario: Scenario, states: np.ndarray, guess_states: np.ndarray | None = None, title: str = "") -> Figure:
    """Figure of states (N, T+1, nx): solid paths with safety circles; the guess (same shape) dashed."""
    if scenario.dim == 2:
        fig, ax = plt.subplots(figsize=(6, 6))
        _obstacles(ax, scenario)
        if guess_states is not None:
            _paths_2d(ax, scenario, guess_states, "--", "guess", circles=False)
        _paths_2d(ax, scenario, states, "-o", "plan", circles=True)
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.legend(loc="best", fontsize=8)
    else:
        fig = plt.figure(figsize=(11, 5))
        ax = fig.add_subplot(1, 2, 1)
        ax3 = fig.add_subplot(1, 2, 2, projection="3d")
        _obstacles(ax, scenario)
        if guess_states is not None:
            _paths_2d(ax, scenario, guess_states, "--", "guess", circles=False)
        _paths_2d(ax, scenario, states, "-", "plan", circles=True)
        ax.plot([0], [0], "k*", ms=10, label="chief")
        ax.set_aspect("equal")
        ax.set_xlabel("x radial")
        ax.set_ylabel("y along-track")
        ax.legend(loc="best", fontsize=8)
        _paths_3d(ax3, scenario, states, guess_states)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_plan_png(path, scenario: Scenario, states: np.ndarray, guess_states: np.ndarray | None = None,
                  title: str = "") -> None:
    fig = plot_plan(scenario, states, guess_states, title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
