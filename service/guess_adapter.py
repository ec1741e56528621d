"""Adapter between the service and the library's initial guess; nothing here plans.

When `planner.guess` has `guess(...)` (the learned MLP guess, with its own interpolation fallback for
scenarios no model covers), it is used; otherwise `planner.guess.interpolation`, reported as
``source: "interpolation"``. Models are loaded once at startup (`planner.guess.load_models(model_dir)`).
The library's guess is called with ``model_dir=`` or ``models=``, whichever its signature takes.
"""

from __future__ import annotations

import inspect
import sys
import time
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

import planner.guess  # noqa: F401  (the module; `planner.guess` the attribute is the public function)
from planner.metrics import Metrics, evaluate
from planner.scenario import Scenario

library_guess = sys.modules["planner.guess"]

INTERPOLATION_CARD = {
    "name": "interpolation",
    "family": "all",
    "role": "fallback",
    "description": "straight line from start to goal, least-squares controls (planner.guess.interpolation); "
    "used for scenarios that no loaded model covers",
}


@dataclass
class LoadedModels:
    """What the service loaded; `handle` is whatever the library's load_models returned."""

    source: str  # "mlp" when a learned guess is available, else "interpolation"
    model_dir: str
    handle: Any = None
    cards: list[dict[str, Any]] = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(self.cards)


def _guess_fn():
    return getattr(library_guess, "guess", None)


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return {k: _jsonable(v) for k, v in asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    return obj


def _cards(model_dir: str, handle: Any) -> list[dict[str, Any]]:
    infos = getattr(library_guess, "model_infos", None)
    if infos is not None:
        return [_jsonable(i) for i in infos(model_dir)]
    out = []
    for m in handle or []:
        card = getattr(m, "card", None)
        out.append({"name": getattr(m, "name", str(m)), "family": getattr(m, "family", None),
                    "card": _jsonable(card) if card is not None else None})
    return out


def load_models(model_dir: str | Path) -> LoadedModels:
    """Load the guess models once; raises if the library's loader fails (the service is then not ready)."""
    model_dir = str(model_dir)
    if _guess_fn() is None:
        return LoadedModels(source="interpolation", model_dir=model_dir, cards=[INTERPOLATION_CARD])
    loader = getattr(library_guess, "load_models", None)
    handle = loader(model_dir) if loader is not None else None
    return LoadedModels(source="mlp", model_dir=model_dir, handle=handle, cards=_cards(model_dir, handle))


def _call_library(fn, scenario: Scenario, models: LoadedModels) -> Any:
    params = inspect.signature(fn).parameters
    if "model_dir" in params:
        return fn(scenario, model_dir=models.model_dir)
    if "models" in params:
        return fn(scenario, models=models.handle)
    return fn(scenario)


def make_guess(scenario: Scenario, models: LoadedModels | None) -> dict[str, Any]:
    """The instant trajectory: {"source", "states", "controls", "metrics", "latency_ms", ...} (numpy arrays)."""
    fn = _guess_fn()
    if fn is None or models is None or models.source != "mlp":
        t0 = time.perf_counter()
        states, controls = library_guess.interpolation(scenario)
        latency_ms = (time.perf_counter() - t0) * 1e3
        return {"source": "interpolation", "states": states, "controls": controls,
                "metrics": evaluate(scenario, states, controls).to_dict(), "latency_ms": latency_ms}
    t0 = time.perf_counter()
    result = _call_library(fn, scenario, models)
    elapsed_ms = (time.perf_counter() - t0) * 1e3
    if isinstance(result, tuple):  # (states, controls[, source])
        states, controls = np.asarray(result[0], float), np.asarray(result[1], float)
        out = {"source": result[2] if len(result) > 2 else "mlp", "latency_ms": elapsed_ms}
        metrics: Any = None
    else:  # planner.guess.Guess
        states, controls = np.asarray(result.states, float), np.asarray(result.controls, float)
        out = {"source": result.source, "latency_ms": float(getattr(result, "latency_ms", elapsed_ms))}
        for key in ("family", "model", "message"):
            if hasattr(result, key):
                out[key] = getattr(result, key)
        metrics = getattr(result, "metrics", None)
    if metrics is None:
        metrics = evaluate(scenario, states, controls)
    out.update(states=states, controls=controls,
               metrics=metrics.to_dict() if isinstance(metrics, Metrics) else metrics)
    return out
