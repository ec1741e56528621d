"""Operations, without the API key: liveness (/healthz), readiness (/readyz), Prometheus metrics (/metrics)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.deps import State
from service.api.encoding import json_response
from service.core.state import ServiceState

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="The process is up")
async def healthz() -> Response:
    return json_response({"status": "ok"})


def readiness(svc: ServiceState) -> dict[str, Any]:
    """Ready: at least one model loaded and at least one worker alive; with the worker slots and the queue.
    A model folder without a model is not ready: every guess would be the straight line."""
    error = svc.models_error or (svc.models.problem if svc.models else None)
    models_ok = svc.models is not None and error is None
    pool = svc.pool
    alive = pool.alive if pool is not None else 0
    return {
        "ready": models_ok and alive > 0,
        "models": {"loaded": models_ok, "source": svc.models.source if svc.models else None,
                   "count": svc.models.count if svc.models else 0, "error": error},
        "workers": {"alive": alive, "total": len(pool.slots) if pool else 0, "slots": pool.describe() if pool else []},
        "queue": {"in_flight": svc.jobs.inflight if svc.jobs else 0, "capacity": svc.settings.queue_size},
    }


@router.get("/readyz", summary="Models loaded and workers alive (503 otherwise)",
            responses={503: {"description": "not ready"}})
async def readyz(svc: State) -> Response:
    doc = readiness(svc)
    return json_response(doc, status=200 if doc["ready"] else 503)


@router.get("/metrics", summary="Prometheus metrics (text format)", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}})
async def metrics(svc: State) -> Response:
    if svc.pool is not None:
        svc.metrics.workers_alive.set(svc.pool.alive)
    return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)
