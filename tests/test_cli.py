"""The command line: round trip, and one-line errors without tracebacks."""

import json
import subprocess
import sys

from planner.cli import main


def test_sample_solve_evaluate_plot_round_trip(tmp_path, capsys):
    scen, plan, png = tmp_path / "s.json", tmp_path / "p.json", tmp_path / "p.png"
    assert main(["sample", "di2d-1", "--seed", "3", "-o", str(scen)]) == 0
    assert main(["solve", str(scen), "-o", str(plan)]) == 0
    doc = json.loads(plan.read_text())
    assert set(doc) >= {"scenario", "states", "controls", "metrics", "solver"}
    assert doc["metrics"]["feasible"] and doc["solver"]["status"] == "converged"
    capsys.readouterr()
    assert main(["evaluate", str(plan)]) == 0
    assert json.loads(capsys.readouterr().out)["fuel"] == doc["metrics"]["fuel"]
    assert main(["solve", str(scen), "--init", str(plan), "-o", str(tmp_path / "q.json")]) == 0
    assert main(["plot", str(plan), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sample_count_writes_a_list(capsys):
    assert main(["sample", "pro-10", "--seed", "1", "--count", "2"]) == 0
    docs = json.loads(capsys.readouterr().out)
    assert len(docs) == 2 and len(docs[0]["agents"]) == 10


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
    assert main(["sample", "nope"]) == 2
    assert "unknown" in capsys.readouterr().err


def test_stdin_stdout_and_no_traceback_in_a_real_process():
    proc = subprocess.run(
        [sys.executable, "-m", "planner.cli", "evaluate", "-"], input="[1, 2]", capture_output=True, text=True
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and proc.stderr.startswith("error:")
