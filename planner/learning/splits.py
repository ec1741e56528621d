"""Train / validation / test splits by scenario seed, and the committed test splits (tests/data/<family>.npz).

The split is a fixed hash of the scenario seed, so every model of a family, whatever its dataset size,
holds out the same scenarios: the committed test split is never trained on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.families import sample
from planner.learning import datagen
from planner.scenario import Scenario

SPLIT = (0.70, 0.15, 0.15)  # the paper's train / validation / test fractions
TEST_SPLIT_DIR = Path(__file__).resolve().parents[2] / "tests" / "data"
TRAIN, VAL, TEST = 0, 1, 2
# Knuth's multiplicative hash: consecutive seeds land far apart in [0, 2**32).
_HASH_MULTIPLIER = 2654435761
_HASH_OFFSET = 97


def split_of(seeds: np.ndarray, fractions: tuple[float, float, float] = SPLIT) -> np.ndarray:
    """0 train, 1 validation, 2 test, from a fixed integer hash of each scenario seed."""
    h = (np.asarray(seeds, dtype=np.uint64) * np.uint64(_HASH_MULTIPLIER) + np.uint64(_HASH_OFFSET)) % np.uint64(2**32)
    u = h.astype(np.float64) / 2**32
    return np.where(u < fractions[0], TRAIN, np.where(u < fractions[0] + fractions[1], VAL, TEST))


def export_test_split(family: str, data_dir: str | Path, out_path: str | Path | None = None, k: int = 200,
                      policy: str = "near", all_splits: bool = False) -> dict:
    """Write the first k test-split instances (by seed) of a dataset, float32 + scenario JSON, to tests/data,
    with the refiner hash(es) and commit(s) of the datagen run that solved them.

    all_splits: take every instance (for a family whose data only ever tests, e.g. pro-10)."""
    arrays, report = datagen.load(data_dir, policy=policy)
    test = (split_of(arrays["seed"]) == TEST) | all_splits
    idx = np.nonzero(test)[0][:k]
    out_path = Path(out_path or TEST_SPLIT_DIR / f"{family}.npz")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    scen = [sample(family, int(s)).model_dump_json() for s in arrays["seed"][idx]]
    np.savez_compressed(
        out_path,
        family=np.array(family),
        seed=arrays["seed"][idx],
        scenario_json=np.array(scen),
        features=arrays["features"][idx],
        states=arrays["states"][idx].astype(np.float32),
        controls=arrays["controls"][idx].astype(np.float32),
        fuel=arrays["fuel"][idx],
        status=arrays["status"][idx],
        iterations=arrays["iterations"][idx],
        solve_s=arrays["solve_s"][idx],
        max_rel_violation=arrays["max_rel_violation"][idx],
        policy=np.array(policy),
        # Which refiner version(s) solved this ground truth (datagen.refiner_hash), and the commit.
        refiner_hashes=np.array(report["refiner_hashes"]),
        commits=np.array(report["commits"]),
    )
    return {"path": str(out_path), "n": int(len(idx)), "bytes": out_path.stat().st_size, "data": report}


def load_test_split(family: str, path: str | Path | None = None) -> dict:
    """The committed test split of a family (arrays; `scenario_json` re-validates to Scenario)."""
    path = Path(path or TEST_SPLIT_DIR / f"{family}.npz")
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["states"] = out["states"].astype(np.float64)
    out["controls"] = out["controls"].astype(np.float64)
    return out


def split_scenarios(split: dict, k: int | None = None) -> list[Scenario]:
    """The scenarios of a test split (the first k, or all)."""
    js = split["scenario_json"] if k is None else split["scenario_json"][:k]
    return [Scenario.model_validate_json(str(j)) for j in js]
