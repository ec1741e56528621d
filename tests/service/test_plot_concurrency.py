"""plot.png: rendered off the event loop, a bounded number at once (429 with Retry-After beyond), each finished
picture kept. A deliberately slow render (held until the test releases it) stands in for a heavy plot."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service import plot
from tests.service.conftest import Running, make_settings
from tests.service.slow import slow

pytestmark = pytest.mark.anyio
BOUND_S = 20  # a bound on any one wait, never an expected duration
FAKE_PNG = b"\x89PNG fake"


class HeldRender:
    """Stands in for `service.plot.render_row`: each render blocks its worker thread until released."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.calls = 0
        self.threads: set[int] = set()
        self._lock = threading.Lock()

    def __call__(self, row: dict) -> bytes:
        with self._lock:
            self.calls += 1
            self.threads.add(threading.get_ident())
        assert self.release.wait(BOUND_S), "the test never released the render"
        return FAKE_PNG

    async def started(self, n: int) -> None:
        deadline = time.monotonic() + BOUND_S
        while self.calls < n and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert self.calls >= n, f"{self.calls} of {n} renders started"


@pytest.fixture
def held(monkeypatch) -> HeldRender:
    fake = HeldRender()
    monkeypatch.setattr(plot, "render_row", fake)
    yield fake
    fake.release.set()


async def _plans(c, n: int) -> list[str]:
    return [(await c.post("/v1/plans", json={"scenario": slow(seed)})).json()["id"] for seed in range(1, n + 1)]


async def test_healthz_answers_while_a_plot_renders(tmp_path, held):
    async with Running(make_settings(tmp_path)) as c:
        (plan_id,) = await _plans(c, 1)
        drawing = asyncio.create_task(c.get(f"/v1/plans/{plan_id}/plot.png"))
        await held.started(1)
        assert (await asyncio.wait_for(c.get("/healthz"), BOUND_S)).status_code == 200
        assert not drawing.done()  # the render is still held, and the loop answered anyway
        held.release.set()
        r = await asyncio.wait_for(drawing, BOUND_S)
    assert r.status_code == 200 and r.content == FAKE_PNG
    assert threading.get_ident() not in held.threads  # rendered in a worker thread, not on the loop


async def test_plots_beyond_the_bound_answer_429_with_retry_after_at_once(tmp_path, held):
    async with Running(make_settings(tmp_path, plot_renders=2)) as c:
        ids = await _plans(c, 3)
        drawing = [asyncio.create_task(c.get(f"/v1/plans/{i}/plot.png")) for i in ids[:2]]
        await held.started(2)
        r = await asyncio.wait_for(c.get(f"/v1/plans/{ids[2]}/plot.png"), BOUND_S)
        assert r.status_code == 429, r.status_code
        assert int(r.headers["retry-after"]) >= 1 and "retry after" in r.json()["detail"]
        held.release.set()
        assert [(await asyncio.wait_for(d, BOUND_S)).status_code for d in drawing] == [200, 200]
        assert (await c.get(f"/v1/plans/{ids[2]}/plot.png")).status_code == 200  # a slot is free again


async def test_a_finished_plot_is_served_again_without_rendering(tmp_path, held):
    held.release.set()
    async with Running(make_settings(tmp_path)) as c:
        (plan_id,) = await _plans(c, 1)
        first = await c.get(f"/v1/plans/{plan_id}/plot.png")
        again = await c.get(f"/v1/plans/{plan_id}/plot.png")
    assert first.content == again.content == FAKE_PNG
    assert held.calls == 1


async def test_the_real_plot_is_a_png(tmp_path):
    async with Running(make_settings(tmp_path)) as c:
        (plan_id,) = await _plans(c, 1)
        r = await c.get(f"/v1/plans/{plan_id}/plot.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content.startswith(b"\x89PNG\r\n\x1a\n")
