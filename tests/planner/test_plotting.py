"""Plan figures render to PNG for 2-D, 3-D and CWH plans."""

import io

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.image import imread

from planner import guess, sample
from planner.guesses import interpolation, min_energy
from planner.plotting import plot_plan, save_plan_png

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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
    plan_lines = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-"]
    assert len(plan_lines) == head_on_swap.n_agents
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
