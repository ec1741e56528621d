"""`build()` regenerates reports/paper.md (+ PNG figures, + reports/paper.json) from the shipped models and the
committed test splits.

Everything is measured at build time: network accuracy, fuel and violations on the committed test splits;
inference time (one sample, and a batch of 2000); cold-start and warm-start refinement; each family's general
model (of its dynamics class: di2d or cwh) on the same split and the same cold runs, when shipped. Dataset statistics
come from the model cards (the full datasets are regenerated, not committed). Measurements are in
`report_measure`, figures in `report_figures`; this module writes the sections.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.guesses import DEFAULT_MODEL_DIR, scenario_class
from planner.learning.datagen import git_commit, refiner_hash
from planner.learning.features import signature
from planner.learning.report_figures import fig_fuel_sizes, fig_paths_2d, fig_paths_3d, fig_sweep
from planner.learning.report_measure import baseline_eval, general_eval, general_of, gt_hashes, hybrid_eval, network_eval
from planner.learning.splits import load_test_split, split_scenarios
from planner.learning.train import SWEEP_PATH
from planner.sysinfo import cpu_model, load_average

FAMILIES = ("di2d-1", "di2d-10", "pro-1", "pro-10")
REPORT_PATH = Path(__file__).resolve().parents[2] / "reports" / "paper.md"
# The paper's own results, quoted for the side-by-side rows.
PAPER = {
    "di2d-1": {"rmse": "0.0129 ± 0.0088", "fuel": "n/a", "time": "5e-4 s per sample vs a few seconds (~1000x)",
               "data": "n/a"},
    "di2d-10": {"rmse": "n/a", "fuel": "NN 2.23 ± 0.21 vs GT 1.91 ± 0.46 (+17 %, p = 0.24), 100k data",
                "time": "n/a", "data": "1k / 10k / 100k"},
    "pro-1": {"rmse": "\"accurate\" (no number)", "fuel": "n/a",
              "time": "2000 samples: 0.99 s vs 1.7 h (~6000x)", "data": "n/a"},
    "pro-10": {"rmse": "failed", "fuel": "\"much higher\" than GT (no number)", "time": "n/a", "data": "30k"},
}
WANTED_SIZE = {"di2d-1": ">= 10k", "di2d-10": "100k (+1k, 10k)", "pro-1": ">= 10k", "pro-10": ">= 30k"}
# Test instances refined per family in the hybrid tables (pro-10 cold solves take seconds each).
HYBRID_N = {"di2d-1": 100, "di2d-10": 40, "pro-1": 100, "pro-10": 30}
NOTES = {
    "pro-10": "Note: the pro-10 ground truth is the refiner's cold-start plan, a local optimum of a nonconvex "
    "problem, and different starts reach different local optima. Three networks: pro-10-joint (ours, default: "
    "one network over all ten deputies, trained on pro-10 instances disjoint from the test split); pro-10-paper "
    "(the paper's architecture on the same data); pro-10-per-agent (ours, one network shared by the deputies, "
    "trained on pro-1 data: it plans each deputy's own transfer and ignores the others, so its plans collide). "
    "The networks' plans collide and their state error is no smaller than the minimum-energy transfer's: they "
    "predict each deputy's transfer, not the avoidance. Refined from the guess alone, the plans land in worse "
    "local optima than the cold start's, so a warm start also solves the cold coarse problem and keeps the "
    "coarse plan with less fuel (the coarse fuels rank the fine optima): less fuel than the cold start, but "
    "both coarse solves count in its time. The oracle row (refined from the ground truth itself) shows the "
    "floor: the fine-grid final phase, which every start runs.",
}
# Families whose cold solves are too slow to repeat: the cold side of the hybrid table is the datagen record.
COLD_RECORDED: tuple[str, ...] = ()
NO_ORACLE: tuple[str, ...] = ()  # families whose oracle (refine from the ground truth) is skipped
EXAMPLES = (("di2d-1", "fig3_di2d1.png", "di2d-1 (cf. paper Fig. 3)"),
            ("pro-1", "fig6_pro1.png", "pro-1 (cf. paper Fig. 6)"),
            ("pro-10", "fig7_pro10.png", "pro-10 (cf. paper Fig. 7)"))
# Targets of the learned guesses (the paper's numbers where it has them).
RMSE_TARGET = 0.0129  # di2d-1 state RMSE, the paper's
FUEL10_TOLERANCE = 0.10  # di2d-10 network fuel within 10 % of the ground truth
FUEL20_TOLERANCE = 0.20  # pro-10 network fuel within 20 %
HYBRID_TIME_TARGET = 0.5  # median refine time from the guess <= 0.5x the cold start's
HYBRID_FUEL_TARGET = 1.005  # mean refined fuel from the guess <= 1.005x the cold start's
_TINY_S = 1e-12  # guards a speed-up against a zero time


def _fmt(x: float, digits: int = 3) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    if abs(x) >= 1e4 or abs(x) < 1e-3:
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _pm(a: np.ndarray, digits: int = 3) -> str:
    return f"{_fmt(float(np.mean(a)), digits)} ± {_fmt(float(np.std(a)), digits)}"


def _machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores, load average {load_average():.1f} at start (shared machine)"


@dataclass
class Doc:
    """The report under construction: markdown lines, the numbers for paper.json, figures folder."""

    fig_dir: Path
    model_dir: Path
    models: list
    numbers: dict
    lines: list[str] = field(default_factory=list)
    ex_preds: dict = field(default_factory=dict)  # (family, model name) -> predicted states (K, N, T+1, nx)

    def w(self, text: str) -> None:
        self.lines.append(text)


def _header(doc: Doc) -> None:
    w = doc.w
    w("# Learned warm starts: reproduction of the paper's results, side by side with ours\n")
    w(f"Generated by `planner report` ({time.strftime('%Y-%m-%d %H:%M')}, code {doc.numbers['commit']}) on "
      f"{doc.numbers['machine']}. All numbers below are measured at build time from the shipped models "
      "(`planner/models/`) and held-out test splits (`tests/data/`), except dataset statistics, which come from "
      "the model cards.\n")
    w("## Definitions\n")
    w("- **RMSE** (as in the paper's position-and-velocity RMSE): for each test instance, the root mean square "
      "of the network's error against the refiner's plan over every agent, every step t = 0..T and every "
      "component, in the family's units (DI: unit-square lengths and per-step velocities; PRO: meters and m/s). "
      "*pos* uses the position components, *vel* the velocity components, *state* both together (the paper's "
      "single number). Tables give mean ± std over the test instances.")
    w("- **Fuel**: sum over agents, steps and axes of |u| dt. *Network fuel* is the fuel of the network plan's "
      "controls: for the paper's architecture (which predicts states) the least-squares fit of the dynamics to "
      "the predicted states; for ours (dynamics layer) the predicted controls, whose rollout are the predicted "
      "states exactly. p: Welch two-sample t-test, network fuel vs ground-truth fuel.")
    w("- **Inference time**: `model.predict` in numpy, median; one sample with BLAS limited to one thread (as "
      "`planner.guesses.guess` runs it), a batch of 2000 with the default BLAS threads.")
    w("- **Violations** of the network plan: relative, as in `planner.metrics` (dynamics residual / state scale, "
      "control excess / u_max, collision and obstacle shortfall / required distance). *Feasible* = all <= 1e-6.")
    w("- **Ground truth**: the refiner from a cold start. Instances whose final plan violates any constraint by "
      "more than 1 % relative are left out (policy `near`, counted in the data table).")
    w("- **Paper arch.**: 4 x 100, ReLU, dropout 0.5, predicts states (positions and velocities), MSE; "
      "**ours**: same MLP trunk, output = control change through a fixed linear dynamics layer "
      "(u = u_me + P delta, states = rollout(u); u_me the minimum-energy transfer, P the projection that keeps x(T)), "
      "loss = MSE on standardized states + MSE on standardized controls (pro-1, pro-10: + mean |u| / mean |u_gt|, "
      "`--fuel-weight 1`). pro-10: see its section.")
    w("- **General model** (`planner.learning.setmodel`, role `general`): one set transformer per dynamics class "
      "for any agent count, horizon and obstacle count within its card's domain, trained on its class's "
      "distribution (`planner.learning.distribution`), not on the family's data. Its plan is "
      "`network_guess(scenario, model=NAME)`: the best of its candidates, finished exactly (controls within u_max, "
      "x(T) on the goal, exact rollout); its statistics cover the test instances its domain holds. Its *1 sample* "
      "time is that whole call (model choice, candidates, finishing, exact metrics), not the forward pass alone.\n")


def _data_section(doc: Doc) -> None:
    w = doc.w
    w("## Data\n")
    w("| family | attempted | status counts (refiner) | accepted (policy) | size used by the shipped model | "
      "issue's size | median cold solve (datagen) |")
    w("|---|---|---|---|---|---|---|")
    for fam in FAMILIES:
        ms = [m for m in doc.models if m.family == fam and m.card["role"] == "default"]
        if not ms:
            w(f"| {fam} | – | – | – | no model | {WANTED_SIZE[fam]} | – |")
            continue
        data = ms[0].card["data"]
        test_only = data.get("own_data") == "test"
        for s in data["sources"]:
            own = s["family"] == fam
            used = ("test only" if test_only else data["dataset_size"]) if own else \
                f"{s['accepted']} (trains the per-agent net)"
            w(f"| {fam}{'' if own else ' (via ' + s['family'] + ')'} | {s['attempted']} | "
              f"{', '.join(f'{k} {v}' for k, v in sorted(s['status_counts'].items()))} | {s['accepted']} "
              f"({s['policy']}) | {used} | {WANTED_SIZE[fam] if own else ''} | {_fmt(s['median_solve_s'] * 1e3)} ms |")
    w("")


def _refiner_versions(doc: Doc) -> tuple[str, dict]:
    current = refiner_hash()
    doc.numbers["refiner_hash"] = current
    hashes = {fam: gt_hashes(fam, doc.models) for fam in FAMILIES}
    doc.numbers["gt_refiner_hashes"] = hashes
    doc.w("Refiner versions (sha256 prefix of the refiner's source, `planner.learning.datagen.refiner_hash`) that "
          "solved each test split's ground truth: "
          + "; ".join(f"{fam} {', '.join(h) or 'unknown'}{' (current)' if h == [current] else ''}"
                      for fam, h in hashes.items())
          + f". The hybrid tables below use the current refiner, {current}, for every solve, cold starts included; "
          "where a ground truth is older, compare the hybrid table's cold-start fuel with the ground-truth fuel of "
          "the same instances (given under each table). The full datasets are regenerated, not committed "
          "(`planner datagen`; rates in bench/results/datagen.json).\n")
    return current, hashes


def _model_label(m) -> str:
    arch = "ours" if m.card["architecture"].get("output") == "controls" else "paper arch."
    return f"{m.name} ({arch}, {m.card['role']})"


def _network_table(doc: Doc, fam: str, fam_models: list, split: dict, scen: list, fnum: dict) -> None:
    w = doc.w
    gt_mean = split["fuel"].mean()
    w("| model | data | pos RMSE | vel RMSE | state RMSE | network fuel | fuel / GT | p | plan feasible | "
      "median rel. violation (dyn, ctrl, coll, obst) | 1 sample | batch 2000 |")
    w("|---|---|---|---|---|---|---|---|---|---|---|---|")
    w(f"| **paper** | {PAPER[fam]['data']} | | | {PAPER[fam]['rmse']} | {PAPER[fam]['fuel']} | | | not checked | "
      f"not checked | {PAPER[fam]['time']} | |")
    base = baseline_eval(split, signature(scen[0]))
    w(f"| min-energy transfer (no network) | – | {_pm(base['err']['pos'])} | {_pm(base['err']['vel'])} | "
      f"{_pm(base['err']['state'])} | {_pm(base['fuel'])} | {_fmt(base['fuel'].mean() / gt_mean)} "
      f"| | | | | |")
    fnum["min_energy"] = {"rmse_state": float(base["err"]["state"].mean()),
                          "fuel_ratio": float(base["fuel"].mean() / gt_mean)}
    order = sorted(fam_models, key=lambda m: ({"baseline": 0, "study": 1, "default": 2}[m.card["role"]],
                                              m.card["data"]["dataset_size"]))
    for m in order:
        ev = network_eval(m, split, scen)
        size = m.card["data"]["dataset_size"]
        w(f"| {_model_label(m)} | {size} | {_cells(ev, gt_mean)} | {ev['t_one_s'] * 1e3:.3f} ms | "
          f"{ev['t_batch_s'] * 1e3:.1f} ms |")
        fnum["models"][m.name] = {"role": m.card["role"], "size": size, **_numbers(ev, gt_mean),
                                  "t_batch_ms": ev["t_batch_s"] * 1e3}
        doc.ex_preds[(fam, m.name)] = ev["pred"]
    _general_row(doc, fam, split, scen, fnum)
    w("")


def _cells(ev: dict, gt_mean: float) -> str:
    """A network row's cells from pos RMSE to the median violations."""
    err = ev["err"]
    return (f"{_pm(err['pos'])} | {_pm(err['vel'])} | {_pm(err['state'])} | {_pm(ev['fuel'])} | "
            f"{_fmt(ev['fuel'].mean() / gt_mean)} | {_fmt(ev['p'], 2)} | {ev['feasible'] * 100:.0f} % | "
            f"{', '.join(_fmt(v, 2) for v in ev['viol_median'])}")


