"""The general model's numpy inference: the torch network's arithmetic, candidates through the exact dynamics,
the knot interpolation and the frame. (The candidates' equivariance is tested through planner.guesses, in
tests/planner/test_general_guess.py.)"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from planner.dynamics import discrete
from planner.learning import setmodel
from planner.learning.distribution import sample_class
from planner.learning.setmodel import Frame, knot_matrix, tokens
from planner.scenario import Scenario

torch = pytest.importorskip("torch")

from planner.learning.settrain import KNOTS, build_torch  # noqa: E402

ARCH = {"hidden": 32, "heads": 4, "layers": 2, "candidates": 3}  # not the defaults: the numpy pass reads the card


def _first(name: str, test) -> tuple[int, Scenario]:
    """The first seed of class `name` whose scenario passes `test`, and the scenario."""
    for seed in range(500):
        s = sample_class(name, seed)
        if test(s):
            return seed, s
    raise AssertionError(f"no {name} scenario in 500 seeds passes the test")


CASES = {  # a few agents each: the comparisons are exact, so size adds nothing but time
    "di2d with obstacles": ("di2d", lambda s: 3 <= s.n_agents <= 8 and s.n_obstacles >= 2),
    "di2d without obstacles": ("di2d", lambda s: 3 <= s.n_agents <= 8 and s.n_obstacles == 0),
    "di3d with obstacles": ("di3d", lambda s: 3 <= s.n_agents <= 8 and s.n_obstacles >= 1),
    "cwh": ("cwh", lambda s: 3 <= s.n_agents <= 8),
}


@functools.lru_cache
def _scenario(case: str) -> Scenario:
    return _first(*CASES[case])[1]


@functools.lru_cache
def _nets(name: str):
    """A torch set transformer of class `name` with random weights (every parameter, LayerNorms included, far
    from its initial value), and the same weights saved and loaded as a numpy SetModel."""
    import tempfile

    dim = 2 if name == "di2d" else 3
    knots = KNOTS[name]
    torch.manual_seed(3)
    net = build_torch(5 * dim + setmodel.N_GLOBAL, dim + 1 + setmodel.N_GLOBAL, dim, ARCH["hidden"], ARCH["heads"],
                      ARCH["layers"], ARCH["candidates"], knots)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    net.eval()
    card = {"name": f"{name}-test", "family": name, "class": name, "role": "general",
            "architecture": {"type": setmodel.ARCHITECTURE, **ARCH, "knots": knots, "nu": dim}}
    out = tempfile.mkdtemp(prefix="setmodel-")
    setmodel.save(out, {k: v.detach().numpy() for k, v in net.state_dict().items()}, card)
    return net, setmodel.load(out)


def _torch_knots(net, batch: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """The torch forward pass over scenarios padded into one batch: each scenario's knots (M, N, K, nu)."""
    n = max(len(a) for a, _ in batch)
    k = max(len(o) for _, o in batch)
    agents = np.zeros((len(batch), n, batch[0][0].shape[1]), np.float32)
    obstacles = np.zeros((len(batch), k, batch[0][1].shape[1]), np.float32)
    a_valid = np.zeros((len(batch), n), bool)
    o_valid = np.zeros((len(batch), k), bool)
    for i, (a, o) in enumerate(batch):
        agents[i, : len(a)], a_valid[i, : len(a)] = a, True
        obstacles[i, : len(o)], o_valid[i, : len(o)] = o, True
    with torch.no_grad():
        out = net(torch.tensor(agents), torch.tensor(a_valid), torch.tensor(obstacles), torch.tensor(o_valid))
    return [out[i, : len(a)].numpy().transpose(1, 0, 2, 3) for i, (a, _) in enumerate(batch)]


@pytest.mark.parametrize("case", CASES)
def test_the_numpy_forward_pass_is_the_torch_modules(case):
    scenario = _scenario(case)
    net, model = _nets(CASES[case][0])
    agents, obstacles = tokens(scenario)
    got = model.raw(agents, obstacles)
    (want,) = _torch_knots(net, [(agents, obstacles)])
    assert got.shape == (ARCH["candidates"], scenario.n_agents, KNOTS[CASES[case][0]], scenario.dim)
    assert np.abs(want).max() > 0.1  # a forward pass that does something
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * max(1.0, np.abs(want).max()))


def test_padding_in_a_torch_batch_changes_no_scenarios_output():
    """Training batches pad swarms and obstacle sets to the largest: the masks must make padding invisible."""
    net, model = _nets("di2d")
    with_obstacles, without = _scenario("di2d with obstacles"), _scenario("di2d without obstacles")
    batch = [tokens(with_obstacles), tokens(without)]
    for (agents, obstacles), want in zip(batch, _torch_knots(net, batch), strict=True):
        np.testing.assert_allclose(model.raw(agents, obstacles), want, rtol=0, atol=1e-5 * max(1.0, np.abs(want).max()))


