"""Linear dynamics and their exact zero-order-hold discretization.

State = position then velocity (nx = 2*dim); control = acceleration (nu = dim), held constant over a step.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import expm

from planner.scenario import CWH, DoubleIntegrator, Scenario


def continuous(dynamics: DoubleIntegrator | CWH) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (Ac: (nx, nx), Bc: (nx, nu)) with x' = Ac x + Bc u."""
    dim = dynamics.spatial_dim
    ac = np.zeros((2 * dim, 2 * dim))
    ac[:dim, dim:] = np.eye(dim)
    bc = np.vstack([np.zeros((dim, dim)), np.eye(dim)])
    if isinstance(dynamics, CWH):
        n = dynamics.mean_motion
        ac[3, 0] = 3 * n**2  # x'' = 3n^2 x + 2n y' + u1
        ac[3, 4] = 2 * n
        ac[4, 3] = -2 * n  # y'' = -2n x' + u2
        ac[5, 2] = -(n**2)  # z'' = -n^2 z + u3
    return ac, bc


def zoh(ac: np.ndarray, bc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretization via the matrix exponential of the augmented system [[Ac, Bc], [0, 0]]."""
    nx, nu = bc.shape
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = ac
    aug[:nx, nx:] = bc
    e = expm(aug * dt)
    return e[:nx, :nx], e[:nx, nx:]


def discrete(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(A: (nx, nx), B: (nx, nu)) with x(t+1) = A x(t) + B u(t). Cached per (dynamics, dt); do not mutate."""
    return _discrete(scenario.dynamics, scenario.dt)


@lru_cache(maxsize=256)
def _discrete(dynamics: DoubleIntegrator | CWH, dt: float) -> tuple[np.ndarray, np.ndarray]:
    a, b = zoh(*continuous(dynamics), dt)
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


def rollout(a: np.ndarray, b: np.ndarray, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """Propagate (N, nx) initial states under (N, T, nu) controls; returns states (N, T+1, nx)."""
    n, t, _ = controls.shape
    states = np.empty((n, t + 1, a.shape[0]))
    states[:, 0] = x0
    for k in range(t):
        states[:, k + 1] = states[:, k] @ a.T + controls[:, k] @ b.T
    return states


def control_to_final(a: np.ndarray, b: np.ndarray, horizon: int) -> np.ndarray:
    """G: (nx, T*nu), the map from stacked controls u(0..T-1) to their effect on x(T)."""
    blocks = []
    power = np.eye(a.shape[0])
    for _ in range(horizon):
        blocks.append(power @ b)
        power = a @ power
    return np.hstack(blocks[::-1])


def rollout_maps(a: np.ndarray, b: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(Phi: ((T+1)*nx, nx), Gamma: ((T+1)*nx, T*nu)) with the stacked states x(0..T) = Phi x(0) + Gamma u,
    u the stacked controls u(0..T-1): a rollout as one matrix product."""
    nx, nu = b.shape
    phi = np.zeros(((horizon + 1) * nx, nx))
    gamma = np.zeros(((horizon + 1) * nx, horizon * nu))
    phi[:nx] = np.eye(nx)
    for t in range(horizon):
        rows, prev = slice((t + 1) * nx, (t + 2) * nx), slice(t * nx, (t + 1) * nx)
        phi[rows] = a @ phi[prev]
        gamma[rows] = a @ gamma[prev]
        gamma[rows, t * nu : (t + 1) * nu] = b
    return phi, gamma


@dataclass(frozen=True)
class HorizonMaps:
    """The linear maps of one (dynamics, dt, T), shared read-only by every scenario that has them:
    a_t: (nx, nx), x(0) -> x(T); g: (nx, T*nu), u -> x(T); g_pinv: (T*nu, nx), its pseudo-inverse;
    phi, gamma: the rollout maps."""

    a_t: np.ndarray
    g: np.ndarray
    g_pinv: np.ndarray
    phi: np.ndarray
    gamma: np.ndarray

    def states(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Stacked states x(0..T), (..., (T+1)*nx), from starts x0 (..., nx) and stacked controls u (..., T*nu)."""
        return x0 @ self.phi.T + u @ self.gamma.T

    def control_rows(self, normals: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """(K, T*nu): the coefficients of the controls in n . p(t), for unit normals (K, dim) at steps (K,); p(t)
        the position (the first dim state components) at step t."""
        idx = steps[:, None] * self.a_t.shape[0] + np.arange(normals.shape[1])  # (K, dim) rows of the maps
        return np.einsum("kd,kdc->kc", normals, self.gamma[idx])

    def drift(self, normals: np.ndarray, steps: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """(K,): the start's share of n . p(t) (the free drift from x0, (K, nx)), for normals (K, dim) at steps
        (K,): with `control_rows`, n . p(t) = control_rows @ u + drift."""
        idx = steps[:, None] * self.a_t.shape[0] + np.arange(normals.shape[1])
        return np.einsum("kd,kdc,kc->k", normals, self.phi[idx], x0)

    def min_energy(self, x0: np.ndarray, xt: np.ndarray) -> np.ndarray:
        """Stacked controls (..., T*nu) of the minimum-energy transfer from x0 to xT (..., nx): the least-squares
        controls that land exactly on xT (for a controllable system)."""
        return (xt - x0 @ self.a_t.T) @ self.g_pinv.T


def horizon_maps(scenario: Scenario) -> HorizonMaps:
    """The scenario's HorizonMaps, cached per (dynamics, dt, horizon): a service solves many scenarios of a family."""
    return _horizon_maps(scenario.dynamics, scenario.dt, scenario.horizon)


@lru_cache(maxsize=64)
def _horizon_maps(dynamics: DoubleIntegrator | CWH, dt: float, horizon: int) -> HorizonMaps:
    a, b = _discrete(dynamics, dt)
    g = control_to_final(a, b, horizon)
    maps = HorizonMaps(np.linalg.matrix_power(a, horizon), g, np.linalg.pinv(g), *rollout_maps(a, b, horizon))
    for m in (maps.a_t, maps.g, maps.g_pinv, maps.phi, maps.gamma):
        m.setflags(write=False)
    return maps
