"""Entry points: `serve(host, port)` for `planner serve`, and `python -m service`."""

from __future__ import annotations

import logging

from fastapi import FastAPI

from service import worker
from service.app import create_app
from service.core.config import Settings
from service.jobs import RefineJob

GRACEFUL_SHUTDOWN_S = 5  # running plans go back to the queue within this on SIGTERM
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def app_factory() -> FastAPI:
    """For `uvicorn --factory service.main:app_factory`; settings from PLANNER_* variables."""
    return create_app(Settings())


def serve(host: str | None = None, port: int | None = None, refine_job: RefineJob = worker.refine_job) -> None:
    """Run the service with uvicorn; host and port override PLANNER_HOST / PLANNER_PORT."""
    import uvicorn

    settings = Settings()
    updates = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
    if updates:
        settings = settings.model_copy(update=updates)
    logging.basicConfig(level=settings.log_level.upper(), format=LOG_FORMAT)
    uvicorn.run(
        create_app(settings, refine_job=refine_job),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        access_log=False,
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
    )
