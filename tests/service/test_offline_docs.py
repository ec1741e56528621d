"""The API docs without internet: every script, style sheet and icon /docs and /redoc load is answered by the
service itself (a mission network or a container has no route to a CDN)."""

from __future__ import annotations

from html.parser import HTMLParser
from urllib.parse import urljoin, urlsplit

import httpx
import pytest

from service.app import create_app
from tests.service.conftest import CLIENT_TIMEOUT_S, make_settings

pytestmark = pytest.mark.anyio
BASE = "http://127.0.0.1:8000"
LINKING_ATTRIBUTES = {"src", "href", "spec-url"}  # scripts, styles and icons; ReDoc's document


class _Links(HTMLParser):
    """Every URL an HTML page links to, plus the `url: '...'` Swagger UI is configured with."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        self._in_script = tag == "script"
        self.urls += [v for k, v in attrs if k in LINKING_ATTRIBUTES and v]

    def handle_data(self, data):
        if self._in_script:
            for quote in ("'", '"'):
                marker = f"url: {quote}"
                if marker in data:
                    self.urls.append(data.split(marker, 1)[1].split(quote, 1)[0])


@pytest.fixture
async def client(tmp_path):
    app = create_app(make_settings(tmp_path))
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=BASE, timeout=CLIENT_TIMEOUT_S) as c:
        yield c


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
async def test_every_asset_of_the_docs_page_is_served_by_the_service(client, page):
    r = await client.get(page)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    parser = _Links()
    parser.feed(r.text)
    urls = {urljoin(BASE + page, u) for u in parser.urls}
    assert any(u.endswith(".js") for u in urls), urls  # the page's script is among them
    for url in urls:
        assert urlsplit(url).netloc == urlsplit(BASE).netloc, f"{page} loads {url} from another host"
        asset = await client.get(url)
        assert asset.status_code == 200 and asset.content, url


async def test_the_docs_scripts_are_the_real_bundles(client):
    page = (await client.get("/docs")).text
    parser = _Links()
    parser.feed(page)
    script = next(u for u in parser.urls if u.endswith(".js"))
    r = await client.get(script)
    assert "javascript" in r.headers["content-type"] and b"SwaggerUIBundle" in r.content
    assert '"validatorUrl": null' in page  # Swagger UI's default would fetch a badge from validator.swagger.io
