"""PNG of a plan with `planner.plotting.plot_plan`: the guess dashed, the refined paths solid, safety circles.

`PlotRenderer` renders in worker threads, never on the event loop, and bounds how many renders run or wait
at once (each holds a core for seconds, and matplotlib draws one figure at a time); past the bound it
refuses at once (`PlotsBusy`, a 429 with Retry-After) instead of queueing clients for many seconds. A plan's
guess never changes and its refined plan is written once, so each finished PNG is kept and served again.
"""

from __future__ import annotations

import io
import math
import threading
import time
from collections import OrderedDict
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from starlette.concurrency import run_in_threadpool  # noqa: E402

from planner import Scenario  # noqa: E402
from planner.plotting import plot_plan  # noqa: E402
from service import jsonio  # noqa: E402
from service.core.config import admitted  # noqa: E402

PLOT_CACHE_SIZE = 64  # finished PNGs kept, most recently served first: the plans a team is looking at now
RENDER_S_PRIOR = 1.0  # the render-time estimate behind Retry-After before any plot has been drawn
RENDER_S_MEMORY = 0.8  # weight of the previous estimate in its moving average

_lock = threading.Lock()  # matplotlib's global state (font cache, rcParams, pyplot's figures) is not thread-safe


def render_png(scenario: Scenario, states: np.ndarray | None, guess_states: np.ndarray | None) -> bytes:
    """PNG bytes; `states` is the refined plan (None until it exists), `guess_states` the guess."""
    with _lock:
        main = states if states is not None else guess_states
        fig = plot_plan(scenario, main, guess_states=guess_states if states is not None else None)
        try:
            buf = io.BytesIO()
            fig.savefig(buf, format="png")
            return buf.getvalue()
        finally:
            plt.close(fig)  # pyplot keeps figures alive until closed


def _states(section: str | None) -> np.ndarray | None:
    return np.asarray(jsonio.loads(section)["states"], dtype=float) if section else None


def render_row(row: dict[str, Any]) -> bytes:
    """The PNG of a stored plan (its scenario and sections decoded here, off the event loop too)."""
    return render_png(admitted(jsonio.loads(row["scenario"])), _states(row["refined"]), _states(row["guess"]))


class PlotsBusy(Exception):
    def __init__(self, renders: int, retry_after: int):
        super().__init__(f"{renders} plots are being drawn; retry after {retry_after} s")
        self.retry_after = retry_after


class PlotRenderer:
    """Renders plan PNGs in worker threads, at most `renders` at once (running or waiting), with a cache."""

    def __init__(self, renders: int, cache_size: int = PLOT_CACHE_SIZE):
        self.renders = renders
        self._slots = threading.BoundedSemaphore(renders)
        self._cache: OrderedDict[str, bytes] = OrderedDict()
        self._cache_size = cache_size
        self._render_s = RENDER_S_PRIOR  # moving average, for Retry-After

    @staticmethod
    def key(row: dict[str, Any]) -> str:
        """The plan and which of its two pictures (the guess alone, or the refined plan over it)."""
        return f"{row['id']}:{'refined' if row['refined'] else 'guess'}"

    async def png(self, row: dict[str, Any]) -> bytes:
        """The plan's PNG: from the cache, else rendered in a thread; PlotsBusy when every slot is taken."""
        key = self.key(row)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        if not self._slots.acquire(blocking=False):
            raise PlotsBusy(self.renders, max(1, math.ceil(self._render_s * self.renders)))
        png = await run_in_threadpool(self._render_then_release, row)
        self._cache[key] = png
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return png

    def _render_then_release(self, row: dict[str, Any]) -> bytes:
        """In the worker thread; the slot is released when the render ends, even if its client has gone."""
        t0 = time.perf_counter()
        try:
            return render_row(row)
        finally:
            self._render_s = RENDER_S_MEMORY * self._render_s + (1 - RENDER_S_MEMORY) * (time.perf_counter() - t0)
            self._slots.release()
