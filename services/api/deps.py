"""Typed dependencies of the path operations: the settings, the job manager, the bearer token,
an existing job's id."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.api.config import ApiSettings
from services.api.guard import TokenLimiter, retry_after
from services.api.manager import JobManager, UnknownJob, valid_job_id

_bearer = HTTPBearer(
    auto_error=False, description="the service's token (FE2DEM_API_TOKEN or --token-file)"
)


def get_settings(request: Request) -> ApiSettings:
    return request.app.state.settings


def get_manager(request: Request) -> JobManager:
    return request.app.state.manager


SettingsDep = Annotated[ApiSettings, Depends(get_settings)]
ManagerDep = Annotated[JobManager, Depends(get_manager)]


def _too_many(wait: float, failures: int) -> HTTPException:
    return HTTPException(
        status.HTTP_429_TOO_MANY_REQUESTS,
        f"too many failed bearer tokens from this address ({failures} or more): retry after "
        f"{retry_after(wait)} s (the wait doubles with every further failure)",
        headers={"Retry-After": retry_after(wait), "WWW-Authenticate": "Bearer"},
    )


def require_token(
    request: Request,
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """401 unless the request carries ``Authorization: Bearer <token>`` (when a token is set);
    429 with ``Retry-After`` while the client's address is backing off after
    ``token_failures`` failed tokens (:class:`~services.api.guard.TokenLimiter`).

    The comparison takes the same time whatever the given token (``hmac.compare_digest``)."""
    if settings.token is None:
        return
    limiter: TokenLimiter = request.app.state.token_limiter
    address = request.client.host if request.client is not None else "?"
    wait = limiter.blocked(address)
    if wait > 0:
        raise _too_many(wait, settings.token_failures)
    expected = settings.token.get_secret_value().encode()
    given = credentials.credentials.encode() if credentials is not None else b""
    if (
        credentials is None
        or credentials.scheme.lower() != "bearer"
        or not hmac.compare_digest(given, expected)
    ):
        wait = limiter.failed(address)
        if wait > 0:
            raise _too_many(wait, settings.token_failures)
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a valid bearer token is required (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    limiter.succeeded(address)


def existing_job(
    manager: ManagerDep, job_id: Annotated[str, Path(description="a job id from POST /jobs")]
) -> str:
    """The ``job_id`` path parameter of a job that exists (404 otherwise, also for an id
    that is not of the job-id form — it can never name a folder outside the store)."""
    if not valid_job_id(job_id):
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"no job {job_id!r} (ids are 1–64 letters, digits, '_' or '-')",
        )
    try:
        manager.folder(job_id)
    except UnknownJob:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id!r}") from None
    return job_id


JobId = Annotated[str, Depends(existing_job)]
