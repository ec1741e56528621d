"""`planner batch`: every scenario file of a folder refined on a cluster into the plan document that
`planner solve` writes for it, one file per scenario."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from planner.batch.engine import Item, Summary, map_to_files
from planner.refiner import RefinerSettings
from planner.scenario import DEFAULT_LIMITS, Limits, describe_errors
from planner.solving import scenario_of, solve_plan


@dataclass(frozen=True)
class SolveOptions:
    """What `planner solve` is told for each scenario (see `planner.solving.solve_plan`)."""

    init: str = "interpolation"
    models: str | None = None
    max_iterations: int = RefinerSettings.max_iterations  # the refiner's own default
    time_limit_s: float | None = None
    limits: Limits = DEFAULT_LIMITS


def scenario_items(scenarios_dir: str | Path) -> tuple[list[Item], dict[str, str]]:
    """An item per scenario in `scenarios_dir/*.json` (args: the JSON document), named after its file; a file
    holding a JSON list (as `planner sample --count K` writes) gives NAME-0 .. NAME-(K-1). Also the files that
    cannot be read, name -> reason. Hidden files are ignored; a folder without scenario files is a ValueError."""
    items: list[Item] = []
    failed: dict[str, str] = {}
    taken: dict[str, str] = {}

    def add(name: str, data: Any, path: Path) -> None:
        if name in taken:
            failed[f"{name}@{path.name}"] = f"{path.name}: the name {name} is taken by {taken[name]}"
            return
        taken[name] = path.name
        items.append(Item(name, (data,)))

    for path in sorted(Path(scenarios_dir).glob("*.json")):
        if path.name.startswith("."):
            continue
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            failed[path.stem] = f"{path.name}: {_unreadable(exc)}"
            continue
        if not isinstance(data, list):
            add(path.stem, data, path)
        elif not data:
            failed[path.stem] = f"{path.name}: an empty list of scenarios"
        for k, element in enumerate(data if isinstance(data, list) else []):
            add(f"{path.stem}-{k}", element, path)
    if not items and not failed:
        raise ValueError(f"{scenarios_dir}: no scenario files (*.json)")
    return items, failed


def _unreadable(exc: Exception) -> str:
    if isinstance(exc, json.JSONDecodeError):
        return f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
    if isinstance(exc, UnicodeDecodeError):
        return "not UTF-8 text"
    return exc.strerror or str(exc)


def solve_document(data: Any, options: SolveOptions) -> dict:
    """The plan document of one scenario document (a task on a worker). Raises ValueError with the field and
    the reason for an invalid scenario."""
    try:
        scenario = scenario_of(data, options.limits)
    except ValidationError as exc:  # as one line, and a plain exception that travels between processes
        raise ValueError(describe_errors(exc)) from None
    doc, _ = solve_plan(scenario, options.init, models=options.models, max_iterations=options.max_iterations,
                        time_limit_s=options.time_limit_s)
    return doc


def plan_batch(client, items: list[Item], plans_dir: str | Path, options: SolveOptions = SolveOptions(), *,
               failed: dict[str, str] | None = None, force: bool = False, progress: bool = True) -> Summary:
    """Refine the scenarios of `items` (from `scenario_items`) on the cluster behind `client` into
    `plans_dir/<name>.json`, skipping those already there unless `force`; failures (and the unreadable files
    in `failed`) in `plans_dir/<name>.error.json`."""
    items = [Item(item.name, (*item.args, options)) for item in items]
    return map_to_files(client, solve_document, items, plans_dir, force=force, failed=failed,
                        progress=progress, desc="plans")
