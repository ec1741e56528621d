"""Initial iterates for the refiner: the cold starts (straight line; minimum-energy transfer) and the learned (MLP) guess.

`guess(scenario)` picks the model that serves the scenario: a `default` model whose signature matches it
(dynamics, agent count, horizon, dt, obstacle count) and whose card's domain holds it (the ranges of the
training distribution: positions, velocities, u_max, required distances, radii; `planner.learning.domain`).
It runs the network, finishes its plan exactly (`planner.refiner.finish.finish`: controls within u_max,
x(T) on the goal, states rolled out with the exact dynamics) and compares it with the straight line by
their exact metrics (`better`); the better is the guess. A scenario that no model serves gets the straight
line (`interpolation`). `Guess.source` says which plan it is and `Guess.reason` why the fallback was
given; `network_guess` is the network's finished plan without the comparison. Models are loaded once per
model directory (`load_models`, cached); inference is a numpy forward pass (no torch at serving time).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from planner.dynamics import discrete, horizon_maps
from planner.metrics import Metrics, evaluate
from planner.scenario import Scenario

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "models"  # package data: ships with the package
SIGNATURE_RTOL = 1e-9  # dt and mean motion within this (relative) match: values written back from JSON still do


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
    """An initial plan. source: "mlp" (a network's finished plan) or "interpolation" (the straight line);
    family/model: the model used (None on fallback); states (N, T+1, nx); controls (N, T, nu); metrics of the
    plan itself; latency_ms: compute time of the guess (model choice, network, finishing, both plans' metrics
    and their comparison); reason: why the fallback was given, in one line ("" for a network's guess);
    message: the same for a reader, with what was given instead."""

    source: str
    family: str | None
    model: str | None
    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    latency_ms: float
    message: str = ""
    reason: str = ""

    def to_dict(self) -> dict:
        return {
            "source": self.source,
            "family": self.family,
            "model": self.model,
            "latency_ms": self.latency_ms,
            "metrics": self.metrics.to_dict(),
            "message": self.message,
            "reason": self.reason,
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

    root = DEFAULT_MODEL_DIR if model_dir is None else Path(model_dir).resolve()  # the default: resolved once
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


def _dynamics_text(sig: dict) -> str:
    if sig["dynamics"] == "cwh":
        return "CWH"
    return f"{sig['dim']}-D double integrator"


SIGNATURE_KEYS = (  # the order in which a missing model is explained, and how each value reads
    ("mean_motion", lambda v: f"mean motion {v:.4g} rad/s"),
    ("n_agents", lambda v: f"{v} agent{'s' if v != 1 else ''}"),
    ("horizon", lambda v: f"horizon {v}"),
    ("dt", lambda v: f"dt {v:.4g}"),
    ("n_obstacles", lambda v: f"{v} obstacle{'s' if v != 1 else ''}"),
)


def _same(key: str, a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return bool(np.isclose(a, b, rtol=SIGNATURE_RTOL, atol=0)) if isinstance(a, float) else a == b


def _no_model_reason(sig: dict, candidates: list) -> str:
    """Why no candidate's signature matches sig: the first quantity (dynamics, then SIGNATURE_KEYS) that no
    candidate left shares, with the values they take, e.g. "no model for 12 agents (2-D double integrator
    models: 1 or 10 agents)"."""
    dyn = _dynamics_text(sig)
    left = [m for m in candidates if (m.signature["dynamics"], m.signature["dim"]) == (sig["dynamics"], sig["dim"])]
    if not left:
        have = sorted({_dynamics_text(m.signature) for m in candidates})
        return f"no model for the {dyn}" + (f" (models: {', '.join(have)})" if have else "")
    shared = []
    for key, text in SIGNATURE_KEYS:
        if sig[key] is None and all(m.signature[key] is None for m in left):
            continue
        same = [m for m in left if _same(key, m.signature[key], sig[key])]
        if not same:
            have = sorted({m.signature[key] for m in left if m.signature[key] is not None})
            return (f"no model for {text(sig[key])} ({dyn} models{' for ' + ', '.join(shared) if shared else ''}: "
                    f"{' or '.join(text(v) for v in have)})")
        shared.append(text(sig[key]))
        left = same
    return "no model matches"  # unreachable while SIGNATURE_KEYS and signature_matches agree


def choose_model(scenario: Scenario, model_dir: str | Path | None = None, name: str | None = None):
    """(model, "") for the model that serves scenario: the first default model (or the one named) whose
    signature matches and whose domain holds it; else (None, reason), the reason in one line."""
    from planner.learning.domain import domain_violation
    from planner.learning.features import signature, signature_matches

    models = load_models(model_dir)
    if name is not None:
        candidates = [m for m in models if m.name == name]
        if not candidates:
            return None, f"no model named {name!r}"
    else:
        candidates = [m for m in models if m.card.get("role", "default") == "default"]
    sig = signature(scenario)
    matching = [m for m in candidates if signature_matches(m.signature, sig)]
    if not matching:
        return None, _no_model_reason(sig, candidates)
    whys = []
    for m in matching:
        why = domain_violation(m.card.get("domain"), scenario)
        if why is None:
            return m, ""
        whys.append(f"{why} ({m.name})")
    return None, whys[0]


def find_model(scenario: Scenario, model_dir: str | Path | None = None, name: str | None = None):
    """The model that serves the scenario (`choose_model`), or None if none does."""
    return choose_model(scenario, model_dir, name)[0]


def rank(metrics: Metrics) -> tuple[bool, float, float]:
    """The order of plans by their exact metrics, best first: feasible before infeasible; among feasible plans
    the least fuel (their violations are all within tolerance: noise); among infeasible ones the least largest
    relative violation (dynamics, boundary, control, collision, obstacle, each relative as in
    `planner.metrics`), then the least fuel."""
    if metrics.feasible:
        return (False, 0.0, metrics.fuel)
    return (True, metrics.relative_violations.max(), metrics.fuel)


def _worst(metrics: Metrics) -> str:
    if metrics.feasible:
        return f"feasible, fuel {metrics.fuel:.4g}"
    rel = asdict(metrics.relative_violations)
    kind = max(rel, key=rel.get)
    return f"largest relative violation {rel[kind]:.3g} ({kind})"


def better(network: Metrics, line: Metrics) -> str:
    """"" when the network's plan is at least as good as the straight line by `rank`; else why not, in one line."""
    if rank(network) <= rank(line):
        return ""
    return f"the straight line beats the network's guess by the exact metrics: {_worst(line)} against {_worst(network)}"


def _network_plan(m, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The model's plan for scenario, finished exactly: states (N, T+1, nx), controls (N, T, nu). x(T), which
    finishing lands on the goal to rounding, is pinned to it."""
    from planner.learning.features import features
    from planner.refiner.finish import finish

    _, controls = m.predict(features(scenario)[None])
    states, controls = finish(scenario, controls[0], horizon_maps(scenario))
    states[:, -1] = scenario.goals
    return states, controls


def _line(scenario: Scenario, t0: float, reason: str, message: str) -> Guess:
    states, controls = interpolation(scenario)
    metrics = evaluate(scenario, states, controls)
    return Guess("interpolation", None, None, states, controls, metrics, (time.perf_counter() - t0) * 1e3,
                 message, reason)


def network_guess(scenario: Scenario, model_dir: str | Path | None = None, model: str | None = None) -> Guess:
    """The served model's finished plan, not compared with the straight line: what the network itself gives,
    for studies of it (the report, benchmarks); the straight line, with its `reason`, where no model serves
    the scenario. `guess` is this plus the comparison."""
    t0 = time.perf_counter()
    m, why = choose_model(scenario, model_dir, model)
    if m is None:
        lead = f"no model named {model!r} matches" if model else "no model covers this scenario"
        return _line(scenario, t0, why, f"{lead}: {why}; straight-line interpolation")
    with single_thread():
        states, controls = _network_plan(m, scenario)
        metrics = evaluate(scenario, states, controls)
    return Guess("mlp", m.family, m.name, states, controls, metrics, (time.perf_counter() - t0) * 1e3)


def guess(scenario: Scenario, model_dir: str | Path | None = None, model: str | None = None) -> Guess:
    """The learned guess for `scenario` when a model serves it and its finished plan is at least as good as the
    straight line by `rank`; else the straight line, with `reason` saying why."""
    t0 = time.perf_counter()
    g = network_guess(scenario, model_dir, model)
    if g.source != "mlp":
        return g
    with single_thread():
        states, controls = interpolation(scenario)
        metrics = evaluate(scenario, states, controls)
    if why := better(g.metrics, metrics):
        why = f"{why} ({g.model})"
        return Guess("interpolation", None, None, states, controls, metrics, (time.perf_counter() - t0) * 1e3,
                     f"{why}; straight-line interpolation", why)
    g.latency_ms = (time.perf_counter() - t0) * 1e3
    return g


def refine_start(g: Guess, warm_start: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """The iterate to refine from, given a guess: its (states (N, T+1, nx), controls (N, T, nu)) when
    `warm_start` is asked for and the guess came from a network, else None (the refiner's own cold start).
    A fallback guess carries its `reason` (no model, outside the model's domain, or the network's plan lost to
    the straight line); the start is then cold whatever the reason.

    Why only a network's guess: the straight-line fallback is a worse start than the refiner's cold start,
    which replaces that line by the collision-free optimum (or a coarse-grid solve) before linearizing. The
    CLI, the service's routes and its restart recovery all decide with this one function.
    """
    if warm_start and g.source == "mlp":
        return g.states, g.controls
    return None
