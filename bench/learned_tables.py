"""The learned-guess benchmark's tables: markdown from bench/results/learned.json (`bench/learned.py`).

`bench/tables.py` loads this module and adds each function here to its tables, with its own number format
(`g`), markdown table (`table`) and source line. Each function takes the results document and returns the
table(s) and their notes; the targets shown are the ones the document records.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Table = Callable[[list[str], list[list[str]]], str]
Number = Callable[[float], str]


def share(stat: dict[str, Any]) -> str:
    """A fraction with its count: "97 % (97/100)"; "–" without a sample."""
    if not stat or not stat["n"]:
        return "–"
    return f"{100 * stat['fraction']:.3g} % ({stat['count']}/{stat['n']})"


def _median(stat: dict[str, Any] | None, g: Number, suffix: str = "") -> str:
    return f"{g(stat['median'])}{suffix}" if stat and stat.get("n") else "–"


def _ms(stat: dict[str, Any] | None, g: Number) -> str:
    return _median({**stat, "median": stat["median"] * 1e3} if stat and stat.get("n") else None, g)


def coverage(doc: dict[str, Any], g: Number, table: Table) -> str:
    cov, target = doc["coverage"], doc["targets"]["coverage"]
    rows = [[c["class"], f"`{c['model']}`", f"{c['draws']} (seeds {c['seeds'][0]}..{c['seeds'][1]})",
             share(c["inside_domain"]), share(c["served_inside"]), share(c["network_guess_inside"]),
             share(c["network_guess"])] for c in cov["classes"].values()]
    header = ["class", "general model", "draws of the class distribution", "inside the model's domain",
              "served by a model (of those inside)", f"guess is the network's (of those inside; target {target:.0%})",
              "guess is the network's (all draws)"]
    outside = [[o["case"], o["source"], o["reason"] or "(none)"] for o in cov["outside"]]
    note = ("Served: `choose_model` names a model; the guess is the network's when `guess` keeps it over the "
            "straight line by the exact metrics.\n\n")
    return (table(header, rows) + "\n" + note + table(["outside the domain", "guess", "reason"], outside) + "\n"
            + f"Outside the domains, fallback with a reason: {share(cov['outside_fallback_with_reason'])}.\n\n")


def _start_label(case: dict[str, Any], start: str) -> str:
    return f"`{case['starts'][start]}` ({start})"


def quality(doc: dict[str, Any], g: Number, table: Table) -> str:
    t = doc["targets"]
    rows = []
    for case in doc["cases"]:
        for start, q in case["quality"].items():
            rows.append([case["case"], _start_label(case, start), str(case["instances"]), share(q["network_guesses"]),
                         _median(q["worst_pair_ratio"], g), share(q["collision_free"]), share(q["feasible"]),
                         _median(q["network_fuel_ratio"], g), _median(q["latency_ms"], g)])
    header = ["case", "model", "instances", "network guesses",
              f"worst pair / required, median (target {t['worst_pair_ratio']:g})",
              f"collision-free (target {t['collision_free']:.0%})", "feasible",
              f"network fuel / refined, median (target {t['network_fuel_ratio']:g})", "guess ms, median"]
    skipped = f"Not run: {'; '.join(doc['skipped'])}.\n\n" if doc.get("skipped") else ""
    note = ("The network's finished plan (`network_guess`, the model named); refined: the cold start's converged "
            "plan of the same instance. Medians over the network guesses.\n\n")
    return table(header, rows) + "\n" + note + skipped


def hybrid(doc: dict[str, Any], g: Number, table: Table) -> str:
    t = doc["targets"]
    rows = []
    for case in doc["cases"]:
        for start, h in case["hybrid"].items():
            target = t["hybrid_time_ratio"].get(case["case"], t["hybrid_time_ratio"].get(case["family"]))
            fuel = h["fuel_ratio"]
            rows.append([case["case"], _start_label(case, start), f"{h['warm_ok']['count']}/{h['pairs']}",
                         f"{h['cold_ok']['count']}/{h['pairs']}", _ms(h["cold_s"], g),
                         _median(h["time_ratio"], g, "x") + (f" (≤ {target:g})" if target else ""),
                         _median(h["refine_time_ratio"], g, "x"), _median(h["first_feasible_ratio"], g, "x"),
                         f"{fuel['median']:.4f}x ({fuel['max']:.4f}x)" if fuel["n"] else "–",
                         str(h["time_ratio"]["n"])])
    header = ["case", "guess from", "from guess: converged feasible", "cold: converged feasible", "cold ms, median",
              "time to converged / cold (target)", "refinement alone / cold",
              f"time to first feasible / cold converged (target {t['first_feasible_ratio']:g})",
              f"fuel / cold, median (max; target {t['hybrid_fuel_ratio']:g})", "instances in the medians"]
    note = ("Per instance, the cold refinement and one from each guess, interleaved (the order rotating); times "
            "from the call, the guess's latency added to the refinement from it; medians over the instances where "
            "both runs converged feasible.\n\n")
    return table(header, rows) + "\n" + note


def latency(doc: dict[str, Any], g: Number, table: Table) -> str:
    lat, targets = doc["latency"], doc["targets"]["latency_ms"]
    what = {"guess": "`guess` (as served: model choice, network, finishing, metrics, comparison)",
            "candidates": "`SetModel.candidates` (network and dynamics layer only)"}
    rows = []
    for r in lat["rows"]:
        source = ", ".join(f"{k}: {v}" for k, v in r.get("sources", {}).items()) or "–"
        target = targets.get(str(r["n_agents"])) if r["what"] == "guess" else None
        rows.append([what[r["what"]], str(r["n_agents"]), source, str(r["latency_ms"]["n"]),
                     _median(r["latency_ms"], g), g(r["latency_ms"]["p90"]), f"{target:g}" if target else "–"])
    header = ["timed", "agents", "guess source", "timings", "median ms", "p90 ms", "target ms"]
    reasons = sorted({why for r in lat["rows"] for why in r.get("reasons", [])})
    note = (f"2-D swarms (`swarm-2d`), model `{lat['model']}`, one BLAS thread, each scenario timed "
            f"{lat['repeats']} times." + (f" Fallback: {'; '.join(reasons)}." if reasons else "") + "\n\n")
    return table(header, rows) + "\n" + note
