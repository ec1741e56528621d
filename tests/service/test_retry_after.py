"""Retry-After follows the backlog: clients turned away together are told to come back one drain interval
apart (the recent refine time per worker), not all at the same second."""

from __future__ import annotations

import time
from typing import Any

import pytest

from service.core.status import JobStatus
from service.worker import refine_job
from tests.cases import small
from tests.service.conftest import Running, finished, make_settings, running
from tests.service.slow import SLOW_DT, refine_or_sleep, slow

pytestmark = pytest.mark.anyio

NAP_S = 1.5  # every unmarked plan takes at least this long: the recent refine time is known from below


def napping(scenario: dict[str, Any], *args: Any) -> dict[str, Any]:
    """Marked plans sleep until stopped (`refine_or_sleep`); others sleep NAP_S, then are refined for real."""
    if scenario["dt"] == SLOW_DT:
        return refine_or_sleep(scenario, *args)
    time.sleep(NAP_S)
    return refine_job(scenario, *args)


async def test_clients_turned_away_together_are_told_to_retry_one_drain_interval_apart(tmp_path):
    async with Running(make_settings(tmp_path, workers=1, queue_size=2), refine_job=napping) as c:
        first = (await c.post("/v1/plans", json={"scenario": small(1)})).json()["id"]
        assert (await finished(c, first))["status"] == JobStatus.SUCCEEDED  # one refine of at least NAP_S
        held = [(await c.post("/v1/plans", json={"scenario": slow(k)})).json()["id"] for k in (1, 2)]
        await running(c, held[0])
        waits = []
        for k in range(3):
            r = await c.post("/v1/plans", json={"scenario": small(k + 2)})
            assert r.status_code == 429
            waits.append(int(r.headers["Retry-After"]))
        # One worker frees a place every NAP_S or more: the k-th client waits k of those, rounded up.
        assert waits[0] >= NAP_S and waits[0] < waits[1] < waits[2]
        for k, wait in enumerate(waits, 1):
            assert wait >= k * NAP_S
        for plan_id in held:
            await c.delete(f"/v1/plans/{plan_id}")
