"""Training of the general guess models (`planner.learning.setmodel`) on records of `planner.learning.class_data`.

`train(name, data_dir, out_dir)` turns each record with a feasible plan into dimensionless tokens and targets,
splits them by seed (`planner.learning.splits.split_of`: train, validation, test), and fits the set transformer
with Adam: each scenario scores its best candidate plan (winner takes all) plus WTA_SPREAD times the mean over
candidates, so no candidate is left untrained. The score of a candidate, after the dynamics layer, is the mean
squared error of its controls w = u / u_unit (`CONTROL_UNIT`) plus POSITION_WEIGHT times that of its positions in units of the
required separation d: collisions are a matter of a fraction of d. Each batch is mapped by a random symmetry of
the dynamics (`symmetries`: axis permutations and reflections), which multiplies the data at no solver cost.
Batches hold scenarios of one horizon (one set of dynamics-layer matrices), padded to their largest swarm. The
weights with the best validation score are kept; the card records the data, the loss curve and the command
that re-creates the model.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.learning.class_data import records
from planner.learning.features import control_maps
from planner.learning.setmodel import (
    ARCHITECTURE,
    N_GLOBAL,
    Frame,
    control_unit,
    dimensionless_signature,
    knot_matrix,
    save,
    tokens,
)
from planner.learning.splits import TEST, TRAIN, VAL, split_of
from planner.scenario import Limits, Scenario

log = logging.getLogger(__name__)

WTA_SPREAD = 0.05
POSITION_WEIGHT = 1.0
MAX_TOKENS = 1024  # agents per batch (padded): a few scenarios of 50 agents, many of a few
KNOTS = {"di2d": 20, "di3d": 20, "cwh": 50}  # the classes' longest horizons: a knot per step at most
# The control unit of each class's outputs (setmodel.control_unit): CWH's optimal burns are about 1 % of u_max,
# so in units of u_max the network's errors outweighed the plan (its fuel was hundreds of times the refiner's).
CONTROL_UNIT = {"di2d": "u_max", "di3d": "u_max", "cwh": "min_energy"}
DEFAULTS = {"hidden": 64, "heads": 4, "layers": 3, "candidates": 4, "lr": 1e-3, "epochs": 200, "max_minutes": 30.0,
            "seed": 0, "threads": 2, "patience": 25,
            "augment": 1}


@dataclass
class Example:
    """One scenario's training arrays (frame units): tokens, boundary states, target controls and positions."""

    seed: int
    key: tuple
    agents: np.ndarray  # (N, F_a)
    obstacles: np.ndarray  # (K, F_o)
    x0: np.ndarray  # (N, nx)
    xt: np.ndarray  # (N, nx)
    w: np.ndarray  # (N, T, nu) controls / u_max
    pos: np.ndarray  # (N, T+1, dim) positions in units of d (relative to the frame's centre)
    scale: float  # w -> frame controls
    r_over_d: float


def example(record: dict, unit: str = "u_max") -> Example:
    scenario = Scenario.model_validate_json(record["scenario"], context={"limits": Limits.unlimited()})
    frame = Frame.of(scenario)
    scale = control_unit(scenario, frame, unit)
    agents, obstacles = tokens(scenario, frame)
    d = scenario.dim
    sig = dimensionless_signature(scenario)
    states = frame.states_in(record["states"], d)
    return Example(
        seed=int(record["seed"]), key=(sig["dynamics"], d, sig["mean_motion"], sig["horizon"]),
        agents=agents.astype(np.float32), obstacles=obstacles.astype(np.float32),
        x0=frame.states_in(scenario.starts, d), xt=frame.states_in(scenario.goals, d),
        w=record["controls"] * scenario.dt**2 / frame.length / scale,
        pos=states[..., :d] * frame.length / frame.separation, scale=scale, r_over_d=frame.length / frame.separation,
    )


