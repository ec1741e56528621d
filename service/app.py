"""App factory and lifecycle: `create_app(settings)`; `app_context(app)` starts and stops the runtime parts
(store, models, worker pool, dispatcher). FastAPI's lifespan uses it; in-process tests may enter it directly,
since httpx's ASGITransport runs no lifespan events."""

from __future__ import annotations

import contextlib
import gc
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse

from planner.families import FAMILIES, sample
from service import api
from service.guess_adapter import LoadedModels, load_models, make_guess
from service.jobs import JobManager
from service.metrics import MetricsMiddleware, ServiceMetrics
from service.pool import RefinePool
from service.settings import Settings
from service.store import JobStore

log = logging.getLogger("service")


@dataclass
class ServiceState:
    settings: Settings
    metrics: ServiceMetrics
    validation_context: dict[str, Any]
    store: JobStore | None = None
    pool: RefinePool | None = None
    jobs: JobManager | None = None
    models: LoadedModels | None = None
    models_error: str | None = None
    running: bool = False


def limit_blas_threads(n: int) -> None:
    """Cap BLAS threads in this process (threadpoolctl): a 2-thread OpenBLAS makes a pro-10 forward pass
    ~15x slower on a busy 2-core machine than one thread does."""
    if n <= 0:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        log.warning("threadpoolctl is not installed: BLAS keeps its default thread count")
        return
    threadpool_limits(limits=n)


@contextlib.asynccontextmanager
async def app_context(app: FastAPI) -> AsyncIterator[FastAPI]:
    """Start the store, the models and the workers; stop them on exit. Entering twice is a no-op."""
    svc: ServiceState = app.state.svc
    if svc.running:
        yield app
        return
    s = svc.settings
    limit_blas_threads(s.blas_threads)
    svc.store = JobStore(s.store_path)
    try:
        svc.models = load_models(s.model_dir)
        svc.models_error = None
        for family in FAMILIES:  # pay first-call costs (matrix exponentials, model warm-up) before traffic
            make_guess(sample(family, 0), svc.models)
    except Exception as exc:  # not ready; guesses fall back to interpolation
        log.exception("could not load the guess models from %s", s.model_dir)
        svc.models_error = f"could not load models from {s.model_dir}: {exc}"
    # Startup objects (modules, schemas, models) leave the cyclic GC: a full collection of this process
    # took ~74 ms, a p99 spike for whichever requests it landed on; after freeze() it takes microseconds.
    gc.collect()
    gc.freeze()
    svc.pool = RefinePool(s.workers, nice=s.worker_nice)
    svc.jobs = JobManager(svc.store, svc.pool, svc.metrics, s.queue_size, s.result_ttl_s)
    await svc.jobs.start()
    svc.running = True
    try:
        yield app
    finally:
        svc.running = False
        await svc.jobs.stop()
        svc.store.close()


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    async with app_context(app):
        yield


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the request models whose bodies the handlers validate themselves."""
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in api.REQUEST_MODELS:
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        components.update(js.pop("$defs", {}))
        components[model.__name__] = js
    app.openapi_schema = doc
    return doc


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal error; see the service log"}, status_code=500)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = ServiceMetrics()
    app = FastAPI(
        title="Swarm planner",
        version="1",
        description="An instant trajectory from the network for a spacecraft-swarm scenario, and the plan "
        "refined by SCP on OSQP (warm-started from it) asynchronously. Every answer reports fuel, constraint "
        "violations and latency.",
        lifespan=_lifespan,
    )
    app.state.svc = ServiceState(
        settings=settings,
        metrics=metrics,
        validation_context={"limits": settings.limits, "job_timeout_s": settings.job_timeout_s},
    )
    app.include_router(api.v1)
    app.include_router(api.ops)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_exception_handler(Exception, _internal_error)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