def _numbers(ev: dict, gt_mean: float) -> dict:
    """A network row's numbers for paper.json."""
    err = ev["err"]
    return {"rmse_pos": float(err["pos"].mean()), "rmse_vel": float(err["vel"].mean()),
            "rmse_state": float(err["state"].mean()), "rmse_state_std": float(err["state"].std()),
            "fuel_mean": float(ev["fuel"].mean()), "fuel_std": float(ev["fuel"].std()),
            "fuel_ratio": float(ev["fuel"].mean() / gt_mean), "p": ev["p"], "feasible": ev["feasible"],
            "t_one_ms": ev["t_one_s"] * 1e3}


def _general_row(doc: Doc, fam: str, split: dict, scen: list, fnum: dict) -> None:
    """The general model's row of a family's network table (the table is open), or a line saying there is none."""
    w = doc.w
    m = general_of(doc.models, scen[0])
    if m is None:
        w(f"\n(No general model of class {scenario_class(scen[0])} under the model folder: no row for it.)")
        return
    ev = general_eval(m, doc.model_dir, split, scen)
    served, k = int(ev["served"].sum()), len(scen)
    size = m.card.get("data", {}).get("feasible_used", {}).get("train")  # training scenarios of its class
    rec = fnum["models"][m.name] = {"role": "general", "class": m.model_class, "size": size, "served": served,
                                     "n": k, "outside_reasons": ev["reasons"]}
    if served:
        gt_mean, scope = float(ev["gt_fuel"].mean()), "" if served == k else f", {served} of {k} in its domain"
        w(f"| {m.name} (general, class {m.model_class}{scope}) | {'–' if size is None else f'{size} (class)'} | "
          f"{_cells(ev, gt_mean)} | {ev['t_one_s'] * 1e3:.3f} ms (whole call) | – |")
        rec |= {**_numbers(ev, gt_mean), "t_batch_ms": None}
    if ev["served"][0]:
        doc.ex_preds[(fam, m.name)] = ev["pred"]
    if served < k:
        w(f"\n({k - served} of the {k} instances are outside the {m.name} model's domain"
          f"{' and left out of its row' if served else ', so it has no row'}: "
          f"{'; '.join(r.split(': ', 1)[-1] for r in ev['reasons'][:2])}{'; ...' * (len(ev['reasons']) > 2)}.)")


