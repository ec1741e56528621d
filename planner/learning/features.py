"""The paper's section IV inputs and targets, family signatures, and cheap dynamics-consistent baselines.

Features, per agent (agent-major): start position, start velocity, start acceleration (zeros), goal
position, goal velocity, goal acceleration (zeros) -> 12 numbers in 2-D, 18 in 3-D; then per obstacle:
center and radius -> dim + 1 numbers (the paper's 3 in 2-D).

Targets: states (N, T+1, nx) at every step (positions then velocities). The network predicts the interior
steps t = 1..T-1 only; t = 0 and t = T are pinned to the boundary states.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from planner.dynamics import continuous, control_to_final, zoh
from planner.scenario import CWH, DoubleIntegrator, Scenario


def signature(scenario: Scenario) -> dict:
    """What a model must match to serve a scenario: dynamics, agents, horizon, dt, obstacles."""
    dyn = scenario.dynamics
    return {
        "dynamics": dyn.model,
        "dim": scenario.dim,
        "mean_motion": float(dyn.mean_motion) if isinstance(dyn, CWH) else None,
        "n_agents": scenario.n_agents,
        "horizon": scenario.horizon,
        "dt": float(scenario.dt),
        "n_obstacles": scenario.n_obstacles,
    }


def signature_matches(card_sig: dict, sig: dict, rtol: float = 1e-9) -> bool:
    for key in ("dynamics", "dim", "n_agents", "horizon", "n_obstacles"):
        if card_sig[key] != sig[key]:
            return False
    if not np.isclose(card_sig["dt"], sig["dt"], rtol=rtol, atol=0):
        return False
    if card_sig["mean_motion"] is not None or sig["mean_motion"] is not None:
        if card_sig["mean_motion"] is None or sig["mean_motion"] is None:
            return False
        if not np.isclose(card_sig["mean_motion"], sig["mean_motion"], rtol=rtol, atol=0):
            return False
    return True


def n_agent_features(dim: int) -> int:
    return 6 * dim


def feature_layout(n_agents: int, dim: int, n_obstacles: int) -> list[str]:
    """Names of the feature vector's entries, in order."""
    axes = "xyz"[:dim]
    names = []
    for i in range(n_agents):
        for end in ("start", "goal"):
            for q in ("pos", "vel", "acc"):
                names += [f"agent{i}.{end}.{q}.{a}" for a in axes]
    for m in range(n_obstacles):
        names += [f"obstacle{m}.center.{a}" for a in axes] + [f"obstacle{m}.radius"]
    return names