def build_torch(n_agent: int, n_obstacle: int, nu: int, hidden: int, heads: int, layers: int, candidates: int,
                knots: int):
    """The torch set transformer whose state_dict names `SetModel` reads."""
    import torch
    from torch import nn

    def mlp(n_in: int, n_out: int, width: int) -> nn.Sequential:
        return nn.Sequential(nn.Linear(n_in, width), nn.ReLU(), nn.Linear(width, n_out))

    class Attention(nn.Module):
        def __init__(self):
            super().__init__()
            self.q, self.k, self.v, self.o = (nn.Linear(hidden, hidden) for _ in range(4))

        def forward(self, x, kv, key_valid):
            b, n, _ = x.shape
            dh = hidden // heads
            q = self.q(x).view(b, n, heads, dh).transpose(1, 2)
            k = self.k(kv).view(b, -1, heads, dh).transpose(1, 2)
            v = self.v(kv).view(b, -1, heads, dh).transpose(1, 2)
            z = q @ k.transpose(-1, -2) / math.sqrt(dh)
            z = z.masked_fill(~key_valid[:, None, None, :], float("-inf"))
            return self.o((torch.softmax(z, dim=-1) @ v).transpose(1, 2).reshape(b, n, hidden))

    class Block(nn.Module):
        def __init__(self):
            super().__init__()
            self.ln_self, self.ln_cross, self.ln_ffn = (nn.LayerNorm(hidden) for _ in range(3))
            self.self_attn, self.cross_attn = Attention(), Attention()
            self.ffn = mlp(hidden, hidden, 2 * hidden)

        def forward(self, h, agent_valid, o, obstacle_valid):
            x = self.ln_self(h)
            h = h + self.self_attn(x, x, agent_valid)
            h = h + self.cross_attn(self.ln_cross(h), o, obstacle_valid)
            return h + self.ffn(self.ln_ffn(h))

    class SetTransformer(nn.Module):
        def __init__(self):
            super().__init__()
            self.embed_agents = mlp(n_agent, hidden, hidden)
            self.embed_obstacles = mlp(n_obstacle, hidden, hidden)
            self.null_obstacle = nn.Parameter(torch.zeros(hidden))
            self.blocks = nn.ModuleList(Block() for _ in range(layers))
            self.ln_head = nn.LayerNorm(hidden)
            self.head = mlp(hidden, candidates * knots * nu, hidden)

        def forward(self, agents, agent_valid, obstacles, obstacle_valid):
            """(B, N, F_a), (B, N), (B, K, F_o), (B, K) -> knots (B, N, M, K_knots, nu)."""
            b, n, _ = agents.shape
            h = self.embed_agents(agents)
            o = torch.cat([self.null_obstacle.expand(b, 1, hidden), self.embed_obstacles(obstacles)], dim=1)
            o_valid = torch.cat([torch.ones(b, 1, dtype=torch.bool), obstacle_valid], dim=1)
            for block in self.blocks:
                h = block(h, agent_valid, o, o_valid)
            return self.head(self.ln_head(h)).view(b, n, candidates, knots, nu)

    return SetTransformer()


def _batches(examples: list[Example], rng: np.random.Generator | None) -> list[list[Example]]:
    """Groups of one key (horizon and dynamics), at most MAX_TOKENS padded agents each; shuffled when rng."""
    groups: dict[tuple, list[Example]] = defaultdict(list)
    for ex in examples:
        groups[ex.key].append(ex)
    batches = []
    for group in groups.values():
        order = rng.permutation(len(group)) if rng is not None else np.arange(len(group))
        chunk: list[Example] = []
        width = 0  # the largest swarm in chunk: every scenario of the batch is padded to it
        for i in order:
            ex = group[i]
            if chunk and max(width, len(ex.agents)) * (len(chunk) + 1) > MAX_TOKENS:
                batches.append(chunk)
                chunk, width = [], 0
            chunk.append(ex)
            width = max(width, len(ex.agents))
        if chunk:
            batches.append(chunk)
    if rng is not None:
        batches = [batches[i] for i in rng.permutation(len(batches))]
    return batches


def _pad(arrays: list[np.ndarray], width: int) -> np.ndarray:
    out = np.zeros((len(arrays), width, *arrays[0].shape[1:]), dtype=np.float32)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