def _hybrid_rows(doc: Doc, hy: dict, k: int, gh: list[str], recorded: bool) -> None:
    w = doc.w
    c, h = hy["cold"], hy["warm"]
    if recorded:
        w("(Cold start: the datagen record of the same instances, solved by the same refiner code under "
          "this machine's load at datagen time; not re-solved here because each cold solve takes minutes.)\n")
    w("| start | median SCP iterations | median refine time | mean fuel | feasible | statuses |")
    w("|---|---|---|---|---|---|")
    table = [("cold start", c), (f"family model's guess (`{hy['model']}`)", h)]
    if "general" in hy:
        table.append((f"general model's guess (`{hy['general']['model']}`)", hy["general"]))
    if "oracle" in hy:
        table.append(("ground-truth optimum (oracle start)", hy["oracle"]))
    for key, r in table:
        w(f"| {key} | {r['iters_median']:.0f} | {_fmt(r['time_median_s'] * 1e3)} ms | {_fmt(r['fuel_mean'], 5)} | "
          f"{r['feasible'] * 100:.0f} % | {', '.join(f'{s} {n}' for s, n in r['statuses'].items())} |")
    w(f"\nRatios (family model's guess / cold): time {_fmt(h['time_median_s'] / c['time_median_s'])} (target <= "
      f"{HYBRID_TIME_TARGET}), fuel {_fmt(h['fuel_mean'] / c['fuel_mean'], 5)} (target <= {HYBRID_FUEL_TARGET}); "
      f"median guess compute {h['guess_ms_median']:.3f} ms. Ground-truth fuel of the same {k} instances "
      f"{_fmt(hy['gt_fuel_mean'], 5)} (refiner {', '.join(gh)}): cold / ground truth "
      f"{_fmt(c['fuel_mean'] / hy['gt_fuel_mean'], 4)}."
      + (f" Starting from the optimum itself gives time {_fmt(hy['oracle']['time_median_s'] / c['time_median_s'])}"
         "x cold: the refiner's own floor, which no guess can beat." if "oracle" in hy else "") + "\n")
    if "general" in hy:
        g = hy["general"]
        outside = f"; outside its domain, {k - g['served']} of the {k} start cold (cold run reused)" * (g["served"] < k)
        w(f"General model (`{g['model']}`, same instances, same cold runs): time "
          f"{_fmt(g['time_median_s'] / c['time_median_s'])}, fuel {_fmt(g['fuel_mean'] / c['fuel_mean'], 5)} "
          f"(guess / cold); median guess compute {g['guess_ms_median']:.3f} ms (the whole `network_guess` call)"
          f"{outside}.\n")


