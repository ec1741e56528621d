"""OpenAPI examples of the request bodies: a sampled scenario of each family (seed 0)."""

from __future__ import annotations

from typing import Any

from planner import FAMILIES, Scenario, sample
from planner.guesses import interpolation

EXAMPLE_SEED = 0
EXAMPLE_DIGITS = 3  # rounded obstacle centers and plan values keep the examples readable
PLAN_DIGITS = 4


def _example_scenario(family: str = "di2d-1", seed: int = EXAMPLE_SEED) -> dict[str, Any]:
    data = sample(family, seed).model_dump(mode="json")
    for obs in data.get("obstacles", []):
        obs["center"] = [round(c, EXAMPLE_DIGITS) for c in obs["center"]]
    return data


def _rounded(array: Any) -> list:
    return [[[round(v, PLAN_DIGITS) for v in row] for row in agent] for agent in array.tolist()]


EXAMPLE_SCENARIO = _example_scenario()
_EX_STATES, _EX_CONTROLS = interpolation(Scenario.model_validate(EXAMPLE_SCENARIO))
EXAMPLE_STATES = _rounded(_EX_STATES)
EXAMPLE_CONTROLS = _rounded(_EX_CONTROLS)


def scenario_examples(options: dict[str, Any] | None = None) -> dict[str, Any]:
    """`openapi_examples` of a body holding a scenario (and `options`, when given), one per family."""
    out = {}
    for family in FAMILIES:
        value: dict[str, Any] = {"scenario": sample(family, EXAMPLE_SEED).model_dump(mode="json")}
        if options is not None:
            value["options"] = options
        out[family] = {"summary": f"sampled {family} scenario (seed {EXAMPLE_SEED})", "value": value}
    return out


def evaluate_examples() -> dict[str, Any]:
    return {"di2d-1": {"summary": "straight-line plan of a di2d-1 scenario",
                       "value": {"scenario": EXAMPLE_SCENARIO, "states": EXAMPLE_STATES, "controls": EXAMPLE_CONTROLS}}}
