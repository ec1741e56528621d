"""The service's side of the library's initial guess: load the models once, guess, and encode the guess.

`planner.guesses` does the work (model choice within each card's domain, numpy inference, the comparison
with the straight line by the exact metrics, and the straight-line fallback, with its `reason`). The only
case handled here is a model folder that failed to load at startup: the service is then not ready, and
guesses are the straight line.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from planner import Guess, Scenario, evaluate, guess
from planner.guesses import interpolation, model_infos
from planner.learning.model import CARD, WEIGHTS

MLP = "mlp"  # Guess.source of a network's guess
INTERPOLATION = "interpolation"  # Guess.source of the straight-line fallback
NOT_LOADED_REASON = "the guess models did not load"
NOT_LOADED = f"{NOT_LOADED_REASON}; straight-line interpolation"
log = logging.getLogger("service")

INTERPOLATION_CARD = {
    "name": INTERPOLATION,
    "family": "all",
    "role": "fallback",
    "description": "straight line from start to goal, least-squares controls (planner.guesses.interpolation); "
    "used for scenarios that no loaded model serves (none matches, or the scenario lies outside its domain) and "
    "where the network's plan is worse by the exact metrics",
}


@dataclass
class LoadedModels:
    """The models found in `model_dir` (cards without weights; the library caches the weights)."""

    model_dir: str
    cards: list[dict[str, Any]] = field(default_factory=list)
    source: str = MLP

    @property
    def count(self) -> int:
        return len(self.cards)

    @property
    def problem(self) -> str | None:
        """Why these models cannot serve guesses (the folder is missing, or holds no model), or None."""
        if self.cards:
            return None
        if not Path(self.model_dir).is_dir():
            return f"the model folder {self.model_dir} does not exist; every guess is the straight line"
        return (f"the model folder {self.model_dir} holds no model (no <name>/{CARD} beside its {WEIGHTS}); every "
                "guess is the straight line")


def load_models(model_dir: str | Path) -> LoadedModels:
    """Load the guess models once; raises if the library's loader fails (the service is then not ready). A
    folder without a model loads as no models, with a warning in the log (the service is then not ready)."""
    cards = [{**asdict(info), "path": str(info.path)} for info in model_infos(model_dir)]
    models = LoadedModels(model_dir=str(Path(model_dir).resolve()), cards=cards)
    if models.problem:
        log.warning("%s (PLANNER_MODEL_DIR)", models.problem)
    return models


def make_guess(scenario: Scenario, models: LoadedModels | None) -> Guess:
    """The instant trajectory: the library's guess, or the straight line when the models did not load."""
    if models is not None:
        return guess(scenario, model_dir=models.model_dir)
    t0 = time.perf_counter()
    states, controls = interpolation(scenario)
    latency_ms = (time.perf_counter() - t0) * 1e3
    return Guess(INTERPOLATION, None, None, states, controls, evaluate(scenario, states, controls), latency_ms,
                 NOT_LOADED, NOT_LOADED_REASON)


def guess_document(g: Guess) -> dict[str, Any]:
    """The JSON-ready guess section of an answer (numpy arrays, encoded by `service.jsonio`)."""
    return {"source": g.source, "states": g.states, "controls": g.controls, "metrics": g.metrics.to_dict(),
            "latency_ms": g.latency_ms, "family": g.family, "model": g.model, "message": g.message,
            "reason": g.reason}


def guess_from_document(scenario: Scenario, doc: dict[str, Any]) -> Guess:
    """A stored guess section back as a `Guess` (restart recovery); its metrics are recomputed."""
    states = np.asarray(doc["states"], dtype=float)
    controls = np.asarray(doc["controls"], dtype=float)
    return Guess(doc["source"], doc.get("family"), doc.get("model"), states, controls,
                 evaluate(scenario, states, controls), float(doc.get("latency_ms") or 0.0), doc.get("message") or "",
                 doc.get("reason") or "")
