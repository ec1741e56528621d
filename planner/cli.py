"""Command line: `planner sample|solve|batch|evaluate|plot|demo|serve|submit|datagen|train|sweep|report`.

Conventions: `-` means stdin/stdout; bad input prints one line `error: ...` and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from planner.scenario import describe_errors

DEFAULT_URL = "http://127.0.0.1:8000"  # where `planner serve` listens by default
API_KEY_VARIABLE = "PLANNER_API_KEY"  # the service's own variable, so a key need not appear on the command line


class CliError(Exception):
    """A user-facing error: printed as one line, no traceback."""


def _read_json(path: str) -> Any:
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text()
    except OSError as exc:
        raise CliError(f"{path}: {exc.strerror}") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from exc


def _write_json(data: Any, path: str | None) -> None:
    text = json.dumps(data, indent=None)
    if path in (None, "-"):
        sys.stdout.write(text + "\n")
    else:
        Path(path).write_text(text + "\n")


def _scenario_from(data: Any):
    from planner.solving import scenario_of

    return scenario_of(data)  # a scenario, or a plan document holding one


def cmd_sample(args: argparse.Namespace) -> None:
    from planner.families import sample

    scenarios = [sample(args.family, args.seed + k).model_dump(mode="json") for k in range(args.count)]
    _write_json(scenarios[0] if args.count == 1 else scenarios, args.output)


def _plan_dict(scenario, states, controls, solver: dict | None, extra: dict | None = None) -> dict:
    from planner.plan import Plan

    return Plan(scenario, states, controls, solver=solver, extra=extra or {}).to_dict()


def cmd_solve(args: argparse.Namespace) -> None:
    from planner.plan import Plan
    from planner.solving import INITS, solve_plan, summary_line

    scenario = _scenario_from(_read_json(args.scenario))
    start = None
    if args.init not in INITS:
        init = Plan.from_dict(_read_json(args.init))
        if init.scenario.n_agents != scenario.n_agents or init.scenario.horizon != scenario.horizon:
            raise CliError(f"{args.init}: plan has a different agent count or horizon than the scenario")
        start = (init.states, init.controls, args.init)
    doc, result = solve_plan(scenario, args.init, start=start, models=args.models,
                             max_iterations=args.max_iterations, time_limit_s=args.timeout)
    _write_json(doc, args.output)
    print(summary_line(result), file=sys.stderr)


def cmd_evaluate(args: argparse.Namespace) -> None:
    from planner.plan import Plan

    plan = Plan.from_dict(_read_json(args.plan))
    from planner.metrics import evaluate

    _write_json(evaluate(plan.scenario, plan.states, plan.controls).to_dict(), args.output)


def cmd_plot(args: argparse.Namespace) -> None:
    from planner.plan import Plan
    from planner.plotting import save_plan_png

    plan = Plan.from_dict(_read_json(args.plan))
    save_plan_png(args.output, plan.scenario, plan.states, title=Path(args.plan).name if args.plan != "-" else "")
    print(f"wrote {args.output}", file=sys.stderr)


def cmd_demo(args: argparse.Namespace) -> None:
    """Solve one sampled scenario of each family from a cold start and print a summary table."""
    from planner.families import FAMILIES, sample
    from planner.refiner import refine

    print(f"{'family':8} {'agents':>6} {'status':>10} {'feasible':>8} {'fuel':>10} {'SCP it':>6} {'OSQP it':>7} {'ms':>8}")
    for family in FAMILIES:
        s = sample(family, args.seed)
        r = refine(s)
        m = r.metrics
        print(
            f"{family:8} {s.n_agents:6d} {r.status.value:>10} {str(m.feasible):>8} {m.fuel:10.5g} "
            f"{r.iterations:6d} {r.osqp_iterations:7d} {r.timings['total_s'] * 1e3:8.1f}"
        )


def cmd_serve(args: argparse.Namespace) -> None:
    from service.main import serve

    serve(host=args.host, port=args.port)


def _submitted(plan) -> dict:
    """A plan document (as `planner solve` writes) of a plan answered by the service: the refined plan once it
    has succeeded, else its guess; with the plan's id, status and error."""
    from dataclasses import asdict

    extra = {"id": plan.id, "status": plan.status.value, "error": plan.error}
    if plan.refined is not None:
        refined = plan.refined
        return _plan_dict(plan.scenario, refined.states, refined.controls, asdict(refined.solver),
                          extra | {"init": plan.guess.source if plan.guess else None})
    if plan.guess is None:
        raise CliError(f"plan {plan.id} is {plan.status.value} and has no trajectory: {plan.error}")
    return _plan_dict(plan.scenario, plan.guess.states, plan.guess.controls, None, extra | {"source": plan.guess.source})


