"""Command line: `planner sample|solve|batch|evaluate|plot|demo|serve|submit|datagen|train|sweep|report|datagen-class|
train-general`.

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

from planner.scenario import Limits, describe_errors

DEFAULT_URL = "http://127.0.0.1:8000"  # where `planner serve` listens by default
API_KEY_VARIABLE = "PLANNER_API_KEY"  # the service's own variable, so a key need not appear on the command line
# PLAN_LIMITS_NOTE: `evaluate` and `plot` read plan documents without size limits: a plan holds every agent's
# trajectory already, so its size was accepted where it was solved (e.g. `planner solve --max-agents N`).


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


def _scenario_from(data: Any, limits):
    from planner.solving import scenario_of

    return scenario_of(data, limits)  # a scenario, or a plan document holding one


def _whole(text: str, flag: str, minimum: int) -> int:
    """The whole number `text` of option `flag`, at least `minimum`; else a CliError (one line)."""
    try:
        value = int(text)
    except ValueError:
        raise CliError(f"{flag}: expected a whole number, got {text!r}") from None
    if value < minimum:
        raise CliError(f"{flag}: expected at least {minimum}, got {value}")
    return value


LIMIT_OPTIONS = {"max_agents": ("agents", 1), "max_horizon": ("steps T", 1), "max_obstacles": ("obstacles", 0)}
# Limits' fields as --max-* options: what each counts, and its least value


def _add_limit_arguments(s: argparse.ArgumentParser) -> None:
    from planner.scenario import DEFAULT_LIMITS

    for name, (what, minimum) in LIMIT_OPTIONS.items():
        s.add_argument("--" + name.replace("_", "-"), default=None, metavar="N",
                       help=f"most {what} a scenario may have, N >= {minimum} (default: the library's "
                       f"{getattr(DEFAULT_LIMITS, name)})")


def _limits(args: argparse.Namespace):
    """The size limits of the command's --max-* options, the library's where one is not given."""
    import dataclasses

    from planner.scenario import DEFAULT_LIMITS

    given = {name: _whole(getattr(args, name), "--" + name.replace("_", "-"), minimum)
             for name, (_, minimum) in LIMIT_OPTIONS.items() if getattr(args, name) is not None}
    return dataclasses.replace(DEFAULT_LIMITS, **given)


SAMPLE_HELP = """Sample scenarios of a family, seeded: the same family, size and seed give the same scenario.

The paper's families (fixed size):
  di2d-1    one 2-D double integrator corner to corner past an obstacle (III.A)
  di2d-10   ten 2-D double integrators from random starts to a circle (III.B)
  pro-1     one deputy, PRO to PRO over one orbit, CWH (III.C)
  pro-10    ten deputies, PRO to PRO (III.D)
Families of any size (--agents N), at the paper's densities, placed one agent at a time:
  swarm-2d  2-D double integrator, rest to rest, random starts and goals pairwise clear (0.15) in a square of
            side sqrt(N/10), u_max 0.1 sqrt(N/10), T=10, dt=1
  swarm-3d  the same in 3-D: a cube of side (N/10)^(1/3), u_max 0.1 times the side
  pro       pro-10 with semi-major axes in [25, 75] sqrt(N/10) m

Solve a scenario of more than the library's limits with `planner solve --max-agents N` (and --max-horizon)."""


def cmd_sample(args: argparse.Namespace) -> None:
    from planner.families import FAMILIES, sample
    from planner.swarms import SWARM_FAMILIES, sample_swarm

    count = _whole(args.count, "--count", 1)
    if args.family in SWARM_FAMILIES:
        if args.agents is None:
            raise CliError(f"--agents: {args.family} is sized by --agents N; give the number of agents")
        n = _whole(args.agents, "--agents", 1)
        scenarios = [sample_swarm(args.family, n, args.seed + k) for k in range(count)]
    elif args.family in FAMILIES:
        if args.agents is not None:
            raise CliError(f"--agents: {args.family} is one of the paper's fixed-size families; "
                           f"those sized by --agents are {', '.join(SWARM_FAMILIES)}")
        scenarios = [sample(args.family, args.seed + k) for k in range(count)]
    else:
        raise CliError(f"family: unknown {args.family!r}; choose one of {', '.join([*FAMILIES, *SWARM_FAMILIES])}")
    docs = [s.model_dump(mode="json") for s in scenarios]
    _write_json(docs[0] if count == 1 else docs, args.output)


