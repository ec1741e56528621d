"""Fixtures of the learning tests: the shipped models (loaded once) and the committed test splits."""

import numpy as np
import pytest

from planner.guesses import DEFAULT_MODEL_DIR, load_models
from planner.learning.splits import load_test_split

SHIPPED_FAMILIES = ("di2d-1", "di2d-10", "pro-1", "pro-10")


@pytest.fixture(scope="session")
def models():
    """Every shipped model (planner/models), as the service loads them."""
    return load_models(DEFAULT_MODEL_DIR)


@pytest.fixture(scope="session")
def splits():
    """The committed test split of each shipped family (tests/data/<family>.npz)."""
    return {family: load_test_split(family) for family in SHIPPED_FAMILIES}


def head(split: dict, k: int) -> dict:
    """The first k instances of a test split (its per-instance arrays; scalars such as `family` kept)."""
    n = len(split["seed"])
    return {key: v[:k] if np.ndim(v) and len(v) == n else v for key, v in split.items()}