class _Layer:
    """The dynamics layer of one key, as torch tensors (cached)."""

    def __init__(self):
        self.cache: dict[tuple, tuple] = {}

    def __call__(self, key: tuple, knots: int):
        import torch

        if key not in self.cache:
            model, dim, mean_motion, t = key
            k_me, proj, phi0, psi = control_maps({"dynamics": model, "dim": dim, "mean_motion": mean_motion,
                                                  "dt": 1.0, "horizon": t})
            nx = 2 * dim
            self.cache[key] = tuple(torch.tensor(np.ascontiguousarray(m), dtype=torch.float32) for m in (
                knot_matrix(t, knots), k_me.T, proj.T, phi0.reshape(-1, nx).T, psi.reshape(-1, psi.shape[2]).T))
        return self.cache[key]


def symmetries(model: str, dim: int) -> list[np.ndarray]:
    """The axis maps (dim, dim) that carry a plan of the dynamics to another optimal plan of the mapped scenario:
    for the double integrator every signed permutation of the axes (the box |u_i| <= u_max and the L1 fuel are
    invariant under them); for CWH the half-turn about z and the reflection z -> -z (the radial and along-track
    axes are coupled by the Coriolis terms, which only a simultaneous sign change of both keeps)."""
    if model == "cwh":
        return [np.diag([a, a, b]).astype(float) for a in (1, -1) for b in (1, -1)]
    return [np.eye(dim)[list(p)] * np.array(signs) for p in itertools.permutations(range(dim))
            for signs in itertools.product((1, -1), repeat=dim)]


def transformed(ex: Example, q: np.ndarray) -> Example:
    """The example of the scenario mapped by the axis map q (dim, dim): every vector block rotated."""
    d = q.shape[0]
    n = len(ex.agents)
    agents = ex.agents.copy()
    agents[:, : 5 * d] = (agents[:, : 5 * d].reshape(n, 5, d) @ q.T).reshape(n, 5 * d)
    obstacles = ex.obstacles.copy()
    obstacles[:, :d] = obstacles[:, :d] @ q.T

    def both(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[..., :d] @ q.T, x[..., d:] @ q.T], axis=-1)

    return Example(ex.seed, ex.key, agents, obstacles, both(ex.x0), both(ex.xt), ex.w @ q.T, ex.pos @ q.T, ex.scale,
                   ex.r_over_d)


def batch_loss(net, batch: list[Example], layer: _Layer, knots: int, q: np.ndarray | None = None) -> tuple:
    """(training loss, per-scenario best-candidate scores (B,)) of one batch, mapped by the axis map q if given."""
    import torch

    if q is not None:
        batch = [transformed(ex, q) for ex in batch]
    _, dim, _, t = batch[0].key
    nx, nu = 2 * dim, dim
    n = max(len(e.agents) for e in batch)
    k = max(len(e.obstacles) for e in batch)
    valid = torch.tensor(np.array([[i < len(e.agents) for i in range(n)] for e in batch]))
    o_valid = torch.tensor(np.array([[i < len(e.obstacles) for i in range(k)] for e in batch]), dtype=torch.bool)
    obstacles = _pad([e.obstacles for e in batch], k) if k else np.zeros((len(batch), 0, batch[0].obstacles.shape[1]),
                                                                          np.float32)
    w = net(torch.tensor(_pad([e.agents for e in batch], n)), valid, torch.tensor(obstacles),
            o_valid.reshape(len(batch), k))
    interp, k_me_t, proj_t, phi0_t, psi_t = layer(batch[0].key, knots)
    scale = torch.tensor([e.scale for e in batch], dtype=torch.float32)[:, None, None, None]
    b, _, m = w.shape[:3]
    u = torch.einsum("tk,bnmkj->bnmtj", interp, w).reshape(b, n, m, t * nu) * scale
    x0 = torch.tensor(_pad([e.x0 for e in batch], n))
    xt = torch.tensor(_pad([e.xt for e in batch], n))
    u = (torch.cat([x0, xt], dim=-1) @ k_me_t)[:, :, None] + u @ proj_t
    states = ((x0 @ phi0_t)[:, :, None] + u @ psi_t).view(b, n, m, t + 1, nx)
    r_over_d = torch.tensor([e.r_over_d for e in batch], dtype=torch.float32)[:, None, None, None, None]
    pos = states[..., :dim] * r_over_d
    w_gt = torch.tensor(_pad([e.w for e in batch], n))[:, :, None]
    pos_gt = torch.tensor(_pad([e.pos for e in batch], n))[:, :, None]
    err_w = ((u.view(b, n, m, t, nu) / scale[..., None] - w_gt) ** 2).mean(dim=(-1, -2))
    err_p = ((pos - pos_gt) ** 2).mean(dim=(-1, -2))
    per_agent = err_w + POSITION_WEIGHT * err_p  # (B, N, M)
    counts = valid.sum(dim=1, keepdim=True).float()
    per_scenario = (per_agent * valid[..., None]).sum(dim=1) / counts  # (B, M)
    best = per_scenario.min(dim=1).values
    return (best + WTA_SPREAD * per_scenario.mean(dim=1)).mean(), best.detach()