def _plan_dict(scenario, states, controls, solver: dict | None, extra: dict | None = None) -> dict:
    from planner.plan import Plan

    return Plan(scenario, states, controls, solver=solver, extra=extra or {}).to_dict()


def cmd_solve(args: argparse.Namespace) -> None:
    from planner.plan import Plan
    from planner.solving import INITS, solve_plan, summary_line

    limits = _limits(args)
    scenario = _scenario_from(_read_json(args.scenario), limits)
    start = None
    if args.init not in INITS:
        init = Plan.from_dict(_read_json(args.init), limits)
        if init.scenario.n_agents != scenario.n_agents or init.scenario.horizon != scenario.horizon:
            raise CliError(f"{args.init}: plan has a different agent count or horizon than the scenario")
        start = (init.states, init.controls, args.init)
    doc, result = solve_plan(scenario, args.init, start=start, models=args.models,
                             max_iterations=args.max_iterations, time_limit_s=args.timeout)
    _write_json(doc, args.output)
    print(summary_line(result), file=sys.stderr)


def cmd_evaluate(args: argparse.Namespace) -> None:
    from planner.plan import Plan

    plan = Plan.from_dict(_read_json(args.plan), Limits.unlimited())  # see PLAN_LIMITS_NOTE
    from planner.metrics import evaluate

    _write_json(evaluate(plan.scenario, plan.states, plan.controls).to_dict(), args.output)


def cmd_plot(args: argparse.Namespace) -> None:
    from planner.plan import Plan
    from planner.plotting import save_plan_png

    plan = Plan.from_dict(_read_json(args.plan), Limits.unlimited())  # see PLAN_LIMITS_NOTE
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


def _seconds(text: str | None, flag: str) -> float | None:
    """The positive number of seconds `text` of option `flag` (None stays None); else a CliError (one line)."""
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        raise CliError(f"{flag}: expected seconds, got {text!r}") from None
    if not value > 0:  # also refuses nan
        raise CliError(f"{flag}: expected seconds > 0, got {text}")
    return value


def cmd_batch(args: argparse.Namespace) -> None:
    try:
        from planner.batch.cluster import ClusterUnavailable, connect
        from planner.batch.plans import SolveOptions, plan_batch, scenario_items
    except ImportError as exc:
        raise CliError(f"planner batch needs the batch extra (pip install 'swarm-planner[batch]'): {exc}") from exc
    from planner.solving import INITS

    scenarios, plans = Path(args.scenarios), Path(args.output)
    if not scenarios.is_dir():
        raise CliError(f"{args.scenarios}: not a directory")
    if plans.exists() and not plans.is_dir() or plans.resolve() == scenarios.resolve():
        raise CliError(f"-o {args.output}: expected a directory of its own for the plans")
    if args.address and (args.workers or args.threads_per_worker):
        raise CliError("--workers and --threads-per-worker size the local cluster; --address brings its own workers")
    if args.init not in INITS:
        raise CliError(f"--init: expected one of {', '.join(INITS)}, got {args.init!r}")
    workers = None if args.workers is None else _whole(args.workers, "--workers", 1)
    threads = _whole(args.threads_per_worker or "1", "--threads-per-worker", 1)
    options = SolveOptions(init=args.init, models=args.models, limits=_limits(args),
                           max_iterations=_whole(args.max_iterations, "--max-iterations", 1),
                           time_limit_s=_seconds(args.timeout, "--timeout"))
    items, unreadable = scenario_items(scenarios)
    try:
        with connect(args.address, workers, threads) as client:
            summary = plan_batch(client, items, plans, options, failed=unreadable, force=args.force,
                                 progress=not args.no_progress)
    except ClusterUnavailable as exc:
        raise CliError(str(exc)) from exc
    print(f"batch: {summary.line()}; plans in {plans}", file=sys.stderr)
    if summary.failed:
        raise SystemExit(1)


def _one_line_error(self: argparse.ArgumentParser, message: str):
    """argparse's error without its usage block: one line, as the CLI's own errors (`--help` shows the usage)."""
    self.exit(2, f"{self.prog}: error: {message}\n")


