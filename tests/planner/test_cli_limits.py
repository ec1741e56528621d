"""The command line's scalable families (`planner sample FAMILY --agents N`) and size limits
(`planner solve --max-agents/--max-horizon/--max-obstacles`), and that `evaluate` and `plot` read what `solve`
wrote; every bad value is one line `error: ...` and exit status 2."""

import json

import pytest

from planner import Limits, sample_swarm
from planner.cli import main
from tests.cases import clear_grid

DEFAULT = Limits()


def _one_line_error(capsys, *parts: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for part in parts:
        assert part in err
    return err


@pytest.mark.parametrize("family", ["swarm-2d", "swarm-3d", "pro"])
def test_sample_agents_writes_the_librarys_scenario(family, capsys):
    assert main(["sample", family, "--agents", "12", "--seed", "3"]) == 0
    assert json.loads(capsys.readouterr().out) == sample_swarm(family, 12, 3).model_dump(mode="json")


def test_sample_count_of_a_swarm_writes_consecutive_seeds(capsys):
    assert main(["sample", "swarm-2d", "--agents", "5", "--seed", "7", "--count", "2"]) == 0
    docs = json.loads(capsys.readouterr().out)
    assert docs == [sample_swarm("swarm-2d", 5, seed).model_dump(mode="json") for seed in (7, 8)]


@pytest.mark.parametrize("args,parts", [
    (["di2d-10", "--agents", "20"], ["--agents", "di2d-10", "fixed-size", "swarm-2d, swarm-3d, pro"]),
    (["swarm-2d"], ["--agents", "swarm-2d"]),
    (["swarm-3d", "--agents", "0"], ["--agents: expected at least 1, got 0"]),
    (["pro", "--agents", "ten"], ["--agents: expected a whole number, got 'ten'"]),
    (["swarm-2d", "--agents", "3", "--count", "0"], ["--count: expected at least 1, got 0"]),
    (["swarm-5d", "--agents", "3"], ["unknown 'swarm-5d'", "di2d-1", "swarm-2d"]),
], ids=["paper-family", "missing", "zero", "not-a-number", "count", "unknown"])
def test_bad_sample_arguments_are_one_line_errors(args, parts, capsys):
    assert main(["sample", *args]) == 2
    _one_line_error(capsys, *parts)


def test_sample_help_documents_every_family_and_agents(capsys):
    with pytest.raises(SystemExit):
        main(["sample", "--help"])
    out = capsys.readouterr().out
    for word in ("di2d-1", "di2d-10", "pro-1", "pro-10", "swarm-2d", "swarm-3d", "pro ", "--agents", "sqrt(N/10)"):
        assert word in out


@pytest.mark.parametrize("field,scenario,flag", [
    ("agents", clear_grid(DEFAULT.max_agents + 1), "--max-agents"),
    ("horizon", clear_grid(1, horizon=DEFAULT.max_horizon + 1), "--max-horizon"),
    ("obstacles", clear_grid(1, horizon=10, n_obstacles=DEFAULT.max_obstacles + 1), "--max-obstacles"),
])
def test_solve_refuses_a_scenario_past_its_limit_in_one_line(tmp_path, capsys, field, scenario, flag):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scenario))
    assert main(["solve", str(path)]) == 2
    _one_line_error(capsys, f"{field}: ", "exceed", "limit of")
    lowered = {"--max-agents": "1", "--max-horizon": "1", "--max-obstacles": "0"}[flag]
    assert main(["solve", str(path), flag, lowered]) == 2
    _one_line_error(capsys, f"{field}: ", f"limit of {lowered}")


@pytest.mark.parametrize("flags,scenario", [
    (["--max-horizon", str(DEFAULT.max_horizon + 1)], clear_grid(1, horizon=DEFAULT.max_horizon + 1)),
    (["--max-obstacles", str(DEFAULT.max_obstacles + 1)], clear_grid(1, horizon=10, n_obstacles=DEFAULT.max_obstacles + 1)),
    (["--max-agents", str(DEFAULT.max_agents + 1)], clear_grid(DEFAULT.max_agents + 1)),
], ids=["horizon", "obstacles", "agents"])
def test_raised_limits_solve_and_the_plan_is_evaluated_and_refined_again(tmp_path, capsys, flags, scenario):
    scen, plan, again = tmp_path / "s.json", tmp_path / "p.json", tmp_path / "q.json"
    scen.write_text(json.dumps(scenario))
    assert main(["solve", str(scen), *flags, "-o", str(plan)]) == 0
    doc = json.loads(plan.read_text())
    assert doc["metrics"]["feasible"] is True and doc["solver"]["status"] == "converged"
    capsys.readouterr()
    assert main(["evaluate", str(plan)]) == 0  # a plan document is read at the size it was solved at
    assert json.loads(capsys.readouterr().out)["fuel"] == doc["metrics"]["fuel"]
    assert main(["solve", str(plan), *flags, "--init", str(plan), "-o", str(again)]) == 0
    assert json.loads(again.read_text())["solver"]["warm_started"] is True


def test_a_plan_past_the_default_limits_is_plotted(tmp_path, capsys):
    scen, plan, png = tmp_path / "s.json", tmp_path / "p.json", tmp_path / "p.png"
    scen.write_text(json.dumps(clear_grid(1, horizon=10, n_obstacles=DEFAULT.max_obstacles + 1)))
    assert main(["solve", str(scen), "--max-obstacles", str(DEFAULT.max_obstacles + 1), "-o", str(plan)]) == 0
    assert main(["plot", str(plan), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("flag,value,message", [
    ("--max-agents", "0", "--max-agents: expected at least 1, got 0"),
    ("--max-horizon", "many", "--max-horizon: expected a whole number, got 'many'"),
    ("--max-obstacles", "-1", "--max-obstacles: expected at least 0, got -1"),
])
def test_bad_limit_values_are_one_line_errors(tmp_path, capsys, flag, value, message):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(clear_grid(2, horizon=10)))
    assert main(["solve", str(path), flag, value]) == 2
    _one_line_error(capsys, message)
