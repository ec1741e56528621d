"""Discovery: the loaded guess models (GET /v1/models) and sampled scenarios (GET /v1/scenarios/sample)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Query
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from planner import FAMILIES, SWARM_FAMILIES, Scenario, sample, sample_swarm
from service.api.deps import State
from service.api.encoding import json_response
from service.api.errors import unprocessable
from service.api.guard import guarded_router
from service.guess_adapter import INTERPOLATION_CARD

MAX_SEED = 2**32 - 1  # the samplers' seeds are numpy's 32-bit seeds
AGENTS_LOC = ["query", "agents"]

router = guarded_router(tags=["discovery"])

FamilyName = Literal[tuple([*FAMILIES, *SWARM_FAMILIES])]  # type: ignore[valid-type]


@router.get("/models", summary="The loaded guess models, with model-card metadata")
async def get_models(svc: State) -> Response:
    models = svc.models
    return json_response({
        "source": models.source if models else None,
        "model_dir": svc.settings.model_dir,
        "models": models.cards if models else [],
        "fallback": INTERPOLATION_CARD,
        "error": svc.models_error,
    })


@router.get("/scenarios/sample", summary="A scenario sampled from a family: the paper's four, or one of any size",
            response_model=Scenario,
            description=f"The paper's families ({', '.join(FAMILIES)}) have a fixed size and take no `agents`. "
                        f"The scalable families ({', '.join(SWARM_FAMILIES)}) need `agents`, at most the "
                        "service's `PLANNER_MAX_AGENTS`. The same family, seed and size always give the same "
                        "scenario.")
async def get_sample(
    svc: State,
    family: Annotated[FamilyName, Query(description="scenario family")] = "di2d-1",  # type: ignore[valid-type]
    seed: Annotated[int, Query(ge=0, le=MAX_SEED)] = 0,
    agents: Annotated[int | None, Query(ge=1, description=f"number of agents: required for {', '.join(SWARM_FAMILIES)}"
                                        ", refused for the paper's fixed-size families; at most the service's "
                                        "PLANNER_MAX_AGENTS")] = None,
) -> Response:
    if family in FAMILIES:
        if agents is not None:
            raise unprocessable(AGENTS_LOC, f"{family} is one of the paper's fixed-size families; those sized by "
                                            f"agents are {', '.join(SWARM_FAMILIES)}")
        return json_response(_admitted(sample(family, seed), family, svc.settings.limits).model_dump(mode="json"))
    if agents is None:
        raise unprocessable(AGENTS_LOC, f"{family} is sized by agents; give the number of agents")
    limit = svc.settings.limits.max_agents
    if agents > limit:
        raise unprocessable(AGENTS_LOC, f"{agents} agents exceed the limit of {limit}")
    # A large swarm takes a noticeable time to place and encode: done in a worker thread, off the event loop.
    return json_response(await run_in_threadpool(_swarm_document, family, agents, seed, svc.settings.limits))


def _swarm_document(family: str, agents: int, seed: int, limits) -> dict:
    return _admitted(sample_swarm(family, agents, seed), family, limits).model_dump(mode="json")


def _admitted(scenario: Scenario, family: str, limits) -> Scenario:
    """The sampled scenario, or a 422 naming the family when this service's size limits would refuse it (a
    service run with PLANNER_MAX_HORIZON below 100 cannot plan a PRO transfer, so it does not sample one)."""
    for size, limit, setting in ((scenario.horizon, limits.max_horizon, "PLANNER_MAX_HORIZON"),
                                 (scenario.n_obstacles, limits.max_obstacles, "PLANNER_MAX_OBSTACLES")):
        if size > limit:
            what = ("step" if setting == "PLANNER_MAX_HORIZON" else "obstacle") + ("s" if size != 1 else "")
            raise unprocessable(["query", "family"], f"{family} scenarios have {size} {what}, above this service's "
                                                     f"limit of {limit} ({setting})")
    return scenario
