"""Training: a smoke run end to end (data -> card -> numpy model), determinism, and the `train` extra's check."""

import importlib.util
import json

import numpy as np
import pytest

from planner.families import sample
from planner.learning import datagen
from planner.learning.dataset import loss_scale, prepare
from planner.learning.domain import family_domain
from planner.learning.extras import require_train_extra
from planner.learning.features import control_maps, signature
from planner.learning.model import load
from planner.learning.splits import TEST, TRAIN, VAL, split_of


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """Fourteen solved di2d-1 instances (enough for all three splits)."""
    pytest.importorskip("tqdm")  # datagen's progress bar: the train extra
    out = tmp_path_factory.mktemp("data") / "di2d-1"
    datagen.run("di2d-1", 14, seed=0, out_dir=out, workers=1, shard_size=7, progress=False)
    return out


def _train(tiny_data, out, **kw):
    from planner.learning.train import train

    options = dict(hidden=(8,), max_epochs=3, patience=2, threads=1, batch_size=4, save_model=True)
    return train("di2d-1", tiny_data, out, **{**options, **kw})


def test_training_writes_a_model_whose_card_matches_its_weights(tiny_data, tmp_path):
    pytest.importorskip("torch")
    card = _train(tiny_data, tmp_path / "m", output="controls", fuel_weight=0.5)
    m = load(tmp_path / "m")
    arrays, _ = datagen.load(tiny_data, policy="near")
    assert card["family"] == "di2d-1" and card["architecture"]["residual"] == "min_energy"
    assert card["architecture"]["parameters"] == sum(w.size + b.size for w, b in m.weights)
    assert card["features"]["size"] == m.x_mean.size == arrays["features"].shape[1]
    assert card["training"]["epochs"] <= 3 and len(card["training"]["loss_curve"]["val"]) == card["training"]["epochs"]
    split = split_of(arrays["seed"])
    assert {k: card["data"]["split"][k] for k in ("train", "val", "test")} == {
        "train": int((split == TRAIN).sum()), "val": int((split == VAL).sum()), "test": int((split == TEST).sum())}
    assert "committed_test_split" in card["metrics"], "annotated against tests/data/di2d-1.npz"
    assert card["domain"] == family_domain("di2d-1")  # the ranges its guesses are served in
    states, controls = m.predict(arrays["features"][:2])
    np.testing.assert_allclose(states[:, :, -1], arrays["states"][:2, :, -1], atol=1e-9)
    assert json.loads((tmp_path / "m" / "card.json").read_text()) == card


def test_training_is_deterministic_for_a_seed(tiny_data, tmp_path):
    pytest.importorskip("torch")
    from safetensors.numpy import load_file

    a = _train(tiny_data, tmp_path / "a", seed=1)
    b = _train(tiny_data, tmp_path / "b", seed=1)
    ta, tb = load_file(str(tmp_path / "a" / "model.safetensors")), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(np.array_equal(ta[k], tb[k]) for k in ta)
    assert a["training"]["loss_curve"] == b["training"]["loss_curve"]


def test_too_little_data_is_refused(tiny_data, tmp_path):
    pytest.importorskip("torch")
    with pytest.raises(ValueError, match="only 3 accepted"):
        _train(tiny_data, tmp_path / "x", limit=3)
    with pytest.raises(ValueError, match="per_agent needs an obstacle-free family"):
        _train(tiny_data, tmp_path / "y", structure="per_agent")


def test_controls_targets_are_the_change_from_the_minimum_energy_controls(tiny_data):
    arrays, _ = datagen.load(tiny_data, policy="near")
    sig = signature(sample("di2d-1", int(arrays["seed"][0])))
    y, aux = prepare(arrays, sig, "min_energy", "controls")
    k_me = control_maps(sig)[0]
    x0, xt = arrays["states"][:, 0, 0], arrays["states"][:, 0, -1]
    u_me = np.concatenate([x0, xt], axis=-1) @ k_me.T
    np.testing.assert_allclose(y, arrays["controls"].reshape(len(y), -1) - u_me, atol=1e-12)
    np.testing.assert_allclose(aux["u_me"][:, 0], u_me, atol=1e-12)


def test_loss_scale_floors_constant_quantities():
    rows = np.zeros((5, 2 * 4))  # 2 steps of a 2-D state: (x, y, vx, vy)
    rows[:, 0] = np.arange(5.0)  # only x varies
    std = loss_scale(rows, width=4, dim=2)
    assert std[0] == pytest.approx(np.std(np.arange(5.0)))
    assert std[1] == pytest.approx(1e-3 * std[0])  # y: floored at 1e-3 of the positions' largest std
    assert np.all(std > 0)


def test_missing_train_extra_is_one_clear_error(monkeypatch, capsys):
    from planner.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    with pytest.raises(ValueError, match=r"needs torch.*train extra"):
        require_train_extra("train")
    for argv in (["train", "di2d-1", "--data", "d", "--out", "o"], ["datagen", "di2d-1", "--n", "1", "--out", "o"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: planner ") and "pip install 'swarm-planner[train]'" in err[0]
