"""Size limits that configure: the service's settings (PLANNER_MAX_AGENTS, _HORIZON, _OBSTACLES) are the one
`Limits` every route, the worker and plot.png apply; past them a 422 names the field, never a 500."""

from __future__ import annotations

import pytest

from planner import Limits
from service.core.config import Settings
from service.core.status import JobStatus
from tests.cases import clear_grid
from tests.service.conftest import Running, finished, make_settings

pytestmark = pytest.mark.anyio

DEFAULT = Limits()
RAISED = {"PLANNER_MAX_AGENTS": DEFAULT.max_agents + 1, "PLANNER_MAX_HORIZON": DEFAULT.max_horizon + 1,
          "PLANNER_MAX_OBSTACLES": DEFAULT.max_obstacles + 1}


BEYOND_THE_LIBRARYS = {  # one scenario per limit, past the library's default and within RAISED
    "agents": clear_grid(DEFAULT.max_agents + 1),
    "horizon": clear_grid(1, horizon=DEFAULT.max_horizon + 1),
    "obstacles": clear_grid(1, horizon=10, n_obstacles=DEFAULT.max_obstacles + 1),
}
BEYOND_RAISED = {
    "agents": (clear_grid(DEFAULT.max_agents + 2), f"{DEFAULT.max_agents + 2} agents exceed the limit of "
               f"{DEFAULT.max_agents + 1}"),
    "horizon": (clear_grid(1, horizon=DEFAULT.max_horizon + 2), f"horizon {DEFAULT.max_horizon + 2} exceeds the "
                f"limit of {DEFAULT.max_horizon + 1} steps"),
    "obstacles": (clear_grid(1, horizon=10, n_obstacles=DEFAULT.max_obstacles + 2),
                  f"{DEFAULT.max_obstacles + 2} obstacles exceed the limit of {DEFAULT.max_obstacles + 1}"),
}


@pytest.fixture(scope="module")
async def raised(tmp_path_factory):
    """A service started with every size limit one above the library's, read from the environment."""
    with pytest.MonkeyPatch.context() as mp:
        for name, value in RAISED.items():
            mp.setenv(name, str(value))
        settings = make_settings(tmp_path_factory.mktemp("limits"))
    assert settings.limits == Limits(*RAISED.values())
    async with Running(settings) as c:
        yield c


def test_the_service_limits_default_to_the_librarys():
    assert Settings().limits == DEFAULT


@pytest.mark.parametrize("field", list(BEYOND_THE_LIBRARYS))
async def test_a_raised_limit_admits_and_solves_a_scenario_past_the_librarys(raised, field):
    r = await raised.post("/v1/solve", json={"scenario": BEYOND_THE_LIBRARYS[field]})
    assert r.status_code == 200, r.text
    refined = r.json()["refined"]
    assert refined["metrics"]["feasible"] is True and refined["solver"]["status"] == "converged"


async def test_a_plan_past_the_librarys_limits_is_refined_and_plotted(raised):
    r = await raised.post("/v1/plans", json={"scenario": BEYOND_THE_LIBRARYS["obstacles"]})
    assert r.status_code == 202, r.text
    doc = await finished(raised, r.json()["id"])
    assert doc["status"] == JobStatus.SUCCEEDED, doc["error"]
    png = await raised.get(f"/v1/plans/{doc['id']}/plot.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"


@pytest.mark.parametrize("route", ["/v1/guess", "/v1/plans", "/v1/solve"])
@pytest.mark.parametrize("field", list(BEYOND_RAISED))
async def test_past_the_configured_limit_is_a_422_naming_the_field(raised, route, field):
    scenario, message = BEYOND_RAISED[field]
    r = await raised.post(route, json={"scenario": scenario})
    assert r.status_code == 422, r.text
    [error] = r.json()["detail"]
    assert error["loc"] == ["body", "scenario", field] and message in error["msg"]