def fit(examples: dict[str, list[Example]], options: dict) -> tuple[object, dict]:
    """Adam on the training examples; returns the net with the best validation score and its history."""
    import torch

    torch.manual_seed(options["seed"])
    torch.set_num_threads(options["threads"])
    rng = np.random.default_rng(options["seed"])
    first = examples[TRAIN][0]
    dim = first.key[1]
    net = build_torch(first.agents.shape[1], first.obstacles.shape[1], dim, options["hidden"], options["heads"],
                      options["layers"], options["candidates"], options["knots"])
    opt = torch.optim.Adam(net.parameters(), lr=options["lr"])
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=options["epochs"])
    layer = _Layer()
    maps = symmetries(first.key[0], dim)
    hist = {"train": [], "val": [], "best_val": math.inf, "best_epoch": -1, "epochs": 0, "stopped": "epochs"}
    best_state = None
    started = time.perf_counter()
    for epoch in range(options["epochs"]):
        net.train()
        total, count = 0.0, 0
        for batch in _batches(examples[TRAIN], rng):
            q = maps[rng.integers(len(maps))] if options["augment"] else None
            loss, _ = batch_loss(net, batch, layer, options["knots"], q)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            total += float(loss.detach()) * len(batch)
            count += len(batch)
        sched.step()
        val = evaluate_loss(net, examples[VAL], layer, options["knots"])
        hist["train"].append(total / count)
        hist["val"].append(val)
        hist["epochs"] = epoch + 1
        if val < hist["best_val"]:
            hist["best_val"], hist["best_epoch"] = val, epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        log.info("epoch %d train %.4f val %.4f (%.0f s)", epoch, total / count, val, time.perf_counter() - started)
        if epoch - hist["best_epoch"] >= options["patience"]:
            hist["stopped"] = "patience"
            break
        if time.perf_counter() - started > 60 * options["max_minutes"]:
            hist["stopped"] = "max_minutes"
            break
    hist["train_s"] = time.perf_counter() - started
    if best_state is None:
        raise RuntimeError(f"no finite validation loss in {hist['epochs']} epochs: the training diverged")
    net.load_state_dict(best_state)
    return net, hist


def evaluate_loss(net, examples: list[Example], layer: _Layer, knots: int) -> float:
    """Mean best-candidate score over examples."""
    import torch

    net.eval()
    scores = []
    with torch.no_grad():
        for batch in _batches(examples, None):
            scores.append(batch_loss(net, batch, layer, knots)[1].numpy())
    return float(np.concatenate(scores).mean()) if scores else math.nan


def check_options(opts: dict) -> None:
    """ValueError naming the first option out of range: counts at least 1, hidden a multiple of heads."""
    for key in ("epochs", "hidden", "heads", "layers", "candidates", "knots", "threads", "patience"):
        if not int(opts[key]) >= 1:
            raise ValueError(f"{key}: expected at least 1, got {opts[key]}")
    if opts["hidden"] % opts["heads"]:
        raise ValueError(f"hidden: expected a multiple of heads ({opts['heads']}), got {opts['hidden']}")
    for key in ("lr", "max_minutes"):
        if not opts[key] > 0:  # also refuses nan
            raise ValueError(f"{key}: expected > 0, got {opts[key]}")


