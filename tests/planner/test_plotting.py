"""Plan figures render to PNG for 2-D, 3-D and CWH plans."""

import io

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import EllipseCollection
from matplotlib.image import imread

from planner import guess, sample, sample_swarm
from planner.guesses import interpolation, min_energy
from planner.plotting import plot_plan, save_plan_png

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SWARM = 1000  # agents of the large swarm figures
COLOURS = 10  # tab10: agents share a colour, and a line, ten apart


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _render(tmp_path, scenario, states, guess_states=None, title=""):
    path = tmp_path / "plan.png"
    save_plan_png(path, scenario, states, guess_states, title)
    return path.read_bytes()


def _assert_drawn_png(data: bytes) -> None:
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 10_000  # paths, circles, axes and labels, not an empty canvas
    pixels = imread(io.BytesIO(data))
    assert pixels.shape[0] > 300 and pixels.shape[1] > 300
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 20  # many colours drawn


def test_a_2d_plan_with_an_obstacle_and_its_guess_renders(tmp_path):
    s = sample("di2d-1", 3)
    states, _ = min_energy(s)
    _assert_drawn_png(_render(tmp_path, s, states, interpolation(s)[0], title="di2d-1"))


def test_a_swarm_plan_renders(tmp_path):
    s = sample("di2d-10", 0)
    _assert_drawn_png(_render(tmp_path, s, guess(s).states))


def test_a_3d_double_integrator_plan_renders(tmp_path, di3d):
    _assert_drawn_png(_render(tmp_path, di3d, min_energy(di3d)[0], interpolation(di3d)[0]))


@pytest.mark.parametrize("family", ["pro-1", "pro-10"])
def test_a_cwh_plan_renders(tmp_path, family):
    s = sample(family, 1)
    g = guess(s)
    _assert_drawn_png(_render(tmp_path, s, g.states, interpolation(s)[0]))


def test_2d_figures_have_one_equal_aspect_panel_with_every_path(head_on_swap):
    states, _ = min_energy(head_on_swap)
    fig = plot_plan(head_on_swap, states, interpolation(head_on_swap)[0], title="swap")
    (ax,) = fig.axes
    assert ax.get_aspect() == 1.0
    assert fig._suptitle.get_text() == "swap"
    plan_lines = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-" and ln.get_visible()]
    assert len(plan_lines) == head_on_swap.n_agents  # one line per colour, and each agent of these two has its own
    np.testing.assert_allclose(plan_lines[0].get_xydata(), states[0, :, :2])
    assert ax.get_legend() is not None


def test_3d_figures_have_a_plane_and_a_3d_panel(single_cwh):
    states, _ = min_energy(single_cwh)
    fig = plot_plan(single_cwh, states)
    plane, space = fig.axes
    assert plane.get_xlabel() == "x radial" and plane.get_ylabel() == "y along-track"
    assert space.name == "3d" and space.get_zlabel() == "z"
    xs, ys, zs = space.get_lines()[0].get_data_3d()
    np.testing.assert_allclose(np.stack([xs, ys, zs], 1), states[0, :, :3])


@pytest.mark.parametrize("family", ["swarm-2d", "swarm-3d"])
def test_a_thousand_agent_swarm_plan_renders(tmp_path, family):
    s = sample_swarm(family, SWARM, 0)
    states = interpolation(s)[0]
    _assert_drawn_png(_render(tmp_path, s, states, states, title=family))


def test_a_swarm_figure_is_a_few_artists_drawing_every_agent():
    s = sample_swarm("swarm-2d", SWARM, 0)
    states = interpolation(s)[0]
    fig = plot_plan(s, states, states)
    (ax,) = fig.axes
    plan = [ln for ln in ax.get_lines() if ln.get_visible() and ln.get_marker() == "o"]
    assert len(plan) == COLOURS and len(ax.get_lines()) <= 2 * COLOURS + 1 and not ax.texts
    drawn = np.concatenate([ln.get_xydata() for ln in plan])
    drawn = drawn[~np.isnan(drawn).any(axis=1)]
    np.testing.assert_array_equal(np.unique(drawn, axis=0), np.unique(states[..., :2].reshape(-1, 2), axis=0))
    (circles,) = [c for c in ax.collections if isinstance(c, EllipseCollection)]
    np.testing.assert_array_equal(circles.get_offsets(), states[..., :2].reshape(-1, 2))  # a circle at every step
    low, high = states[..., :2].min(axis=(0, 1)), states[..., :2].max(axis=(0, 1))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < low[0] - s.agent_radius and y0 < low[1] - s.agent_radius  # the outermost circles inside the axes
    assert x1 > high[0] + s.agent_radius and y1 > high[1] + s.agent_radius
