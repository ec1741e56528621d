"""The `train` extra: data generation and training need packages that serving does not (torch, tqdm).

`pip install .` serves and solves; `pip install '.[train]'` adds what `planner datagen`, `train` and `sweep`
need. The commands check first, so a missing package is one clear error, not an ImportError deep in a run.
"""

from __future__ import annotations

import importlib.util

TRAIN_PACKAGES = ("torch", "tqdm")


def require_train_extra(command: str) -> None:
    """Raise ValueError naming the missing packages when the `train` extra is not installed."""
    missing = [p for p in TRAIN_PACKAGES if importlib.util.find_spec(p) is None]
    if missing:
        raise ValueError(f"planner {command} needs {', '.join(missing)}, which serving does not: install the "
                         "train extra (pip install 'swarm-planner[train]')")
