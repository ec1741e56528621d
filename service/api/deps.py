"""`Annotated` dependencies of the routes: the service state, the API-key schemes, a stored plan.

The API key itself is checked by `service.api.guard.GuardedRoute` before the body is read; the security
dependencies here declare its two schemes (X-API-Key, Bearer) in the generated OpenAPI document.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, Request, Security
from fastapi.security import APIKeyHeader, HTTPBearer

from service.core.state import ServiceState

PLAN_ID_MAX_LENGTH = 64  # ids are 32 hex digits; longer path segments are refused before the store is asked


def get_state(request: Request) -> ServiceState:
    return request.app.state.svc


State = Annotated[ServiceState, Depends(get_state)]

API_KEY_SCHEMES = [
    Security(APIKeyHeader(name="X-API-Key", auto_error=False, description="the service's API key")),
    Security(HTTPBearer(auto_error=False, description="the service's API key as a bearer token")),
]

PlanId = Annotated[str, Path(description="the id answered by POST /v1/plans", max_length=PLAN_ID_MAX_LENGTH)]


def find_row(svc: ServiceState, plan_id: str) -> dict[str, Any]:
    """The stored plan, or 404 (unknown, or past its TTL)."""
    row = svc.store.get(plan_id, ttl_s=svc.settings.result_ttl_s)
    if row is None:
        raise HTTPException(404, f"no plan with id {plan_id!r} (unknown, or expired after "
                                 f"{svc.settings.result_ttl_s:g} s)")
    return row


def get_row(svc: State, plan_id: PlanId) -> dict[str, Any]:
    return find_row(svc, plan_id)


PlanRow = Annotated[dict[str, Any], Depends(get_row)]
