"""Datagen: resumable shards that record every outcome, acceptance policies, the refiner version stamp."""

import numpy as np
import pytest

from planner.families import sample
from planner.learning import datagen
from planner.learning.features import features


def test_datagen_shards_resume_and_count_every_outcome(tmp_path):
    pytest.importorskip("tqdm")  # the train extra
    out = tmp_path / "di2d-1"
    res = datagen.run("di2d-1", 3, seed=7, out_dir=out, workers=1, shard_size=2, progress=False)
    assert res.solved_now == 3 and sorted(p.name for p in out.glob("shard_*.npz")) == [
        "shard_00000000.npz", "shard_00000001.npz"]
    again = datagen.run("di2d-1", 3, seed=7, out_dir=out, workers=1, shard_size=2, progress=False)
    assert again.solved_now == 0, "finished shards are skipped"
    arrays, report = datagen.load(out, policy="near")
    assert report["attempted"] == 3
    assert report["accepted"] + report["left_out"] == 3
    assert sum(report["status_counts"].values()) == 3
    assert arrays["states"].shape[1:] == (1, 11, 4) and arrays["controls"].shape[1:] == (1, 10, 2)
    np.testing.assert_array_equal(arrays["features"][0], features(sample("di2d-1", int(arrays["seed"][0]))))
    with pytest.raises(ValueError, match="holds family"):
        datagen.run("di2d-1", 3, seed=8, out_dir=out, workers=1, shard_size=2, progress=False)


def test_a_lost_shard_is_solved_again_and_a_larger_n_extends_the_dataset(tmp_path):
    pytest.importorskip("tqdm")
    out = tmp_path / "d"
    datagen.run("di2d-1", 4, seed=0, out_dir=out, workers=1, shard_size=2, progress=False)
    first = dict(np.load(out / "shard_00000001.npz"))
    (out / "shard_00000001.npz").unlink()  # as if the run had been killed with this shard in flight
    res = datagen.run("di2d-1", 6, seed=0, out_dir=out, workers=1, shard_size=2, progress=False)
    assert res.solved_now == 4
    again = dict(np.load(out / "shard_00000001.npz"))
    np.testing.assert_array_equal(again["seed"], first["seed"])
    np.testing.assert_allclose(again["fuel"], first["fuel"], rtol=1e-12)  # the refiner is deterministic
    arrays, report = datagen.load(out, policy="near")
    assert report["attempted"] == 6
    np.testing.assert_array_equal(datagen.load(out, policy="near", limit=4)[0]["seed"], arrays["seed"][:4])


def test_recorded_plans_are_the_refiners_and_their_fuel_is_their_l1_thrust(tmp_path):
    pytest.importorskip("tqdm")
    datagen.run("pro-1", 2, seed=3, out_dir=tmp_path, workers=1, shard_size=2, progress=False)
    arrays, _ = datagen.load(tmp_path, policy="feasible")
    sc = sample("pro-1", int(arrays["seed"][0]))
    np.testing.assert_allclose(arrays["fuel"][0], np.abs(arrays["controls"][0]).sum() * sc.dt, rtol=1e-12)
    np.testing.assert_allclose(arrays["states"][0][:, 0], sc.starts)
    np.testing.assert_allclose(arrays["states"][0][:, -1], sc.goals, atol=1e-6 * np.abs(sc.goals).max())


def _packed(status, feasible, violation):
    k = len(status)
    return {"status": np.array(status), "feasible": np.array(feasible), "max_rel_violation": np.array(violation),
            "states": np.zeros((k, 1, 3, 4))}


def test_acceptance_policies_on_known_outcomes():
    arrays = _packed(["converged", "max_iterations", "max_iterations", "error", "converged"],
                     [True, True, False, False, False], [0.0, 1e-7, 5e-3, 0.0, 0.5])
    arrays["states"][4, 0, 1, 0] = np.nan
    np.testing.assert_array_equal(datagen.accept_mask(arrays, "converged"), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(datagen.accept_mask(arrays, "feasible"), [1, 1, 0, 0, 0])
    np.testing.assert_array_equal(datagen.accept_mask(arrays, "near"), [1, 1, 1, 0, 0])
    with pytest.raises(ValueError, match="policy"):
        datagen.accept_mask(arrays, "any")


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="family"):
        datagen.run("di3d-7", 1, out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="at least 1"):
        datagen.run("di2d-1", 0, out_dir=tmp_path, progress=False)
    with pytest.raises(FileNotFoundError, match="no shards"):
        datagen.load(tmp_path)


def test_refiner_hash_stamps_the_refiner_source():
    h = datagen.refiner_hash()
    assert len(h) == 12 and int(h, 16) >= 0
    assert datagen.refiner_sources(), "the refiner's source files are found"
    assert datagen.refiner_hash() == h
