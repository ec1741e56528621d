"""Discovery: the loaded guess models (GET /v1/models) and sampled scenarios (GET /v1/scenarios/sample)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Query
from fastapi.responses import Response

from planner import FAMILIES, Scenario, sample
from service.api.deps import State
from service.api.encoding import json_response
from service.api.guard import guarded_router
from service.guess_adapter import INTERPOLATION_CARD

MAX_SEED = 2**32 - 1  # the samplers' seeds are numpy's 32-bit seeds

router = guarded_router(tags=["discovery"])

FamilyName = Literal[tuple(FAMILIES)]  # type: ignore[valid-type]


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


@router.get("/scenarios/sample", summary="A scenario sampled from one of the paper's families",
            response_model=Scenario)
async def get_sample(
    family: Annotated[FamilyName, Query(description="scenario family")] = "di2d-1",  # type: ignore[valid-type]
    seed: Annotated[int, Query(ge=0, le=MAX_SEED)] = 0,
) -> Response:
    return json_response(sample(family, seed).model_dump(mode="json"))
