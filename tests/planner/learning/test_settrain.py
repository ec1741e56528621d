"""Training of the general model on class_data's records: a loadable model whose card tells what it was trained
on and how, its validation score recomputed from the numpy model, and `planner train-general`'s errors."""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest

pytest.importorskip("torch")

from planner.cli import main  # noqa: E402
from planner.learning import class_data, setdomain, setmodel, settrain  # noqa: E402
from planner.learning.distribution import sample_class  # noqa: E402
from planner.learning.splits import TEST, TRAIN, VAL, split_of  # noqa: E402
from planner.scenario import Limits, Scenario  # noqa: E402
from tests.cases import cli_exit  # noqa: E402

SMALL = {"epochs": 2, "threads": 1, "hidden": 16, "heads": 4, "layers": 1, "candidates": 2, "patience": 5}
DOMAIN_SEEDS = 200  # the card's domain from fewer draws than the default: the same code, a quicker test


def _seeds(count: int) -> list[int]:
    """Seeds of di2d scenarios of at most three agents and one obstacle: each refined in milliseconds."""
    return [s for s in range(400) if (sc := sample_class("di2d", s)).n_agents <= 3 and sc.n_obstacles <= 1][:count]


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """Twenty di2d records as class_data's workers write them."""
    out = tmp_path_factory.mktemp("di2d")
    for seed in _seeds(20):
        class_data.write_record(out / f"{class_data.record_name('di2d', seed)}.npz", class_data.solve_record("di2d", seed))
    return out


@pytest.fixture
def quick_domain(monkeypatch):
    monkeypatch.setattr(setdomain, "class_domain", functools.partial(setdomain.class_domain, seeds=DOMAIN_SEEDS))


@pytest.fixture(scope="module")
def trained(records, tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(setdomain, "class_domain", functools.partial(setdomain.class_domain, seeds=DOMAIN_SEEDS))
        card = settrain.train("di2d", records, out, SMALL, command="planner train-general di2d ...")
    return out, card


def test_training_writes_a_loadable_model_whose_card_has_the_domain_data_and_loss_curve(records, trained):
    out, card = trained
    model = setmodel.load(out)
    assert json.loads((out / setmodel.CARD).read_text()) == card == model.card
    assert card["class"] == "di2d" and card["role"] == "general" and card["architecture"]["type"] == "set"
    assert {k: card["architecture"][k] for k in ("hidden", "heads", "layers", "candidates")} == {
        k: SMALL[k] for k in ("hidden", "heads", "layers", "candidates")}
    assert card["domain"] == setdomain.class_domain("di2d", DOMAIN_SEEDS)
    seeds = np.array(_seeds(20))
    assert card["data"]["records"] == 20
    assert card["data"]["feasible_used"] == {name: int((split_of(seeds) == k).sum())
                                             for name, k in (("train", TRAIN), ("val", VAL), ("test", TEST))}
    curve = card["training"]["loss_curve"]
    assert card["training"]["epochs_run"] == 2 and len(curve["train"]) == len(curve["val"]) == 2
    assert all(math.isfinite(v) for v in curve["train"] + curve["val"])
    assert math.isfinite(card["training"]["best_val"]) and card["training"]["best_val"] == pytest.approx(
        min(curve["val"]), rel=1e-5)
    assert card["architecture"]["parameters"] == sum(v.size for v in model.tensors.values())
    assert card["command"] == "planner train-general di2d ..."


def _score(model: setmodel.SetModel, rec: dict) -> float:
    """The loss's best-candidate score of one record, from the numpy model (settrain's docstring): per candidate,
    the agents' mean of MSE(u / u_max) + POSITION_WEIGHT MSE(position / d); the least over candidates."""
    scenario = Scenario.model_validate_json(rec["scenario"], context={"limits": Limits.unlimited()})
    states, controls = model.candidates(scenario)
    d = scenario.dim
    err_w = ((controls / scenario.u_max - rec["controls"] / scenario.u_max) ** 2).mean(axis=(-1, -2))
    err_p = (((states[..., :d] - rec["states"][..., :d]) / scenario.agent_separation) ** 2).mean(axis=(-1, -2))
    return float((err_w + settrain.POSITION_WEIGHT * err_p).mean(axis=1).min())


def test_the_cards_validation_score_is_the_numpy_models(records, trained):
    out, card = trained
    model = setmodel.load(out)
    val = [r for r in class_data.records(records, "di2d") if split_of(int(r["seed"])) == VAL]
    assert val
    assert np.mean([_score(model, r) for r in val]) == pytest.approx(card["training"]["best_val"], rel=1e-4)


def test_too_few_records_are_a_value_error_naming_the_folder(records, tmp_path):
    for path in sorted(records.iterdir())[:5]:
        (tmp_path / path.name).write_bytes(path.read_bytes())
    with pytest.raises(ValueError, match=rf"^{tmp_path}: \d+ training and \d+ validation records of class di2d: "
                                         r"too few to train$"):
        settrain.train("di2d", tmp_path, tmp_path / "model", SMALL)
    assert not (tmp_path / "model").exists()


def _cli(capsys, *argv: str) -> tuple[int, list[str]]:
    return cli_exit(capsys, "train-general", *argv)


@pytest.mark.parametrize(("argv", "message"), [
    (["di2d", "--data", "{empty}"], "{empty}: 0 training and 0 validation records of class di2d: too few to train"),
    (["di4d", "--data", "{data}"], "argument CLASS: invalid choice: 'di4d'"),
    (["di2d", "--data", "{data}", "--epochs", "0"], "epochs: expected at least 1, got 0"),
    (["di2d", "--data", "{data}", "--hidden", "30"], "hidden: expected a multiple of heads (4), got 30"),
    (["di2d", "--data", "{data}", "--epochs", "many"], "argument --epochs: invalid int value: 'many'"),
    (["di2d", "--out", "{out}"], "the following arguments are required: --data"),
])
def test_bad_arguments_are_one_line_and_exit_2(capsys, records, tmp_path, argv, message):
    where = {"empty": str(tmp_path / "empty"), "data": str(records), "out": str(tmp_path / "model")}
    argv = [a.format(**where) for a in argv] + ([] if "--out" in argv else ["--out", where["out"]])
    code, err = _cli(capsys, *argv)
    assert code == 2 and len(err) == 1 and message.format(**where) in err[0], err
    assert not (tmp_path / "model").exists()


def test_the_command_trains_and_prints_its_result(capsys, records, tmp_path, quick_domain):
    argv = ["di2d", "--data", str(records), "--out", str(tmp_path / "m"), "--epochs", "1", "--threads", "1",
            "--hidden", "8", "--layers", "1", "--candidates", "1"]
    assert main(["train-general", *argv]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["epochs_run"] == 1 and math.isfinite(printed["best_val"])
    card = setmodel.load(tmp_path / "m").card
    assert card["command"] == "planner train-general " + " ".join(argv)  # the command that re-creates it
