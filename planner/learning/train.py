"""Training: the paper's MLP (and improvements) on refiner data; the Fig. 2 architecture sweep.

Defaults are the paper's: 4 hidden layers of 100 units, ReLU, dropout 0.5, MSE on positions and
velocities, Adam with lr 1e-3, a 70/15/15 split and early stopping on the validation loss. Inputs and
outputs are standardized (mean/std over the training split, stored with the model). Deterministic for
a given seed (single process, torch deterministic algorithms, seeded shuffling).

The split is by scenario seed (a fixed hash of the seed), so every model of a family, whatever its
dataset size, holds out the same scenarios: the committed test split (tests/data/<family>.npz) is never
trained on.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from planner.families import sample
from planner.learning import datagen
from planner.learning.features import (
    baseline_maps,
    baseline_states,
    control_maps,
    feature_layout,
    n_agent_features,
    signature,
)
from planner.learning.model import build_torch, linear_layers, save

log = logging.getLogger(__name__)

PAPER_HIDDEN = (100, 100, 100, 100)
SPLIT = (0.70, 0.15, 0.15)
TEST_SPLIT_DIR = Path(__file__).resolve().parents[2] / "tests" / "data"


def split_of(seeds: np.ndarray, fractions: tuple[float, float, float] = SPLIT) -> np.ndarray:
    """0 train, 1 validation, 2 test, from a fixed integer hash of each scenario seed."""
    h = (np.asarray(seeds, dtype=np.uint64) * np.uint64(2654435761) + np.uint64(97)) % np.uint64(2**32)
    u = h.astype(np.float64) / 2**32
    return np.where(u < fractions[0], 0, np.where(u < fractions[0] + fractions[1], 1, 2))


def _targets(arrays: dict, sig: dict, residual: str | None) -> np.ndarray:
    """(K, N, T-1, nx) interior states, minus the baseline when residual."""
    states = arrays["states"]
    interior = states[:, :, 1:-1]
    if not residual:
        return interior
    phi0, phit = baseline_maps(sig, residual)
    base = baseline_states(states[:, :, 0], states[:, :, -1], phi0[1:-1], phit[1:-1])
    return interior - base


def _prepare(arrays: dict, sig: dict, residual: str | None, output: str) -> tuple[np.ndarray, dict]:
    """Network targets y (K, ...) and, for output "controls", the per-agent aux arrays of the loss."""
    k = len(arrays["seed"])
    if output == "states":
        return _targets(arrays, sig, residual).reshape(k, -1), {}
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


def _loss_scale(rows: np.ndarray, width: int, dim: int) -> np.ndarray:
    """Per-entry std of per-agent rows (..., steps*width), floored per quantity (positions / velocities or
    control axes together) at 1e-3 of that quantity's largest std, so constant entries (e.g. z) stay finite."""
    std = rows.reshape(-1, rows.shape[-1]).std(axis=0).reshape(-1, width)
    groups = [slice(0, dim), slice(dim, 2 * dim)] if width == 2 * dim else [slice(0, width)]
    for g in groups:
        std[:, g] = np.maximum(std[:, g], 1e-3 * max(float(std[:, g].max()), 1e-300))
    return std.reshape(-1)


def _aux_rows(aux: dict) -> dict:
    return {k: v.reshape(-1, 1, v.shape[-1]) for k, v in aux.items()}


