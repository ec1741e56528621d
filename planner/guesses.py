"""Initial iterates for the refiner: the cold starts (straight line; minimum-energy transfer) and the learned guess.

Two kinds of model serve guesses (`choose_model`), in this order:

- a family model (`planner.learning.model`, an MLP for one fixed family): a `default` model whose signature
  matches the scenario (dynamics, agent count, horizon, dt, obstacle count) and whose card's domain holds it
  (the ranges of the training distribution: positions, velocities, u_max, required distances, radii;
  `planner.learning.domain`);
- else the general model of the scenario's dynamics class (`planner.learning.setmodel`, a set transformer:
  2-D double integrator -> di2d, 3-D -> di3d, CWH -> cwh) whose card's domain holds it
  (`planner.learning.setdomain.class_violation`: agent, obstacle and step counts and dimensionless shape).

The network's plan is finished exactly (`planner.refiner.finish.finish`: controls within u_max, x(T) on the
goal, states rolled out with the exact dynamics). A general model proposes several candidate plans
(`SetModel.candidates`); they are ordered by a cheap analogue of the exact metrics (`candidate_order`:
collision and obstacle shortfall, then fuel after clipping), and the first GENERAL_FINISHED of them are
finished and the best by their exact metrics (`rank`) kept. The network's plan is then compared with the
straight line by their exact metrics (`better`); the better is the guess. A scenario that no model serves gets the straight line
(`interpolation`). `Guess.source` says which plan it is ("mlp": a network's plan, whichever kind of model;
"interpolation": the straight line) and `Guess.reason` why the fallback was given; `network_guess` is the
network's finished plan without the comparison. Models are loaded once per model directory (`load_models`,
cached); inference is a numpy forward pass (no torch at serving time).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from planner.dynamics import discrete, horizon_maps
from planner.metrics import FEASIBILITY_TOL, Metrics, dynamics_residual, evaluate, state_scale
from planner.metrics import plan_rank as rank  # the order of plans by their exact metrics, best first
from planner.scenario import Scenario

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "models"  # package data: ships with the package
ROOTS_CACHED = 64  # absolute model folders whose resolved path is kept: a process uses one or two
SIGNATURE_RTOL = 1e-9  # dt and mean motion within this (relative) match: values written back from JSON still do
GENERAL_FINISHED = 1  # a general model's candidates finished and evaluated exactly, best by candidate_order first:
# its first is nearly always the best of all by the exact metrics, and each one more costs a full evaluation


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
    """An initial plan. source: "mlp" (a network's finished plan, from a family model or a general one) or
    "interpolation" (the straight line); family: the model's family (a general model's: its dynamics class,
    di2d, di3d or cwh), model: its name (both None on fallback); states (N, T+1, nx); controls (N, T, nu);
    metrics of the plan itself; latency_ms: compute time of the guess (model choice, network, finishing, the
    metrics and the comparison with the straight line); reason: why the fallback was given, in one line ("" for
    a network's guess); message: the same for a reader, with what was given instead."""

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
    """What the service lists at /v1/models: the card's metadata, without the weights. signature: a family
    model's card signature (dynamics, dim, mean_motion, n_agents, horizon, dt, n_obstacles: the values it
    must match); a general model's `general_signature` (ranges)."""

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


@lru_cache(maxsize=ROOTS_CACHED)
def _resolved(path: Path) -> Path:
    return path.resolve()


def _model_root(model_dir: str | Path | None) -> Path:
    """model_dir resolved: the default and absolute paths once each (a resolve is a few system calls, on every
    guess), a relative one at each call, against the working directory of the moment."""
    if model_dir is None:
        return DEFAULT_MODEL_DIR
    path = Path(model_dir)
    return _resolved(path) if path.is_absolute() else path.resolve()


def load_models(model_dir: str | Path | None = None, reload: bool = False) -> list:
    """All models under model_dir (each a folder with card.json + model.safetensors), loaded once and cached.

    Returns family models (planner.learning.model.LoadedModel: `.name`, `.family`, `.card`, `.signature`) and
    general ones (planner.learning.setmodel.SetModel, card architecture type "set": `.name`, `.family` (its
    class), `.card`), sorted so that a family's role "default" model comes first. Folders without a card are
    ignored.
    """
    from planner.learning import setmodel
    from planner.learning.model import CARD, WEIGHTS, load

    root = _model_root(model_dir)
    key = str(root)
    with _LOCK:
        if reload or key not in _CACHE:
            models = []
            if root.is_dir():
                for card_path in sorted(root.glob(f"*/{CARD}")):
                    folder = card_path.parent
                    if (folder / WEIGHTS).exists():
                        models.append(setmodel.load(folder) if setmodel.is_set_model(folder) else load(folder))
            rank = {"default": 0, "general": 0, "baseline": 1, "study": 2}
            models.sort(key=lambda m: (m.family, rank.get(m.card.get("role"), 3), m.name))
            _CACHE[key] = models
        return _CACHE[key]


def is_general(m) -> bool:
    """Whether a loaded model is a general (set) model rather than a family model."""
    return m.card.get("architecture", {}).get("type") == "set"


def general_signature(card: dict) -> dict:
    """What a general model takes, from its card's domain: dynamics and dim, and [low, high] ranges of the
    agent, step and obstacle counts (CWH: of the orbits over the horizon too); any dt, any mean motion."""
    dom = card["domain"]
    sig = {"dynamics": dom["dynamics"], "dim": dom["dim"], "class": card["class"],
           **{key: list(dom[key]) for key in ("n_agents", "horizon", "n_obstacles")}}
    if dom.get("orbits") is not None:
        sig["orbits"] = list(dom["orbits"])
    return sig


def model_infos(model_dir: str | Path | None = None) -> list[ModelInfo]:
    return [ModelInfo(m.name, m.family, m.card.get("role", "default"), m.path,
                      general_signature(m.card) if is_general(m) else m.signature, m.card)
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


def scenario_class(scenario: Scenario) -> str:
    """The dynamics class of a scenario, as general models name it: di2d, di3d or cwh."""
    if scenario.dynamics.model == "cwh":
        return "cwh"
    return f"di{scenario.dim}d"


def _general_violation(m, scenario: Scenario) -> str | None:
    from planner.learning.setdomain import class_violation

    why = class_violation(m.domain, scenario)
    return None if why is None else f"outside the {m.name} model's domain: {why}"


def _family_choice(scenario: Scenario, candidates: list):
    """(family model, "") among candidates whose signature matches and whose domain holds scenario, or
    (None, reason)."""
    from planner.learning.domain import domain_violation
    from planner.learning.features import signature, signature_matches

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


def choose_model(scenario: Scenario, model_dir: str | Path | None = None, name: str | None = None):
    """(model, "") for the model that serves scenario, else (None, reason), the reason in one line.

    Unnamed: the first default family model whose signature matches and whose domain holds the scenario; else
    the general model of its class (`scenario_class`) whose domain holds it; the reason is the general
    model's where the class has one ("outside the di2d-general model's domain: n_agents 60 outside [1, 50]"),
    else the family models'. Named (`name`): that model, family or general, if it serves the scenario."""
    models = load_models(model_dir)
    if name is not None:
        named = [m for m in models if m.name == name]
        if not named:
            return None, f"no model named {name!r}"
        if is_general(named[0]):
            why = _general_violation(named[0], scenario)
            return (named[0], "") if why is None else (None, why)
        return _family_choice(scenario, named)
    family = [m for m in models if not is_general(m) and m.card.get("role", "default") == "default"]
    m, why = _family_choice(scenario, family)
    if m is not None:
        return m, ""
    general = [g for g in models if is_general(g) and g.card.get("role") == "general"
               and g.model_class == scenario_class(scenario)]
    whys = []
    for g in general:
        if (general_why := _general_violation(g, scenario)) is None:
            return g, ""
        whys.append(general_why)
    return None, whys[0] if whys else why


def find_model(scenario: Scenario, model_dir: str | Path | None = None, name: str | None = None):
    """The model that serves the scenario (`choose_model`), or None if none does."""
    return choose_model(scenario, model_dir, name)[0]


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

    _, controls = m.predict(features(scenario)[None])
    return _finished(scenario, controls[0])


def _finished(scenario: Scenario, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A network's controls (N, T, nu) finished exactly (`planner.refiner.finish.finish`), x(T), which finishing
    lands on the goal to rounding, pinned to it: states (N, T+1, nx), controls (N, T, nu)."""
    from planner.refiner.finish import finish

    states, controls = finish(scenario, controls, horizon_maps(scenario))
    states[:, -1] = scenario.goals
    return states, controls


def candidate_order(scenario: Scenario, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """(M,) indices of M candidate plans (states (M, N, T+1, nx), controls (M, N, T, nu)), best first by a cheap
    analogue of `rank`: the largest shortfall of an agent pair or an agent and an obstacle from the required
    distance, relative to it (0 where within FEASIBILITY_TOL), then the fuel of the controls clipped to u_max.
    A candidate meets the dynamics and boundary states already, and finishing changes one whose controls are
    within u_max little, so this orders candidates much as their finished plans' exact metrics do, at a
    fraction of the cost (one proximity query for all candidates)."""
    from planner.proximity import lengths, near_pairs

    s = scenario
    m, n, steps = states.shape[:3]
    pos = states[..., : s.dim]
    shortfall = np.zeros(m)
    if n > 1:  # the candidates' steps side by side: a pair's step k * (T+1) + t is candidate k's step t
        i, j, t, dist = near_pairs(pos.transpose(1, 0, 2, 3).reshape(n, m * steps, s.dim), s.agent_separation)
        np.maximum.at(shortfall, t // steps, 1.0 - dist / s.agent_separation)
    if s.n_obstacles:
        dist = lengths(pos[:, :, None] - s.obstacle_centers[None, None, :, None])  # (M, N, K, T+1)
        need = s.obstacle_separation[None, None, :, None]
        shortfall = np.maximum(shortfall, (1.0 - dist / need).max(axis=(1, 2, 3)))
    shortfall[shortfall <= FEASIBILITY_TOL] = 0.0
    fuel = np.abs(np.clip(controls, -s.u_max, s.u_max)).sum(axis=(1, 2, 3))
    return np.lexsort((fuel, shortfall))


def _general_plan(m, scenario: Scenario) -> tuple[np.ndarray, np.ndarray, Metrics]:
    """A general model's plan for scenario: its candidates ordered by `candidate_order`, the first
    GENERAL_FINISHED finished exactly (x(T) pinned to the goal), the best by `rank` of their exact metrics."""
    states, controls = m.candidates(scenario)
    best = None
    for k in candidate_order(scenario, states, controls)[:GENERAL_FINISHED]:
        plan_states, plan_controls = _finished(scenario, controls[k])
        metrics = evaluate(scenario, plan_states, plan_controls)
        if best is None or rank(metrics) < rank(best[2]):
            best = (plan_states, plan_controls, metrics)
    return best


def _line(scenario: Scenario, t0: float, reason: str, message: str) -> Guess:
    states, controls = interpolation(scenario)
    metrics = evaluate(scenario, states, controls)
    return Guess("interpolation", None, None, states, controls, metrics, (time.perf_counter() - t0) * 1e3,
                 message, reason)


def network_guess(scenario: Scenario, model_dir: str | Path | None = None, model: str | None = None) -> Guess:
    """The served model's finished plan, not compared with the straight line: what the network itself gives,
    for studies of it (the report, benchmarks); the straight line, with its `reason`, where no model serves
    the scenario. `guess` is this plus the comparison."""
    with single_thread():
        return _network_guess(scenario, model_dir, model, time.perf_counter())


def _network_guess(scenario: Scenario, model_dir: str | Path | None, model: str | None, t0: float) -> Guess:
    """`network_guess`, its BLAS already held to one thread; t0: when the guess began."""
    m, why = choose_model(scenario, model_dir, model)
    if m is None:
        lead = f"no model named {model!r} matches" if model else "no model covers this scenario"
        return _line(scenario, t0, why, f"{lead}: {why}; straight-line interpolation")
    if is_general(m):
        states, controls, metrics = _general_plan(m, scenario)
    else:
        states, controls = _network_plan(m, scenario)
        metrics = evaluate(scenario, states, controls)
    return Guess("mlp", m.family, m.name, states, controls, metrics, (time.perf_counter() - t0) * 1e3)


def _line_dynamics(scenario: Scenario, states: np.ndarray, controls: np.ndarray) -> float:
    """The largest relative dynamics residual of a plan, measured as `planner.metrics.evaluate` measures it
    (relative to the state scale): a lower bound on its largest relative violation, so a plan whose own largest
    relative violation is below it (or a feasible plan, when it exceeds the tolerance) beats it by `rank`
    whatever its other metrics. A rest-to-rest straight line breaks the dynamics, so it need not be evaluated
    in full."""
    residual = dynamics_residual(scenario, states, controls)
    return float((residual / state_scale(scenario)).max(initial=0.0))


def guess(scenario: Scenario, model_dir: str | Path | None = None, model: str | None = None) -> Guess:
    """The learned guess for `scenario` when a model serves it and its finished plan is at least as good as the
    straight line by `rank`; else the straight line, with `reason` saying why."""
    t0 = time.perf_counter()
    with single_thread():  # once for the network and the comparison
        g = _network_guess(scenario, model_dir, model, t0)
        if g.source != "mlp":
            return g
        states, controls = interpolation(scenario)
        line = _line_dynamics(scenario, states, controls)
        if line > FEASIBILITY_TOL and (g.metrics.feasible or g.metrics.relative_violations.max() < line):
            g.latency_ms = (time.perf_counter() - t0) * 1e3  # the network's plan wins by rank
            return g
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