def _hybrid_section(doc: Doc, fam: str, default, split: dict, scen: list, gh: list[str], fnum: dict,
                    hybrid_n: dict) -> None:
    k = min(hybrid_n[fam], len(scen))
    rec = split if fam in COLD_RECORDED else None
    general = general_of(doc.models, scen[0])
    hy = hybrid_eval(default, scen[:k], split["fuel"], rec,
                     oracle=None if (rec is not None or fam in NO_ORACLE) else split,
                     general=None if general is None else general.name, model_dir=doc.model_dir)
    hy["cold_recorded"] = rec is not None
    hy["model"] = default.name
    fnum["hybrid"] = hy
    c = hy["cold"]
    speed = c["time_median_s"] / max(fnum["models"][default.name]["t_one_ms"] / 1e3, _TINY_S)
    fnum["speedup_vs_refiner"] = speed
    doc.w(f"Speed-up of the network ({default.name}, one sample) over the cold-start refiner's median time "
          f"({_fmt(c['time_median_s'] * 1e3)} ms on this machine): **{speed:,.0f}x**.\n")
    also = "" if general is None else f", and from the general model's, `{general.name}`,"
    doc.w(f"Hybrid, first {k} test instances, refine from the family model's guess (`{default.name}`){also} vs cold start "
          "(the minimum-energy transfer when there is nothing to avoid; else the straight line, then the "
          "collision-free optimum, or for long horizons the plan solved on a 5x coarser grid). A long-horizon "
          "warm start also solves the cold coarse problem and keeps the coarse plan with less fuel, so its "
          "time includes both coarse solves:\n")
    _hybrid_rows(doc, hy, k, gh, rec is not None)