def _delegate(module: str, function: str = "main"):
    """Subcommands of the learning pipeline parse their own arguments (see `planner COMMAND --help`); their
    argument errors, unreachable schedulers, unwritable paths and missing extras are one line each."""

    def run(args: argparse.Namespace) -> None:
        import importlib

        rest = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
        usage_error, argparse.ArgumentParser.error = argparse.ArgumentParser.error, _one_line_error
        try:
            code = getattr(importlib.import_module(module), function)(rest)
        except ImportError as exc:
            raise CliError(f"planner {args.command} needs {exc.name or exc}: install its extra (pip install "
                           "'swarm-planner[train,batch]')") from None
        except OSError as exc:
            raise CliError(f"{exc.filename}: {exc.strerror}" if exc.filename else str(exc)) from None
        except Exception as exc:
            cluster = sys.modules.get("planner.batch.cluster")  # only a command that imported it can raise its error
            if cluster is None or not isinstance(exc, cluster.ClusterUnavailable):
                raise
            raise CliError(str(exc)) from None
        finally:
            argparse.ArgumentParser.error = usage_error
        if code:
            raise SystemExit(code)

    return run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="planner", description="Hybrid warm-start planner for spacecraft swarms")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sample", help="sample a scenario of a family", description=SAMPLE_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("family", help="di2d-1, di2d-10, pro-1, pro-10 (the paper's); swarm-2d, swarm-3d, pro (any size)")
    s.add_argument("--agents", default=None, metavar="N",
                   help="number of agents, N >= 1: required by swarm-2d, swarm-3d and pro, refused by the others")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--count", default="1", metavar="K", help="K scenarios of seeds seed..seed+K-1 (a JSON list if K > 1)")
    s.add_argument("-o", "--output", default="-")
    s.set_defaults(func=cmd_sample)

    s = sub.add_parser("solve", help="refine a plan for a scenario")
    s.add_argument("scenario")
    s.add_argument("--init", default="interpolation", help="interpolation (the refiner's cold start) | mlp | PLAN.json")
    s.add_argument("--models", default=None, help="model directory for --init mlp (default: the shipped models)")
    s.add_argument("--max-iterations", type=int, default=40)
    s.add_argument("--timeout", type=float, default=None, help="seconds")
    _add_limit_arguments(s)
    s.add_argument("-o", "--output", default="-")
    s.set_defaults(func=cmd_solve)

    s = sub.add_parser("batch", help="refine every scenario of a folder on a Dask cluster (resumable)")
    s.add_argument("scenarios", metavar="SCENARIOS_DIR", help="*.json: scenarios, plan documents, or lists of scenarios")
    s.add_argument("-o", "--output", required=True, metavar="PLANS_DIR", help="<name>.json as `planner solve` writes")
    s.add_argument("--address", default=None, help="an existing Dask scheduler, tcp://host:port (default: a local cluster)")
    s.add_argument("--workers", default=None, metavar="N", help="local worker processes (default: one per core)")
    s.add_argument("--threads-per-worker", default=None, metavar="N", help="threads of each local worker (default 1)")
    s.add_argument("--init", default="interpolation", help="interpolation (the refiner's cold start) | mlp")
    s.add_argument("--models", default=None, help="model directory for --init mlp (default: the shipped models)")
    s.add_argument("--max-iterations", default="40", metavar="K", help="SCP iterations at most (default 40)")
    s.add_argument("--timeout", default=None, metavar="SECONDS", help="time limit of each refinement")
    _add_limit_arguments(s)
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

    for name, (module, function, text) in _DELEGATED.items():
        s = sub.add_parser(name, help=text, add_help=False)
        s.add_argument("rest", nargs=argparse.REMAINDER)
        s.set_defaults(func=_delegate(module, function))
    return p


_DELEGATED = {  # command: (module, function, help)
    "datagen": ("planner.learning.datagen", "main", "generate training data with the refiner"),
    "train": ("planner.learning.train", "main", "train the MLP of a family"),
    "sweep": ("planner.learning.train", "sweep_main", "depth/width sweep (paper Fig. 2)"),
    "report": ("planner.learning.report", "main", "regenerate reports/paper.md"),
    "datagen-class": ("planner.learning.class_data", "main",
                      "training data of a general model: a dynamics class's scenarios, solved on Dask"),
    "train-general": ("planner.learning.settrain", "main", "train the general (set) model of a dynamics class"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in _DELEGATED:  # these parse their own arguments, --help included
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
