"""Plain helpers shared by the tests: scenarios, scenario builders and closed-form references."""

import json
import math
from pathlib import Path

import numpy as np

from planner.dynamics import discrete, rollout
from planner.families import sample
from planner.scenario import Scenario

TEST_DATA = Path(__file__).resolve().parent / "data"  # committed test splits and stored reference points


def small(seed: int = 1) -> dict:
    """A di2d-1 scenario (one agent, ten steps): refined in milliseconds."""
    return sample("di2d-1", seed).model_dump(mode="json")


def scenario_dict(**changes) -> dict:
    """A valid 2-D double-integrator scenario as JSON data (two agents, no obstacles), with `changes` applied."""
    base = {
        "dynamics": {"model": "double_integrator", "dim": 2},
        "dt": 1.0,
        "horizon": 10,
        "u_max": 0.1,
        "agent_radius": 0.05,
        "clearance": 0.05,
        "agents": [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}, {"start": [0.5, 0, 0, 0], "goal": [0, 1, 0, 0]}],
        "obstacles": [],
    }
    return {**base, **changes}


def in_length_unit(data: dict, k: float) -> dict:
    """Scenario JSON data with every length-carrying number (states, centers, radii, clearance, u_max) multiplied
    by `k`: the same problem in another length unit."""
    out = {**data, "u_max": data["u_max"] * k, "agent_radius": data["agent_radius"] * k,
           "clearance": data["clearance"] * k}
    out["agents"] = [{"start": [v * k for v in a["start"]], "goal": [v * k for v in a["goal"]]} for a in data["agents"]]
    out["obstacles"] = [{"center": [v * k for v in o["center"]], "radius": o["radius"] * k}
                        for o in data.get("obstacles", [])]
    return out


def at_rest(*points) -> list[dict]:
    """Agents from and to rest: at_rest((start, goal), ...) with positions of any dimension."""
    return [{"start": [*p, *[0.0] * len(p)], "goal": [*q, *[0.0] * len(q)]} for p, q in points]


def clear_grid(n_agents: int, horizon: int = 1, n_obstacles: int = 0) -> dict:
    """n agents on a unit grid, each a tenth to the right at t = T (or where it is, for T = 1, which leaves no
    step to move in), with obstacles in a row below the grid: a clear plan, refined at once at any size."""
    side = math.ceil(math.sqrt(n_agents))
    move = 0.1 if horizon > 1 else 0.0
    agents = [{"start": [float(k % side), float(k // side), 0.0, 0.0],
               "goal": [k % side + move, float(k // side), 0.0, 0.0]} for k in range(n_agents)]
    obstacles = [{"center": [float(m), -1.0], "radius": 0.1} for m in range(n_obstacles)]
    return {"dynamics": {"model": "double_integrator", "dim": 2}, "dt": 1.0, "horizon": horizon, "u_max": 0.1,
            "agent_radius": 0.05, "clearance": 0.05, "agents": agents, "obstacles": obstacles}


def cw_transition(n: float, t: float) -> np.ndarray:
    """Clohessy-Wiltshire state-transition matrix Phi(t) (x radial, y along-track, z cross-track; mean motion n),
    the textbook closed form of the unforced Hill equations."""
    s, c = np.sin(n * t), np.cos(n * t)
    return np.array(
        [
            [4 - 3 * c, 0, 0, s / n, 2 * (1 - c) / n, 0],
            [6 * (s - n * t), 1, 0, -2 * (1 - c) / n, (4 * s - 3 * n * t) / n, 0],
            [0, 0, c, 0, 0, s / n],
            [3 * n * s, 0, 0, c, 2 * s, 0],
            [-6 * n * (1 - c), 0, 0, -2 * s, 4 * c - 3, 0],
            [0, 0, -n * s, 0, 0, c],
        ]
    )


def step_by_step(a: np.ndarray, b: np.ndarray, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """Reference rollout, one agent and one step at a time: x0 (N, nx), controls (N, T, nu) -> (N, T+1, nx)."""
    out = []
    for i in range(len(x0)):
        xs = [np.array(x0[i], dtype=float)]
        for u in controls[i]:
            xs.append(a @ xs[-1] + b @ u)
        out.append(xs)
    return np.array(out)


def exact_rollout(scenario: Scenario, controls: np.ndarray) -> np.ndarray:
    """The states (N, T+1, nx) that controls (N, T, nu) produce from the scenario's starts."""
    return rollout(*discrete(scenario), scenario.starts, controls)


def lstsq_controls(scenario: Scenario, states: np.ndarray) -> np.ndarray:
    """The least-squares fit of B u(t) to x(t+1) - A x(t), one agent and step at a time (numpy's lstsq):
    states (N, T+1, nx) -> controls (N, T, nu)."""
    a, b = discrete(scenario)
    return np.array([[np.linalg.lstsq(b, x1 - a @ x0, rcond=None)[0] for x0, x1 in zip(xs[:-1], xs[1:], strict=True)]
                     for xs in states])


def solved_by_cli(tmp_path, capsys, scenario: dict, *args: str) -> dict:
    """The plan document `planner solve` writes for the scenario (JSON data), with the given options; its files
    are solve-in.json and solve-out.json in tmp_path."""
    from planner.cli import main

    scen, plan = tmp_path / "solve-in.json", tmp_path / "solve-out.json"
    scen.write_text(json.dumps(scenario))
    assert main(["solve", str(scen), *args, "-o", str(plan)]) == 0
    capsys.readouterr()
    return json.loads(plan.read_text())


def cli_exit(capsys, *argv: str) -> tuple[int, list[str]]:
    """`planner ARGV...` run in process: its exit code (argparse's SystemExit included) and its stderr lines."""
    from planner.cli import main

    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err.splitlines()