@pytest.mark.parametrize("case", CASES)
def test_every_candidate_meets_the_exact_dynamics_and_both_boundary_states(case):
    scenario = _scenario(case)
    _, model = _nets(CASES[case][0])
    states, controls = model.candidates(scenario)
    m, n, t = ARCH["candidates"], scenario.n_agents, scenario.horizon
    assert states.shape == (m, n, t + 1, scenario.nx) and controls.shape == (m, n, t, scenario.nu)
    a, b = discrete(scenario)  # the exact zero-order hold
    scale = np.abs(states).max()
    residual = states[:, :, 1:] - states[:, :, :-1] @ a.T - controls @ b.T  # x(T) = A x(T-1) + B u(T-1) included
    assert np.abs(residual).max() <= 1e-9 * scale
    np.testing.assert_array_equal(states[:, :, 0], np.broadcast_to(scenario.starts, (m, n, scenario.nx)))
    np.testing.assert_array_equal(states[:, :, -1], np.broadcast_to(scenario.goals, (m, n, scenario.nx)))
    assert not np.allclose(states[0], states[1])  # distinct candidates


def test_the_frame_is_dimensionless_and_undoes_itself():
    scenario = _scenario("cwh")
    frame = Frame.of(scenario)
    np.testing.assert_array_equal(frame.centre, np.zeros(3))  # CWH keeps the chief at the origin
    assert frame.length >= scenario.agent_separation and frame.dt == scenario.dt
    back = frame.states_out(frame.states_in(scenario.starts, 3), 3)
    np.testing.assert_allclose(back, scenario.starts, rtol=1e-12, atol=1e-12 * np.abs(scenario.starts).max())


@pytest.mark.parametrize(("horizon", "knots"), [(8, 20), (20, 20), (50, 20), (100, 50), (13, 5)])
def test_the_knot_matrix_is_a_partition_of_unity_exact_on_linear_functions_inside_the_knots(horizon, knots):
    m = knot_matrix(horizon, knots)
    assert m.shape == (horizon, knots) and (m >= 0).all()
    np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-12)
    at_knots, at_steps = (np.arange(knots) + 0.5) / knots, (np.arange(horizon) + 0.5) / horizon
    f = lambda s: 2.0 - 3.0 * s  # noqa: E731
    inside = (at_steps >= at_knots[0]) & (at_steps <= at_knots[-1])
    np.testing.assert_allclose((m @ f(at_knots))[inside], f(at_steps[inside]), atol=1e-12)
    np.testing.assert_allclose((m @ f(at_knots))[at_steps < at_knots[0]], f(at_knots[0]), atol=1e-12)  # held
    np.testing.assert_allclose((m @ f(at_knots))[at_steps > at_knots[-1]], f(at_knots[-1]), atol=1e-12)


def test_only_a_set_models_folder_loads_as_one(tmp_path):
    from planner.guesses import DEFAULT_MODEL_DIR

    _, model = _nets("cwh")
    assert setmodel.is_set_model(model.path) and model.model_class == "cwh"
    mlp = DEFAULT_MODEL_DIR / "di2d-1"  # a shipped family model (an MLP)
    assert not setmodel.is_set_model(mlp) and not setmodel.is_set_model(tmp_path)
    with pytest.raises(ValueError, match="not a general"):
        setmodel.load(mlp)


@pytest.mark.parametrize("unit", setmodel.CONTROL_UNITS)
@pytest.mark.parametrize("case", ["di2d with obstacles", "cwh"])
def test_a_zero_output_is_the_minimum_energy_transfer_in_either_control_unit(case, unit):
    # w = 0 leaves only u_me: the least-norm controls that reach every goal (closed form: pinv of the map u -> x(T))
    from planner.dynamics import horizon_maps

    s = _scenario(case)
    zero = np.zeros((1, s.n_agents, 7, s.nu))
    states, controls = setmodel.dynamics_layer(s, Frame.of(s), zero, unit)
    maps = horizon_maps(s)
    expected = maps.min_energy(s.starts, s.goals).reshape(s.n_agents, s.horizon, s.nu)
    np.testing.assert_allclose(controls[0], expected, rtol=1e-7, atol=1e-12 * s.u_max)
    np.testing.assert_array_equal(states[0, :, -1], s.goals)


def test_the_min_energy_control_unit_is_the_rms_of_the_minimum_energy_controls_in_frame_units():
    from planner.dynamics import horizon_maps

    s = _scenario("cwh")
    frame = Frame.of(s)
    u_me = horizon_maps(s).min_energy(s.starts, s.goals)  # scenario units
    rms = float(np.sqrt((u_me**2).mean())) * s.dt**2 / frame.length
    assert setmodel.control_unit(s, frame, "min_energy") == pytest.approx(rms, rel=1e-9)
    assert setmodel.control_unit(s, frame, "u_max") == pytest.approx(s.u_max * s.dt**2 / frame.length, rel=1e-12)
    with pytest.raises(ValueError, match="control unit"):
        setmodel.control_unit(s, frame, "watts")
