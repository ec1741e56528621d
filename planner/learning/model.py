"""The paper's MLP, its artifact (safetensors weights + JSON model card) and a fast numpy forward pass.

Artifact layout, `planner/models/<name>/` (package data):
    model.safetensors  weights `layers.{k}.weight` (out, in) / `layers.{k}.bias` (out,) for the Linear
                       layers in order, and the standardization `norm.x_mean`, `norm.x_std`, `norm.y_mean`,
                       `norm.y_std`; loads without executing code.
    card.json          family, signature (dynamics, agents, horizon, dt, obstacles), architecture,
                       feature and target layout, normalization summary, data, splits, metrics, timing,
                       code version.

Network: input x (F,) standardized -> [Linear, ReLU, Dropout] x depth -> Linear -> y (standardized).
Output "states" (the paper): y, de-standardized, is the interior states t = 1..T-1 or their residual from
a baseline (`interpolation` or `min_energy`), agent-major, then step, then state component; controls
are then the least-squares fit of the dynamics. Output "controls" (ours, a fixed linear dynamics layer):
y is a control change delta (T*nu per agent, time-major) added to the minimum-energy controls after
projection onto the changes that keep x(T): u = u_me + P delta; states are the exact rollout of u, so
the plan meets the dynamics and both boundary states by construction. Structure
`joint` maps the whole scenario's features to every agent's states; `per_agent` maps one agent's
6*dim features to that agent's states and is applied to each agent (for obstacle-free families).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.learning.features import (
    baseline_maps,
    baseline_states,
    boundary_from_features,
    control_maps,
    discrete_for,
    n_agent_features,
)

WEIGHTS = "model.safetensors"
CARD = "card.json"


def build_torch(n_in: int, n_out: int, hidden: list[int], dropout: float):
    """The torch module: [Linear, ReLU, Dropout] per hidden layer, then a Linear output layer."""
    from torch import nn

    layers: list = []
    prev = n_in
    for h in hidden:
        layers += [nn.Linear(prev, h), nn.ReLU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        prev = h
    layers.append(nn.Linear(prev, n_out))
    return nn.Sequential(*layers)


def linear_layers(net) -> list:
    from torch import nn

    return [m for m in net if isinstance(m, nn.Linear)]


def save(out_dir: str | Path, net, norm: dict[str, np.ndarray], card: dict) -> None:
    """Write model.safetensors and card.json into out_dir."""
    from safetensors.numpy import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for k, lin in enumerate(linear_layers(net)):
        tensors[f"layers.{k}.weight"] = lin.weight.detach().cpu().numpy().astype(np.float32)
        tensors[f"layers.{k}.bias"] = lin.bias.detach().cpu().numpy().astype(np.float32)
    for key, val in norm.items():
        tensors[f"norm.{key}"] = np.asarray(val, dtype=np.float64)
    save_file(tensors, str(out / WEIGHTS), metadata={"format": "planner-mlp-v1"})
    (out / CARD).write_text(json.dumps(card, indent=2) + "\n")


@dataclass
class LoadedModel:
    """A model ready for inference in numpy (no torch needed)."""

    name: str
    path: str
    card: dict
    weights: list[tuple[np.ndarray, np.ndarray]]  # (W^T (in, out) float32, b (out,) float32)
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    phi0: np.ndarray | None = field(default=None, repr=False)
    phit: np.ndarray | None = field(default=None, repr=False)
    a: np.ndarray = field(default=None, repr=False)
    b_pinv: np.ndarray = field(default=None, repr=False)
    maps: tuple | None = field(default=None, repr=False)  # control_maps(signature) for output "controls"

    @property
    def family(self) -> str:
        return self.card["family"]

    @property
    def signature(self) -> dict:
        return self.card["signature"]

    @property
    def structure(self) -> str:
        return self.card["architecture"]["structure"]

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Raw network: features (B, F_in) in family units -> de-standardized outputs (B, F_out)."""
        h = ((x - self.x_mean) / self.x_std).astype(np.float32)
        last = len(self.weights) - 1
        for k, (wt, b) in enumerate(self.weights):
            h = h @ wt
            h += b
            if k < last:
                np.maximum(h, 0.0, out=h)
        return h.astype(np.float64) * self.y_std + self.y_mean

    @property
    def output(self) -> str:
        return self.card["architecture"].get("output", "states")

    def predict(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scenario features (B, F) -> states (B, N, T+1, nx) with pinned boundaries, controls (B, N, T, nu)."""
        if self.output == "controls":
            return self._predict_controls(feats)
        states = self.predict_states(feats)
        return states, self.controls(states)

    def _raw(self, feats: np.ndarray) -> np.ndarray:
        sig = self.signature
        n, dim = sig["n_agents"], sig["dim"]
        bsz = feats.shape[0]
        if self.structure == "per_agent":
            per = feats[:, : n * n_agent_features(dim)].reshape(bsz * n, n_agent_features(dim))
            return self.forward(per).reshape(bsz, n, -1)
        return self.forward(feats).reshape(bsz, n, -1)

    def _predict_controls(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sig = self.signature
        n, dim, t = sig["n_agents"], sig["dim"], sig["horizon"]
        feats = np.atleast_2d(feats)
        starts, goals = boundary_from_features(feats, n, dim)
        k_me_t, proj_t, phi0_t, psi_t = self._flat_maps()
        delta = self._raw(feats)  # (B, N, T nu)
        u = np.concatenate([starts, goals], axis=-1) @ k_me_t + delta @ proj_t
        states = (starts @ phi0_t + u @ psi_t).reshape(feats.shape[0], n, t + 1, 2 * dim)
        states[:, :, 0] = starts
        states[:, :, -1] = goals
        return states, u.reshape(feats.shape[0], n, t, dim)

    def _flat_maps(self):
        """The dynamics layer as right-multiplied matrices (cached): k_me^T, P^T, Phi0^T, Psi^T."""
        if getattr(self, "_flat", None) is None:
            k_me, proj, phi0, psi = self.maps
            nx = phi0.shape[1]
            self._flat = (np.ascontiguousarray(k_me.T), np.ascontiguousarray(proj.T),
                          np.ascontiguousarray(phi0.reshape(-1, nx).T), np.ascontiguousarray(psi.reshape(-1, psi.shape[2]).T))
        return self._flat

    def predict_states(self, feats: np.ndarray) -> np.ndarray:
        """Scenario features (B, F) -> states (B, N, T+1, nx), boundary states pinned."""
        sig = self.signature
        n, dim, t = sig["n_agents"], sig["dim"], sig["horizon"]
        nx = 2 * dim
        feats = np.atleast_2d(feats)
        bsz = feats.shape[0]
        if self.output == "controls":
            return self._predict_controls(feats)[0]
        starts, goals = boundary_from_features(feats, n, dim)  # (B, N, nx)
        out = self._raw(feats).reshape(bsz, n, t - 1, nx)
        states = np.empty((bsz, n, t + 1, nx))
        if self.phi0 is not None:
            base = baseline_states(starts, goals, self.phi0[1:-1], self.phit[1:-1])
            states[:, :, 1:-1] = base + out
        else:
            states[:, :, 1:-1] = out
        states[:, :, 0] = starts
        states[:, :, -1] = goals
        return states

    def controls(self, states: np.ndarray) -> np.ndarray:
        """Least-squares controls (..., N, T, nu) for states (..., N, T+1, nx): argmin |x(t+1) - A x(t) - B u|."""
        rhs = states[..., 1:, :] - states[..., :-1, :] @ self.a.T
        return rhs @ self.b_pinv.T


def load(path: str | Path) -> LoadedModel:
    """Load one model directory (safetensors + card)."""
    from safetensors.numpy import load_file

    path = Path(path)
    card = json.loads((path / CARD).read_text())
    tensors = load_file(str(path / WEIGHTS))
    depth = card["architecture"]["n_linear"]
    weights = []
    for k in range(depth):
        w = tensors[f"layers.{k}.weight"].astype(np.float32)
        weights.append((np.ascontiguousarray(w.T), tensors[f"layers.{k}.bias"].astype(np.float32)))
    sig = card["signature"]
    residual = card["architecture"]["residual"]
    phi0 = phit = None
    if residual:
        phi0, phit = baseline_maps(sig, residual)
    a, b = discrete_for(sig)
    maps = control_maps(sig) if card["architecture"].get("output", "states") == "controls" else None
    return LoadedModel(
        name=card["name"],
        path=str(path),
        card=card,
        weights=weights,
        x_mean=tensors["norm.x_mean"],
        x_std=tensors["norm.x_std"],
        y_mean=tensors["norm.y_mean"],
        y_std=tensors["norm.y_std"],
        phi0=phi0,
        phit=phit,
        a=a,
        b_pinv=np.linalg.pinv(b),
        maps=maps,
    )
