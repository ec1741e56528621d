"""Entry points: `serve(host, port)` for `planner serve`, and `python -m service`."""

from __future__ import annotations

import logging

from fastapi import FastAPI

from service.app import create_app
from service.settings import Settings


def app_factory() -> FastAPI:
    """For `uvicorn --factory service.main:app_factory`; settings from PLANNER_* variables."""
    return create_app(Settings())


def serve(host: str | None = None, port: int | None = None) -> None:
    """Run the service with uvicorn; host and port override PLANNER_HOST / PLANNER_PORT."""
    import uvicorn

    settings = Settings()
    updates = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
    if updates:
        settings = settings.model_copy(update=updates)
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        access_log=False,
        timeout_graceful_shutdown=5,
    )
