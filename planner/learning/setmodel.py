"""The general guess model: a set transformer per dynamics class, for any agent count, obstacles, horizon and scale.

One model serves every scenario of its class (`planner.learning.distribution`) inside the domain on its card.
Its inputs are dimensionless and relative, so translations (double integrator), scalings of length and of time
and permutations of the agents or of the obstacles change nothing but the units of the plan:

    frame       centre c: the mean of all start and goal positions (double integrator; CWH keeps the chief at
                the origin, where its dynamics are written); length R: the root mean square distance of those
                positions from c, at least the required separation d; time unit dt.
    agent token [p0, v0 T, pg, vg T, pg - p0] / R (5 dim) and the scenario's global features (G).
    obstacle    [centre - c, radius + agent_radius + clearance] / R and the global features; a learned null
    token       obstacle joins every set, so a scenario without obstacles needs no special case.
    global      log(R / d), log(u_max dt^2 T^2 / R) (the reach of full thrust over the horizon), T / T_SCALE,
                n dt T / (2 pi) (CWH; 0 for the double integrator), log N.

Network (`build_torch` for training, `SetModel.raw` in numpy for serving, the same arithmetic):
    embed: Linear-ReLU-Linear per token -> [block] x layers -> LayerNorm-Linear-ReLU-Linear per agent
    block: h += SelfAttention(LN h) over the agents; h += CrossAttention(LN h, obstacles); h += FFN(LN h)
    output: M candidate plans per agent, each the controls w = u / u_unit at K knots of a normalized time grid;
                u_unit is u_max, or for CWH the RMS of the minimum-energy controls (`control_unit`).

Candidates reach the scenario's horizon through a fixed linear dynamics layer: w is interpolated to the T steps
(`knot_matrix`), the controls u are projected onto those that reach the goal exactly (u = u_me + P u, with the
minimum-energy controls u_me and the null-space projection P of `planner.learning.features.control_maps`, in
the dimensionless dynamics: dt = 1, mean motion n dt) and the states are their exact rollout, so every
candidate meets the dynamics and both boundary states by construction. Training (`planner.learning.settrain`)
scores each scenario by its best candidate (winner takes all), so the candidates can settle on different ways
around an encounter instead of their average; at inference the caller keeps the candidate whose finished plan
is best by the exact metrics (`planner.guesses`).

Artifact, `planner/models/<name>/`: model.safetensors (the torch state_dict's tensors by name) and card.json
(architecture type "set", class, sizes, domain, data, training, metrics).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from planner.learning.features import control_maps
from planner.scenario import CWH, Scenario

WEIGHTS = "model.safetensors"
CARD = "card.json"
ARCHITECTURE = "set"
T_SCALE = 20.0  # horizons are given to the network as T / T_SCALE: order one across the classes' ranges
N_GLOBAL = 5
LN_EPS = 1e-5  # torch's LayerNorm default, which the numpy pass must match
CONTROL_UNITS = ("u_max", "min_energy")
MIN_CONTROL_UNIT = 1e-6  # of u_max: a unit for a scenario whose minimum-energy controls vanish (nothing to do)


@dataclass(frozen=True)
class Frame:
    """The dimensionless frame of one scenario: centre (dim,), length R, time unit dt, agent separation d."""

    centre: np.ndarray
    length: float
    dt: float
    separation: float

    @classmethod
    def of(cls, scenario: Scenario) -> Frame:
        d = scenario.dim
        pos = np.concatenate([scenario.starts[:, :d], scenario.goals[:, :d]])
        centre = np.zeros(d) if isinstance(scenario.dynamics, CWH) else pos.mean(axis=0)
        rms = float(np.sqrt(((pos - centre) ** 2).sum(axis=1).mean()))
        return cls(centre=centre, length=max(rms, scenario.agent_separation), dt=scenario.dt,
                   separation=scenario.agent_separation)

    def states_in(self, states: np.ndarray, dim: int) -> np.ndarray:
        """Scenario states (..., nx) -> frame states: positions (p - c) / R, velocities v dt / R."""
        out = np.array(states, dtype=float)
        out[..., :dim] = (out[..., :dim] - self.centre) / self.length
        out[..., dim:] *= self.dt / self.length
        return out

    def states_out(self, states: np.ndarray, dim: int) -> np.ndarray:
        out = np.array(states, dtype=float)
        out[..., :dim] = out[..., :dim] * self.length + self.centre
        out[..., dim:] *= self.length / self.dt
        return out


def dimensionless_signature(scenario: Scenario) -> dict:
    """The signature of the scenario's dynamics with dt = 1 (`control_maps` takes it): the dynamics in frame units."""
    n = scenario.dynamics.mean_motion * scenario.dt if isinstance(scenario.dynamics, CWH) else None
    return {"dynamics": scenario.dynamics.model, "dim": scenario.dim, "mean_motion": n, "dt": 1.0,
            "horizon": scenario.horizon}


