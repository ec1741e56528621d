"""PNG of a plan with `planner.plotting.plot_plan`: the guess dashed, the refined paths solid, safety circles."""

from __future__ import annotations

import io
import threading

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from planner import Scenario  # noqa: E402
from planner.plotting import plot_plan  # noqa: E402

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
