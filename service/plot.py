"""PNG of a plan: the guess dashed, the refined paths solid, safety circles (Agg backend, no pyplot).

Uses `planner.plotting.plot_plan(scenario, states, ax=None, guess_states=None)` once the library has it;
until then the minimal renderer below. Swap by deleting `_fallback_figure`.
"""

from __future__ import annotations

import io
import threading

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from planner.scenario import Scenario  # noqa: E402

_lock = threading.Lock()  # matplotlib's global state (font cache, rcParams) is not thread-safe


def _library_plot():
    try:
        from planner import plotting
    except ImportError:
        return None
    return getattr(plotting, "plot_plan", None)


def _fallback_figure(scenario: Scenario, states: np.ndarray | None, guess_states: np.ndarray | None) -> Figure:
    fig = Figure(figsize=(6, 6), dpi=100)
    ax = fig.add_subplot()
    colors = matplotlib.colormaps["tab10"]
    for i in range(scenario.n_agents):
        c = colors(i % 10)
        if guess_states is not None:
            g = guess_states[i]
            ax.plot(g[:, 0], g[:, 1], "--", color=c, lw=1, alpha=0.7, label="guess" if i == 0 else None)
        if states is not None:
            s = states[i]
            ax.plot(s[:, 0], s[:, 1], "-", color=c, lw=1.6, label="refined" if i == 0 else None)
        for point in (scenario.starts[i], scenario.goals[i]):
            ax.add_patch(Circle((point[0], point[1]), scenario.agent_radius, fill=False, color=c, lw=0.8))
    for m in range(scenario.n_obstacles):
        center = scenario.obstacle_centers[m]
        ax.add_patch(Circle((center[0], center[1]), scenario.obstacle_radii[m], color="0.35", alpha=0.6))
        ax.add_patch(Circle((center[0], center[1]), float(scenario.obstacle_separation[m]), fill=False,
                            color="0.35", ls=":", lw=0.8))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"{scenario.n_agents} agents, T = {scenario.horizon}: guess dashed, refined solid")
    if states is not None or guess_states is not None:
        ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return fig


def render_png(scenario: Scenario, states: np.ndarray | None, guess_states: np.ndarray | None) -> bytes:
    """PNG bytes; `states` is the refined plan (None until it exists), `guess_states` the guess."""
    with _lock:
        plot_plan = _library_plot()
        if plot_plan is not None:
            main = states if states is not None else guess_states
            fig = plot_plan(scenario, main, guess_states=guess_states if states is not None else None)
        else:
            fig = _fallback_figure(scenario, states, guess_states)
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        if plot_plan is not None:  # the library may use pyplot, which keeps figures alive until closed
            import matplotlib.pyplot as plt

            plt.close(fig)
        return buf.getvalue()