def reach(scenario: Scenario, frame: Frame) -> float:
    """u_max in frame units times T^2: how far full thrust carries an agent over the horizon, in R."""
    return scenario.u_max * scenario.dt**2 * scenario.horizon**2 / frame.length


def global_features(scenario: Scenario, frame: Frame) -> np.ndarray:
    """(N_GLOBAL,) the scenario's global features (module docstring)."""
    orbits = (scenario.dynamics.mean_motion * scenario.duration / (2 * math.pi)
              if isinstance(scenario.dynamics, CWH) else 0.0)
    return np.array([math.log(frame.length / frame.separation), math.log(reach(scenario, frame)),
                     scenario.horizon / T_SCALE, orbits, math.log(scenario.n_agents)])


def tokens(scenario: Scenario, frame: Frame | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Agent tokens (N, 5 dim + G) and obstacle tokens (K, dim + 1 + G) of a scenario (module docstring)."""
    frame = frame or Frame.of(scenario)
    d, t = scenario.dim, scenario.horizon
    g = global_features(scenario, frame)
    x0 = frame.states_in(scenario.starts, d)
    xt = frame.states_in(scenario.goals, d)
    agents = np.concatenate([x0[:, :d], x0[:, d:] * t, xt[:, :d], xt[:, d:] * t, xt[:, :d] - x0[:, :d],
                             np.broadcast_to(g, (scenario.n_agents, N_GLOBAL))], axis=1)
    need = scenario.obstacle_radii + scenario.agent_radius + scenario.clearance
    centres = (scenario.obstacle_centers.reshape(-1, d) - frame.centre) / frame.length
    obstacles = np.concatenate([centres, (need / frame.length)[:, None],
                                np.broadcast_to(g, (len(need), N_GLOBAL))], axis=1)
    return agents, obstacles


@lru_cache(maxsize=256)
def knot_matrix(horizon: int, knots: int) -> np.ndarray:
    """(T, K) linear interpolation from K knots at normalized times (k + 1/2) / K to the T step midpoints
    (t + 1/2) / T, constant beyond the outer knots."""
    at = (np.arange(horizon) + 0.5) / horizon * knots - 0.5
    low = np.clip(np.floor(at).astype(int), 0, knots - 1)
    high = np.minimum(low + 1, knots - 1)
    frac = np.clip(at - low, 0.0, 1.0)
    m = np.zeros((horizon, knots))
    np.add.at(m, (np.arange(horizon), low), 1 - frac)
    np.add.at(m, (np.arange(horizon), high), frac)
    m.setflags(write=False)
    return m


def control_unit(scenario: Scenario, frame: Frame, unit: str = "u_max") -> float:
    """The control, in frame units, that an output w = 1 stands for (CONTROL_UNITS): u_max, or the root mean
    square of the scenario's minimum-energy controls, for classes whose optimal burns are a small fraction of
    u_max (CWH's PRO-to-PRO transfers burn about 1 % of it), where errors in units of u_max swamp the plan."""
    if unit == "u_max":
        return reach(scenario, frame) / scenario.horizon**2
    if unit != "min_energy":
        raise ValueError(f"control unit: unknown {unit!r}; choose one of {', '.join(CONTROL_UNITS)}")
    k_me = control_maps(dimensionless_signature(scenario))[0]
    d = scenario.dim
    u_me = np.concatenate([frame.states_in(scenario.starts, d), frame.states_in(scenario.goals, d)], axis=1) @ k_me.T
    return max(float(np.sqrt((u_me**2).mean())), MIN_CONTROL_UNIT * reach(scenario, frame) / scenario.horizon**2)


def dynamics_layer(scenario: Scenario, frame: Frame, w_knots: np.ndarray, unit: str = "u_max"
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate knots w (M, N, K, nu) in control units `unit` -> states (M, N, T+1, nx) and controls (M, N, T, nu)
    in scenario units, through the exact dynamics: boundary states met, controls rolled out."""
    sig = dimensionless_signature(scenario)
    k_me, proj, phi0, psi = control_maps(sig)
    d, t, nu = scenario.dim, scenario.horizon, scenario.nu
    m, n = w_knots.shape[:2]
    scale = control_unit(scenario, frame, unit)  # w -> controls in frame units
    u = np.matmul(knot_matrix(t, w_knots.shape[2]), w_knots).reshape(m, n, t * nu) * scale  # knots -> steps
    x0 = frame.states_in(scenario.starts, d)
    xt = frame.states_in(scenario.goals, d)
    u = np.concatenate([x0, xt], axis=1) @ k_me.T + u @ proj.T
    nx = 2 * d
    states = (x0 @ phi0.reshape(-1, nx).T + u @ psi.reshape(-1, t * nu).T).reshape(m, n, t + 1, nx)
    controls = u.reshape(m, n, t, nu) * frame.length / frame.dt**2
    out = frame.states_out(states, d)
    out[:, :, 0], out[:, :, -1] = scenario.starts, scenario.goals
    return out, controls


# ---- the network in numpy -------------------------------------------------------------------------------------


def _layer_norm(x: np.ndarray, gain: np.ndarray, bias: np.ndarray) -> np.ndarray:
    centred = x - x.sum(axis=-1, keepdims=True) * (1.0 / x.shape[-1])  # sums, not np.mean: less overhead per call
    var = np.einsum("ij,ij->i", centred, centred)[:, None] * (1.0 / x.shape[-1])
    return centred * (gain / np.sqrt(var + LN_EPS)) + bias


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


@dataclass
class SetModel:
    """A general model ready for inference in numpy (no torch needed)."""

    name: str
    path: str
    card: dict
    tensors: dict[str, np.ndarray] = field(repr=False)

    @property
    def arch(self) -> dict:
        return self.card["architecture"]

    @property
    def family(self) -> str:
        return self.card["family"]

    @property
    def model_class(self) -> str:
        return self.card["class"]

    @property
    def domain(self) -> dict:
        return self.card["domain"]

    def __post_init__(self):
        """Transposed weights, and each attention's query, key and value maps as one matrix: one product each."""
        t = self.tensors
        self._w = {k[: -len(".weight")]: (np.ascontiguousarray(v.T), t[k[: -len(".weight")] + ".bias"])
                   for k, v in t.items() if k.endswith(".weight") and v.ndim == 2}
        for b in range(self.arch["layers"]):
            for kind in ("self_attn", "cross_attn"):
                p = f"blocks.{b}.{kind}"
                parts = [self._w[f"{p}.{x}"] for x in "qkv"]
                self._w[f"{p}.qkv"] = (np.ascontiguousarray(np.concatenate([w for w, _ in parts], axis=1)),
                                       np.concatenate([c for _, c in parts]))

    def _linear(self, prefix: str, x: np.ndarray) -> np.ndarray:
        w, b = self._w[prefix]
        return x @ w + b

    def _mlp(self, prefix: str, x: np.ndarray) -> np.ndarray:
        return self._linear(f"{prefix}.2", np.maximum(self._linear(f"{prefix}.0", x), 0.0))

    def _ln(self, prefix: str, x: np.ndarray) -> np.ndarray:
        return _layer_norm(x, self.tensors[f"{prefix}.weight"], self.tensors[f"{prefix}.bias"])

    def _attention(self, prefix: str, q_in: np.ndarray, kv_in: np.ndarray | None = None) -> np.ndarray:
        """Multi-head attention of q_in (n, H) over kv_in (m, H); over q_in itself when kv_in is None."""
        heads = self.arch["heads"]
        n, h = q_in.shape
        dh = h // heads
        w, b = self._w[f"{prefix}.qkv"]
        if kv_in is None:
            qkv = q_in @ w + b
            q, k, v = qkv[:, :h], qkv[:, h : 2 * h], qkv[:, 2 * h :]
        else:
            q = q_in @ w[:, :h] + b[:h]
            kv = kv_in @ w[:, h:] + b[h:]
            k, v = kv[:, :h], kv[:, h:]
        q = q.reshape(n, heads, dh).transpose(1, 0, 2)
        k = k.reshape(-1, heads, dh).transpose(1, 2, 0)
        v = v.reshape(-1, heads, dh).transpose(1, 0, 2)
        att = _softmax(q @ k / math.sqrt(dh))  # (heads, n, m)
        return self._linear(f"{prefix}.o", (att @ v).transpose(1, 0, 2).reshape(n, h))

    def _cross_attention(self, block: str, h: np.ndarray, o: np.ndarray) -> np.ndarray:
        """Block's attention of the agents h (N, H) over the obstacle tokens o (K + 1, H). With the null token alone
        (no obstacles) every softmax weight is 1, whatever the queries: each agent gets that token's value."""
        prefix = f"{block}.cross_attn"
        if len(o) > 1:
            return self._attention(prefix, self._ln(f"{block}.ln_cross", h), o)
        w, b = self._w[f"{prefix}.qkv"]
        n, hidden = h.shape
        value = (o @ w[:, hidden:] + b[hidden:])[:, hidden:]  # (1, H), as `_attention` computes it
        return self._linear(f"{prefix}.o", np.repeat(value, n, axis=0))  # the same product, so the same digits

    def raw(self, agents: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """Tokens (N, F_a), (K, F_o) -> candidate knots w (M, N, K_knots, nu)."""
        a = self.arch
        agents = agents.astype(np.float32)
        obstacles = obstacles.astype(np.float32)
        h = self._mlp("embed_agents", agents)
        o = self._mlp("embed_obstacles", obstacles) if len(obstacles) else np.zeros((0, a["hidden"]), np.float32)
        o = np.concatenate([self.tensors["null_obstacle"][None], o])
        for b in range(a["layers"]):
            x = self._ln(f"blocks.{b}.ln_self", h)
            h = h + self._attention(f"blocks.{b}.self_attn", x)
            h = h + self._cross_attention(f"blocks.{b}", h, o)
            h = h + self._mlp(f"blocks.{b}.ffn", self._ln(f"blocks.{b}.ln_ffn", h))
        out = self._mlp("head", self._ln("ln_head", h))
        n = len(agents)
        return out.reshape(n, a["candidates"], a["knots"], a["nu"]).transpose(1, 0, 2, 3).astype(np.float64)

    def candidates(self, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
        """The M candidate plans: states (M, N, T+1, nx), controls (M, N, T, nu), dynamics and boundary states
        exact; controls may exceed u_max (the caller finishes them)."""
        frame = Frame.of(scenario)
        agents, obstacles = tokens(scenario, frame)
        return dynamics_layer(scenario, frame, self.raw(agents, obstacles), self.arch.get("control_unit", "u_max"))


def save(out_dir: str | Path, state_dict: dict[str, np.ndarray], card: dict) -> None:
    """Write model.safetensors (float32 tensors by name) and card.json into out_dir."""
    from safetensors.numpy import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in state_dict.items()}, str(out / WEIGHTS),
              metadata={"format": "planner-set-v1"})
    (out / CARD).write_text(json.dumps(card, indent=2) + "\n")


def load(path: str | Path) -> SetModel:
    """Load one general model directory (safetensors + card); no code is executed."""
    from safetensors.numpy import load_file

    path = Path(path)
    card = json.loads((path / CARD).read_text())
    if card.get("architecture", {}).get("type") != ARCHITECTURE:
        raise ValueError(f"{path}: not a general (set) model")
    return SetModel(name=card["name"], path=str(path), card=card, tensors=load_file(str(path / WEIGHTS)))


def is_set_model(path: str | Path) -> bool:
    try:
        card = json.loads((Path(path) / CARD).read_text())
    except (OSError, ValueError):
        return False
    return card.get("architecture", {}).get("type") == ARCHITECTURE
