"""App factory and lifecycle: `create_app(settings)`; `app_context(app)` starts and stops the runtime parts
(store, models, worker pool, dispatcher). FastAPI's lifespan uses it; in-process tests may enter it directly,
since httpx's ASGITransport runs no lifespan events.

The app answers only the configured Host names (DNS rebinding), CORS only for configured origins, and
serves its API docs' scripts and styles itself (fastapi-offline), so /docs and /redoc work without internet.
"""

from __future__ import annotations

import contextlib
import gc
import logging
from collections.abc import AsyncIterator

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from starlette.middleware.cors import CORSMiddleware
from starlette.middleware.trustedhost import TrustedHostMiddleware

from planner import FAMILIES, sample
from planner.learning.distribution import sample_class
from service import worker
from service.api import errors, schemas
from service.api.routes import ROUTERS
from service.core.config import Settings
from service.core.shutdown import Shutdown
from service.core.state import ServiceState
from service.guess_adapter import load_models, make_guess
from service.jobs import JobManager, RefineJob
from service.metrics import MetricsMiddleware, ServiceMetrics
from service.plot import PlotRenderer
from service.pool import RefinePool
from service.store import JobStore

log = logging.getLogger("service")
WARMUP_SEED = 0  # any scenario of a family pays its first-call costs

DESCRIPTION = ("An instant trajectory from the network for a spacecraft-swarm scenario, and the plan refined by SCP "
               "on OSQP (warm-started from it) asynchronously. Every answer reports fuel, constraint violations and "
               "latency.")
CORS_METHODS = ["GET", "POST", "DELETE"]  # every method the API answers
CORS_HEADERS = ["Content-Type", "X-API-Key", "Authorization"]  # what a client sends: the body type, the key
CORS_EXPOSED = ["Location", "Retry-After"]  # what a client reads: the new plan, when to retry
SWAGGER_UI = {"validatorUrl": None}  # no badge from Swagger's online validator: the docs page loads nothing remote


def limit_blas_threads(n: int) -> None:
    """Cap BLAS threads in this process (threadpoolctl): one sample's small matrix products run fastest, and
    with the least jitter, on one thread; 0 leaves the library default."""
    if n <= 0:
        return
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=n)


def _load_models(svc: ServiceState) -> None:
    """Load the models and pay each family's and each general model's class's first-call costs (matrix
    exponentials, imports, warm-up) before traffic; on failure the service is not ready and guesses are the
    straight line."""
    s = svc.settings
    try:
        svc.models = load_models(s.model_dir)
        svc.models_error = None
        for family in FAMILIES:
            make_guess(sample(family, WARMUP_SEED), svc.models)
        for name in sorted({c["card"]["class"] for c in svc.models.cards if c["role"] == "general"}):
            make_guess(sample_class(name, WARMUP_SEED), svc.models)
    except Exception as exc:
        log.exception("could not load the guess models from %s", s.model_dir)
        svc.models, svc.models_error = None, f"could not load models from {s.model_dir}: {exc}"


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
    _load_models(svc)
    # Startup objects (modules, schemas, models) leave the cyclic GC: a full collection of them is a latency
    # spike for whichever requests it lands on; after freeze() a collection skips them.
    gc.collect()
    gc.freeze()
    svc.pool = RefinePool(s.workers, nice=s.worker_nice)
    svc.jobs = JobManager(svc.store, svc.pool, svc.metrics, s.queue_size, s.result_ttl_s, refine_job=svc.refine_job)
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


def create_app(settings: Settings | None = None, refine_job: RefineJob = worker.refine_job) -> FastAPI:
    """The service app. `refine_job` is what a worker runs for each plan (a picklable module-level function)."""
    settings = settings or Settings()
    metrics = ServiceMetrics()
    app = FastAPIOffline(title="Swarm planner", version="1", description=DESCRIPTION, lifespan=_lifespan,
                         separate_input_output_schemas=False, swagger_ui_parameters=SWAGGER_UI)
    app.state.svc = ServiceState(settings=settings, metrics=metrics, refine_job=refine_job)
    schemas.install_openapi(app, settings)
    app.state.shutdown = Shutdown()
    app.state.plots = PlotRenderer(settings.plot_renders)
    for router in ROUTERS:
        app.include_router(router)
    # The last added is the outermost: metrics count every request, a wrong Host included.
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=CORS_METHODS,
                           allow_headers=CORS_HEADERS, expose_headers=CORS_EXPOSED)
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=settings.trusted_hosts)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    errors.install(app)
    return app


def begin_shutdown(app: FastAPI) -> None:
    """The server has begun to stop: open event streams send their last event, long-polls answer 503."""
    app.state.shutdown.begin()