def features_from_arrays(starts: np.ndarray, goals: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """starts, goals (..., N, nx); centers (..., M, dim); radii (..., M) -> (..., F)."""
    dim = starts.shape[-1] // 2
    zeros = np.zeros(starts.shape[:-1] + (dim,))
    per_agent = np.concatenate([starts, zeros, goals, zeros], axis=-1)  # (..., N, 6 dim)
    lead = starts.shape[:-2]
    parts = [per_agent.reshape(lead + (-1,))]
    if centers.shape[-2]:
        obs = np.concatenate([centers, radii[..., None]], axis=-1)
        parts.append(obs.reshape(lead + (-1,)))
    return np.concatenate(parts, axis=-1)


def features(scenario: Scenario) -> np.ndarray:
    """(F,) the paper's input vector for one scenario."""
    return features_from_arrays(scenario.starts, scenario.goals, scenario.obstacle_centers, scenario.obstacle_radii)


def boundary_from_features(x: np.ndarray, n_agents: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(..., F) features -> starts, goals (..., N, nx)."""
    nx = 2 * dim
    per = x[..., : n_agents * 6 * dim].reshape(x.shape[:-1] + (n_agents, 6 * dim))
    return per[..., :nx], per[..., 3 * dim : 3 * dim + nx]


@lru_cache(maxsize=32)
def _discrete_cached(model: str, dim: int, mean_motion: float | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
    dyn = CWH(mean_motion=mean_motion) if model == "cwh" else DoubleIntegrator(dim=dim)
    return zoh(*continuous(dyn), dt)


def discrete_for(sig: dict) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of a signature, cached (the refiner's exact ZOH discretization)."""
    a, b = _discrete_cached(sig["dynamics"], sig["dim"], sig["mean_motion"], sig["dt"])
    return a.copy(), b.copy()


@lru_cache(maxsize=32)
def _baseline_cached(model: str, dim: int, mean_motion: float | None, dt: float, horizon: int, kind: str):
    nx = 2 * dim
    t = horizon
    if kind == "interpolation":
        s = np.linspace(0.0, 1.0, t + 1)
        phi0 = (1 - s)[:, None, None] * np.eye(nx)[None]
        phit = s[:, None, None] * np.eye(nx)[None]
        return phi0, phit
    if kind != "min_energy":
        raise ValueError(f"baseline: unknown {kind!r}")
    # x(t) = phi0[t] x0 + psi[t] u_me with u_me = k_me [x0; xT]: linear in (x0, xT).
    k_me, _, phi0, psi = _control_cached(model, dim, mean_motion, dt, horizon)
    return phi0 + psi @ k_me[:, :nx], psi @ k_me[:, nx:]


def baseline_maps(sig: dict, kind: str = "min_energy") -> tuple[np.ndarray, np.ndarray]:
    """(Phi0, PhiT), each (T+1, nx, nx), with baseline states x(t) = Phi0[t] x0 + PhiT[t] xT.

    kind "min_energy": the dynamics-consistent minimum-energy (least-squares control) transfer, which
    meets both boundary states exactly; "interpolation": the straight line of `planner.guesses.interpolation`.
    """
    return _baseline_cached(sig["dynamics"], sig["dim"], sig["mean_motion"], float(sig["dt"]), sig["horizon"], kind)


def baseline_states(starts: np.ndarray, goals: np.ndarray, phi0: np.ndarray, phit: np.ndarray) -> np.ndarray:
    """starts, goals (..., N, nx) -> baseline states (..., N, T+1, nx)."""
    return np.einsum("tij,...nj->...nti", phi0, starts) + np.einsum("tij,...nj->...nti", phit, goals)


@lru_cache(maxsize=32)
def _control_cached(model: str, dim: int, mean_motion: float | None, dt: float, horizon: int):
    nx, t = 2 * dim, horizon
    a, b = _discrete_cached(model, dim, mean_motion, dt)
    g = control_to_final(a, b, t)  # (nx, T nu); column block k acts on u(k)
    g_pinv = np.linalg.pinv(g)
    a_pow = [np.eye(nx)]
    for _ in range(t):
        a_pow.append(a @ a_pow[-1])
    k_me = np.hstack([-g_pinv @ a_pow[t], g_pinv])  # u_me = k_me [x0; xT]
    proj = np.eye(t * dim) - g_pinv @ g  # onto controls that leave x(T) unchanged
    psi = np.zeros((t + 1, nx, t * dim))
    for s in range(1, t + 1):
        psi[s] = a @ psi[s - 1]
        psi[s][:, (s - 1) * dim : s * dim] = b
    phi0 = np.stack(a_pow)  # (T+1, nx, nx)
    return k_me, proj, phi0, psi


def control_maps(sig: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linear maps of the dynamics layer, controls stacked time-major (u(0), ..., u(T-1)) per agent:

    k_me (T nu, 2 nx): minimum-energy controls u_me = k_me [x0; xT] (exactly meet both boundary states);
    proj (T nu, T nu): projection onto control changes that keep x(T); phi0 (T+1, nx, nx), psi (T+1, nx, T nu):
    states x(t) = phi0[t] x0 + psi[t] u.
    """
    return _control_cached(sig["dynamics"], sig["dim"], sig["mean_motion"], float(sig["dt"]), sig["horizon"])
