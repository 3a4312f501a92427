"""The API's documentation pages, served offline: ``/docs`` (Swagger UI) and ``/redoc``.

FastAPI's own pages load Swagger UI and ReDoc from a public CDN (and ReDoc's fonts from
Google), so on a machine without the internet they are blank. Here the same pages
(FastAPI's :func:`~fastapi.openapi.docs.get_swagger_ui_html` and
:func:`~fastapi.openapi.docs.get_redoc_html`) point at copies shipped in the package,
``services/api/static/vendor/`` (npm's ``swagger-ui-dist`` and ``redoc``, their versions,
licences and checksums in ``versions.json``, how to update them in its ``README.md``),
served under ``/static/vendor/``.

Like FastAPI's pages, ``/docs``, ``/redoc``, ``/openapi.json`` and the static files need
no token (the Host/Origin checks of :class:`~services.api.guard.HostOriginMiddleware`
still apply); the operations tried from the page need it (Swagger UI's "Authorize").
The pages carry a ``Content-Security-Policy`` allowing this origin only, so that nothing
on them (an image in a description, a link to a schema) reaches another host.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from starlette.staticfiles import StaticFiles

STATIC_URL = "/static"
VENDOR_URL = f"{STATIC_URL}/vendor"
ASSET_MAX_AGE_S = 86_400  # the URLs carry the vendored version: an update changes them

# the pages' scripts are inline (FastAPI's) or from this origin; ReDoc's search runs in a
# worker made from a blob, its styles are inline; images only from here or data: URLs
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self' 'unsafe-inline'; style-src 'self' "
    "'unsafe-inline'; img-src 'self' data:; font-src 'self' data:; connect-src 'self'; "
    "worker-src 'self' blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


def static_dir() -> Path:
    """The package's ``static`` folder (``services/api/static``), installed or not."""
    return Path(str(resources.files("services.api") / "static"))


@cache
def vendored() -> dict:
    """``versions.json``: per vendored package (``swagger-ui``, ``redoc``) its npm name,
    version, licence, tarball integrity and the sha256 of every file copied."""
    return json.loads((static_dir() / "vendor" / "versions.json").read_text())


def asset_url(package: str, name: str) -> str:
    """The URL of a vendored file, with the package's version as query (cache busting)."""
    return f"{VENDOR_URL}/{package}/{name}?v={vendored()[package]['version']}"


class StaticAssets(StaticFiles):
    """Starlette's static files (paths confined to the folder, symbolic links not
    followed, ETag and Last-Modified) with a ``Cache-Control`` and ``nosniff``."""

    def file_response(self, *args, **kwargs):
        response = super().file_response(*args, **kwargs)
        response.headers["Cache-Control"] = f"public, max-age={ASSET_MAX_AGE_S}"
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response


def _page(response: HTMLResponse) -> HTMLResponse:
    response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Cache-Control"] = "no-cache"
    return response


def add_docs(app: FastAPI) -> None:
    """``/docs``, ``/redoc`` and ``/static`` on ``app`` (built with ``docs_url=None,
    redoc_url=None``; its ``openapi_url`` is kept)."""
    favicon = asset_url("swagger-ui", "favicon-32x32.png")

    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return _page(
            get_swagger_ui_html(
                openapi_url=root + app.openapi_url,
                title=f"{app.title} - Swagger UI",
                swagger_js_url=root + asset_url("swagger-ui", "swagger-ui-bundle.js"),
                swagger_css_url=root + asset_url("swagger-ui", "swagger-ui.css"),
                swagger_favicon_url=root + favicon,
                oauth2_redirect_url=None,
                swagger_ui_parameters={"validatorUrl": None},
            )
        )

    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return _page(
            get_redoc_html(
                openapi_url=root + app.openapi_url,
                title=f"{app.title} - ReDoc",
                redoc_js_url=root + asset_url("redoc", "redoc.standalone.js"),
                redoc_favicon_url=root + favicon,
                with_google_fonts=False,
            )
        )

    app.add_route("/docs", swagger_ui, include_in_schema=False)
    app.add_route("/redoc", redoc, include_in_schema=False)
    app.mount(STATIC_URL, StaticAssets(directory=static_dir()), name="static")
