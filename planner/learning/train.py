"""Training: the paper's MLP (and our dynamics-layer variant) on refiner data; the Fig. 2 architecture sweep.

Defaults are the paper's: 4 hidden layers of 100 units, ReLU, dropout 0.5, MSE on positions and
velocities, Adam with lr 1e-3, a 70/15/15 split by scenario seed (`splits`) and early stopping on the
validation loss. Inputs and outputs are standardized (mean/std over the training split, stored with the
model). Deterministic for a given seed (single process, torch deterministic algorithms, seeded shuffling).
Needs the `train` extra (torch).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from planner.families import sample
from planner.learning import datagen
from planner.learning.card import annotate, model_card, write_card
from planner.learning.dataset import Part, controls_head, training_parts
from planner.learning.evaluation import evaluate_split
from planner.learning.extras import require_train_extra
from planner.learning.features import signature
from planner.learning.model import build_torch, linear_layers, load, save
from planner.learning.splits import TEST, TRAIN, VAL, split_of

log = logging.getLogger(__name__)

PAPER_HIDDEN = (100, 100, 100, 100)  # the paper's architecture (Fig. 2's best)
# Standardization: an input whose std is below this (relative to its mean) is constant and gets std 1, so it
# stays 0; an output's std is floored at this fraction of the largest, so the network cannot move a constant.
CONSTANT_INPUT_RTOL = 1e-12
OUTPUT_STD_FLOOR = 1e-4
_TINY = 1e-300  # guards a floor against an all-zero quantity
LOG_EVERY_EPOCHS = 10
MIN_TRAIN_INSTANCES = 10  # fewer accepted instances cannot fill three splits
SWEEP_MAX_MINUTES = 10  # per grid point
SWEEP_PATH = Path(__file__).resolve().parents[2] / "reports" / "sweep.json"  # read by the report


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass


def standardization(x_tr: np.ndarray, y_tr: np.ndarray) -> dict[str, np.ndarray]:
    """Mean and std of the training inputs (R, F) and targets (R, Y); constant inputs (e.g. the zero
    accelerations) get std 1, constant outputs (e.g. the z axis of in-plane transfers) a tiny std."""
    x_mean, x_std = x_tr.mean(axis=0), x_tr.std(axis=0)
    y_mean, y_std = y_tr.mean(axis=0), y_tr.std(axis=0)
    x_std = np.where(x_std > CONSTANT_INPUT_RTOL * (1 + np.abs(x_mean)), x_std, 1.0)
    y_std = np.maximum(y_std, OUTPUT_STD_FLOOR * max(float(y_std.max()), _TINY))
    return {"x_mean": x_mean, "x_std": x_std, "y_mean": y_mean, "y_std": y_std}


def _tensor(a):
    import torch

    return torch.as_tensor(np.asarray(a, dtype=np.float32))


def _loss_function(head: dict | None, norm: dict):
    """loss(out, idx, aux, target) on standardized outputs: their MSE, or with `head` (output "controls")
    the MSE of the standardized interior states and controls that the control changes lead to."""
    import torch

    if head is None:
        return lambda out, idx, aux, target: torch.mean((out - target) ** 2)
    hm, hp, hs, hu = (_tensor(head[k]) for k in ("m", "p", "s_std", "u_std"))
    ym, ys = _tensor(norm["y_mean"]), _tensor(norm["y_std"])
    tnu = hp.shape[0]

    def loss_fn(out, idx, aux, target):
        delta = (out * ys + ym).reshape(-1, tnu)
        s_me, s_gt, u_me, u_gt = (aux[k][idx].reshape(-1, aux[k].shape[-1]) for k in ("s_me", "s_gt", "u_me", "u_gt"))
        states = s_me + delta @ hm.T
        u = u_me + delta @ hp.T
        loss = torch.mean(((states - s_gt) / hs) ** 2) + torch.mean(((u - u_gt) / hu) ** 2)
        if head.get("fuel_weight"):
            loss = loss + head["fuel_weight"] * torch.mean(torch.abs(u)) / head["fuel_scale"]
        return loss

    return loss_fn


def _epochs(net, data: dict, loss_fn, options: dict) -> tuple[dict, dict]:
    """Adam with seeded shuffling and early stopping; returns (best state dict, history)."""
    import torch

    xt, yt, at, xv, yv, av = (data[k] for k in ("xt", "yt", "at", "xv", "yv", "av"))
    batch_size, max_minutes = options["batch_size"], options["max_minutes"]
    opt = torch.optim.Adam(net.parameters(), lr=options["lr"], weight_decay=options["weight_decay"])
    gen = torch.Generator().manual_seed(options["seed"])
    best = (np.inf, None, 0)
    hist = {"train": [], "val": []}
    t0 = time.perf_counter()
    stopped = "max_epochs"
    for epoch in range(options["max_epochs"]):
        net.train()
        perm = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for i in range(0, len(xt), batch_size):
            idx = perm[i : i + batch_size]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(xt[idx]), idx, at, yt[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        net.eval()
        with torch.inference_mode():
            val = float(loss_fn(net(xv), slice(None), av, yv))
        hist["train"].append(total / len(xt))
        hist["val"].append(val)
        if val < best[0]:
            best = (val, {k: v.clone() for k, v in net.state_dict().items()}, epoch)
        if options["progress"] and epoch % LOG_EVERY_EPOCHS == 0:
            log.info("epoch %d train %.4g val %.4g best %.4g@%d", epoch, hist["train"][-1], val, best[0], best[2])
        if epoch - best[2] >= options["patience"]:
            stopped = "early_stopping"
            break
        if max_minutes is not None and time.perf_counter() - t0 > 60 * max_minutes:
            stopped = "time_limit"
            break
    hist.update(best_epoch=best[2], best_val=best[0], epochs=len(hist["val"]), stopped=stopped,
                train_s=time.perf_counter() - t0)
    return best[1], hist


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

    x_tr (R, F), y_tr (R, Y) and the validation pair. Without `head` the loss is the MSE of the standardized
    outputs. With `head` (output "controls", `dataset.controls_head`) the outputs are control changes delta,
    and the loss is the MSE of the resulting standardized interior states plus that of the controls.
    """
    import torch

    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.use_deterministic_algorithms(True)
    norm = standardization(x_tr, y_tr)
    x_mean, x_std, y_mean, y_std = (norm[k] for k in ("x_mean", "x_std", "y_mean", "y_std"))
    data = {"xt": _tensor((x_tr - x_mean) / x_std), "yt": _tensor((y_tr - y_mean) / y_std),
            "xv": _tensor((x_va - x_mean) / x_std), "yv": _tensor((y_va - y_mean) / y_std), "at": None, "av": None}
    loss_fn = _loss_function(head, norm)
    if head is not None:
        data["at"] = {k: _tensor(v) for k, v in aux_tr.items()}
        data["av"] = {k: _tensor(v) for k, v in aux_va.items()}
    net = build_torch(x_tr.shape[1], y_tr.shape[1], list(hidden), dropout)
    options = {"lr": lr, "weight_decay": weight_decay, "seed": seed, "batch_size": batch_size,
               "max_epochs": max_epochs, "patience": patience, "max_minutes": max_minutes, "progress": progress}
    best, hist = _epochs(net, data, loss_fn, options)
    net.load_state_dict(best)
    net.eval()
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


