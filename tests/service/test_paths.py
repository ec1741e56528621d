"""Nothing the service finds on disk depends on the directory it starts in: the store lives in a documented
data folder (found again by a later run started elsewhere), the models ship inside the package, and a model
folder without a model makes the service not ready, with a warning in the log."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from planner.guesses import DEFAULT_MODEL_DIR
from service.core.config import APP_NAME, STORE_FILE, Settings
from service.core.status import JobStatus
from tests.cases import small
from tests.service.conftest import Running, finished

pytestmark = pytest.mark.anyio


@pytest.fixture
def clean_env(monkeypatch):
    for name in ("PLANNER_DATA_DIR", "PLANNER_STORE_PATH", "PLANNER_MODEL_DIR", "XDG_DATA_HOME"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_the_default_paths_do_not_depend_on_the_working_directory(tmp_path, clean_env):
    seen = set()
    for where in (tmp_path / "a", tmp_path / "b"):
        where.mkdir()
        clean_env.chdir(where)
        s = Settings()
        seen.add((s.store_path, s.model_dir))
    ((store, models),) = seen
    assert Path(store).is_absolute() and not Path(store).is_relative_to(tmp_path)
    assert Path(store) == Path.home() / ".local" / "share" / APP_NAME / STORE_FILE
    assert Path(models) == DEFAULT_MODEL_DIR


def test_the_data_folder_follows_xdg_and_planner_data_dir(tmp_path, clean_env):
    clean_env.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert Settings().store_path == str(tmp_path / "xdg" / APP_NAME / STORE_FILE)
    clean_env.setenv("PLANNER_DATA_DIR", str(tmp_path / "mine"))
    assert Settings().store_path == str(tmp_path / "mine" / STORE_FILE)


def test_a_relative_store_path_is_resolved_once_at_start(tmp_path, clean_env):
    clean_env.chdir(tmp_path)
    assert Settings(store_path="state/jobs.sqlite").store_path == str(tmp_path / "state" / "jobs.sqlite")


async def test_a_run_started_elsewhere_finds_the_plans_of_the_last(tmp_path, clean_env):
    clean_env.setenv("PLANNER_DATA_DIR", str(tmp_path / "data"))
    clean_env.chdir(tmp_path)
    async with Running(Settings(workers=1)) as c:
        plan_id = (await c.post("/v1/plans", json={"scenario": small()})).json()["id"]
        assert (await finished(c, plan_id))["status"] == JobStatus.SUCCEEDED
    assert (tmp_path / "data" / STORE_FILE).is_file()  # created on start
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    clean_env.chdir(elsewhere)
    async with Running(Settings(workers=1)) as c:
        assert (await c.get(f"/v1/plans/{plan_id}")).json()["status"] == JobStatus.SUCCEEDED


async def test_a_model_folder_without_a_model_is_not_ready_and_says_so(tmp_path, clean_env, caplog):
    empty = tmp_path / "models"
    empty.mkdir()
    caplog.set_level(logging.WARNING, logger="service")
    async with Running(Settings(workers=1, data_dir=tmp_path, model_dir=str(empty))) as c:
        r = await c.get("/readyz")
        assert r.status_code == 503, r.text
        models = r.json()["models"]
        assert models["loaded"] is False and models["count"] == 0
        assert str(empty) in models["error"] and "holds no model" in models["error"]
        guess = (await c.post("/v1/guess", json={"scenario": small()})).json()["guess"]
        assert guess["source"] == "interpolation"
    assert any("holds no model" in rec.getMessage() and rec.levelno == logging.WARNING for rec in caplog.records)


async def test_a_missing_model_folder_is_not_ready_and_says_so(tmp_path, clean_env):
    async with Running(Settings(workers=1, data_dir=tmp_path, model_dir=str(tmp_path / "nowhere"))) as c:
        r = await c.get("/readyz")
        assert r.status_code == 503 and "does not exist" in r.json()["models"]["error"]
