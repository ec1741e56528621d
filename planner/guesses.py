"""Initial iterates for the refiner: the cold starts (straight line; minimum-energy transfer) and the learned (MLP) guess.

`guess(scenario)` picks the model whose family matches the scenario (dynamics, agent count, horizon, dt,
obstacle count), runs it, pins t=0 and t=T to the boundary states, derives controls consistent with the
predicted states (least squares on the dynamics) and reports the guess's own metrics. A scenario that no
model covers falls back to `interpolation`, and `Guess.source` says so. Models are loaded once per model
directory (`load_models`, cached); inference is a numpy forward pass (no torch at serving time).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.dynamics import discrete, horizon_maps
from planner.metrics import Metrics, evaluate
from planner.scenario import Scenario

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "models"  # package data: ships with the package


def interpolation(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Straight-line start: states (N, T+1, nx) interpolated linearly from start to goal,
    controls (N, T, nu) the least-squares fit of the dynamics to those states."""
    t = np.linspace(0.0, 1.0, scenario.horizon + 1)[None, :, None]
    states = scenario.starts[:, None, :] * (1 - t) + scenario.goals[:, None, :] * t
    return states, controls_from_states(scenario, states)


def min_energy(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-energy start: controls (N, T, nu) of least norm that reach every goal exactly, and their exact
    states (N, T+1, nx). Unlike the straight line it obeys the dynamics, though it may exceed u_max."""
    maps = horizon_maps(scenario)
    u = maps.min_energy(scenario.starts, scenario.goals)  # (N, T*nu)
    states = maps.states(scenario.starts, u).reshape(scenario.n_agents, scenario.horizon + 1, scenario.nx)
    return states, u.reshape(scenario.n_agents, scenario.horizon, scenario.nu)


def controls_from_states(scenario: Scenario, states: np.ndarray) -> np.ndarray:
    """Least-squares controls (N, T, nu) for states (N, T+1, nx): argmin |x(t+1) - A x(t) - B u|."""
    a, b = discrete(scenario)
    rhs = states[:, 1:] - states[:, :-1] @ a.T  # (N, T, nx)
    sol, *_ = np.linalg.lstsq(b, rhs.reshape(-1, scenario.nx).T, rcond=None)
    return sol.T.reshape(scenario.n_agents, scenario.horizon, scenario.nu)


@dataclass
class Guess:
    """An initial plan. source: "mlp" or "interpolation"; family/model: the model used (None on fallback);
    states (N, T+1, nx); controls (N, T, nu); metrics of the guess itself; latency_ms: compute time of the
    guess (features, network, boundary pinning, controls), excluding the metrics."""

    source: str
    family: str | None
    model: str | None
    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    latency_ms: float
    message: str = ""

    def to_dict(self) -> dict:
        return {
            "source": self.source,
            "family": self.family,
            "model": self.model,
            "latency_ms": self.latency_ms,
            "metrics": self.metrics.to_dict(),
            "message": self.message,
        }


@dataclass
class ModelInfo:
    """What the service lists at /v1/models: the card's metadata, without the weights."""

    name: str
    family: str
    role: str
    path: str
    signature: dict
    card: dict = field(repr=False)


_CACHE: dict[str, list] = {}
_LOCK = threading.Lock()
_THREADPOOLS = None


def single_thread():
    """Context manager that limits BLAS to one thread: one sample's small matmuls run 10x faster (and with far
    less jitter) than with a multi-threaded BLAS on a busy machine. A no-op without threadpoolctl."""
    global _THREADPOOLS
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - optional
        return contextlib.nullcontext()
    if _THREADPOOLS is None:
        _THREADPOOLS = ThreadpoolController()
    return _THREADPOOLS.limit(limits=1, user_api="blas")


def load_models(model_dir: str | Path | None = None, reload: bool = False) -> list:
    """All models under model_dir (each a folder with card.json + model.safetensors), loaded once and cached.

    Returns planner.learning.model.LoadedModel objects (`.name`, `.family`, `.card`, `.signature`), sorted
    so that a family's role "default" model comes first. Folders without a card are ignored.
    """
    from planner.learning.model import CARD, WEIGHTS, load

    root = Path(model_dir or DEFAULT_MODEL_DIR).resolve()
    key = str(root)
    with _LOCK:
        if reload or key not in _CACHE:
            models = []
            if root.is_dir():
                for card_path in sorted(root.glob(f"*/{CARD}")):
                    if (card_path.parent / WEIGHTS).exists():
                        models.append(load(card_path.parent))
            rank = {"default": 0, "baseline": 1, "study": 2}
            models.sort(key=lambda m: (m.family, rank.get(m.card.get("role"), 3), m.name))
            _CACHE[key] = models
        return _CACHE[key]


def model_infos(model_dir: str | Path | None = None) -> list[ModelInfo]:
    return [ModelInfo(m.name, m.family, m.card.get("role", "default"), m.path, m.signature, m.card)
            for m in load_models(model_dir)]


def find_model(scenario: Scenario, model_dir: str | Path | None = None, name: str | None = None):
    """The default model matching the scenario's signature (or the named one, if it matches); None if none."""
    from planner.learning.features import signature, signature_matches

    sig = signature(scenario)
    for m in load_models(model_dir):
        if name is not None and m.name != name:
            continue
        if name is None and m.card.get("role", "default") != "default":
            continue
        if signature_matches(m.signature, sig):
            return m
    return None


def guess(scenario: Scenario, model_dir: str | Path | None = None, model: str | None = None) -> Guess:
    """The learned guess for `scenario`, or the interpolation fallback when no model covers it."""
    from planner.learning.features import features

    m = find_model(scenario, model_dir, model)
    if m is None:
        t0 = time.perf_counter()
        states, controls = interpolation(scenario)
        latency = (time.perf_counter() - t0) * 1e3
        why = f"no model named {model!r} matches" if model else "no model covers this scenario"
        return Guess("interpolation", None, None, states, controls, evaluate(scenario, states, controls), latency,
                     f"{why} (dynamics, agents, horizon, dt, obstacles); straight-line interpolation")
    with single_thread():
        t0 = time.perf_counter()
        states, _ = m.predict(features(scenario)[None])
        states = states[0]
        states[:, 0] = scenario.starts
        states[:, -1] = scenario.goals
        controls = m.controls(states)  # least squares on the dynamics (exact for dynamics-layer models)
        latency = (time.perf_counter() - t0) * 1e3
    return Guess("mlp", m.family, m.name, states, controls, evaluate(scenario, states, controls), latency)


def refine_start(g: Guess, warm_start: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """The iterate to refine from, given a guess: its (states (N, T+1, nx), controls (N, T, nu)) when
    `warm_start` is asked for and the guess came from a network, else None (the refiner's own cold start).

    Why only a network's guess: the straight-line fallback is a worse start than the refiner's cold start,
    which replaces that line by the collision-free optimum (or a coarse-grid solve) before linearizing. The
    CLI, the service's routes and its restart recovery all decide with this one function.
    """
    if warm_start and g.source == "mlp":
        return g.states, g.controls
    return None
