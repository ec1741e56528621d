"""The model card (card.json beside model.safetensors): what a model is, what it was trained on, how it scores.

`model_card` writes the description at training time, with the model's domain (the ranges of its family's
sampler, `planner.learning.domain`: `guess` serves only scenarios inside them); `annotate` records the model's
metrics on its family's committed test split, which the tests check the shipped weights against;
`annotate_domains` (re)writes the domains of existing cards. `annotate_all` and `annotate_domains` walk the
family models only: a general (set) model's card carries its class's domain (`planner.learning.setdomain`,
written by `planner.learning.settrain`), and its metrics on its class's committed test split are recorded by
`planner.learning.setsplit.annotate`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from planner.guesses import DEFAULT_MODEL_DIR
from planner.learning import datagen
from planner.learning.domain import DOMAIN_SEEDS, family_domain
from planner.learning.evaluation import evaluate_split
from planner.learning.features import feature_layout
from planner.learning.model import CARD, load
from planner.learning.setmodel import is_set_model
from planner.learning.splits import SPLIT, TEST_SPLIT_DIR, load_test_split

LOSS_CURVE_DIGITS = 6  # rounding of the per-epoch losses stored in the card


def _loss_text(output: str, fuel_weight: float) -> str:
    if output == "states":
        return "MSE of the standardized targets (positions and velocities)"
    return ("MSE of the standardized interior states (positions and velocities) + MSE of the standardized "
            "controls, through the fixed dynamics layer u = u_me + P delta, x = rollout(u)"
            + (f" + {fuel_weight} * mean|u| / mean|u_gt|" if fuel_weight else ""))


def _io_sections(sig: dict, options: dict, n_in: int, n_out: int) -> dict:
    n, dim, t = sig["n_agents"], sig["dim"], sig["horizon"]
    per_agent = options["structure"] == "per_agent"
    return {
        "features": {
            "size": n_in,
            "layout": "per agent: start pos, start vel, start acc (0), goal pos, goal vel, goal acc (0); "
            "then per obstacle: center, radius",
            "names": feature_layout(1 if per_agent else n, dim, 0 if per_agent else sig["n_obstacles"]),
        },
        "targets": {
            "size": n_out,
            "layout": f"[{'1 (each agent)' if per_agent else n} agent][t=1..{t - 1}][state: "
            f"{dim} positions then {dim} velocities], row-major; t=0 and t={t} pinned to the boundary states",
            "residual_of": options["residual"],
            "output": options["output"],
            "loss": _loss_text(options["output"], options["fuel_weight"]),
        },
    }


def _training_section(options: dict, hist: dict) -> dict:
    keys = ("lr", "batch_size", "max_epochs", "patience", "weight_decay", "seed", "threads", "fuel_weight")
    return {
        "optimizer": "adam", **{k: options[k] for k in keys},
        "epochs": hist["epochs"], "best_epoch": hist["best_epoch"], "stopped": hist["stopped"],
        "best_val_loss": hist["best_val"], "train_s": hist["train_s"],
        "loss_curve": {"train": [round(v, LOSS_CURVE_DIGITS) for v in hist["train"]],
                       "val": [round(v, LOSS_CURVE_DIGITS) for v in hist["val"]]},
    }


def _data_section(options: dict, reports: list[dict], dataset_size: int, sizes: dict) -> dict:
    own_data = options["own_data"]
    return {
        "sources": reports,
        "accept_policy": options["policy"],
        "limit": options["limit"],
        "dataset_size": dataset_size,
        "split": {"fractions": list(SPLIT) if own_data == "split" else "own data: test only; extra data: "
                  "train/val by hash (its test hash-split unused)",
                  "by": "hash of scenario seed (planner.learning.splits.split_of)", **sizes},
        "own_data": own_data,
    }


def model_card(family: str, sig: dict, options: dict, shapes: dict, norm: dict, hist: dict, data: dict) -> dict:
    """The card of a freshly trained model. options: the training arguments (name, role, hidden, dropout,
    residual, structure, output, optimizer settings, policy, limit, own_data, command); shapes: n_in, n_out,
    n_linear, parameters; norm: the standardization arrays; hist: `fit`'s history; data: reports, size, sizes."""
    return {
        "name": options["name"],
        "family": family,
        "role": options["role"],
        "signature": sig,
        "agents": sig["n_agents"],
        "horizon": sig["horizon"],
        "dimensions": sig["dim"],
        "architecture": {
            "type": "mlp", "structure": options["structure"], "hidden": list(options["hidden"]),
            "n_linear": shapes["n_linear"], "activation": "relu", "dropout": options["dropout"],
            "residual": options["residual"], "output": options["output"], "parameters": shapes["parameters"],
        },
        **_io_sections(sig, options, shapes["n_in"], shapes["n_out"]),
        "normalization": {
            "inputs": "x_std = (x - norm.x_mean) / norm.x_std (tensors in model.safetensors; std 1 for constants)",
            "outputs": "y = y_std * norm.y_std + norm.y_mean",
            "x_std_range": [float(norm["x_std"].min()), float(norm["x_std"].max())],
            "y_std_range": [float(norm["y_std"].min()), float(norm["y_std"].max())],
        },
        "training": _training_section(options, hist),
        "data": _data_section(options, data["reports"], data["size"], data["sizes"]),
        "domain": family_domain(family),
        "code_version": datagen.git_commit(),
        "command": options["command"],
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def write_card(model_path: str | Path, card: dict) -> None:
    (Path(model_path) / CARD).write_text(json.dumps(card, indent=2) + "\n")


def _refresh_own_data(card: dict, model) -> None:
    """A family whose own data only ever tests the model: refresh its count and test metrics as it grows."""
    src = card["data"]["sources"][0]
    if Path(src["dir"]).exists():
        arrays, report = datagen.load(src["dir"], policy=card["data"]["accept_policy"])
        card["data"]["sources"][0] = {"family": src["family"], "dir": src["dir"], **report}
        card["data"]["dataset_size"] = int(len(arrays["seed"]))
        card["data"]["split"]["test"] = int(len(arrays["seed"]))
        card["metrics"]["test"] = evaluate_split(model, arrays)


def annotate(model_path: str | Path, split_path: str | Path | None = None) -> dict | None:
    """Record a model's metrics on its family's committed test split in its card (checked by the tests)."""
    model_path = Path(model_path)
    card = json.loads((model_path / CARD).read_text())
    path = Path(split_path or TEST_SPLIT_DIR / f"{card['family']}.npz")
    if not path.exists():
        return None
    split = load_test_split(card["family"], path)
    model = load(model_path)
    if card["data"].get("own_data") == "test":
        _refresh_own_data(card, model)
    got = evaluate_split(model, {k: split[k] for k in ("features", "states", "fuel")})
    got["split_file"] = f"tests/data/{path.name}"
    got["seeds"] = [int(split["seed"][0]), int(split["seed"][-1])]
    card["metrics"]["committed_test_split"] = got
    write_card(model_path, card)
    return got


def _family_cards(model_dir: str | Path) -> list[Path]:
    """The card paths of the family models under model_dir (general models left out)."""
    return [path for path in sorted(Path(model_dir).glob(f"*/{CARD}")) if not is_set_model(path.parent)]


def annotate_all(model_dir: str | Path = DEFAULT_MODEL_DIR) -> None:
    for card in _family_cards(model_dir):
        annotate(card.parent)


def annotate_domains(model_dir: str | Path = DEFAULT_MODEL_DIR, seeds: int = DOMAIN_SEEDS) -> dict[str, dict]:
    """Write each family model's `domain` (its family's, `family_domain`) into its card under model_dir, keeping
    every other field; returns {model name: domain}. Re-creates the shipped cards' domains:
    `python -c "from planner.learning.card import annotate_domains; annotate_domains()"`."""
    domains: dict[str, dict] = {}
    written = {}
    for path in _family_cards(model_dir):
        card = json.loads(path.read_text())
        if card["family"] not in domains:
            domains[card["family"]] = family_domain(card["family"], seeds)
        card["domain"] = domains[card["family"]]
        write_card(path.parent, card)
        written[card["name"]] = card["domain"]
    return written