def cmd_submit(args: argparse.Namespace) -> None:
    from planner.client.errors import PlannerError
    from planner.client.sync import Client

    data = _read_json(args.scenario)
    try:
        with Client(args.url, api_key=args.api_key or None) as client:
            handle = client.submit(data, max_iterations=args.max_iterations, timeout_s=args.refine_timeout)
            plan = handle.wait(args.timeout) if args.wait else handle.plan
    except PlannerError as exc:
        raise CliError(str(exc)) from exc
    _write_json(_submitted(plan), args.output)
    if plan.refined is not None:
        m, solver = plan.refined.metrics, plan.refined.solver
        print(f"plan {plan.id} {plan.status.value}: {solver.status.value}, fuel {m.fuel:.6g}, feasible {m.feasible}, "
              f"{solver.iterations} SCP iterations, {plan.timings.total_ms:.1f} ms", file=sys.stderr)
    elif plan.status.terminal:
        print(f"error: plan {plan.id} {plan.status.value}: {plan.error}", file=sys.stderr)
        raise SystemExit(1)
    else:
        print(f"plan {plan.id} {plan.status.value}: the {plan.guess.source} guess written; "
              f"`GET {args.url.rstrip('/')}/v1/plans/{plan.id}` for the refined plan", file=sys.stderr)


def _positive(kind):
    def parse(text: str):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
        return value

    return parse


def cmd_batch(args: argparse.Namespace) -> None:
    import dataclasses

    try:
        from planner.batch.cluster import ClusterUnavailable, connect
        from planner.batch.plans import SolveOptions, plan_batch, scenario_items
    except ImportError as exc:
        raise CliError(f"planner batch needs the batch extra (pip install 'swarm-planner[batch]'): {exc}") from exc
    from planner.scenario import DEFAULT_LIMITS

    scenarios, plans = Path(args.scenarios), Path(args.output)
    if not scenarios.is_dir():
        raise CliError(f"{args.scenarios}: not a directory")
    if plans.exists() and not plans.is_dir() or plans.resolve() == scenarios.resolve():
        raise CliError(f"-o {args.output}: expected a directory of its own for the plans")
    if args.address and (args.workers or args.threads_per_worker):
        raise CliError("--workers and --threads-per-worker size the local cluster; --address brings its own workers")
    sizes = {k: v for k, v in (("max_agents", args.max_agents), ("max_horizon", args.max_horizon)) if v is not None}
    options = SolveOptions(init=args.init, models=args.models, max_iterations=args.max_iterations,
                           time_limit_s=args.timeout, limits=dataclasses.replace(DEFAULT_LIMITS, **sizes))
    items, unreadable = scenario_items(scenarios)
    try:
        with connect(args.address, args.workers, args.threads_per_worker or 1) as client:
            summary = plan_batch(client, items, plans, options, failed=unreadable, force=args.force,
                                 progress=not args.no_progress)
    except ClusterUnavailable as exc:
        raise CliError(str(exc)) from exc
    print(f"batch: {summary.line()}; plans in {plans}", file=sys.stderr)
    if summary.failed:
        raise SystemExit(1)


