"""Shared fixtures of the service tests: settings, an app with its runtime started, a client on it."""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest

from service.app import app_context, create_app
from service.core.config import Settings
from service.core.status import TERMINAL, JobStatus
from tests.service.slow import refine_or_sleep

CLIENT_TIMEOUT_S = 60  # an upper bound for any one request, never an expected duration


@pytest.fixture(scope="module")
def anyio_backend():
    return "asyncio"


def make_settings(tmp_path, **kw) -> Settings:
    base = {"store_path": str(tmp_path / "jobs.sqlite"), "workers": 1, "queue_size": 8, "job_timeout_s": 60}
    return Settings(**{**base, **kw})


class Running:
    """An app with its runtime started (workers run `refine_or_sleep`), and a client on it."""

    def __init__(self, s: Settings, refine_job=refine_or_sleep):
        self.app = create_app(s, refine_job=refine_job)
        self._ctx = app_context(self.app)

    async def __aenter__(self) -> httpx.AsyncClient:
        await self._ctx.__aenter__()
        self.client = httpx.AsyncClient(transport=httpx.ASGITransport(app=self.app), base_url="http://127.0.0.1",
                                        timeout=CLIENT_TIMEOUT_S)
        return self.client

    async def __aexit__(self, *exc) -> None:
        await self.client.aclose()
        await self._ctx.__aexit__(*exc)


@pytest.fixture(scope="module")
async def client(tmp_path_factory):
    """One service with two workers for a test module."""
    async with Running(make_settings(tmp_path_factory.mktemp("svc"), workers=2)) as c:
        yield c


async def wait_status(client: httpx.AsyncClient, plan_id: str, want: set[str], limit_s: float = 30) -> dict:
    """Poll until the plan's status is in `want` (or the bound passes; the caller asserts the status)."""
    deadline = time.monotonic() + limit_s
    while True:
        doc = (await client.get(f"/v1/plans/{plan_id}", params={"wait": 0.2})).json()
        if doc["status"] in want or time.monotonic() > deadline:
            return doc
        await asyncio.sleep(0.05)


async def finished(client: httpx.AsyncClient, plan_id: str, limit_s: float = 60) -> dict:
    return await wait_status(client, plan_id, set(TERMINAL), limit_s)


async def running(client: httpx.AsyncClient, plan_id: str) -> dict:
    doc = await wait_status(client, plan_id, {JobStatus.RUNNING})
    assert doc["status"] == JobStatus.RUNNING, doc
    return doc
