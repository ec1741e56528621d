"""Class datagen on the Dask batch engine: one record per seed, resumable, plans feasible by the exact metrics;
and `planner datagen-class`'s errors, one line each."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("distributed")

from planner.cli import main  # noqa: E402
from planner.learning import class_data  # noqa: E402
from planner.learning.distribution import sample_class  # noqa: E402
from planner.metrics import evaluate  # noqa: E402
from planner.scenario import Limits, Scenario  # noqa: E402
from tests.cases import cli_exit  # noqa: E402


def _small_seeds(name: str, count: int, most_agents: int = 5) -> list[int]:
    """The first `count` seeds whose scenario has at most `most_agents` agents and one obstacle: refined in a
    fraction of a second (the distribution draws agent counts log-uniformly, so these are common)."""
    seeds = [s for s in range(300) if (sc := sample_class(name, s)).n_agents <= most_agents and sc.n_obstacles <= 1]
    return seeds[:count]


SEEDS = _small_seeds("di2d", 4)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Records of four di2d seeds made by `generate` on a local 2-worker cluster, then one deleted and the
    same call made again: (folder, first summary, rerun summary, the kept records' bytes before the rerun)."""
    out = tmp_path_factory.mktemp("records")
    first = class_data.generate("di2d", SEEDS, out, workers=2, progress=False)
    kept = {p.name: p.read_bytes() for p in out.iterdir()}
    gone = class_data.record_name("di2d", SEEDS[1]) + ".npz"
    (out / gone).unlink()
    again = class_data.generate("di2d", SEEDS, out, workers=2, progress=False)
    return out, first, again, {name: data for name, data in kept.items() if name != gone}


def test_generate_writes_one_record_per_seed_on_a_local_cluster(generated):
    out, first, _, _ = generated
    assert len(first.done) == len(SEEDS) and not first.skipped and not first.failed
    assert sorted(p.name for p in out.iterdir()) == [f"di2d-{s:08d}.npz" for s in SEEDS]  # no temporary files


def test_a_rerun_skips_the_records_on_disk_and_writes_the_missing_one(generated):
    out, _, again, kept = generated
    assert len(again.done) == 1 and len(again.skipped) == len(SEEDS) - 1 and not again.failed
    assert {name: (out / name).read_bytes() for name in kept} == kept  # untouched, not even rewritten
    assert (out / class_data.record_name("di2d", SEEDS[1])).with_suffix(".npz").exists()


def _check_record(rec: dict, name: str) -> None:
    """A record's plan is its scenario's, and feasible by the metrics recomputed from the scenario's JSON."""
    scenario = Scenario.model_validate_json(str(rec["scenario"]), context={"limits": Limits.unlimited()})
    assert scenario == sample_class(name, int(rec["seed"]))
    n, t = scenario.n_agents, scenario.horizon
    assert rec["states"].shape == (n, t + 1, scenario.nx) and rec["controls"].shape == (n, t, scenario.nu)
    metrics = evaluate(scenario, rec["states"], rec["controls"])
    assert bool(rec["feasible"]) and metrics.feasible
    assert str(rec["status"]) == "converged"
    assert float(rec["fuel"]) == pytest.approx(metrics.fuel, rel=1e-9)
    assert float(rec["solve_s"]) > 0 and int(rec["iterations"]) >= 0


def test_every_written_record_holds_a_feasible_plan_of_its_seeds_scenario(generated):
    out, _, _, _ = generated
    recs = list(class_data.records(out, "di2d"))
    assert [int(r["seed"]) for r in recs] == SEEDS
    for rec in recs:
        _check_record(rec, "di2d")


@pytest.mark.parametrize("name", ["di3d", "cwh"])
def test_a_record_of_the_other_classes_holds_a_feasible_plan(tmp_path, name):
    seed = _small_seeds(name, 1, most_agents=2)[0]
    class_data.write_record(tmp_path / "r.npz", class_data.solve_record(name, seed))
    with np.load(tmp_path / "r.npz", allow_pickle=False) as z:
        _check_record({k: z[k] for k in z.files}, name)


def test_records_leave_out_infeasible_plans_unless_asked_and_summary_counts_them(generated, tmp_path):
    out, _, _, _ = generated
    for path in out.iterdir():
        (tmp_path / path.name).write_bytes(path.read_bytes())
    with np.load(out / f"di2d-{SEEDS[0]:08d}.npz", allow_pickle=False) as z:
        failed = {k: z[k] for k in z.files} | {"feasible": np.array(False), "status": np.array("time_limit")}
    class_data.write_record(tmp_path / "di2d-99999999.npz", failed)
    (tmp_path / "cwh-00000001.npz").write_bytes((out / f"di2d-{SEEDS[0]:08d}.npz").read_bytes())  # another class
    assert [int(r["seed"]) for r in class_data.records(tmp_path, "di2d")] == SEEDS
    assert len(list(class_data.records(tmp_path, "di2d", feasible_only=False))) == len(SEEDS) + 1
    got = class_data.summary(tmp_path, "di2d")
    assert got["records"] == len(SEEDS) + 1 and got["feasible"] == len(SEEDS)
    assert got["statuses"] == {"converged": len(SEEDS), "time_limit": 1}
    sizes = [sample_class("di2d", s).n_agents for s in SEEDS]
    assert got["agents"] == [min(sizes), max(sizes)]
    assert class_data.summary(tmp_path / "none", "di2d") == {"records": 0}


# ---------- the command ----------


def _cli(capsys, *argv: str) -> tuple[int, list[str]]:
    return cli_exit(capsys, "datagen-class", *argv)


@pytest.mark.parametrize(("argv", "message"), [
    (["di4d", "--seeds", "0:2"], "argument CLASS: invalid choice: 'di4d'"),
    (["di2d", "--seeds", "5:2"], "--seeds: expected A:B with 0 <= A < B, got '5:2'"),
    (["di2d", "--seeds", "two"], "--seeds: expected A:B with 0 <= A < B, got 'two'"),
    (["di2d"], "the following arguments are required: --seeds"),
    (["di2d", "--seeds", "0:1", "--address", "nonsense://host", "--no-progress"], "unknown address scheme"),
])
def test_bad_arguments_are_one_line_and_exit_2(capsys, tmp_path, argv, message):
    code, err = _cli(capsys, *argv, "--out", str(tmp_path / "records"))
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "records").exists() or not any((tmp_path / "records").iterdir())


def test_an_output_path_that_is_a_file_is_one_line(capsys, tmp_path):
    (tmp_path / "taken").write_text("")
    code, err = _cli(capsys, "di2d", "--seeds", f"{SEEDS[0]}:{SEEDS[0] + 1}", "--out", str(tmp_path / "taken"),
                     "--workers", "1", "--no-progress")
    assert code == 2 and err == [f"error: {tmp_path / 'taken'}: File exists"]


def test_the_command_writes_the_records_and_prints_its_summary(capsys, tmp_path):
    seed = SEEDS[0]
    code = main(["datagen-class", "di2d", "--seeds", f"{seed}:{seed + 1}", "--out", str(tmp_path), "--workers", "1",
                 "--no-progress"])
    printed = json.loads(capsys.readouterr().out)
    assert code == 0 and printed["done"] == 1 and printed["records"] == printed["feasible"] == 1
    assert [p.name for p in tmp_path.iterdir()] == [f"di2d-{seed:08d}.npz"]