def _delegate(module: str, function: str = "main"):
    """Subcommands of the learning pipeline parse their own arguments (see `planner COMMAND --help`)."""

    def run(args: argparse.Namespace) -> None:
        import importlib

        rest = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
        code = getattr(importlib.import_module(module), function)(rest)
        if code:
            raise SystemExit(code)

    return run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="planner", description="Hybrid warm-start planner for spacecraft swarms")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sample", help="sample a scenario of a family")
    s.add_argument("family")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--count", type=int, default=1)
    s.add_argument("-o", "--output", default="-")
    s.set_defaults(func=cmd_sample)

    s = sub.add_parser("solve", help="refine a plan for a scenario")
    s.add_argument("scenario")
    s.add_argument("--init", default="interpolation", help="interpolation (the refiner's cold start) | mlp | PLAN.json")
    s.add_argument("--models", default=None, help="model directory for --init mlp (default: the shipped models)")
    s.add_argument("--max-iterations", type=int, default=40)
    s.add_argument("--timeout", type=float, default=None, help="seconds")
    s.add_argument("-o", "--output", default="-")
    s.set_defaults(func=cmd_solve)

    s = sub.add_parser("batch", help="refine every scenario of a folder on a Dask cluster (resumable)")
    s.add_argument("scenarios", metavar="SCENARIOS_DIR", help="*.json: scenarios, plan documents, or lists of scenarios")
    s.add_argument("-o", "--output", required=True, metavar="PLANS_DIR", help="<name>.json as `planner solve` writes")
    s.add_argument("--address", default=None, help="an existing Dask scheduler, tcp://host:port (default: a local cluster)")
    s.add_argument("--workers", type=_positive(int), default=None, help="local worker processes (default: one per core)")
    s.add_argument("--threads-per-worker", type=_positive(int), default=None, help="local threads per worker (default 1)")
    s.add_argument("--init", choices=("interpolation", "mlp"), default="interpolation")
    s.add_argument("--models", default=None, help="model directory for --init mlp (default: the shipped models)")
    s.add_argument("--max-iterations", type=_positive(int), default=40)
    s.add_argument("--timeout", type=_positive(float), default=None, help="seconds per refinement")
    s.add_argument("--max-agents", type=_positive(int), default=None, help="largest swarm accepted (default: the library's)")
    s.add_argument("--max-horizon", type=_positive(int), default=None, help="longest horizon accepted (default: the library's)")
    s.add_argument("--force", action="store_true", help="redo scenarios whose plan exists (default: skip them)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_batch)

    s = sub.add_parser("evaluate", help="metrics of a plan")
    s.add_argument("plan")
    s.add_argument("-o", "--output", default="-")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("plot", help="plot a plan to PNG")
    s.add_argument("plan")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=cmd_plot)

    s = sub.add_parser("demo", help="solve one scenario of each family and print a table")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("serve", help="run the HTTP service")
    s.add_argument("--host", default=None)
    s.add_argument("--port", type=int, default=None)
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("submit", help="plan a scenario on a running service (the guess; with --wait the refined plan)")
    s.add_argument("scenario", help="scenario JSON file (or a plan document with one), - for stdin")
    s.add_argument("--url", default=DEFAULT_URL, help=f"the service (default {DEFAULT_URL})")
    s.add_argument("--wait", action="store_true", help="wait for the plan to end; exit 1 unless it succeeds")
    s.add_argument("--timeout", type=float, default=None, help="seconds to wait with --wait (default: until it ends)")
    s.add_argument("--api-key", default=os.environ.get(API_KEY_VARIABLE), help=f"default: ${API_KEY_VARIABLE}")
    s.add_argument("--max-iterations", type=int, default=None, help="SCP iterations (default: the service's)")
    s.add_argument("--refine-timeout", type=float, default=None, help="seconds of refinement (default: the service's)")
    s.add_argument("-o", "--output", default="-", help="the plan document (as `planner solve` writes)")
    s.set_defaults(func=cmd_submit)

    for name, text in (
        ("datagen", "generate training data with the refiner"),
        ("train", "train the MLP of a family"),
        ("sweep", "depth/width sweep (paper Fig. 2)"),
        ("report", "regenerate reports/paper.md"),
    ):
        module, function = _DELEGATED[name]
        s = sub.add_parser(name, help=text, add_help=False)
        s.add_argument("rest", nargs=argparse.REMAINDER)
        s.set_defaults(func=_delegate(module, function))
    return p


_DELEGATED = {
    "datagen": ("planner.learning.datagen", "main"),
    "train": ("planner.learning.train", "main"),
    "sweep": ("planner.learning.train", "sweep_main"),
    "report": ("planner.learning.report", "main"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in _DELEGATED:  # these parse their own arguments, --help included
        module, function = _DELEGATED[argv[0]]
        argv = [argv[0], "--", *argv[1:]]
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:
        print(f"error: {describe_errors(exc)}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
