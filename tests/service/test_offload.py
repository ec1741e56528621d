"""Large requests do their heavy work (the guess and its metrics) in a worker thread, so the event loop keeps
answering others; small ones stay on the loop, where the hand-off would cost as much as the work."""

from __future__ import annotations

import threading

import pytest

from planner import sample
from service.api import admission
from service.api.routes import sync
from tests.cases import small
from tests.service.conftest import Running, make_settings

pytestmark = pytest.mark.anyio
LARGE = sample("pro-10", 0).model_dump(mode="json")  # ten deputies over a hundred steps


def _threads_of(monkeypatch, module, name: str) -> list[int]:
    """Replace `module.name` by itself recording the thread of each call; the threads, in call order."""
    threads: list[int] = []
    real = getattr(module, name)

    def recording(*args, **kwargs):
        threads.append(threading.get_ident())
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, recording)
    return threads


async def test_a_large_plan_is_guessed_off_the_event_loop_and_a_small_one_on_it(tmp_path, monkeypatch):
    guesses = _threads_of(monkeypatch, admission, "make_guess")
    async with Running(make_settings(tmp_path)) as c:
        large = await c.post("/v1/plans", json={"scenario": LARGE})
        small_plan = await c.post("/v1/plans", json={"scenario": small()})
        for r in (large, small_plan):
            assert r.status_code == 202, r.text
            await c.delete(r.headers["location"])
    assert guesses[0] != threading.get_ident()
    assert guesses[1] == threading.get_ident()


async def test_a_large_guess_and_a_large_evaluation_run_off_the_event_loop(tmp_path, monkeypatch):
    guesses = _threads_of(monkeypatch, admission, "make_guess")
    evaluations = _threads_of(monkeypatch, sync, "evaluate")
    async with Running(make_settings(tmp_path)) as c:
        guess = (await c.post("/v1/guess", json={"scenario": LARGE})).json()["guess"]
        r = await c.post("/v1/evaluate", json={"scenario": LARGE, "states": guess["states"],
                                               "controls": guess["controls"]})
    assert r.status_code == 200, r.text
    assert guesses and evaluations
    assert threading.get_ident() not in {*guesses, *evaluations}