def _check_inputs(arrays: dict, data_dir, sig: dict, options: dict) -> None:
    own_test = options["own_data"] == "test"
    if len(arrays["seed"]) < (1 if own_test else MIN_TRAIN_INSTANCES):
        raise ValueError(f"data: only {len(arrays['seed'])} accepted instances in {data_dir}")
    if own_test and not options["extra_data"]:
        raise ValueError("own_data: 'test' needs extra_data to train on")
    if options["structure"] == "per_agent" and sig["n_obstacles"]:
        raise ValueError("structure: per_agent needs an obstacle-free family")


def _fit_parts(parts: dict[int, Part], head: dict | None, options: dict):
    tr, va = parts[TRAIN], parts[VAL]
    return fit(tr.x, tr.y, va.x, va.y, hidden=tuple(options["hidden"]), dropout=options["dropout"],
               seed=options["seed"], lr=options["lr"], batch_size=options["batch_size"],
               max_epochs=options["max_epochs"], patience=options["patience"], weight_decay=options["weight_decay"],
               max_minutes=options["max_minutes"], progress=True, aux_tr=tr.aux if head else None,
               aux_va=va.aux if head else None, head=head)


def _score(model_path: Path, arrays: dict, split: np.ndarray) -> dict:
    model = load(model_path)
    metrics = {}
    for key, s in (("train", TRAIN), ("val", VAL), ("test", TEST)):
        sub = {k: v[split == s] for k, v in arrays.items()}
        if len(sub["seed"]):
            metrics[key] = evaluate_split(model, sub)
    return metrics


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
    which then trains on extra_data alone; for a family whose cold solves cost minutes each).
    """
    options = {k: v for k, v in locals().items() if k not in ("family", "data_dir", "out_dir")}
    _set_threads(threads)
    t_start = time.perf_counter()
    arrays, extra, reports = _load_sources(family, data_dir, extra_data, policy, limit)
    sig = signature(sample(family, int(arrays["seed"][0]))) if len(arrays["seed"]) else {"n_obstacles": 0}
    _check_inputs(arrays, data_dir, sig, options)
    if output == "controls":
        options["residual"] = residual = "min_energy"  # the dynamics layer starts from the minimum-energy controls
    split = split_of(arrays["seed"]) if own_data == "split" else np.full(len(arrays["seed"]), TEST)
    parts = training_parts(arrays, split, sig, family, residual, output, structure, extra)
    head = controls_head(sig, parts[TRAIN].aux, fuel_weight) if output == "controls" else None
    sizes = {k: int((split == s).sum()) for k, s in (("train", TRAIN), ("val", VAL), ("test", TEST))}
    sizes["train_rows"] = int(len(parts[TRAIN].x))
    sizes["val_rows"] = int(len(parts[VAL].x))
    net, norm, hist = _fit_parts(parts, head, options)
    options["name"] = name = name or Path(out_dir).name
    shapes = {"n_in": int(parts[TRAIN].x.shape[1]), "n_out": int(parts[TRAIN].y.shape[1]),
              "n_linear": len(linear_layers(net)), "parameters": int(sum(p.numel() for p in net.parameters()))}
    card = model_card(family, sig, options, shapes, norm, hist,
                      {"reports": reports, "size": int(len(arrays["seed"])), "sizes": sizes})
    model_path = Path(out_dir) if save_model else Path("/tmp") / f"planner-model-{name}-{seed}"
    save(model_path, net, norm, card)
    card["metrics"] = _score(model_path, arrays, split)
    card["training"]["total_s"] = time.perf_counter() - t_start
    write_card(model_path, card)
    if save_model:
        annotate(model_path)
    log.info("trained %s: %s", name, json.dumps(card["metrics"].get("test", {})))
    return json.loads((model_path / "card.json").read_text())


def sweep(
    family: str,
    data_dir: str | Path,
    out: str | Path = SWEEP_PATH,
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
                         threads=threads, role="sweep", save_model=False, residual=residual,
                         max_minutes=SWEEP_MAX_MINUTES)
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

def sweep_main(argv: list[str] | None = None) -> int:
    """`planner sweep FAMILY --data DIR [--out reports/sweep.json] [--depths 3,4,...] [--widths 10,...]`."""
    import argparse

    ap = argparse.ArgumentParser(prog="planner sweep")
    ap.add_argument("family")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", default=str(SWEEP_PATH))
    ap.add_argument("--depths", default="3,4,6,8,10,12")
    ap.add_argument("--widths", default="10,25,50,100,150,200")
    ap.add_argument("--dropout", type=float, default=0.5)
    ap.add_argument("--max-epochs", type=int, default=150)
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    require_train_extra("sweep")
    logging.basicConfig(level=logging.WARNING)
    res = sweep(args.family, args.data, args.out, depths=tuple(int(v) for v in args.depths.split(",")),
                widths=tuple(int(v) for v in args.widths.split(",")), dropout=args.dropout,
                max_epochs=args.max_epochs, patience=args.patience, limit=args.limit, threads=args.threads)
    print(json.dumps(min(res["points"], key=lambda p: p["val_mse"])))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`planner train FAMILY --data DIR --out planner/models/NAME [options]`."""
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
    require_train_extra("train")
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