def _per_agent(x: np.ndarray, y: np.ndarray, n: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    f = n_agent_features(dim)
    return x[:, : n * f].reshape(-1, f), y.reshape(x.shape[0] * n, y.shape[-1] // n)


def state_errors(pred: np.ndarray, true: np.ndarray, dim: int) -> dict[str, np.ndarray]:
    """Per-instance RMSE over every agent, step t = 0..T and component: positions, velocities, both."""
    d = pred - true
    k = d.shape[0]
    return {
        "pos": np.sqrt((d[..., :dim] ** 2).reshape(k, -1).mean(axis=1)),
        "vel": np.sqrt((d[..., dim:] ** 2).reshape(k, -1).mean(axis=1)),
        "state": np.sqrt((d**2).reshape(k, -1).mean(axis=1)),
    }


def evaluate_split(model, arrays: dict) -> dict:
    """RMSE (mean, std) and fuel of a LoadedModel's plans against the ground truth of `arrays`."""
    from planner.learning.model import LoadedModel

    assert isinstance(model, LoadedModel)
    dim = model.signature["dim"]
    pred, controls = model.predict(arrays["features"])
    err = state_errors(pred, arrays["states"], dim)
    dt = model.signature["dt"]
    fuel = np.abs(controls).sum(axis=(1, 2, 3)) * dt
    out = {"n": int(len(pred))}
    for key, val in err.items():
        out[f"rmse_{key}_mean"] = float(val.mean())
        out[f"rmse_{key}_std"] = float(val.std())
    out["fuel_net_mean"] = float(fuel.mean())
    out["fuel_net_std"] = float(fuel.std())
    out["fuel_true_mean"] = float(arrays["fuel"].mean())
    out["fuel_true_std"] = float(arrays["fuel"].std())
    out["fuel_ratio"] = out["fuel_net_mean"] / max(out["fuel_true_mean"], 1e-300)
    return out


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass


def fit(
    x_tr: np.ndarray,
    y_tr: np.ndarray,
    x_va: np.ndarray,
    y_va: np.ndarray,
    hidden: tuple[int, ...],
    dropout: float,
    seed: int,
    lr: float = 1e-3,
    batch_size: int = 256,
    max_epochs: int = 300,
    patience: int = 20,
    weight_decay: float = 0.0,
    max_minutes: float | None = None,
    progress: bool = False,
    aux_tr: dict | None = None,
    aux_va: dict | None = None,
    head: dict | None = None,
) -> tuple[object, dict, dict]:
    """Train one network on standardized data; returns (net, norm, history) with the best-validation weights.

    Without `head` the loss is the MSE of the standardized outputs. With `head` (output "controls") the
    outputs are control changes delta, and the loss is the MSE of the resulting standardized interior
    states plus the MSE of the resulting standardized controls (see `_controls_head`).
    """
    import torch

    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.use_deterministic_algorithms(True)
    x_mean, x_std = x_tr.mean(axis=0), x_tr.std(axis=0)
    y_mean, y_std = y_tr.mean(axis=0), y_tr.std(axis=0)
    # Constant inputs (e.g. the zero accelerations, di2d-1's fixed ends) get std 1, so they stay 0. Constant
    # outputs (e.g. the z axis of in-plane PRO transfers) get a tiny std, so the network cannot move them.
    x_std = np.where(x_std > 1e-12 * (1 + np.abs(x_mean)), x_std, 1.0)
    y_std = np.maximum(y_std, 1e-4 * max(float(y_std.max()), 1e-300))
    norm = {"x_mean": x_mean, "x_std": x_std, "y_mean": y_mean, "y_std": y_std}

    def t(a):
        return torch.as_tensor(np.asarray(a, dtype=np.float32))

    xt, yt = t((x_tr - x_mean) / x_std), t((y_tr - y_mean) / y_std)
    xv, yv = t((x_va - x_mean) / x_std), t((y_va - y_mean) / y_std)
    if head is not None:
        hm, hp = t(head["m"]), t(head["p"])
        hs, hu = t(head["s_std"]), t(head["u_std"])
        ym, ys = t(y_mean), t(y_std)
        tnu = hp.shape[0]
        at = {k: t(v) for k, v in aux_tr.items()}
        av = {k: t(v) for k, v in aux_va.items()}

    def loss_fn(out, idx, aux, target):
        if head is None:
            return torch.mean((out - target) ** 2)
        delta = (out * ys + ym).reshape(-1, tnu)
        s_me, s_gt, u_me, u_gt = (aux[k][idx].reshape(-1, aux[k].shape[-1]) for k in ("s_me", "s_gt", "u_me", "u_gt"))
        states = s_me + delta @ hm.T
        u = u_me + delta @ hp.T
        loss = torch.mean(((states - s_gt) / hs) ** 2) + torch.mean(((u - u_gt) / hu) ** 2)
        if head.get("fuel_weight"):
            loss = loss + head["fuel_weight"] * torch.mean(torch.abs(u)) / head["fuel_scale"]
        return loss

    net = build_torch(x_tr.shape[1], y_tr.shape[1], list(hidden), dropout)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(seed)
    best = (np.inf, None, 0)
    hist = {"train": [], "val": []}
    t0 = time.perf_counter()
    stopped = "max_epochs"
    for epoch in range(max_epochs):
        net.train()
        perm = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for i in range(0, len(xt), batch_size):
            idx = perm[i : i + batch_size]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(xt[idx]), idx, at if head is not None else None, yt[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        net.eval()
        with torch.inference_mode():
            val = float(loss_fn(net(xv), slice(None), av if head is not None else None, yv))
        hist["train"].append(total / len(xt))
        hist["val"].append(val)
        if val < best[0]:
            best = (val, {k: v.clone() for k, v in net.state_dict().items()}, epoch)
        if progress and epoch % 10 == 0:
            log.info("epoch %d train %.4g val %.4g best %.4g@%d", epoch, hist["train"][-1], val, best[0], best[2])
        if epoch - best[2] >= patience:
            stopped = "early_stopping"
            break
        if max_minutes is not None and time.perf_counter() - t0 > 60 * max_minutes:
            stopped = "time_limit"
            break
    net.load_state_dict(best[1])
    net.eval()
    hist.update(best_epoch=best[2], best_val=best[0], epochs=len(hist["val"]), stopped=stopped,
                train_s=time.perf_counter() - t0)
    return net, norm, hist


def _load_sources(family: str, data_dir, extra_data, policy: str, limit: int | None):
    arrays, report = datagen.load(data_dir, policy=policy, limit=limit)
    reports = [{"family": family, "dir": str(data_dir), **report}]
    extra = []
    for fam, d in extra_data or []:
        a, r = datagen.load(d, policy=policy)
        extra.append((fam, a))
        reports.append({"family": fam, "dir": str(d), **r})
    return arrays, extra, reports


def train(
    family: str,
    data_dir: str | Path,
    out_dir: str | Path,
    hidden: tuple[int, ...] = PAPER_HIDDEN,
    dropout: float = 0.5,
    seed: int = 0,
    residual: str | None = None,
    structure: str = "joint",
    output: str = "states",
    lr: float = 1e-3,
    batch_size: int = 256,
    max_epochs: int = 300,
    patience: int = 20,
    weight_decay: float = 0.0,
    limit: int | None = None,
    policy: str = "near",
    extra_data: list[tuple[str, str]] | None = None,
    threads: int = 2,
    role: str = "default",
    name: str | None = None,
    max_minutes: float | None = 30.0,
    command: str | None = None,
    save_model: bool = True,
    own_data: str = "split",
    fuel_weight: float = 0.0,
) -> dict:
    """Train a model for `family` from the dataset in `data_dir`; write it to `out_dir`; return its card.

    residual: None (the paper: predict the states), "interpolation" or "min_energy" (predict the states'
    residual from that baseline). structure: "joint" (the paper) or "per_agent" (one network shared by
    the agents; obstacle-free families only). extra_data: [(family, dir)] of per-agent-compatible datasets
    whose agents are added to a per_agent model's training split (e.g. pro-1 data for pro-10).
    limit: use only the first `limit` attempted instances (dataset-size study).
    fuel_weight: output "controls" only; adds fuel_weight * mean|u| / mean|u_gt| to the loss (the optimum's
    own objective), which counters the fuel inflation of imitating bang-bang controls.
    own_data: "split" (70/15/15 by seed hash) or "test" (the family's own instances only test the model,
    which then trains on extra_data alone; for pro-10, whose cold solves cost minutes each).
    """
    from planner.learning.model import load

    _set_threads(threads)
    t_start = time.perf_counter()
    arrays, extra, reports = _load_sources(family, data_dir, extra_data, policy, limit)
    if len(arrays["seed"]) < (1 if own_data == "test" else 10):
        raise ValueError(f"data: only {len(arrays['seed'])} accepted instances in {data_dir}")
    if own_data == "test" and not extra_data:
        raise ValueError("own_data: 'test' needs extra_data to train on")
    sc = sample(family, int(arrays["seed"][0]))
    sig = signature(sc)
    n, dim, t = sig["n_agents"], sig["dim"], sig["horizon"]
    if structure == "per_agent" and sig["n_obstacles"]:
        raise ValueError("structure: per_agent needs an obstacle-free family")
    if output == "controls":
        residual = "min_energy"
    split = split_of(arrays["seed"]) if own_data == "split" else np.full(len(arrays["seed"]), 2)
    x = arrays["features"]
    y, aux = _prepare(arrays, sig, residual, output)
    parts = {s: (x[split == s], y[split == s], {k: v[split == s] for k, v in aux.items()}) for s in (0, 1, 2)}
    if structure == "per_agent":
        parts = {s: (*_per_agent(*parts[s][:2], n, dim), _aux_rows(parts[s][2])) for s in parts}
        for fam, a in extra:
            esig = signature(sample(fam, int(a["seed"][0])))
            if esig["dim"] != dim or esig["horizon"] != t or esig["dynamics"] != sig["dynamics"]:
                raise ValueError(f"extra_data: {fam} does not share {family}'s dynamics/horizon")
            es = split_of(a["seed"])
            ey, eaux = _prepare(a, esig, residual, output)
            for s in (0, 1):  # extra data only ever trains/validates; the test split is the family's own
                ex_, ey_ = _per_agent(a["features"][es == s], ey[es == s], esig["n_agents"], dim)
                ea = _aux_rows({k: v[es == s] for k, v in eaux.items()})
                merged = {k: np.concatenate([parts[s][2][k], ea[k]]) for k in ea}
                parts[s] = (np.concatenate([parts[s][0], ex_]), np.concatenate([parts[s][1], ey_]), merged)
    head = None
    if output == "controls":
        _, proj, _, psi = control_maps(sig)
        m = np.concatenate(list(psi[1:-1]), axis=0) @ proj  # interior states per unit delta
        tr_aux = parts[0][2]
        head = {"m": m, "p": proj, "s_std": _loss_scale(tr_aux["s_gt"], 2 * dim, dim),
                "u_std": _loss_scale(tr_aux["u_gt"], dim, dim), "fuel_weight": fuel_weight,
                "fuel_scale": float(np.abs(tr_aux["u_gt"]).mean())}
    sizes = {k: int((split == s).sum()) for k, s in (("train", 0), ("val", 1), ("test", 2))}
    sizes["train_rows"] = int(len(parts[0][0]))
    sizes["val_rows"] = int(len(parts[1][0]))
    net, norm, hist = fit(*parts[0][:2], *parts[1][:2], hidden=tuple(hidden), dropout=dropout, seed=seed, lr=lr,
                          batch_size=batch_size, max_epochs=max_epochs, patience=patience,
                          weight_decay=weight_decay, max_minutes=max_minutes, progress=True,
                          aux_tr=parts[0][2] if head else None, aux_va=parts[1][2] if head else None, head=head)
    name = name or Path(out_dir).name
    card = {
        "name": name,
        "family": family,
        "role": role,
        "signature": sig,
        "agents": n,
        "horizon": t,
        "dimensions": dim,
        "architecture": {
            "type": "mlp",
            "structure": structure,
            "hidden": list(hidden),
            "n_linear": len(linear_layers(net)),
            "activation": "relu",
            "dropout": dropout,
            "residual": residual,
            "output": output,
            "parameters": int(sum(p.numel() for p in net.parameters())),
        },
        "features": {
            "size": int(parts[0][0].shape[1]),
            "layout": "per agent: start pos, start vel, start acc (0), goal pos, goal vel, goal acc (0); "
            "then per obstacle: center, radius",
            "names": feature_layout(1 if structure == "per_agent" else n, dim, 0 if structure == "per_agent"
                                    else sig["n_obstacles"]),
        },
        "targets": {
            "size": int(parts[0][1].shape[1]),
            "layout": f"[{'1 (each agent)' if structure == 'per_agent' else n} agent][t=1..{t - 1}][state: "
            f"{dim} positions then {dim} velocities], row-major; t=0 and t={t} pinned to the boundary states",
            "residual_of": residual,
            "output": output,
            "loss": "MSE of the standardized targets (positions and velocities)" if output == "states" else
            "MSE of the standardized interior states (positions and velocities) + MSE of the standardized "
            "controls, through the fixed dynamics layer u = u_me + P delta, x = rollout(u)"
            + (f" + {fuel_weight} * mean|u| / mean|u_gt|" if fuel_weight else ""),
        },
        "normalization": {
            "inputs": "x_std = (x - norm.x_mean) / norm.x_std (tensors in model.safetensors; std 1 for constants)",
            "outputs": "y = y_std * norm.y_std + norm.y_mean",
            "x_std_range": [float(norm["x_std"].min()), float(norm["x_std"].max())],
            "y_std_range": [float(norm["y_std"].min()), float(norm["y_std"].max())],
        },
        "training": {
            "optimizer": "adam", "lr": lr, "batch_size": batch_size, "max_epochs": max_epochs,
            "patience": patience, "weight_decay": weight_decay, "seed": seed, "threads": threads,
            "fuel_weight": fuel_weight,
            "epochs": hist["epochs"], "best_epoch": hist["best_epoch"], "stopped": hist["stopped"],
            "best_val_loss": hist["best_val"], "train_s": hist["train_s"],
            "loss_curve": {"train": [round(v, 6) for v in hist["train"]], "val": [round(v, 6) for v in hist["val"]]},
        },
        "data": {
            "sources": reports,
            "accept_policy": policy,
            "limit": limit,
            "dataset_size": int(len(arrays["seed"])),
            "split": {"fractions": list(SPLIT) if own_data == "split" else "own data: test only; extra data: "
                      "train/val by hash (its test hash-split unused)",
                      "by": "hash of scenario seed (planner.learning.train.split_of)", **sizes},
            "own_data": own_data,
        },
        "code_version": datagen.git_commit(),
        "command": command,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    out = Path(out_dir)
    tmp_dir = out if save_model else Path("/tmp") / f"planner-model-{name}-{seed}"
    save(tmp_dir, net, norm, card)
    model = load(tmp_dir)
    metrics = {}
    for key, s in (("train", 0), ("val", 1), ("test", 2)):
        sub = {k: v[split == s] for k, v in arrays.items()}
        if len(sub["seed"]):
            metrics[key] = evaluate_split(model, sub)
    card["metrics"] = metrics
    card["training"]["total_s"] = time.perf_counter() - t_start
    (tmp_dir / "card.json").write_text(json.dumps(card, indent=2) + "\n")
    if save_model:
        annotate(tmp_dir)
    log.info("trained %s: %s", name, json.dumps(metrics.get("test", {})))
    return json.loads((tmp_dir / "card.json").read_text())


def export_test_split(family: str, data_dir: str | Path, out_path: str | Path | None = None, k: int = 200,
                      policy: str = "near", all_splits: bool = False) -> dict:
    """Write the first k test-split instances (by seed) of a dataset, float32 + scenario JSON, to tests/data,
    with the refiner hash(es) and commit(s) of the datagen run that solved them.

    all_splits: take every instance (for a family whose data only ever tests, e.g. pro-10)."""
    arrays, report = datagen.load(data_dir, policy=policy)
    test = (split_of(arrays["seed"]) == 2) | all_splits
    idx = np.nonzero(test)[0][:k]
    out_path = Path(out_path or TEST_SPLIT_DIR / f"{family}.npz")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    scen = [sample(family, int(s)).model_dump_json() for s in arrays["seed"][idx]]
    np.savez_compressed(
        out_path,
        family=np.array(family),
        seed=arrays["seed"][idx],
        scenario_json=np.array(scen),
        features=arrays["features"][idx],
        states=arrays["states"][idx].astype(np.float32),
        controls=arrays["controls"][idx].astype(np.float32),
        fuel=arrays["fuel"][idx],
        status=arrays["status"][idx],
        iterations=arrays["iterations"][idx],
        solve_s=arrays["solve_s"][idx],
        max_rel_violation=arrays["max_rel_violation"][idx],
        policy=np.array(policy),
        # Which refiner version(s) solved this ground truth (sha256 prefix of planner/refiner.py), and the commit.
        refiner_hashes=np.array(report["refiner_hashes"]),
        commits=np.array(report["commits"]),
    )
    return {"path": str(out_path), "n": int(len(idx)), "bytes": out_path.stat().st_size, "data": report}


def load_test_split(family: str, path: str | Path | None = None) -> dict:
    """The committed test split of a family (arrays; `scenario_json` re-validates to Scenario)."""
    path = Path(path or TEST_SPLIT_DIR / f"{family}.npz")
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["states"] = out["states"].astype(np.float64)
    out["controls"] = out["controls"].astype(np.float64)
    return out


def sweep(
    family: str,
    data_dir: str | Path,
    out: str | Path = "reports/sweep.json",
    depths: tuple[int, ...] = (3, 4, 6, 8, 12),
    widths: tuple[int, ...] = (10, 50, 100, 200),
    dropout: float = 0.5,
    seed: int = 0,
    max_epochs: int = 150,
    patience: int = 15,
    limit: int | None = None,
    threads: int = 2,
    residual: str | None = None,
) -> dict:
    """The paper's Fig. 2: validation and test MSE for each (depth, width); results to `out` (JSON).

    Resumable: grid points already in `out` are skipped.
    """
    out = Path(out)
    results = json.loads(out.read_text()) if out.exists() else {"family": family, "points": []}
    done = {(p["depth"], p["width"]) for p in results["points"]}
    for depth in depths:
        for width in widths:
            if (depth, width) in done:
                continue
            card = train(family, data_dir, f"/tmp/sweep-{family}-{depth}x{width}", hidden=(width,) * depth,
                         dropout=dropout, seed=seed, max_epochs=max_epochs, patience=patience, limit=limit,
                         threads=threads, role="sweep", save_model=False, residual=residual, max_minutes=10)
            te = card["metrics"]["test"]
            results["points"].append({
                "depth": depth, "width": width, "val_mse": card["training"]["best_val_loss"],
                "test_rmse_state": te["rmse_state_mean"], "test_rmse_pos": te["rmse_pos_mean"],
                "epochs": card["training"]["epochs"], "train_s": card["training"]["train_s"],
                "parameters": card["architecture"]["parameters"],
            })
            results.update(dropout=dropout, seed=seed, max_epochs=max_epochs, patience=patience,
                           dataset_size=card["data"]["dataset_size"], residual=residual,
                           reduced=set(depths) != set(range(3, 13)) or min(widths) > 10 or max(widths) < 200
                           or len(widths) < 5)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=2) + "\n")
    return results

def annotate(model_path: str | Path, split_path: str | Path | None = None) -> dict | None:
    """Record a model's metrics on its family's committed test split in its card (checked by the tests)."""
    from planner.learning.model import load

    model_path = Path(model_path)
    card_path = model_path / "card.json"
    card = json.loads(card_path.read_text())
    path = Path(split_path or TEST_SPLIT_DIR / f"{card['family']}.npz")
    if not path.exists():
        return None
    split = load_test_split(card["family"], path)
    model = load(model_path)
    if card["data"].get("own_data") == "test":
        # The family's own data only ever tests this model: refresh its count and test metrics as it grows.
        src = card["data"]["sources"][0]
        if Path(src["dir"]).exists():
            arrays, report = datagen.load(src["dir"], policy=card["data"]["accept_policy"])
            card["data"]["sources"][0] = {"family": src["family"], "dir": src["dir"], **report}
            card["data"]["dataset_size"] = int(len(arrays["seed"]))
            card["data"]["split"]["test"] = int(len(arrays["seed"]))
            card["metrics"]["test"] = evaluate_split(model, arrays)
    got = evaluate_split(model, {k: split[k] for k in ("features", "states", "fuel")})
    got["split_file"] = f"tests/data/{path.name}"
    got["seeds"] = [int(split["seed"][0]), int(split["seed"][-1])]
    card["metrics"]["committed_test_split"] = got
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return got


def annotate_all(model_dir: str | Path = "models") -> None:
    for card in sorted(Path(model_dir).glob("*/card.json")):
        annotate(card.parent)


def sweep_main(argv: list[str] | None = None) -> int:
    """`planner sweep FAMILY --data DIR [--out reports/sweep.json] [--depths 3,4,...] [--widths 10,...]`."""
    import argparse

    ap = argparse.ArgumentParser(prog="planner sweep")
    ap.add_argument("family")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", default="reports/sweep.json")
    ap.add_argument("--depths", default="3,4,6,8,10,12")
    ap.add_argument("--widths", default="10,25,50,100,150,200")
    ap.add_argument("--dropout", type=float, default=0.5)
    ap.add_argument("--max-epochs", type=int, default=150)
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    res = sweep(args.family, args.data, args.out, depths=tuple(int(v) for v in args.depths.split(",")),
                widths=tuple(int(v) for v in args.widths.split(",")), dropout=args.dropout,
                max_epochs=args.max_epochs, patience=args.patience, limit=args.limit, threads=args.threads)
    print(json.dumps(min(res["points"], key=lambda p: p["val_mse"])))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m planner.learning.train FAMILY --data DIR --out models/FAMILY [options]`."""
    import argparse
    import shlex
    import sys

    ap = argparse.ArgumentParser(prog="planner train")
    ap.add_argument("family")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--hidden", default="100,100,100,100", help="comma-separated widths, e.g. 100,100,100,100")
    ap.add_argument("--dropout", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--residual", choices=["none", "interpolation", "min_energy"], default="none")
    ap.add_argument("--structure", choices=["joint", "per_agent"], default="joint")
    ap.add_argument("--output", choices=["states", "controls"], default="states")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--max-epochs", type=int, default=300)
    ap.add_argument("--patience", type=int, default=20)
    ap.add_argument("--weight-decay", type=float, default=0.0)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--accept", choices=list(datagen.POLICIES), default="near")
    ap.add_argument("--extra-data", action="append", default=[], metavar="FAMILY=DIR")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--role", default="default", choices=["default", "baseline", "study"])
    ap.add_argument("--max-minutes", type=float, default=30.0)
    ap.add_argument("--own-data", choices=["split", "test"], default="split")
    ap.add_argument("--fuel-weight", type=float, default=0.0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    card = train(
        args.family, args.data, args.out, hidden=tuple(int(h) for h in args.hidden.split(",")),
        dropout=args.dropout, seed=args.seed, residual=None if args.residual == "none" else args.residual,
        structure=args.structure, output=args.output, lr=args.lr, batch_size=args.batch_size, max_epochs=args.max_epochs,
        patience=args.patience, weight_decay=args.weight_decay, limit=args.limit, policy=args.accept,
        extra_data=[tuple(e.split("=", 1)) for e in args.extra_data], threads=args.threads, role=args.role,
        max_minutes=args.max_minutes, own_data=args.own_data, fuel_weight=args.fuel_weight,
        command="planner train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])),
    )
    print(json.dumps(card["metrics"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

