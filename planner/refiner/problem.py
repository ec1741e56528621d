"""The refinement problem of one scenario: everything that does not change during a run, built once.

Discretization, scaling, the horizon maps, the required distances in scaled units, the QP's rows that never
change, and the vertex search; plus the conversions between plans and the QP's decision vector z
(`planner.refiner.layout`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.dynamics import HorizonMaps, discrete, horizon_maps
from planner.refiner.layout import CoreData, Layout, core_data
from planner.refiner.scaling import Scaling
from planner.refiner.settings import RefinerSettings
from planner.refiner.vertex import VertexSearch
from planner.scenario import Scenario


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class Problem:
    """One scenario's refinement problem. a_s, b_s: the dynamics in scaled units (D^-1 A D, D^-1 B u_ref);
    d_agent, d_obs (M,), obs_c (M, dim): required distances and obstacle centres in units of L; d_min: the
    smallest required distance (the trust region's unit); convex: no collision rows, ever (one agent, no
    obstacles)."""

    scenario: Scenario
    settings: RefinerSettings
    scaling: Scaling
    a_s: np.ndarray
    b_s: np.ndarray
    lay: Layout
    maps: HorizonMaps
    d_agent: float
    d_obs: np.ndarray
    obs_c: np.ndarray
    d_min: float
    core: CoreData
    vertices: VertexSearch
    convex: bool

    @classmethod
    def of(cls, scenario: Scenario, settings: RefinerSettings | None = None) -> Problem:
        settings = settings or RefinerSettings()
        a, b = discrete(scenario)
        scaling = Scaling.of(scenario)
        sc = scaling.state
        a_s = a * sc[None, :] / sc[:, None]  # D^-1 A D
        b_s = b * scaling.u_ref / sc[:, None]  # D^-1 B u_ref
        lay = Layout(scenario.n_agents, scenario.horizon, scenario.nx, scenario.nu)
        maps = horizon_maps(scenario)
        d_agent = scenario.agent_separation / scaling.length
        d_obs = scenario.obstacle_separation / scaling.length
        obs_c = scenario.obstacle_centers / scaling.length
        required = ([d_agent] if scenario.n_agents > 1 else []) + list(d_obs)
        d_min = float(min(required, default=1.0))
        vertices = VertexSearch(scenario, settings.vertex, settings.pattern.deep_fraction, maps, scaling.state,
                                scaling.length)
        core = core_data(scenario, lay, a_s, b_s, scaling.state, scaling.w_max, settings.loop.penalty)
        convex = scenario.n_agents == 1 and scenario.n_obstacles == 0
        return cls(scenario, settings, scaling, a_s, b_s, lay, maps, d_agent, d_obs, obs_c, d_min, core, vertices,
                   convex)

    @property
    def exact_final(self) -> bool:
        """Whether collision rows end in exact LP rounds (`FinalSettings.lp_above`), not proximal ADMM solves."""
        return self.scenario.n_agents > self.settings.final.lp_above

    def to_z(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The core of z (no collision slacks) of the plan (states (N, T+1, nx), controls (N, T, nu))."""
        lay = self.lay
        z = np.zeros(lay.n_core)
        blocks = z.reshape(lay.n, lay.block)
        xs = states / self.scaling.state
        w = controls / self.scaling.u_ref
        nxs = (lay.t + 1) * lay.nx
        nw = lay.t * lay.nu
        blocks[:, :nxs] = xs.reshape(lay.n, -1)
        blocks[:, nxs : nxs + nw] = np.maximum(w, 0).reshape(lay.n, -1)
        blocks[:, nxs + nw : nxs + 2 * nw] = np.maximum(-w, 0).reshape(lay.n, -1)
        return z

    def from_z(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The plan (states (N, T+1, nx), controls (N, T, nu)) in z, in the scenario's units."""
        lay = self.lay
        blocks = z[: lay.n_core].reshape(lay.n, lay.block)
        nxs = (lay.t + 1) * lay.nx
        nw = lay.t * lay.nu
        states = blocks[:, :nxs].reshape(lay.n, lay.t + 1, lay.nx) * self.scaling.state
        w = blocks[:, nxs : nxs + nw] - blocks[:, nxs + nw : nxs + 2 * nw]
        return states, w.reshape(lay.n, lay.t, lay.nu) * self.scaling.u_ref

    def positions(self, z: np.ndarray) -> np.ndarray:
        """(N, T+1, dim) scaled positions in z."""
        lay = self.lay
        x = z[: lay.n_core].reshape(lay.n, lay.block)[:, : (lay.t + 1) * lay.nx]
        return x.reshape(lay.n, lay.t + 1, lay.nx)[:, :, : self.scenario.dim]

    def fuel(self, z: np.ndarray) -> float:
        """The fuel of z in the scenario's units."""
        return float(z[self.core.w_cols].sum() * self.scaling.u_ref * self.scenario.dt)

    def max_slack(self, z: np.ndarray) -> float:
        """The largest slack in z (terminal and collision rows), 0 when none is positive."""
        slacks = np.concatenate([z[self.core.slack_cols], z[self.lay.n_core :]])
        return float(np.maximum(slacks, 0).max(initial=0.0))
