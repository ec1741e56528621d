"""The viewer page (/ui): the page and every file it references are served from the package with their types,
nothing it loads comes from elsewhere, and it stays out of the OpenAPI schema."""

from __future__ import annotations

import re
import tomllib
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urljoin, urlsplit

import httpx
import pytest

import service
from planner import FAMILIES
from service.app import create_app
from tests.service.conftest import make_settings

PAGE = "/ui/"
TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}
SVG_NAMESPACE = "http://www.w3.org/2000/svg"  # an XML namespace name in app.js, never fetched
ABSOLUTE_URL = re.compile(r"""(?:https?:)?//[^\s"'`)<>]+""")
UI_FILES = Path(service.__file__).parent / "ui"


class References(HTMLParser):
    """Every src and href of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [value for name, value in attrs if name in ("src", "href") and value]


def references(html: str) -> list[str]:
    parser = References()
    parser.feed(html)
    return parser.urls


@pytest.fixture
async def ui_client(tmp_path):
    """The app without its runtime: the viewer's files need no models or workers."""
    app = create_app(make_settings(tmp_path))
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://127.0.0.1") as client:
        yield client


def media_type(response: httpx.Response) -> str:
    return response.headers["content-type"].split(";")[0].strip()


@pytest.mark.anyio
async def test_the_page_and_every_file_it_references_are_served_with_their_types(ui_client):
    page = await ui_client.get(PAGE)
    assert page.status_code == 200
    assert media_type(page) == TYPES[".html"]
    urls = [u for u in references(page.text) if urlsplit(u).scheme != "data"]
    assert {Path(u).suffix for u in urls} == {".js", ".css"}
    for url in urls:
        asset = await ui_client.get(urljoin(PAGE, url))
        assert asset.status_code == 200, url
        assert media_type(asset) == TYPES[Path(url).suffix], url
        assert asset.headers["x-content-type-options"] == "nosniff"


@pytest.mark.anyio
async def test_nothing_the_page_loads_comes_from_another_site(ui_client):
    page = await ui_client.get(PAGE)
    for url in references(page.text):
        parts = urlsplit(url)
        if parts.scheme == "data":  # inline, such as the empty icon that spares the browser a /favicon.ico
            continue
        assert not parts.scheme and not parts.netloc, url
        text = (await ui_client.get(urljoin(PAGE, url))).text
        assert set(ABSOLUTE_URL.findall(text)) <= {SVG_NAMESPACE}, url
    # and the browser is told to refuse anything from elsewhere
    policy = dict(d.strip().split(" ", 1) for d in page.headers["content-security-policy"].split(";"))
    assert policy["default-src"] == "'none'"
    assert all(policy[d] == "'self'" for d in ("script-src", "style-src", "connect-src"))


@pytest.mark.anyio
async def test_the_page_without_its_slash_redirects_keeping_the_query(ui_client):
    answer = await ui_client.get("/ui", params={"family": "di2d-10", "seed": 1})
    assert answer.status_code == 307
    # relative, so that it also holds behind a proxy that serves the service under a prefix
    assert answer.headers["location"] == "ui/?family=di2d-10&seed=1"


@pytest.mark.anyio
@pytest.mark.parametrize("name", ["missing.js", "..%2Froutes%2Fui.py", "%2E%2E%2Fapp.py"])
async def test_only_the_viewer_files_are_served(ui_client, name):
    answer = await ui_client.get(f"/ui/{name}")
    assert answer.status_code == 404
    assert "detail" in answer.json()


@pytest.mark.anyio
async def test_the_configuration_lists_the_families_to_sample(ui_client):
    config = (await ui_client.get("/ui/config.json")).json()
    assert config["families"] == list(FAMILIES)
    assert 0 < config["feasibility_tol"] < 1


@pytest.mark.anyio
async def test_the_viewer_is_outside_the_openapi_schema(ui_client):
    paths = (await ui_client.get("/openapi.json")).json()["paths"]
    assert paths and not [p for p in paths if p.startswith("/ui")]


@pytest.mark.anyio
async def test_the_files_are_found_from_any_working_directory(ui_client, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("", "app.js", "style.css"):
        assert (await ui_client.get(PAGE + name)).status_code == 200, name


def test_the_viewer_files_are_package_data():
    pyproject = Path(service.__file__).parent.parent / "pyproject.toml"
    if not pyproject.exists():
        pytest.skip("an installed package: the files served above are the ones it ships")
    package_data = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]
    assert "service" in package_data, 'pyproject.toml must declare the viewer as package data: service = ["ui/*"]'
    # every viewer file is package data, so `pip install .` (no editable install) serves the page
    shipped = {p for pattern in package_data["service"] for p in UI_FILES.parent.glob(pattern)}
    assert {p for p in UI_FILES.rglob("*") if p.is_file()} <= shipped
