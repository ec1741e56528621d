"""The numpy inference path: the forward pass against torch, the safetensors artifact, both output kinds."""

import json

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from planner.families import sample
from planner.guesses import DEFAULT_MODEL_DIR
from planner.learning.features import baseline_maps, baseline_states, control_maps, features, signature
from planner.learning.model import CARD, WEIGHTS, LoadedModel, load
from planner.metrics import evaluate


def _write_model(path, sig: dict, hidden: list[int], n_in: int, n_out: int, output: str, residual, seed: int = 0):
    """A model artifact with random weights and standardization, written without torch."""
    rng = np.random.default_rng(seed)
    sizes = [n_in, *hidden, n_out]
    tensors = {}
    for k, (i, o) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        tensors[f"layers.{k}.weight"] = rng.normal(scale=1 / np.sqrt(i), size=(o, i)).astype(np.float32)
        tensors[f"layers.{k}.bias"] = rng.normal(scale=0.1, size=o).astype(np.float32)
    tensors["norm.x_mean"] = rng.normal(size=n_in)
    tensors["norm.x_std"] = rng.uniform(0.5, 2.0, size=n_in)
    tensors["norm.y_mean"] = rng.normal(scale=0.01, size=n_out)
    tensors["norm.y_std"] = rng.uniform(0.001, 0.01, size=n_out)
    path.mkdir(parents=True)
    save_file(tensors, str(path / WEIGHTS))
    card = {"name": path.name, "family": "test", "role": "study", "signature": sig,
            "architecture": {"n_linear": len(sizes) - 1, "structure": "joint", "residual": residual, "output": output,
                             "hidden": hidden}}
    (path / CARD).write_text(json.dumps(card))
    return tensors


def test_numpy_forward_pass_is_the_mlp_written_out_by_hand(tmp_path):
    sc = sample("di2d-10", 0)
    sig = signature(sc)
    n_out = sc.n_agents * (sc.horizon - 1) * sc.nx
    t = _write_model(tmp_path / "m", sig, [7, 5], features(sc).size, n_out, "states", None)
    m = load(tmp_path / "m")
    x = np.stack([features(sample("di2d-10", s)) for s in range(3)])
    h = (x - t["norm.x_mean"]) / t["norm.x_std"]
    h = np.maximum(h @ t["layers.0.weight"].T.astype(np.float64) + t["layers.0.bias"], 0)
    h = np.maximum(h @ t["layers.1.weight"].T.astype(np.float64) + t["layers.1.bias"], 0)
    y = (h @ t["layers.2.weight"].T.astype(np.float64) + t["layers.2.bias"]) * t["norm.y_std"] + t["norm.y_mean"]
    np.testing.assert_allclose(m.forward(x), y, rtol=1e-4, atol=1e-6 * np.abs(y).max())


def test_numpy_forward_pass_equals_the_torch_module(tmp_path):
    torch = pytest.importorskip("torch")
    from planner.learning.model import build_torch, save

    sc = sample("pro-1", 0)
    n_in, n_out = features(sc).size, (sc.horizon - 1) * sc.nx
    torch.manual_seed(3)
    net = build_torch(n_in, n_out, [16, 8], dropout=0.5).eval()
    rng = np.random.default_rng(2)
    norm = {"x_mean": rng.normal(size=n_in), "x_std": rng.uniform(0.5, 2, n_in),
            "y_mean": rng.normal(size=n_out), "y_std": rng.uniform(0.5, 2, n_out)}
    card = {"name": "t", "family": "pro-1", "role": "study", "signature": signature(sc),
            "architecture": {"n_linear": 3, "structure": "joint", "residual": None, "output": "states"}}
    save(tmp_path / "t", net, norm, card)
    m = load(tmp_path / "t")
    x = np.stack([features(sample("pro-1", s)) for s in range(4)])
    with torch.inference_mode():
        z = torch.as_tensor(((x - norm["x_mean"]) / norm["x_std"]).astype(np.float32))
        want = net(z).numpy().astype(np.float64) * norm["y_std"] + norm["y_mean"]
    np.testing.assert_allclose(m.forward(x), want, rtol=1e-5, atol=1e-5)


def test_residual_states_model_adds_the_baseline_and_pins_the_boundary(tmp_path):
    sc = sample("di2d-1", 1)
    sig = signature(sc)
    _write_model(tmp_path / "r", sig, [6], features(sc).size, (sc.horizon - 1) * sc.nx, "states", "min_energy")
    m = load(tmp_path / "r")
    x = features(sc)[None]
    states, controls = m.predict(x)
    phi0, phit = baseline_maps(sig, "min_energy")
    base = baseline_states(sc.starts, sc.goals, phi0, phit)
    np.testing.assert_allclose(states[0, :, 1:-1], base[:, 1:-1] + m.forward(x).reshape(1, sc.horizon - 1, sc.nx))
    np.testing.assert_array_equal(states[0, :, 0], sc.starts)
    np.testing.assert_array_equal(states[0, :, -1], sc.goals)
    assert controls.shape == (1, sc.n_agents, sc.horizon, sc.nu)


@pytest.mark.parametrize("family", ["di2d-10", "pro-1"])
def test_controls_model_plans_obey_the_dynamics_and_reach_the_goal_exactly(tmp_path, family):
    """Whatever its weights, a dynamics-layer model's plan is a rollout that ends at x(T) = goal."""
    sc = sample(family, 2)
    sig = signature(sc)
    k_me = control_maps(sig)[0]
    _write_model(tmp_path / "c", sig, [9], features(sc).size, sc.n_agents * k_me.shape[0], "controls", "min_energy")
    m = load(tmp_path / "c")
    states, controls = m.predict(features(sc)[None])
    met = evaluate(sc, states[0], controls[0])
    assert met.relative_violations.dynamics < 1e-9
    assert met.relative_violations.boundary < 1e-8
    np.testing.assert_array_equal(states[0, :, -1], sc.goals)
    np.testing.assert_allclose(m.predict_states(features(sc)[None]), states)


def test_least_squares_controls_of_a_model_recover_exact_rollout_controls():
    m = load(DEFAULT_MODEL_DIR / "di2d-1-paper")
    sc = sample("di2d-1", 0)
    rng = np.random.default_rng(4)
    u = rng.uniform(-sc.u_max, sc.u_max, size=(sc.n_agents, sc.horizon, sc.nu))
    x = np.empty((sc.n_agents, sc.horizon + 1, sc.nx))
    x[:, 0] = sc.starts
    for t in range(sc.horizon):
        x[:, t + 1] = x[:, t] @ m.a.T + u[:, t] @ np.linalg.pinv(m.b_pinv).T
    np.testing.assert_allclose(m.controls(x), u, atol=1e-12)


def test_model_loads_without_code_execution():
    # the shipped MLPs (a general model's tensors are its set transformer's, loaded in test_setmodel)
    cards = [c for c in DEFAULT_MODEL_DIR.glob(f"*/{CARD}") if json.loads(c.read_text())["architecture"]["type"] == "mlp"]
    assert cards
    for card in cards:
        tensors = load_file(str(card.parent / WEIGHTS))
        assert all(k.startswith(("layers.", "norm.")) for k in tensors)


def test_loaded_model_is_numpy_only():
    m = load(DEFAULT_MODEL_DIR / "di2d-1")
    assert isinstance(m, LoadedModel)
    assert all(isinstance(w, np.ndarray) and w.dtype == np.float32 for pair in m.weights for w in pair)
