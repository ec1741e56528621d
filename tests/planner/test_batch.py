"""`planner batch` on real Dask clusters: the same plans as `planner solve`, resume, failures that never stop
the batch, an existing scheduler by address, and the engine under it for other jobs."""

import json
import operator

import numpy as np
import pytest

pytest.importorskip("distributed")

from distributed import Client, LocalCluster  # noqa: E402

from planner import sample  # noqa: E402
from planner.batch.engine import Item, map_to_files, write_atomically, write_json  # noqa: E402
from planner.batch.plans import scenario_items  # noqa: E402
from planner.cli import main  # noqa: E402
from tests.cases import solved_by_cli  # noqa: E402


@pytest.fixture(scope="module")
def scheduler():
    """The address of a 2-worker local cluster started by the test, as an existing cluster for `--address`."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster:
        yield cluster.scheduler_address


def _folder(tmp_path, head_on_swap) -> tuple:
    """Five scenarios: two files, a list of two (as `planner sample --count` writes), a plan-shaped document."""
    scenarios, plans = tmp_path / "scenarios", tmp_path / "plans"
    scenarios.mkdir()
    for seed in (1, 2):
        (scenarios / f"one-{seed}.json").write_text(json.dumps(sample("di2d-1", seed).model_dump(mode="json")))
    (scenarios / "pair.json").write_text(json.dumps([sample("di2d-1", s).model_dump(mode="json") for s in (3, 4)]))
    (scenarios / "swap.json").write_text(json.dumps({"scenario": head_on_swap.model_dump(mode="json")}))
    return scenarios, plans


NAMES = {"one-1", "one-2", "pair-0", "pair-1", "swap"}


def _batch(capsys, *argv: str, progress: bool = False) -> tuple[int, str]:
    """The exit status of `planner batch ARGV` (a failed plan exits 1 through SystemExit) and its stderr."""
    try:
        code = main(["batch", *argv, *([] if progress else ["--no-progress"])])
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def test_a_local_two_worker_cluster_writes_the_plans_planner_solve_writes(tmp_path, capsys, head_on_swap):
    scenarios, plans = _folder(tmp_path, head_on_swap)
    code, err = _batch(capsys, str(scenarios), "-o", str(plans), "--workers", "2", progress=True)
    assert code == 0 and "5 done, 0 skipped (output exists), 0 failed" in err
    assert "plans: 100%" in err and "5/5" in err  # the progress bar, on stderr
    assert {p.name for p in plans.iterdir()} == {f"{n}.json" for n in NAMES}  # no temporary or error files
    for name in NAMES:
        doc = json.loads((plans / f"{name}.json").read_text())
        want = solved_by_cli(tmp_path, capsys, doc["scenario"])
        assert set(doc) == set(want) and doc["scenario"] == want["scenario"]
        assert doc["solver"]["status"] == want["solver"]["status"] == "converged"
        assert doc["solver"]["init"] == want["solver"]["init"] == "interpolation"
        assert doc["metrics"]["fuel"] == pytest.approx(want["metrics"]["fuel"], rel=1e-9)
        assert doc["metrics"]["feasible"] and want["metrics"]["feasible"]
        np.testing.assert_allclose(doc["states"], want["states"], atol=1e-9)
        np.testing.assert_allclose(doc["controls"], want["controls"], atol=1e-9)


def test_a_rerun_skips_finished_plans_and_force_redoes_them(tmp_path, capsys, scheduler, head_on_swap):
    scenarios, plans = _folder(tmp_path, head_on_swap)
    assert _batch(capsys, str(scenarios), "-o", str(plans), "--address", scheduler)[0] == 0
    kept = (plans / "one-1.json").read_bytes()
    (plans / "swap.json").unlink()
    code, err = _batch(capsys, str(scenarios), "-o", str(plans), "--address", scheduler)
    assert code == 0 and "1 done, 4 skipped (output exists), 0 failed" in err
    assert (plans / "one-1.json").read_bytes() == kept  # untouched: not even rewritten
    assert json.loads((plans / "swap.json").read_text())["metrics"]["feasible"]
    code, err = _batch(capsys, str(scenarios), "-o", str(plans), "--address", scheduler, "--force", "--init", "mlp")
    assert code == 0 and "5 done, 0 skipped (output exists), 0 failed" in err
    doc = json.loads((plans / "one-1.json").read_text())
    assert doc["solver"]["init"] == "mlp" and doc["solver"]["warm_started"]  # the shipped di2d-1 model, on the workers
    want = solved_by_cli(tmp_path, capsys, doc["scenario"], "--init", "mlp")
    assert doc["metrics"] == want["metrics"] and doc["solver"]["iterations"] == want["solver"]["iterations"]


def test_bad_scenario_files_are_reported_and_the_batch_goes_on(tmp_path, capsys, scheduler, head_on_swap):
    scenarios, plans = _folder(tmp_path, head_on_swap)
    (scenarios / "broken.json").write_text('{"dt": 1')
    (scenarios / "negative.json").write_text(json.dumps({**sample("di2d-1", 5).model_dump(mode="json"), "u_max": -1.0}))
    (scenarios / "mixed.json").write_text(json.dumps([sample("di2d-1", 6).model_dump(mode="json"), 7]))
    (scenarios / "swarm.json").write_text(json.dumps(sample("di2d-10", 0).model_dump(mode="json")))
    code, err = _batch(capsys, str(scenarios), "-o", str(plans), "--address", scheduler, "--max-agents", "5")
    assert code == 1 and "6 done, 0 skipped (output exists), 4 failed" in err
    reasons = {p.name.removesuffix(".error.json"): json.loads(p.read_text())["error"] for p in plans.glob("*.error.json")}
    assert set(reasons) == {"broken", "negative", "mixed-1", "swarm"}
    assert "not valid JSON" in reasons["broken"] and "u_max" in reasons["negative"]
    assert "expected a JSON object" in reasons["mixed-1"] and "exceed" in reasons["swarm"]
    for name, reason in reasons.items():
        assert f"failed: {name}: {reason}" in err and "\n" not in reason
    assert (plans / "mixed-0.json").exists() and "Traceback" not in err

    for name, seed in (("broken", 8), ("negative", 5)):  # mended
        (scenarios / f"{name}.json").write_text(json.dumps(sample("di2d-1", seed).model_dump(mode="json")))
    (scenarios / "mixed.json").write_text(json.dumps([sample("di2d-1", s).model_dump(mode="json") for s in (6, 7)]))
    code, err = _batch(capsys, str(scenarios), "-o", str(plans), "--address", scheduler)  # the default limits
    assert code == 0 and "4 done, 6 skipped (output exists), 0 failed" in err  # failures are retried
    assert not list(plans.glob("*.error.json"))


@pytest.mark.parametrize("argv,reason", [
    (["missing", "-o", "plans"], "not a directory"),
    (["scenarios", "-o", "scenarios"], "a directory of its own"),
    (["scenarios", "-o", "plans", "--address", "tcp://127.0.0.1:8786", "--workers", "2"], "--address brings its own"),
    (["scenarios", "-o", "plans", "--address", "no-port"], "missing port"),
    (["empty", "-o", "plans"], "no scenario files"),
    (["scenarios", "-o", "plans", "--workers", "0"], "--workers: expected at least 1"),
    (["scenarios", "-o", "plans", "--timeout", "-1"], "--timeout: expected seconds > 0"),
    (["scenarios", "-o", "plans", "--init", "plan.json"], "--init: expected one of interpolation, mlp"),
    (["scenarios", "-o", "plans", "--max-agents", "many"], "--max-agents: expected a whole number"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, monkeypatch, head_on_swap, argv, reason):
    _folder(tmp_path, head_on_swap)
    (tmp_path / "empty").mkdir()
    argv = [str(tmp_path / a) if a in ("missing", "scenarios", "plans", "empty") else a for a in argv]
    code, err = _batch(capsys, *argv)
    assert code == 2 and err.startswith("error:") and reason in err and err.count("\n") == 1
    assert not (tmp_path / "plans").exists()


def test_the_engine_maps_any_function_to_files_and_reports_its_failures(tmp_path, scheduler, capsys):
    def write_text(path, value):
        path.write_text(f"{value}\n")

    items = [Item("half", (1, 2)), Item("quarter", (1, 4)), Item("bad", (1, 0))]
    with Client(scheduler) as client:
        summary = map_to_files(client, operator.truediv, items, tmp_path, suffix=".txt", write=write_text,
                               progress=False)
        assert sorted(summary.done) == ["half", "quarter"] and summary.failed == {"bad": "division by zero"}
        assert (tmp_path / "half.txt").read_text() == "0.5\n" and not (tmp_path / "bad.txt").exists()
        again = map_to_files(client, operator.truediv, items, tmp_path, suffix=".txt", write=write_text,
                             progress=False)
    assert sorted(again.skipped) == ["half", "quarter"] and list(again.failed) == ["bad"]
    assert "failed: bad: division by zero" in capsys.readouterr().err


def test_an_interrupted_write_leaves_no_file(tmp_path):
    def half_then_fail(path, data):
        path.write_text(json.dumps(data)[:5])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomically(tmp_path / "plan.json", half_then_fail, {"states": [1, 2, 3]})
    assert list(tmp_path.iterdir()) == []
    write_atomically(tmp_path / "plan.json", write_json, {"states": [1, 2, 3]})
    assert json.loads((tmp_path / "plan.json").read_text()) == {"states": [1, 2, 3]}
    assert [p.name for p in tmp_path.iterdir()] == ["plan.json"]


def test_every_worker_of_a_connected_cluster_runs_blas_on_one_thread(scheduler):
    from threadpoolctl import threadpool_info

    from planner.batch.cluster import connect

    with connect(scheduler) as client:
        pools = client.run(threadpool_info)
    assert len(pools) == 2
    for worker_pools in pools.values():
        blas = [p for p in worker_pools if p["user_api"] == "blas"]
        assert blas and all(p["num_threads"] == 1 for p in blas)


def test_a_list_element_named_like_another_file_is_reported_not_overwritten(tmp_path):
    one = sample("di2d-1", 1).model_dump(mode="json")
    (tmp_path / "a-0.json").write_text(json.dumps(one))
    (tmp_path / "a.json").write_text(json.dumps([one, one]))
    (tmp_path / ".hidden.json").write_text("{")
    items, failed = scenario_items(tmp_path)
    assert [item.name for item in items] == ["a-0", "a-1"]
    assert failed == {"a-0@a.json": "a.json: the name a-0 is taken by a-0.json"}