def _family_section(doc: Doc, fam: str, current: str, gh: list[str], hybrid_n: dict) -> None:
    fam_models = [m for m in doc.models if m.family == fam]
    if not fam_models:
        return
    split = load_test_split(fam)
    scen = split_scenarios(split)
    fnum: dict = {"n_test": len(scen), "models": {}}
    doc.numbers["families"][fam] = fnum
    doc.w(f"## {fam}\n")
    doc.w(f"Test split: {len(scen)} held-out instances (`tests/data/{fam}.npz`); ground-truth fuel "
          f"{_pm(split['fuel'])}, solved cold by refiner {', '.join(gh) or 'unknown'} "
          f"({'the current one' if gh == [current] else 'an earlier version; the current one is ' + current}).\n")
    if fam in NOTES:
        doc.w(NOTES[fam] + "\n")
    _network_table(doc, fam, fam_models, split, scen, fnum)
    default = [m for m in fam_models if m.card["role"] == "default"]
    if default:
        _hybrid_section(doc, fam, default[0], split, scen, gh, fnum, hybrid_n)


def _size_study(doc: Doc) -> None:
    study = [m for m in doc.models if m.family == "di2d-10" and m.card["architecture"].get("output") == "controls"]
    if not study or "di2d-10" not in doc.numbers["families"]:
        return
    w = doc.w
    split = load_test_split("di2d-10")
    scen = split_scenarios(split)
    study.sort(key=lambda m: m.card["data"]["dataset_size"])
    w("## di2d-10 data-size study (cf. paper Fig. 4, 5)\n")
    w("Our architecture trained on the first 1k / 10k / ... attempted instances; all evaluated on the same "
      "test split. The paper: 1k, 10k and 100k; at 100k network fuel 2.23 ± 0.21 vs ground truth 1.91 ± 0.46.\n")
    w("| model | dataset size | state RMSE | network fuel | fuel / GT | p |")
    w("|---|---|---|---|---|---|")
    fuels = []
    for m in study:
        r = doc.numbers["families"]["di2d-10"]["models"][m.name]
        w(f"| {m.name} | {r['size']} | {_fmt(r['rmse_state'])} ± {_fmt(r['rmse_state_std'])} | "
          f"{_fmt(r['fuel_mean'])} ± {_fmt(r['fuel_std'])} | {_fmt(r['fuel_ratio'])} | {_fmt(r['p'], 2)} |")
        fuels.append((f"{m.name}\n(n={r['size']})", network_eval(m, split, scen)["fuel"]))
    fig_fuel_sizes(doc.fig_dir / "fig5_fuel_vs_size.png", fuels, split["fuel"])
    w("\n![fuel vs data size](figures/fig5_fuel_vs_size.png)\n")
    j = 0
    preds = {f"{m.name} (n={m.card['data']['dataset_size']})": doc.ex_preds[("di2d-10", m.name)][j] for m in study}
    fig_paths_2d(doc.fig_dir / "fig4_di2d10_sizes.png", scen[j], split["states"][j], preds,
                 "di2d-10: ground truth and networks trained on growing data (cf. paper Fig. 4)")
    w("![di2d-10 paths](figures/fig4_di2d10_sizes.png)\n")


