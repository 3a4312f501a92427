"""The dashboard at ``/`` (issue 16): a page of the job service built on its REST API and
its server-sent events only — no second backend.

``/`` answers ``static/dashboard/index.html`` (its script ``app.js`` and style ``app.css``:
plain JavaScript, no build step; the load–displacement curve drawn by uPlot, vendored in
``static/vendor/uplot/`` like Swagger UI). The page needs no token, like ``/docs``; what
it shows does: with a token set it shows only its login form until ``GET /jobs`` accepts
the token given there (kept in the tab's ``sessionStorage``, sent as
``Authorization: Bearer``; the event streams are read with ``fetch``, which can send
that header, not ``EventSource``). The Host/Origin checks of
:class:`~services.api.guard.HostOriginMiddleware` apply as everywhere, and the page's
``Content-Security-Policy`` allows scripts, styles and requests of this origin only.
"""

from __future__ import annotations

import hashlib
from functools import cache

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse

from services.api.docs_pages import STATIC_URL, asset_url, static_dir

DASHBOARD_URL = f"{STATIC_URL}/dashboard"
# no inline script; uPlot sets element styles from its script (allowed without
# 'unsafe-inline'), the chart is a canvas; downloads of files fetched with the token are
# blob: URLs
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


@cache
def _version(name: str) -> str:
    """The first 12 hex digits of a dashboard file's sha256 (its URLs' cache buster)."""
    data = (static_dir() / "dashboard" / name).read_bytes()
    return hashlib.sha256(data).hexdigest()[:12]


def dashboard_html(root: str = "", token_required: bool = False) -> str:
    """``index.html`` with its asset URLs, the API's root (a proxy prefix) and whether a
    token is required filled in (so that the page shows its login form without first
    asking ``GET /jobs`` for a 401, an error in the browser's console; a 401 says as much
    to anyone)."""
    page = (static_dir() / "dashboard" / "index.html").read_text()
    values = {
        "root": root,
        "token_required": "yes" if token_required else "no",
        "app_js": f"{root}{DASHBOARD_URL}/app.js?v={_version('app.js')}",
        "app_css": f"{root}{DASHBOARD_URL}/app.css?v={_version('app.css')}",
        "uplot_js": root + asset_url("uplot", "uPlot.iife.min.js"),
        "uplot_css": root + asset_url("uplot", "uPlot.min.css"),
        "favicon": root + asset_url("swagger-ui", "favicon-32x32.png"),
    }
    for key, value in values.items():
        page = page.replace("{{" + key + "}}", value)
    return page


def add_dashboard(app: FastAPI) -> None:
    """``GET /`` on ``app`` (its static files are under ``/static``, mounted by
    :func:`~services.api.docs_pages.add_docs`)."""

    async def dashboard(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        token_required = request.app.state.settings.token is not None
        response = HTMLResponse(dashboard_html(root, token_required))
        response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Cache-Control"] = "no-cache"
        return response

    app.add_route("/", dashboard, methods=["GET"], include_in_schema=False)
