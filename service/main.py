"""Entry points: `serve(host, port)` for `planner serve`, and `python -m service`."""

from __future__ import annotations

import logging
import socket

import uvicorn
from fastapi import FastAPI

from service import worker
from service.app import begin_shutdown, create_app
from service.core.config import Settings
from service.jobs import RefineJob

GRACEFUL_SHUTDOWN_S = 5  # running plans go back to the queue within this on SIGTERM
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def app_factory() -> FastAPI:
    """For `uvicorn --factory service.main:app_factory`; settings from PLANNER_* variables."""
    return create_app(Settings())


class _Server(uvicorn.Server):
    """uvicorn's server, telling the app as it begins to stop, before it waits for open connections (so
    streams and long-polls answer at once rather than being cancelled at the graceful timeout)."""

    def __init__(self, config: uvicorn.Config, app: FastAPI):
        super().__init__(config)
        self._app = app

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        begin_shutdown(self._app)
        await super().shutdown(sockets)


def serve(host: str | None = None, port: int | None = None, refine_job: RefineJob = worker.refine_job) -> None:
    """Run the service with uvicorn; host and port override PLANNER_HOST / PLANNER_PORT."""
    settings = Settings()
    updates = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
    if updates:
        settings = settings.model_copy(update=updates)
    logging.basicConfig(level=settings.log_level.upper(), format=LOG_FORMAT)
    app = create_app(settings, refine_job=refine_job)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            access_log=False, timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S)
    _Server(config, app).run()
