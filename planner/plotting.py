"""Plan figures in the style of the paper: 2-D paths with safety circles (Fig. 3, 4); CWH x-y and 3-D (Fig. 1, 6)."""

from __future__ import annotations

import functools

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.markers import MarkerStyle  # noqa: E402
from matplotlib.path import Path  # noqa: E402
from matplotlib.textpath import TextPath  # noqa: E402

from planner.scenario import Scenario  # noqa: E402

LABEL_SIZE_PT = 7  # font size of the S and F at each start and finish: small beside the safety circles
COLOURS = 10  # tab10's colours, one per agent, repeating every ten agents


def _agent_colors(n_agents: int) -> np.ndarray:
    """RGBA (N, 4): agent i in tab10's colour i mod 10."""
    return plt.cm.tab10(np.arange(n_agents) % COLOURS)


def _colour_groups(paths: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """paths (N, T+1, d) as one polyline per colour: (colour index, (points, d)), the paths of the agents of that
    colour joined by a row of NaN, which ends one path and starts the next. One artist per colour instead of one
    per agent keeps a swarm's figure a few artists at any N; up to ten agents each group is one agent."""
    n, _, dim = paths.shape
    gap = np.full((n, 1, dim), np.nan)
    joined = np.concatenate([paths, gap], axis=1)
    return [(k, joined[k::COLOURS].reshape(-1, dim)[:-1]) for k in range(min(n, COLOURS))]


def _safety_circles(ax, points: np.ndarray, colors: np.ndarray, radius: float) -> None:
    """One outlined circle of `radius` (data units) around each point (M, 2), in colours (M, 4), as a single
    collection."""
    ax.add_collection(EllipseCollection(2 * radius, 2 * radius, 0.0, units="xy", offsets=points,
                                        offset_transform=ax.transData, facecolors="none", edgecolors=colors,
                                        linewidths=0.4, alpha=0.5))
    # A collection counts by its centres alone where a circle patch counts by its outline: in the axes' data
    # limits and in the "best" legend place, which keeps clear of the circles. An invisible line through each
    # circle's four extreme points (NaN between circles) gives both the circles' extents, at four points a
    # circle where the patch's whole outline path would weigh on the legend search at every draw.
    extremes = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [np.nan, np.nan]]) * radius
    marks = (points[:, None, :] + extremes[None]).reshape(-1, 2)
    ax.plot(marks[:, 0], marks[:, 1], visible=False)


@functools.cache
def _letter_outline(letter: str) -> tuple[np.ndarray, np.ndarray, float]:
    """The outline (vertices, codes) of `letter` placed as a LABEL_SIZE_PT text label centred on (0, 0) would
    be, and the scatter size (points^2) that draws it at that font size; built once per letter."""
    glyph = TextPath((0, 0), letter, size=LABEL_SIZE_PT)
    ink = glyph.get_extents()
    line = TextPath((0, 0), "lp", size=LABEL_SIZE_PT).get_extents()  # the line box a text centres vertically
    vertices = glyph.vertices - [(ink.x0 + ink.x1) / 2, (line.y0 + line.y1) / 2]
    # A path marker is scaled to span its size across its largest coordinate: that span, squared, is the size.
    return vertices, glyph.codes, float(2 * np.abs(vertices).max()) ** 2


def _letter_marker(letter: str) -> tuple[MarkerStyle, float]:
    """`letter` as a scatter marker and its size: one scatter labels every agent's start (or finish) where a
    text per agent would cost a layout each."""
    vertices, codes, size = _letter_outline(letter)
    return MarkerStyle(Path(vertices, codes)), size


def _paths_2d(ax, scenario: Scenario, states: np.ndarray, style: str, label: str, circles: bool) -> None:
    colors = _agent_colors(scenario.n_agents)
    paths = states[..., :2]
    for k, polyline in _colour_groups(paths):
        ax.plot(polyline[:, 0], polyline[:, 1], style, color=colors[k], lw=1.2, label=label if k == 0 else None)
    if circles:
        steps = paths.shape[1]
        _safety_circles(ax, paths.reshape(-1, 2), np.repeat(colors, steps, axis=0), scenario.agent_radius)
        for letter, points in (("S", paths[:, 0]), ("F", paths[:, -1])):
            marker, size = _letter_marker(letter)
            ax.scatter(points[:, 0], points[:, 1], marker=marker, s=size, color=plt.rcParams["text.color"],
                       linewidths=0, zorder=plt.Text.zorder)  # above the paths, where text is drawn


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
    colors = _agent_colors(scenario.n_agents)
    paths = states[..., :3]
    for k, polyline in _colour_groups(paths):
        ax3.plot(*polyline.T, color=colors[k])
    # Without depth shading: each start and goal keeps its agent's colour, as a lone point's marker would.
    ax3.scatter(*paths[:, 0].T, color=colors, marker="o", s=12, depthshade=False)
    ax3.scatter(*paths[:, -1].T, color=colors, marker="s", s=12, depthshade=False)
    if guess_states is not None:
        for k, polyline in _colour_groups(guess_states[..., :3]):
            ax3.plot(*polyline.T, "--", color=colors[k], lw=0.8)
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
