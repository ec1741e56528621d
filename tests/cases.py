"""Scenarios shared by the tests."""

from planner import sample


def small(seed: int = 1) -> dict:
    """A di2d-1 scenario (one agent, ten steps): refined in milliseconds."""
    return sample("di2d-1", seed).model_dump(mode="json")
