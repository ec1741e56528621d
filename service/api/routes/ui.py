"""The viewer page: GET /ui/ and its assets, static files shipped in the package (`service/ui`, found by the
package's location, never the working directory), plus /ui/config.json (the families to sample and the
feasibility tolerance the page marks violations against). Outside the OpenAPI schema and without the API key:
the page holds no data; its calls to /v1 carry the key the engineer types in."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse, Response

from planner import FAMILIES
from planner.metrics import FEASIBILITY_TOL
from service.api.encoding import json_response

UI_DIR = Path(str(files("service") / "ui"))
INDEX = "index.html"
# The only files served, with their types (fixed here rather than guessed from the platform's MIME tables).
ASSETS = {
    INDEX: "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
# Everything the page loads comes from this service; its scripts and styles are files, never inline.
HEADERS = {
    "Content-Security-Policy": ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
                                "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"),
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",  # revalidate, so a new version of the page is seen at once
}

router = APIRouter(prefix="/ui", tags=["viewer"], include_in_schema=False)


def _file(name: str) -> FileResponse:
    return FileResponse(UI_DIR / name, media_type=ASSETS[name], headers=HEADERS)


@router.get("")
async def ui_redirect(request: Request) -> Response:
    """/ui -> /ui/ with the query kept, so the page's relative links resolve inside /ui/; the target is
    relative, so the redirect also holds behind a proxy that mounts the service under a prefix."""
    query = request.url.query
    return RedirectResponse("ui/" + (f"?{query}" if query else ""))


@router.get("/")
async def ui_index() -> FileResponse:
    return _file(INDEX)


@router.get("/config.json")
async def ui_config() -> Response:
    return json_response({"families": list(FAMILIES), "feasibility_tol": FEASIBILITY_TOL}, headers=HEADERS)


@router.get("/{name}")
async def ui_asset(name: str) -> FileResponse:
    if name not in ASSETS:
        raise HTTPException(404, f"no viewer file {name!r}")
    return _file(name)
