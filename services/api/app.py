"""The FastAPI application of the REST job service: :func:`create_app`.

The lifespan starts the :class:`~.manager.JobManager` (reloading the job records and
starting the runner thread) and stops it; a pure ASGI middleware caps the request body
(``413`` above ``max_body_bytes``, checked on ``Content-Length`` and on the bytes actually
received); validation errors answer ``422`` with one item per wrong field and the same as
text, in the format of :func:`macro_server.job.schema.parse_job`'s messages.
"""

from __future__ import annotations

import json
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from macro_server.job.schema import shown_value
from services.api.config import ApiSettings
from services.api.dashboard import add_dashboard
from services.api.docs_pages import add_docs
from services.api.guard import HostOriginMiddleware, TokenLimiter
from services.api.manager import JobManager, StoreError, utf8_safe
from services.api.routes import open_router, router

log = logging.getLogger("fe2dem.api")

_BODYLESS = frozenset({"GET", "HEAD", "OPTIONS"})
DRAIN_BYTES = 64 << 20  # an oversized body is read and dropped up to this size


class BodyLimitMiddleware:
    """Reject request bodies above ``max_bytes`` with 413 before the application sees them.

    The body is read (at most ``max_bytes`` + one chunk) and replayed to the application;
    a declared ``Content-Length`` above the limit is refused before any of it is kept.
    Either way the rest of an oversized body is read and dropped (up to
    :data:`DRAIN_BYTES`, nothing stored) before the answer, so that the client sees the 413.
    """

    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in _BODYLESS:
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await self._reply(send, 400, "Content-Length is not an integer")
                    return
                if declared > self.max_bytes:
                    await self._too_large(receive if declared <= DRAIN_BYTES else None, send)
                    return
        chunks, total = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                await self._too_large(
                    receive if message.get("more_body", False) else None, send, total
                )
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, receive, send, received: int = 0):
        """413; the rest of the body (up to :data:`DRAIN_BYTES`) is read and dropped first,
        so that a client still sending it can read the answer (else it meets a closed
        connection)."""
        if receive is not None:
            while received < DRAIN_BYTES:
                message = await receive()
                if message["type"] != "http.request":
                    return  # the client left
                received += len(message.get("body", b""))
                if not message.get("more_body", False):
                    break
        await self._reply(
            send,
            413,
            f"the request body exceeds the limit of {self.max_bytes} bytes (--max-body-bytes)",
        )

    @staticmethod
    async def _reply(send, status: int, detail: str):
        body = json.dumps({"detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _validation_problem(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming every wrong field (dotted path below the body) with the admissible values."""
    detail, lines = [], []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        if loc and loc[0] == "body":
            loc = loc[1:]
        where = ".".join(str(p) for p in loc) or "(top level)"
        value = err.get("input")
        shown = shown_value(value) if isinstance(value, (str, int, float, bool)) else ""
        if err.get("type") == "extra_forbidden":
            shown = ""
        lines.append(f"{where}{shown}: {err['msg']}")
        detail.append({"loc": loc, "msg": err["msg"], "type": err["type"]})
    return JSONResponse(status_code=422, content={"detail": detail, "message": "\n".join(lines)})


def _store_problem(request: Request, exc: StoreError) -> JSONResponse:
    """507 when the store is full, 503 when it cannot be written otherwise; nothing was
    changed (the state the clients see is the state on disk)."""
    status = 507 if exc.full else 503
    return JSONResponse(
        status_code=status,
        content={"detail": utf8_safe(f"{exc}; nothing was changed, retry once it is writable")},
        headers={"Retry-After": "10"},
    )


def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    """500 as JSON (never bare text) naming the error; the traceback goes to the log."""
    log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
    return JSONResponse(
        status_code=500,
        content={
            "detail": utf8_safe(
                f"internal error of the job service ({type(exc).__name__}: {exc}); see its log"
            )
        },
    )


def create_app(settings: ApiSettings, manager: JobManager) -> FastAPI:
    """The application: routes, token check, body limit, error format, lifespan, the
    docs pages with their scripts served from the package (:mod:`~services.api.docs_pages`)
    and the dashboard at ``/`` (:mod:`~services.api.dashboard`).

    Parameters
    ----------
    settings : ApiSettings
        Token and limits (the address is uvicorn's business).
    manager : JobManager
        Started by the lifespan, stopped at shutdown.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        manager.start()
        log.info(
            "job service on store %s (%s)",
            settings.store,
            "token required" if settings.token is not None else "no token",
        )
        try:
            yield
        finally:
            manager.stop()

    app = FastAPI(
        title="fe2dem job service",
        description="Queue two-scale FE×DEM jobs, follow their progress, fetch their "
        "results. The body of POST /jobs is the TOML job file as JSON, that of "
        "POST /jobs/toml the TOML file itself. The dashboard is at /.",
        version="1",
        lifespan=lifespan,
        docs_url=None,  # FastAPI's pages load their scripts from a CDN: add_docs serves them
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.manager = manager
    app.state.token_limiter = TokenLimiter(
        settings.token_failures, settings.token_backoff_s, settings.token_backoff_max_s
    )
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    # added last, so it runs first: a request for a host not served is refused unread
    app.add_middleware(
        HostOriginMiddleware,
        host_allowed=settings.host_allowed,
        origins=settings.allowed_origins,
    )
    app.add_exception_handler(RequestValidationError, _validation_problem)
    app.add_exception_handler(StoreError, _store_problem)
    app.add_exception_handler(Exception, _internal_error)
    app.include_router(router)
    app.include_router(open_router)
    add_docs(app)
    add_dashboard(app)
    return app
