"""Cross-site requests against a service without an API key: a web page may send a "simple" request (text/plain,
a form, no type) without asking first, and may reach a loopback service under its own name (DNS rebinding).
JSON bodies must be declared JSON, the Host must be one the service answers, and CORS is off unless configured."""

from __future__ import annotations

import httpx
import pytest

from service import jsonio
from service.app import create_app
from tests.cases import small
from tests.service.conftest import CLIENT_TIMEOUT_S, make_settings

pytestmark = pytest.mark.anyio

GUESS = {"scenario": small()}
JSON_ROUTES = ("/v1/guess", "/v1/plans", "/v1/solve", "/v1/evaluate")
TOOL = "https://tool.example"  # a browser tool's origin


def _client(tmp_path, base_url: str = "http://127.0.0.1:8000", **settings) -> httpx.AsyncClient:
    """A client on an app whose runtime is not started: every check here answers before a worker is needed,
    and a guess is then the straight line."""
    app = create_app(make_settings(tmp_path, **settings))
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=base_url, timeout=CLIENT_TIMEOUT_S)


@pytest.mark.parametrize("content_type", [None, "text/plain", "text/plain;charset=UTF-8",
                                          "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"])
async def test_a_json_body_not_declared_json_answers_415_on_every_json_route(tmp_path, content_type):
    headers = {"content-type": content_type} if content_type else {}
    async with _client(tmp_path) as c:
        for path in JSON_ROUTES:
            r = await c.post(path, content=jsonio.dumps(GUESS), headers=headers)
            assert r.status_code == 415, (path, r.text)
            assert "application/json" in r.json()["detail"]


@pytest.mark.parametrize("content_type", ["application/json", "application/json; charset=utf-8",
                                          "application/scenario+json"])
async def test_a_body_declared_json_is_answered(tmp_path, content_type):
    async with _client(tmp_path) as c:
        r = await c.post("/v1/guess", content=jsonio.dumps(GUESS), headers={"content-type": content_type})
    assert r.status_code == 200, r.text
    assert len(r.json()["guess"]["states"]) == len(small()["agents"])


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.1:8000", "localhost", "localhost:8000"])
async def test_loopback_host_names_are_answered_by_default(tmp_path, host):
    async with _client(tmp_path) as c:
        assert (await c.get("/healthz", headers={"host": host})).status_code == 200
        assert (await c.post("/v1/guess", json=GUESS, headers={"host": host})).status_code == 200


@pytest.mark.parametrize("path", ["/healthz", "/v1/scenarios/sample", "/docs"])
async def test_another_host_name_is_refused_with_400(tmp_path, path):
    async with _client(tmp_path) as c:
        r = await c.get(path, headers={"host": "rebind.attacker.example:8000"})
    assert r.status_code == 400


async def test_the_bind_host_and_configured_hosts_are_answered_and_no_others(tmp_path):
    async with _client(tmp_path, host="10.1.2.3") as c:
        assert (await c.get("/healthz", headers={"host": "10.1.2.3:8000"})).status_code == 200
    async with _client(tmp_path, allowed_hosts=["planner.mission.example"]) as c:
        assert (await c.get("/healthz", headers={"host": "planner.mission.example"})).status_code == 200
        assert (await c.get("/healthz", headers={"host": "localhost"})).status_code == 400
    async with _client(tmp_path, allowed_hosts=["*"]) as c:
        assert (await c.get("/healthz", headers={"host": "anything.example"})).status_code == 200


def test_hosts_and_origins_are_read_comma_separated_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PLANNER_ALLOWED_HOSTS", "planner.example, 10.0.0.5")
    monkeypatch.setenv("PLANNER_CORS_ORIGINS", TOOL)
    s = make_settings(tmp_path)
    assert s.trusted_hosts == ["planner.example", "10.0.0.5"]
    assert s.cors_origins == [TOOL]


async def test_cors_is_off_by_default(tmp_path):
    async with _client(tmp_path) as c:
        pre = await c.options("/v1/guess", headers={"origin": TOOL, "access-control-request-method": "POST",
                                                    "access-control-request-headers": "content-type"})
        r = await c.post("/v1/guess", json=GUESS, headers={"origin": TOOL})
    assert "access-control-allow-origin" not in pre.headers
    assert "access-control-allow-origin" not in r.headers


async def test_configured_origins_may_call_the_api_and_others_may_not(tmp_path):
    async with _client(tmp_path, cors_origins=[TOOL]) as c:
        pre = await c.options("/v1/plans", headers={"origin": TOOL, "access-control-request-method": "POST",
                                                    "access-control-request-headers": "content-type, x-api-key"})
        assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == TOOL
        r = await c.post("/v1/guess", json=GUESS, headers={"origin": TOOL})
        assert r.headers["access-control-allow-origin"] == TOOL
        assert "location" in r.headers["access-control-expose-headers"].lower()
        other = await c.options("/v1/plans", headers={"origin": "https://elsewhere.example",
                                                      "access-control-request-method": "POST"})
        assert other.status_code == 400 and "access-control-allow-origin" not in other.headers
