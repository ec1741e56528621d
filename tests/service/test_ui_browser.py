"""The viewer in a real headless browser (Debian's chromium) against real services on loopback.

Chromium alone: a sample submitted on load (`?autosubmit=1`) ends refined in the DOM and in a screenshot, with
virtual time, which does not advance while the event stream is open, so the refined plan arrives first. With
Playwright driving the same chromium (skipped without it; never `playwright install`): a click-through from
sample to refined plan with the service's own numbers on the page, a guess drawn while its plan is still
refining and then cancelled, the service's 422 message, the plane of a CWH plan, and an API key."""

from __future__ import annotations

import json
import re
import struct
import subprocess
from pathlib import Path

import httpx
import pytest

from tests.service.slow import slow
from tests.service.test_e2e import SLOW, Server

CHROMIUM = "/usr/bin/chromium"
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"needs {CHROMIUM} (apt-get install chromium)")]

BROWSER_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars"]
WINDOW = (1440, 900)
VIRTUAL_TIME_MS = 60_000  # virtual time granted after the network is idle: far beyond what the page waits
BROWSER_WITHIN_S = 120  # bounds, never expected durations
STATE_WITHIN_MS = 60_000
API_KEY = "viewer-test-key"
FAMILY, SEED = "di2d-1", 3  # one agent and one obstacle: refined at once


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The service with the deliberately slow test job: marked plans refine until cancelled, others for real."""
    srv = Server(tmp_path_factory.mktemp("ui") / "jobs.sqlite", module=SLOW, workers=1).start()
    yield srv
    srv.stop()


def url(server: Server, query: str = "") -> str:
    return f"http://127.0.0.1:{server.port}/ui" + (f"?{query}" if query else "")


def chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    command = [CHROMIUM, *BROWSER_FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
               f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--virtual-time-budget={VIRTUAL_TIME_MS}", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=BROWSER_WITHIN_S, check=True)


def app_attributes(dom: str) -> dict[str, str]:
    tag = re.search(r"<main [^>]*>", dom)
    assert tag, dom[:2000]
    return dict(re.findall(r'([\w-]+)="([^"]*)"', tag.group(0)))


def test_a_sample_submitted_on_load_ends_refined_with_the_services_fuel(server, tmp_path):
    dom = chromium(tmp_path, "--dump-dom", url(server, f"family={FAMILY}&seed={SEED}&autosubmit=1")).stdout
    app = app_attributes(dom)
    assert app["data-state"] == "refined", app
    plan = server.client.get(f"/v1/plans/{app['data-plan-id']}").json()
    assert float(app["data-fuel-refined"]) == plan["refined"]["metrics"]["fuel"]
    assert float(app["data-fuel-guess"]) == plan["guess"]["metrics"]["fuel"]
    assert dom.count("<polyline") == 2  # one agent: its guess and its refined path


def test_a_screenshot_shows_the_page_at_the_window_size(server, tmp_path):
    shot = tmp_path / "viewer.png"
    chromium(tmp_path, f"--screenshot={shot}", url(server, f"family={FAMILY}&seed={SEED}&autosubmit=1"))
    header = shot.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", header[16:24]) == WINDOW


# ---- Playwright click-through ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": WINDOW[0], "height": WINDOW[1]})
    page = context.new_page()
    page.set_default_timeout(STATE_WITHIN_MS)
    yield page
    context.close()


def wait_state(page, state: str) -> None:
    try:
        page.wait_for_selector(f'#app[data-state="{state}"]')
    except Exception as exc:  # playwright's TimeoutError: say where the page stands instead
        where = {k: page.text_content(k) for k in ("#status", "#error")}
        raise AssertionError(f"not {state}: {page.get_attribute('#app', 'data-state')} {where}") from exc


def cell(page, col: str, key: str) -> str:
    return page.text_content(f'td[data-col="{col}"][data-key="{key}"]').strip()


def test_sampling_and_submitting_by_clicks_shows_both_plans_and_their_metrics(server, page):
    page.goto(url(server))
    wait_state(page, "idle")
    page.select_option("#family", FAMILY)
    page.fill("#seed", str(SEED))
    page.click("#load")
    wait_state(page, "idle")
    scenario = server.client.get("/v1/scenarios/sample", params={"family": FAMILY, "seed": SEED}).json()
    assert page.evaluate("JSON.parse(document.getElementById('scenario').value)") == scenario
    assert page.locator("#plot circle.obstacle").count() == len(scenario["obstacles"])
    page.click("#submit")
    wait_state(page, "refined")
    plan = server.client.get(f"/v1/plans/{page.get_attribute('#app', 'data-plan-id')}").json()
    refined = plan["refined"]
    assert float(page.get_attribute("#app", "data-fuel-refined")) == refined["metrics"]["fuel"]
    assert cell(page, "refined", "source") == refined["solver"]["status"]
    assert cell(page, "refined", "feasible") == ("yes" if refined["metrics"]["feasible"] else "no")
    assert cell(page, "guess", "source") == plan["guess"]["model"]
    assert cell(page, "refined", "latency").endswith(" ms")
    assert page.locator("#plot .guess polyline").count() == page.locator("#plot .refined polyline").count() == 1
    page.uncheck("#show-guess")
    assert page.locator("#plot .guess polyline").count() == 0


def test_the_guess_is_drawn_while_the_plan_refines_and_a_cancel_is_reported(server, page):
    page.goto(url(server))
    wait_state(page, "idle")
    page.fill("#scenario", json.dumps(slow()))
    page.click("#submit")
    wait_state(page, "guess")
    assert page.locator("#plot .guess polyline").count() == len(slow()["agents"])
    assert page.locator("#plot .refined polyline").count() == 0
    assert cell(page, "guess", "fuel") and not cell(page, "refined", "fuel")
    page.click("#cancel")
    wait_state(page, "failed")
    assert "cancelled" in page.text_content("#error")


def test_invalid_input_shows_the_services_message_naming_the_field(server, page):
    page.goto(url(server))
    wait_state(page, "idle")
    bad = {**slow(), "dt": -1}
    answer = server.client.post("/v1/plans", json={"scenario": bad})
    assert answer.status_code == 422
    msg = next(e["msg"] for e in answer.json()["detail"] if e["loc"][-1] == "dt")
    page.fill("#scenario", json.dumps(bad))
    page.click("#submit")
    wait_state(page, "error")
    error = page.text_content("#error")
    assert error.startswith("422") and f"scenario.dt: {msg}" in error
    page.fill("#scenario", '{"dt": ')
    page.click("#submit")
    assert "not valid JSON" in page.text_content("#error")


def test_a_cwh_plan_is_projected_on_the_chosen_plane(server, page):
    page.goto(url(server, "family=pro-1&seed=0&plane=x-z"))
    wait_state(page, "idle")
    assert page.input_value("#plane") == "x-z"
    assert "z cross-track" in page.text_content("#plot")
    page.select_option("#plane", "x-y")
    assert "y along-track" in page.text_content("#plot")
    page.goto(url(server, f"family={FAMILY}&seed={SEED}"))
    wait_state(page, "idle")
    assert page.is_disabled("#plane")  # a 2-D scenario has one plane


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory):
    with pytest.MonkeyPatch.context() as env:
        env.setenv("PLANNER_API_KEY", API_KEY)
        srv = Server(tmp_path_factory.mktemp("ui-key") / "jobs.sqlite", workers=1).start()
    yield srv
    srv.stop()


def test_with_an_api_key_the_page_sends_it_and_follows_the_plan_without_the_event_stream(keyed_server, page):
    page.goto(url(keyed_server))
    wait_state(page, "error")
    unauthorized = httpx.get(f"http://127.0.0.1:{keyed_server.port}/v1/scenarios/sample").json()["detail"]
    assert page.text_content("#error") == f"401 Unauthorized\n{unauthorized}"
    page.fill("#api-key", API_KEY)
    page.click("#load")
    wait_state(page, "idle")
    page.click("#submit")
    wait_state(page, "refined")
    assert page.get_attribute("#app", "data-fuel-refined")