def _examples(doc: Doc) -> None:
    doc.w("## Example plans\n")
    for fam, fig, title in EXAMPLES:
        if fam not in doc.numbers["families"]:
            continue
        split = load_test_split(fam)
        sc = split_scenarios(split, 1)[0]
        preds = {name: doc.ex_preds[(f, name)][0] for (f, name) in doc.ex_preds if f == fam}
        draw = fig_paths_2d if sc.dim == 2 else fig_paths_3d
        draw(doc.fig_dir / fig, sc, split["states"][0], preds, title)
        doc.w(f"![{title}](figures/{fig})\n")


def _sweep_section(doc: Doc, sweep_path: Path) -> None:
    if not sweep_path.exists():
        return
    w = doc.w
    sweep = json.loads(sweep_path.read_text())
    doc.numbers["sweep"] = sweep
    fig_sweep(doc.fig_dir / "fig2_sweep.png", sweep)
    pts = sweep["points"]
    depths, widths = sorted({p["depth"] for p in pts}), sorted({p["width"] for p in pts})
    w("## Architecture sweep (cf. paper Fig. 2)\n")
    w(f"Family {sweep['family']}, {sweep['dataset_size']} instances, dropout {sweep['dropout']}, paper output "
      f"(states), max {sweep['max_epochs']} epochs, patience {sweep['patience']}; "
      f"grid: layers {depths} x units {widths} ({len(pts)} points"
      f"{'; a reduced grid of the paper' + chr(39) + 's 3-12 layers x 10-200 units' if sweep.get('reduced') else ''}).\n")
    best = min(pts, key=lambda p: p["val_mse"])
    w(f"Lowest validation MSE: {best['depth']} layers x {best['width']} units ({_fmt(best['val_mse'])}); "
      "the paper found 4 x 100.\n")
    w("| layers \\ units | " + " | ".join(str(u) for u in widths) + " |")
    w("|---" * (len(widths) + 1) + "|")
    for d in depths:
        row = {p["width"]: p["val_mse"] for p in pts if p["depth"] == d}
        w(f"| {d} | " + " | ".join(_fmt(row.get(u, float("nan"))) for u in widths) + " |")
    w("\n![sweep](figures/fig2_sweep.png)\n")


