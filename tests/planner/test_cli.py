"""The command line: round trip, the warm-start policy of `solve --init`, one-line errors without tracebacks."""

import json
import subprocess
import sys

import numpy as np
import pytest

from planner import evaluate, load_scenario, sample
from planner.cli import main
from planner.guesses import guess, interpolation
from tests.cases import solved_by_cli


def test_sample_solve_evaluate_plot_round_trip(tmp_path, capsys):
    scen, plan, png = tmp_path / "s.json", tmp_path / "p.json", tmp_path / "p.png"
    assert main(["sample", "di2d-1", "--seed", "3", "-o", str(scen)]) == 0
    assert json.loads(scen.read_text()) == sample("di2d-1", 3).model_dump(mode="json")
    assert main(["solve", str(scen), "-o", str(plan)]) == 0
    doc = json.loads(plan.read_text())
    assert set(doc) >= {"scenario", "states", "controls", "metrics", "solver"}
    assert doc["metrics"]["feasible"] and doc["solver"]["status"] == "converged"
    s = load_scenario(doc["scenario"])
    assert doc["metrics"]["fuel"] == evaluate(s, np.array(doc["states"]), np.array(doc["controls"])).fuel
    capsys.readouterr()
    assert main(["evaluate", str(plan)]) == 0
    assert json.loads(capsys.readouterr().out)["fuel"] == doc["metrics"]["fuel"]
    assert main(["solve", str(scen), "--init", str(plan), "-o", str(tmp_path / "q.json")]) == 0
    again = json.loads((tmp_path / "q.json").read_text())
    assert again["solver"]["init"] == str(plan) and again["solver"]["warm_started"] is True
    assert again["metrics"]["fuel"] <= doc["metrics"]["fuel"] * (1 + 1e-9)  # an optimum refines to itself
    assert main(["plot", str(plan), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_solve_from_a_networks_guess_is_warm_started(tmp_path, capsys):
    scenario = sample("di2d-1", 3)
    assert guess(scenario).source == "mlp"  # the shipped di2d-1 model covers it
    doc = solved_by_cli(tmp_path, capsys, scenario.model_dump(mode="json"), "--init", "mlp")
    assert doc["solver"]["init"] == "mlp" and doc["solver"]["warm_started"] is True
    assert doc["metrics"]["feasible"] is True


def test_solve_with_init_mlp_and_no_model_refines_from_the_cold_start(tmp_path, capsys, unserved):
    uncovered = unserved(sample("di2d-1", 3).model_dump(mode="json"))  # more obstacles than any model takes
    assert guess(load_scenario(uncovered)).source == "interpolation"
    doc = solved_by_cli(tmp_path, capsys, uncovered, "--init", "mlp")
    assert doc["solver"]["init"] == "interpolation"
    assert doc["solver"]["warm_started"] is False  # the straight line is no warm start
    cold = solved_by_cli(tmp_path, capsys, uncovered)
    assert doc["solver"]["iterations"] == cold["solver"]["iterations"]
    assert doc["metrics"]["fuel"] == cold["metrics"]["fuel"]  # the same run as the default cold start


def test_solve_with_an_empty_model_folder_falls_back_to_the_cold_start(tmp_path, capsys):
    (tmp_path / "none").mkdir()
    doc = solved_by_cli(tmp_path, capsys, sample("di2d-1", 3).model_dump(mode="json"), "--init", "mlp",
                 "--models", str(tmp_path / "none"))
    assert doc["solver"]["init"] == "interpolation" and doc["solver"]["warm_started"] is False


def test_solve_from_a_plan_of_another_shape_is_refused(tmp_path, capsys):
    s = sample("di2d-1", 3)
    states, controls = interpolation(s)
    other = tmp_path / "o.json"
    other.write_text(json.dumps({"scenario": {**s.model_dump(mode="json"), "horizon": 10},
                                 "states": states.tolist(), "controls": controls.tolist()}))
    scen = tmp_path / "s.json"
    scen.write_text(json.dumps({**s.model_dump(mode="json"), "horizon": 12}))
    assert main(["solve", str(scen), "--init", str(other)]) == 2
    assert "different agent count or horizon" in capsys.readouterr().err


def test_sample_count_writes_a_list(capsys):
    assert main(["sample", "pro-10", "--seed", "1", "--count", "2"]) == 0
    docs = json.loads(capsys.readouterr().out)
    assert len(docs) == 2 and len(docs[0]["agents"]) == 10
    assert docs[1] == sample("pro-10", 2).model_dump(mode="json")


def test_bad_inputs_give_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["solve", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "not valid JSON" in err and "\n" not in err
    bad.write_text(json.dumps({"agents": [{"start": [0, 0], "goal": [1, 1, 0, 0]}]}))
    assert main(["solve", str(bad)]) == 2
    assert "agents.0.start" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().err
    assert main(["sample", "nope"]) == 2
    assert "unknown" in capsys.readouterr().err


@pytest.mark.parametrize("doc,reason", [([1, 2], "expected a JSON object"), ({"scenario": {}}, "states")])
def test_evaluate_of_a_bad_plan_names_the_reason(tmp_path, capsys, doc, reason):
    plan = tmp_path / "p.json"
    plan.write_text(json.dumps(doc))
    assert main(["evaluate", str(plan)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and reason in err and "Traceback" not in err


def test_stdin_stdout_and_no_traceback_in_a_real_process():
    proc = subprocess.run(
        [sys.executable, "-m", "planner.cli", "evaluate", "-"], input="[1, 2]", capture_output=True, text=True
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and proc.stderr.startswith("error:")
