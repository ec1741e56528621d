"""Network inputs and targets from datagen arrays, per split: what `train.fit` consumes.

Output "states" (the paper): targets are the interior states t = 1..T-1, or their residual from a baseline.
Output "controls" (ours): targets are control changes delta from the minimum-energy controls; the loss
(see `controls_head`) compares the states and controls they lead to through the fixed dynamics layer,
so per-agent auxiliary arrays (minimum-energy and ground-truth states and controls) travel with them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planner.families import sample
from planner.learning.features import baseline_maps, baseline_states, control_maps, n_agent_features, signature
from planner.learning.splits import TEST, TRAIN, VAL, split_of

# The loss scale of a quantity is floored at this fraction of its largest std, so constant entries
# (e.g. the z axis of in-plane transfers) stay finite.
LOSS_SCALE_FLOOR = 1e-3
_TINY = 1e-300  # guards a floor against an all-zero quantity


@dataclass
class Part:
    """One split's rows: inputs x (R, F), targets y (R, Y), auxiliary arrays of the controls loss (R, ...)."""

    x: np.ndarray
    y: np.ndarray
    aux: dict = field(default_factory=dict)


def targets(arrays: dict, sig: dict, residual: str | None) -> np.ndarray:
    """(K, N, T-1, nx) interior states, minus the baseline when residual."""
    states = arrays["states"]
    interior = states[:, :, 1:-1]
    if not residual:
        return interior
    phi0, phit = baseline_maps(sig, residual)
    base = baseline_states(states[:, :, 0], states[:, :, -1], phi0[1:-1], phit[1:-1])
    return interior - base


def prepare(arrays: dict, sig: dict, residual: str | None, output: str) -> tuple[np.ndarray, dict]:
    """Network targets y (K, ...) and, for output "controls", the per-agent aux arrays of the loss."""
    k = len(arrays["seed"])
    if output == "states":
        return targets(arrays, sig, residual).reshape(k, -1), {}
    if output != "controls":
        raise ValueError(f"output: unknown {output!r}; choose states or controls")
    k_me, _, phi0, psi = control_maps(sig)
    states = arrays["states"]
    n = states.shape[1]
    x0, xt = states[:, :, 0], states[:, :, -1]
    u_me = np.concatenate([x0, xt], axis=-1) @ k_me.T  # (K, N, T nu)
    s_me = np.einsum("tij,knj->knti", phi0[1:-1], x0) + np.einsum("tij,knj->knti", psi[1:-1], u_me)
    u_gt = arrays["controls"].reshape(k, n, -1)
    aux = {"s_me": s_me.reshape(k, n, -1), "s_gt": states[:, :, 1:-1].reshape(k, n, -1), "u_me": u_me, "u_gt": u_gt}
    return (u_gt - u_me).reshape(k, -1), aux


def loss_scale(rows: np.ndarray, width: int, dim: int) -> np.ndarray:
    """Per-entry std of per-agent rows (..., steps*width), floored per quantity (positions / velocities or
    control axes together) at LOSS_SCALE_FLOOR of that quantity's largest std."""
    std = rows.reshape(-1, rows.shape[-1]).std(axis=0).reshape(-1, width)
    groups = [slice(0, dim), slice(dim, 2 * dim)] if width == 2 * dim else [slice(0, width)]
    for g in groups:
        std[:, g] = np.maximum(std[:, g], LOSS_SCALE_FLOOR * max(float(std[:, g].max()), _TINY))
    return std.reshape(-1)


def _aux_rows(aux: dict) -> dict:
    return {k: v.reshape(-1, 1, v.shape[-1]) for k, v in aux.items()}


def _per_agent(x: np.ndarray, y: np.ndarray, n: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    f = n_agent_features(dim)
    return x[:, : n * f].reshape(-1, f), y.reshape(x.shape[0] * n, y.shape[-1] // n)


def _select(arrays_y: np.ndarray, aux: dict, x: np.ndarray, mask: np.ndarray) -> Part:
    return Part(x[mask], arrays_y[mask], {k: v[mask] for k, v in aux.items()})


def _add_extra(parts: dict[int, Part], extra: list[tuple[str, dict]], sig: dict, family: str, residual: str | None,
               output: str) -> None:
    """Append the agents of per-agent-compatible datasets to the train and validation parts (never test)."""
    dim, t = sig["dim"], sig["horizon"]
    for fam, a in extra:
        esig = signature(sample(fam, int(a["seed"][0])))
        if esig["dim"] != dim or esig["horizon"] != t or esig["dynamics"] != sig["dynamics"]:
            raise ValueError(f"extra_data: {fam} does not share {family}'s dynamics/horizon")
        es = split_of(a["seed"])
        ey, eaux = prepare(a, esig, residual, output)
        for s in (TRAIN, VAL):
            ex_, ey_ = _per_agent(a["features"][es == s], ey[es == s], esig["n_agents"], dim)
            ea = _aux_rows({k: v[es == s] for k, v in eaux.items()})
            merged = {k: np.concatenate([parts[s].aux[k], ea[k]]) for k in ea}
            parts[s] = Part(np.concatenate([parts[s].x, ex_]), np.concatenate([parts[s].y, ey_]), merged)


def training_parts(arrays: dict, split: np.ndarray, sig: dict, family: str, residual: str | None, output: str,
                   structure: str, extra: list[tuple[str, dict]]) -> dict[int, Part]:
    """The train / validation / test parts of a dataset; per_agent: one row per agent, extra data appended."""
    y, aux = prepare(arrays, sig, residual, output)
    parts = {s: _select(y, aux, arrays["features"], split == s) for s in (TRAIN, VAL, TEST)}
    if structure == "per_agent":
        n, dim = sig["n_agents"], sig["dim"]
        parts = {s: Part(*_per_agent(p.x, p.y, n, dim), _aux_rows(p.aux)) for s, p in parts.items()}
        _add_extra(parts, extra, sig, family, residual, output)
    return parts


def controls_head(sig: dict, train_aux: dict, fuel_weight: float) -> dict:
    """The fixed dynamics layer of output "controls" and the scales of its loss.

    m: interior states per unit delta; p: the projection onto changes that keep x(T); s_std / u_std: per-entry
    loss scales of states and controls; fuel_weight * mean|u| / fuel_scale is the optional fuel term."""
    dim = sig["dim"]
    _, proj, _, psi = control_maps(sig)
    m = np.concatenate(list(psi[1:-1]), axis=0) @ proj
    return {"m": m, "p": proj, "s_std": loss_scale(train_aux["s_gt"], 2 * dim, dim),
            "u_std": loss_scale(train_aux["u_gt"], dim, dim), "fuel_weight": fuel_weight,
            "fuel_scale": float(np.abs(train_aux["u_gt"]).mean())}