def _default_numbers(numbers: dict, fam: str) -> dict | None:
    fm = numbers["families"].get(fam, {}).get("models", {})
    return next((v for v in fm.values() if v["role"] == "default"), None)


def _target_rows(numbers: dict) -> list[tuple[str, float, bool, str]]:
    """(target, value, met, shown value) for every target whose family has a model."""
    tg = []
    d1 = _default_numbers(numbers, "di2d-1")
    if d1:
        tg.append((f"di2d-1 state RMSE <= {RMSE_TARGET} (paper); aim 0.005", d1["rmse_state"],
                   d1["rmse_state"] <= RMSE_TARGET, f"{d1['rmse_state']:.4f}"))
    d10 = _default_numbers(numbers, "di2d-10")
    if d10:
        tg.append((f"di2d-10 network fuel within 10 % of GT (at {d10['size']} instances; 100k asked)",
                   d10["fuel_ratio"], abs(d10["fuel_ratio"] - 1) <= FUEL10_TOLERANCE,
                   f"{(d10['fuel_ratio'] - 1) * 100:+.1f} %"))
    p10 = _default_numbers(numbers, "pro-10")
    if p10:
        tg.append(("pro-10 network fuel within 20 % of GT", p10["fuel_ratio"],
                   abs(p10["fuel_ratio"] - 1) <= FUEL20_TOLERANCE, f"{(p10['fuel_ratio'] - 1) * 100:+.1f} %"))
    for fam in FAMILIES:
        hy = numbers["families"].get(fam, {}).get("hybrid")
        if not hy:
            continue
        c, h = hy["cold"], hy["warm"]
        tr = h["time_median_s"] / c["time_median_s"]
        fr = h["fuel_mean"] / c["fuel_mean"]
        tg.append((f"{fam} hybrid: 100 % feasible after refinement", h["feasible"], h["feasible"] == 1.0,
                   f"{h['feasible'] * 100:.0f} %"))
        tg.append((f"{fam} hybrid: median refine time from guess <= {HYBRID_TIME_TARGET}x cold", tr,
                   tr <= HYBRID_TIME_TARGET, f"{tr:.2f}x"))
        tg.append((f"{fam} hybrid: mean refined fuel <= {HYBRID_FUEL_TARGET}x cold", fr, fr <= HYBRID_FUEL_TARGET,
                   f"{fr:.4f}x"))
    return tg


def _targets_section(doc: Doc) -> None:
    doc.w("## Targets\n")
    doc.w("| target | value | met |")
    doc.w("|---|---|---|")
    tg = _target_rows(doc.numbers)
    for name, _, ok, txt in tg:
        doc.w(f"| {name} | {txt} | {'yes' if ok else '**no**'} |")
    doc.numbers["targets"] = [{"target": n, "value": v, "met": bool(ok)} for n, v, ok, _ in tg]


def build(out: str | Path = REPORT_PATH, model_dir: str | Path = DEFAULT_MODEL_DIR,
          hybrid_n: dict | None = None, sweep_path: str | Path = SWEEP_PATH) -> dict:
    """Regenerate the report; returns the numbers it printed (also written to reports/paper.json)."""
    import matplotlib

    matplotlib.use("Agg")
    from planner.guesses import load_models

    out = Path(out)
    fig_dir = out.parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    hybrid_n = {**HYBRID_N, **(hybrid_n or {})}
    t_build = time.perf_counter()
    numbers: dict = {"machine": _machine(), "commit": git_commit(), "families": {}}
    model_dir = Path(model_dir).resolve()
    doc = Doc(fig_dir, model_dir, load_models(model_dir, reload=True), numbers)
    _header(doc)
    _data_section(doc)
    current, hashes = _refiner_versions(doc)
    for fam in FAMILIES:
        _family_section(doc, fam, current, hashes[fam], hybrid_n)
    _size_study(doc)
    _examples(doc)
    _sweep_section(doc, Path(sweep_path))
    _targets_section(doc)
    doc.w(f"\nReport built in {time.perf_counter() - t_build:.0f} s.\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(doc.lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(numbers, indent=2, default=_json_default) + "\n")
    return numbers


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="planner report")
    ap.add_argument("--out", default=str(REPORT_PATH))
    ap.add_argument("--models", default=str(DEFAULT_MODEL_DIR))
    args = ap.parse_args(argv)
    build(args.out, args.models)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
