"""Scenario schema shared by the library, the CLI and the API (pydantic v2).

A scenario is one planning problem: dynamics, time grid, actuation bound, geometry and the
agents' start and goal states. Validation is strict: JSON numbers only where numbers are meant (no
strings, no booleans), every value within the physical and numerical bounds below, and every error names
the field and the reason.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from functools import cached_property
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

# CWH mean motion of a 500 km circular orbit, rad/s (the paper's PRO cases).
DEFAULT_MEAN_MOTION = 0.001131

# Bounds of every number of a scenario, in its own consistent units. The refiner non-dimensionalizes each scenario
# (positions by its extent, velocities by its speed, controls by the burn that changes that speed in one step), so
# any unit system works alike; the bounds keep every product it forms of a few of these numbers (u_max*dt^2,
# squared distances, matrix exponentials) a normal float64, far from its overflow and underflow at 1e+-308.
MAX_MAGNITUDE = 1e9  # largest |state component|, obstacle coordinate, radius, clearance, dt and u_max: metres or
#                     kilometres, seconds or hours all fit, and a square of it is still exact to float64's digits
MIN_POSITIVE = 1e-9  # smallest dt and u_max: the reciprocal of MAX_MAGNITUDE, the same margin on the small side
MAX_MEAN_MOTION = 1.0  # rad/s: an orbit of 6.3 s; a circular orbit skimming any planet or moon is slower than 2e-3
MAX_PHASE_PER_STEP = 2 * math.pi  # mean_motion*dt, rad: at most one orbit per step; a longer step skips whole
#                                     periods of the relative motion, and constraints held at the steps say nothing
#                                     about them
STATE_SIZES = (4, 6)  # position then velocity: 2*dim numbers for dim 2 or 3
DISTANCE_TOLERANCE = 1e-9  # relative: starts and goals placed at exactly the required distance pass despite rounding


@dataclass(frozen=True)
class Limits:
    """Size limits enforced at validation; pass as ``context={"limits": Limits(...)}``."""

    max_agents: int = 1000  # the largest swarm the refiner is built and benchmarked for
    max_horizon: int = 1000  # ten orbits at the paper's PRO step (100 steps an orbit)
    max_obstacles: int = 50  # every agent is measured against every obstacle at every step: obstacles stay few

    @classmethod
    def unlimited(cls) -> Limits:
        """No size limit: for scenarios the caller has made or already admitted against its own limits."""
        return cls(max_agents=sys.maxsize, max_horizon=sys.maxsize, max_obstacles=sys.maxsize)


DEFAULT_LIMITS = Limits()

FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]  # strict: a JSON integer, never "1" or true
Coordinate = Annotated[FiniteFloat, Field(ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE)]
Length = Annotated[FiniteFloat, Field(ge=0, le=MAX_MAGNITUDE)]
Scale = Annotated[FiniteFloat, Field(ge=MIN_POSITIVE, le=MAX_MAGNITUDE)]
# The lengths are checked against the dynamics by the scenario (whose error says how many it expects); the
# schema declares the range every scenario allows.
StateVector = Annotated[list[Coordinate], Field(json_schema_extra={"minItems": STATE_SIZES[0], "maxItems": STATE_SIZES[1]})]
Point = Annotated[list[Coordinate], Field(json_schema_extra={"minItems": STATE_SIZES[0] // 2,
                                                              "maxItems": STATE_SIZES[1] // 2})]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class DoubleIntegrator(_Strict):
    """Free-space point mass: acceleration equals thrust, in 2-D or 3-D."""

    model: Literal["double_integrator"] = "double_integrator"
    dim: Literal[2, 3] = 2

    @property
    def spatial_dim(self) -> int:
        return self.dim


class CWH(_Strict):
    """Clohessy-Wiltshire relative motion about a circular orbit; LVLH x radial, y along-track, z normal."""

    model: Literal["cwh"] = "cwh"
    mean_motion: FiniteFloat = Field(DEFAULT_MEAN_MOTION, gt=0, le=MAX_MEAN_MOTION, description="rad/s")

    @property
    def spatial_dim(self) -> int:
        return 3


Dynamics = Annotated[DoubleIntegrator | CWH, Field(discriminator="model")]


class Agent(_Strict):
    start: StateVector = Field(description="position then velocity")
    goal: StateVector = Field(description="position then velocity, to be reached at t = T")


class Obstacle(_Strict):
    center: Point
    radius: Length


def _limits(info: ValidationInfo) -> Limits:
    ctx = info.context or {}
    return ctx.get("limits", DEFAULT_LIMITS)


def _error(loc: tuple, message: str, value: object) -> InitErrorDetails:
    return InitErrorDetails(
        type=PydanticCustomError("scenario", message), loc=loc, input=value
    )


class Scenario(_Strict):
    """One swarm planning problem. Distances must hold at every step t = 0..T."""

    dynamics: Dynamics = Field(default_factory=DoubleIntegrator)
    dt: Scale = Field(1.0, description="seconds per step; for CWH, mean_motion*dt is at most 2*pi (one orbit per step)")
    horizon: Annotated[int, Strict()] = Field(10, ge=1, description="number of steps T")
    u_max: Scale = Field(0.1, description="bound on each acceleration component")
    agent_radius: Length = 0.05
    clearance: Length = 0.05
    agents: list[Agent] = Field(min_length=1)
    obstacles: list[Obstacle] = Field(default_factory=list)

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        frozen=True,
        json_schema_extra={
            "examples": [
                {
                    "dynamics": {"model": "double_integrator", "dim": 2},
                    "dt": 1.0,
                    "horizon": 10,
                    "u_max": 0.1,
                    "agent_radius": 0.1,
                    "clearance": 0.1,
                    "agents": [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}],
                    "obstacles": [{"center": [0.5, 0.45], "radius": 0.1}],
                }
            ]
        },
    )

    @field_validator("horizon")
    @classmethod
    def _horizon_limit(cls, v: int, info: ValidationInfo) -> int:
        limit = _limits(info).max_horizon
        if v > limit:
            raise ValueError(f"horizon {v} exceeds the limit of {limit} steps")
        return v

    @field_validator("agents")
    @classmethod
    def _agent_limit(cls, v: list[Agent], info: ValidationInfo) -> list[Agent]:
        limit = _limits(info).max_agents
        if len(v) > limit:
            raise ValueError(f"{len(v)} agents exceed the limit of {limit}")
        return v

    @field_validator("obstacles")
    @classmethod
    def _obstacle_limit(cls, v: list[Obstacle], info: ValidationInfo) -> list[Obstacle]:
        limit = _limits(info).max_obstacles
        if len(v) > limit:
            raise ValueError(f"{len(v)} obstacles exceed the limit of {limit}")
        return v

    @model_validator(mode="after")
    def _check_geometry(self) -> Scenario:
        errors: list[InitErrorDetails] = []
        nx, dim = self.nx, self.dim
        for k, agent in enumerate(self.agents):
            for name in ("start", "goal"):
                vec = getattr(agent, name)
                if len(vec) != nx:
                    errors.append(
                        _error(("agents", k, name), f"expected {nx} numbers (position then velocity), got {len(vec)}", vec)
                    )
        for m, obs in enumerate(self.obstacles):
            if len(obs.center) != dim:
                errors.append(_error(("obstacles", m, "center"), f"expected {dim} numbers, got {len(obs.center)}", obs.center))
        phase = getattr(self.dynamics, "mean_motion", 0.0) * self.dt
        if phase > MAX_PHASE_PER_STEP:
            errors.append(_error(("dt",), f"mean_motion*dt is {phase:.6g} rad per step, more than one orbit "
                                 f"({MAX_PHASE_PER_STEP:.6g} rad): take a shorter step", self.dt))
        if not errors:
            errors = self._distance_errors()
        if errors:
            raise ValidationError.from_exception_data("Scenario", errors)
        return self

    def _distance_errors(self) -> list[InitErrorDetails]:
        """Starts and goals closer than required, to another agent's (found by a k-d tree, so a large swarm
        costs N log N) or to an obstacle: ordered by agent, its agent errors before its obstacle errors."""
        from scipy.spatial import cKDTree  # imported here: it costs a tenth of a second, paid by swarms only

        errors: list[InitErrorDetails] = []
        need = self.agent_separation * (1 - DISTANCE_TOLERANCE)
        for name, states in (("start", self.starts), ("goal", self.goals)):
            found: list[tuple[int, int, int, InitErrorDetails]] = []  # (agent, 0 agent | 1 obstacle, other, error)
            pos = states[:, : self.dim]
            pairs = cKDTree(pos).query_pairs(need, output_type="ndarray") if self.n_agents > 1 else np.empty((0, 2))
            for i, j in sorted(pairs.tolist()):
                dist = float(np.linalg.norm(pos[i] - pos[j]))
                if dist < need:
                    found.append((i, 0, j, _error(
                        ("agents", j, name), f"{name} is {dist:.6g} from agent {i}'s, less than the required "
                        f"{self.agent_separation:.6g} (2*agent_radius + clearance)", list(states[j]))))
            if self.n_obstacles:
                dist = np.linalg.norm(pos[:, None] - self.obstacle_centers[None], axis=-1)  # (N, M)
                for i, m in zip(*np.nonzero(dist < self.obstacle_separation * (1 - DISTANCE_TOLERANCE)), strict=True):
                    found.append((int(i), 1, int(m), _error(
                        ("agents", int(i), name), f"{name} is {dist[i, m]:.6g} from obstacle {m}'s center, less than "
                        f"the required {self.obstacle_separation[m]:.6g} (agent_radius + radius + clearance)",
                        list(states[i]))))
            errors += [error for *_, error in sorted(found, key=lambda f: f[:3])]
        return errors

    # Derived quantities, as numpy arrays with documented shapes.
    @property
    def dim(self) -> int:
        """Spatial dimension (2 or 3); also the control dimension."""
        return self.dynamics.spatial_dim

    @property
    def nx(self) -> int:
        return 2 * self.dim

    @property
    def nu(self) -> int:
        return self.dim

    def __eq__(self, other: object) -> bool:
        """Equal fields; the cached arrays (`starts`, `goals`, ...) derive from them and do not take part."""
        if not isinstance(other, Scenario):
            return NotImplemented
        return self.model_dump() == other.model_dump()

    __hash__ = None  # fields are lists: a scenario is not hashable

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    @cached_property
    def starts(self) -> np.ndarray:
        """(N, nx) start states."""
        return np.array([a.start for a in self.agents], dtype=float)

    @cached_property
    def goals(self) -> np.ndarray:
        """(N, nx) goal states."""
        return np.array([a.goal for a in self.agents], dtype=float)

    @cached_property
    def obstacle_centers(self) -> np.ndarray:
        """(M, dim) obstacle centers."""
        return np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, self.dim)

    @cached_property
    def obstacle_radii(self) -> np.ndarray:
        """(M,) obstacle radii."""
        return np.array([o.radius for o in self.obstacles], dtype=float)

    @property
    def agent_separation(self) -> float:
        """Required center distance between two agents."""
        return 2 * self.agent_radius + self.clearance

    @property
    def obstacle_separation(self) -> np.ndarray:
        """(M,) required center distance between an agent and each obstacle."""
        return self.agent_radius + self.obstacle_radii + self.clearance

    @property
    def duration(self) -> float:
        return self.dt * self.horizon


def load_scenario(data: dict | str | bytes, limits: Limits = DEFAULT_LIMITS) -> Scenario:
    """Validate a scenario from a dict or a JSON document."""
    ctx = {"limits": limits}
    if isinstance(data, dict):
        return Scenario.model_validate(data, context=ctx)
    return Scenario.model_validate_json(data, context=ctx)


def describe_errors(err: ValidationError) -> str:
    """One line per error: dotted field path and reason."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "scenario"
        parts.append(f"{loc}: {e['msg']}")
    return "; ".join(parts)
