"""Accuracy and fuel of a network's plans against the refiner's ground truth (model cards and the report)."""

from __future__ import annotations

import numpy as np

from planner.learning.model import LoadedModel

_TINY = 1e-300  # guards a ratio against a zero denominator


def state_errors(pred: np.ndarray, true: np.ndarray, dim: int) -> dict[str, np.ndarray]:
    """Per-instance RMSE over every agent, step t = 0..T and component: positions, velocities, both.

    pred, true: (K, N, T+1, nx) -> each entry (K,)."""
    d = pred - true
    k = d.shape[0]
    return {
        "pos": np.sqrt((d[..., :dim] ** 2).reshape(k, -1).mean(axis=1)),
        "vel": np.sqrt((d[..., dim:] ** 2).reshape(k, -1).mean(axis=1)),
        "state": np.sqrt((d**2).reshape(k, -1).mean(axis=1)),
    }


def plan_fuel(controls: np.ndarray, dt: float) -> np.ndarray:
    """Fuel (L1 of thrust) per instance: controls (K, N, T, nu) -> (K,)."""
    return np.abs(controls).sum(axis=(1, 2, 3)) * dt


def evaluate_split(model: LoadedModel, arrays: dict) -> dict:
    """RMSE (mean, std) and fuel of a model's plans against the ground truth of `arrays`
    (features (K, F), states (K, N, T+1, nx), fuel (K,))."""
    dim = model.signature["dim"]
    pred, controls = model.predict(arrays["features"])
    err = state_errors(pred, arrays["states"], dim)
    fuel = plan_fuel(controls, model.signature["dt"])
    out = {"n": int(len(pred))}
    for key, val in err.items():
        out[f"rmse_{key}_mean"] = float(val.mean())
        out[f"rmse_{key}_std"] = float(val.std())
    out["fuel_net_mean"] = float(fuel.mean())
    out["fuel_net_std"] = float(fuel.std())
    out["fuel_true_mean"] = float(arrays["fuel"].mean())
    out["fuel_true_std"] = float(arrays["fuel"].std())
    out["fuel_ratio"] = out["fuel_net_mean"] / max(out["fuel_true_mean"], _TINY)
    return out
