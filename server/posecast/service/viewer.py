"""The browser viewer, served at ``/`` (page) and ``/static/...`` (its modules, three.js),
and the API docs at ``/docs`` (Swagger UI from ``/static/vendor/swagger-ui``, no CDN, so they
render offline).

The files are built from ``clients/web`` by ``make web`` (``npm ci`` and ``node
clients/web/build.mjs``) into ``posecast/static`` and are not committed. Without them ``/``
answers 503 with a page saying how to build them; the API works either way. The assets
are public (no API key): the page asks for a key when the server has keys (and keeps it in
the tab's ``sessionStorage``; ``/?key=KEY`` works once and is removed from the URL).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

#: Where ``clients/web/build.mjs`` puts the built viewer.
STATIC_DIR = Path(__file__).resolve().parent.parent / "static"

NOT_BUILT = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>posecast: viewer not built</title></head>
<body style="font-family: system-ui, sans-serif; max-width: 44em; margin: 3em auto">
<h1>posecast is running, but its viewer was not built</h1>
<p>The browser viewer's files are missing from <code>{path}</code>. Build them from a
checkout of posecast with <code>make web</code> (which runs <code>npm ci</code> and
<code>node build.mjs</code> in <code>clients/web</code>; Node.js 18 or newer), or start the
server with <code>make serve</code>, which builds them first.</p>
<p>The API works without the viewer: see <a href="/docs">/docs</a>.</p>
</body></html>
"""


DOCS_NOT_BUILT = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>posecast: API docs not built</title></head>
<body style="font-family: system-ui, sans-serif; max-width: 44em; margin: 3em auto">
<h1>posecast's API docs page was not built</h1>
<p>Swagger UI's files are missing from <code>{path}</code>; build them with
<code>make web</code>. The machine-readable description is at
<a href="/openapi.json">/openapi.json</a>.</p>
</body></html>
"""

#: Swagger UI's files inside the built static folder.
SWAGGER_DIR = Path("vendor") / "swagger-ui"


def viewer_built(static_dir: Path = STATIC_DIR) -> bool:
    """Whether the built page and its three.js module are there."""
    return (static_dir / "index.html").is_file() and (
        static_dir / "vendor" / "three" / "three.module.js"
    ).is_file()


def install_viewer(app: FastAPI, static_dir: Path = STATIC_DIR) -> None:
    """Serve the viewer at ``/`` and its files under ``/static`` (checked per request, so
    a build made while the server runs is picked up)."""

    @app.get("/", include_in_schema=False, response_model=None)
    def index() -> FileResponse | HTMLResponse:
        if not viewer_built(static_dir):
            return HTMLResponse(NOT_BUILT.format(path=static_dir), status_code=503)
        return FileResponse(static_dir / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount(
        "/static",
        StaticFiles(directory=static_dir, check_dir=False, follow_symlink=False),
        name="static",
    )


def install_docs(app: FastAPI, static_dir: Path = STATIC_DIR) -> None:
    """Serve Swagger UI at ``/docs`` from the locally built assets (the app must be made
    with ``docs_url=None``); 503 with a page saying how to build them when they are missing."""
    base = "/static/" + SWAGGER_DIR.as_posix()

    @app.get("/docs", include_in_schema=False, response_model=None)
    def docs() -> HTMLResponse:
        if not (static_dir / SWAGGER_DIR / "swagger-ui-bundle.js").is_file():
            return HTMLResponse(DOCS_NOT_BUILT.format(path=static_dir / SWAGGER_DIR), 503)
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} API",
            swagger_js_url=f"{base}/swagger-ui-bundle.js",
            swagger_css_url=f"{base}/swagger-ui.css",
            swagger_favicon_url=f"{base}/favicon-32x32.png",
        )