def train(name: str, data_dir: str | Path, out_dir: str | Path, options: dict | None = None,
          command: str = "") -> dict:
    """Train the general model of class `name` on data_dir's records; writes out_dir; returns the card."""
    from planner.learning.datagen import git_commit
    from planner.learning.extras import require_train_extra
    from planner.learning.setdomain import class_domain

    require_train_extra("train-general")
    if name not in KNOTS:
        raise ValueError(f"class: unknown {name!r}; choose one of {', '.join(KNOTS)}")
    opts = {**DEFAULTS, "knots": KNOTS[name], **(options or {})}
    check_options(opts)
    by_split: dict[str, list[Example]] = defaultdict(list)
    statuses: dict[str, int] = defaultdict(int)
    seen = 0
    for rec in records(data_dir, name, feasible_only=False):
        seen += 1
        statuses[str(rec["status"])] += 1
        if bool(rec["feasible"]):
            by_split[int(split_of(int(rec["seed"])))].append(example(rec, CONTROL_UNIT[name]))
    if len(by_split[TRAIN]) < 10 or not by_split[VAL]:
        raise ValueError(f"{data_dir}: {len(by_split[TRAIN])} training and {len(by_split[VAL])} validation "
                         f"records of class {name}: too few to train")
    net, hist = fit(by_split, opts)
    first = by_split[TRAIN][0]
    state = {k: v.detach().numpy() for k, v in net.state_dict().items()}
    card = {
        "name": f"{name}-general", "family": name, "class": name, "role": "general",
        "architecture": {"type": ARCHITECTURE, "hidden": opts["hidden"], "heads": opts["heads"],
                         "layers": opts["layers"], "candidates": opts["candidates"], "knots": opts["knots"],
                         "control_unit": CONTROL_UNIT[name], "nu": first.key[1], "agent_features": int(first.agents.shape[1]),
                         "obstacle_features": int(first.obstacles.shape[1]), "global_features": N_GLOBAL,
                         "parameters": int(sum(v.size for v in state.values()))},
        "loss": {"wta_spread": WTA_SPREAD, "position_weight": POSITION_WEIGHT,
                 "text": "per scenario: min over candidates + WTA_SPREAD * mean over candidates of "
                         "[MSE of w = u / u_unit + POSITION_WEIGHT * MSE of positions / d], after the dynamics layer"},
        "training": {**{k: opts[k] for k in DEFAULTS}, "epochs_run": hist["epochs"], "best_epoch": hist["best_epoch"],
                     "stopped": hist["stopped"], "best_val": hist["best_val"], "train_s": round(hist["train_s"], 1),
                     "loss_curve": {"train": [round(v, 6) for v in hist["train"]],
                                    "val": [round(v, 6) for v in hist["val"]]}},
        "data": {"dir": str(data_dir), "records": seen, "statuses": dict(statuses),
                 "feasible_used": {"train": len(by_split[TRAIN]), "val": len(by_split[VAL]), "test": len(by_split[TEST])},
                 "split": "by hash of the seed (planner.learning.splits.split_of)",
                 "distribution": f"planner.learning.distribution.sample_class({name!r}, seed)"},
        "domain": class_domain(name),
        "code_version": git_commit(),
        "command": command,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    save(out_dir, state, card)
    return card


def main(argv: list[str] | None = None) -> int:
    """`planner train-general CLASS --data DIR --out MODEL_DIR [--max-minutes M] [--epochs E] [--threads K]`."""
    import argparse

    from planner.learning.distribution import CLASSES

    ap = argparse.ArgumentParser(prog="planner train-general", description=__doc__.splitlines()[0])
    ap.add_argument("name", metavar="CLASS", choices=list(CLASSES))
    ap.add_argument("--data", required=True, help="records of `planner datagen-class`")
    ap.add_argument("--out", required=True, help="model directory to write")
    for key in ("epochs", "max_minutes", "threads", "hidden", "layers", "candidates", "seed", "patience", "augment"):
        ap.add_argument(f"--{key.replace('_', '-')}", type=type(DEFAULTS[key]), default=DEFAULTS[key])
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    options = {k: getattr(args, k) for k in DEFAULTS if hasattr(args, k)}
    try:
        card = train(args.name, args.data, args.out, options, command="planner train-general " + " ".join(
            argv if argv is not None else sys.argv[1:]))
    except ValueError as exc:
        print(f"planner train-general: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: card["training"][k] for k in ("epochs_run", "best_epoch", "best_val", "train_s")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
