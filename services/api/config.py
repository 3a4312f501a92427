"""Settings of the REST job service (``fe2dem api``).

One frozen pydantic model, built from the command line and the environment by
:meth:`ApiSettings.from_args`; every check that can be made before anything starts is made
here, so that ``fe2dem api`` refuses a bad configuration with one clear message:

* the bearer token comes from ``--token-file`` (its content, stripped) or else from the
  environment variable :data:`TOKEN_ENV`; when set it is required on every route but
  ``/health`` and the OpenAPI docs;
* a host beyond loopback (``0.0.0.0``, a LAN address, a host name) requires a token;
* the namespace must be a valid zenoh key segment;
* on loopback without ``--allowed-host`` only loopback Host headers are served (a DNS
  rebinding page cannot reach the service), and a browser's cross-origin request (an
  ``Origin`` other than the service's own, or one of ``--allowed-origin``) is refused;
* failed bearer tokens from one client address are answered 429 after
  ``token_failures`` of them, for a back-off that doubles with every further failure;
* connections: a request must arrive whole within ``request_timeout_s``, an idle
  keep-alive connection is closed after ``keep_alive_s``, at most ``max_connections``
  are open at once.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, model_validator

from micro_worker.service.transport import is_loopback

TOKEN_ENV = "FE2DEM_API_TOKEN"
DEFAULT_MAX_BODY_BYTES = 1_000_000
DEFAULT_MAX_JOB_SIZE = 10_000_000


def default_max_job_memory_mb() -> int:
    """Half the machine's physical memory in MiB (the largest estimated job footprint the
    service accepts by default: the job runs in this process, next to the service)."""
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not POSIX: assume 8 GiB
        total = 8 << 30
    return max(64, int(total // 2 >> 20))


# what a proxy's prefix may be: plain path segments (no query, no '..', nothing to escape in
# the page's URLs)
ROOT_PATH = re.compile(r"(/(?!\.{1,2}(?:/|$))[A-Za-z0-9._~-]+)+")
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")


class SettingsError(ValueError):
    """A configuration ``fe2dem api`` cannot start with; the message says what to change."""


class ApiSettings(BaseModel):
    """Configuration of one ``fe2dem api`` process.

    Parameters
    ----------
    store : Path
        The store root: job folders are ``<store>/jobs/<id>/``; the micro workers must serve
        the same folder (their ``--store``).
    host, port : str, int
        Address uvicorn binds to (loopback by default).
    token : SecretStr or None
        Bearer token required on every route but ``/health`` and the docs (None: open).
    max_body_bytes : int
        Largest request body accepted (larger: 413).
    max_job_size : int
        Largest job accepted, as elements × Gauss points per element × particles per RVE
        (1 for the neo-Hookean material); larger: 422.
    max_job_memory_mb : int
        Largest estimated memory of a job in MiB (``JobSize.estimated_bytes``, measured per
        element and per RVE particle); larger: 422.  Default: half the physical memory.
    connect, listen, zenoh_config, namespace
        The zenoh session of the service (endpoints, a JSON5 file, the key namespace).
    workers : int
        0: use the workers of the deployment; N > 0: start a local deployment (router in this
        process + N worker processes) for a one-command service.
    log_level : str
        Python logging level.
    allowed_hosts : tuple of str
        Host header names (without port) served besides the loopback names (``localhost``,
        127.0.0.0/8, ``[::1]``), which are always served; "*": any. Default (empty): on
        loopback only the loopback names, beyond loopback any.
    allowed_origins : tuple of str
        Browser origins (``scheme://host[:port]``) allowed besides the service's own.
    root_path : str
        The path prefix under which a reverse proxy publishes the service, which the proxy
        strips before forwarding (e.g. ``/fe2dem`` for ``https://host/fe2dem/`` →
        ``http://127.0.0.1:8000/``): the dashboard, the docs pages and the OpenAPI schema
        then link below it. "" (the default): served at the root.
    token_failures : int
        Failed bearer tokens from one client address answered 401; the next ones 429.
    token_backoff_s : float
        The first back-off after ``token_failures`` failures; it doubles with every further
        failure, up to ``token_backoff_max_s``; a correct token ends it.
    request_timeout_s : float
        A connection whose request (headers and body) has not arrived whole within this
        time from its first byte (or from the connection's opening) is closed (408).
    keep_alive_s : int
        An idle keep-alive connection is closed after this time.
    max_connections : int
        Connections open at once; one more is answered 503 and closed.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    store: Path
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    token: SecretStr | None = None
    max_body_bytes: Annotated[int, Field(ge=1024, le=1 << 31)] = DEFAULT_MAX_BODY_BYTES
    max_job_size: Annotated[int, Field(ge=1)] = DEFAULT_MAX_JOB_SIZE
    max_job_memory_mb: Annotated[int, Field(ge=1)] = Field(
        default_factory=default_max_job_memory_mb
    )
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    namespace: str = "fe2dem"
    workers: Annotated[int, Field(ge=0, le=256)] = 0
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    allowed_hosts: tuple[str, ...] = ()
    allowed_origins: tuple[str, ...] = ()
    root_path: str = ""
    token_failures: Annotated[int, Field(ge=1, le=1000)] = 5
    token_backoff_s: Annotated[float, Field(gt=0, le=3600)] = 1.0
    token_backoff_max_s: Annotated[float, Field(gt=0, le=86400)] = 300.0
    request_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 30.0
    keep_alive_s: Annotated[int, Field(ge=1, le=3600)] = 5
    max_connections: Annotated[int, Field(ge=1, le=100_000)] = 512

    @model_validator(mode="after")
    def _check(self):
        from micro_worker.service.keys import Keys

        Keys(self.namespace)  # ValueError naming the namespace
        if self.token is not None and not self.token.get_secret_value():
            raise ValueError("the token is empty")
        if self.token is None and not is_loopback(self.host):
            raise ValueError(
                f"--host {self.host} binds beyond loopback: a bearer token is then "
                f"mandatory (set {TOKEN_ENV} or give --token-file)"
            )
        if self.workers > 0 and (self.connect or self.listen):
            raise ValueError(
                f"--workers {self.workers} starts its own router: do not give "
                "--connect/--listen with it"
            )
        if self.workers == 0 and not (self.connect or self.listen or self.zenoh_config):
            raise ValueError(
                "give the deployment's router with --connect (e.g. "
                "tcp/127.0.0.1:7447), or --workers N for a local deployment"
            )
        for host in self.allowed_hosts:
            if host != "*" and (not host or any(c in host for c in "/:@ ") and host[0] != "["):
                raise ValueError(
                    f"--allowed-host {host!r}: give a host name or address without scheme, "
                    "port or path (e.g. api.example.org, 10.0.0.5, [fd00::1]), or *"
                )
        for origin in self.allowed_origins:
            if not origin.startswith(("http://", "https://")) or origin.count("/") != 2:
                raise ValueError(
                    f"--allowed-origin {origin!r}: give scheme://host[:port] "
                    "(e.g. https://app.example.org), no path"
                )
        if self.root_path and not ROOT_PATH.fullmatch(self.root_path):
            raise ValueError(
                f"--root-path {self.root_path[:100]!r}: give a path of segments of letters, "
                "digits and - _ . ~, starting with / and without a trailing / (e.g. /fe2dem "
                "or /lab/fe2dem), or nothing for the root"
            )
        return self

    @property
    def host_allowed(self):
        """``host_allowed(name)``: whether a Host header's name (port removed, lower case)
        is served; None when every host is (beyond loopback without ``--allowed-host``)."""
        if "*" in self.allowed_hosts:
            return None
        if not self.allowed_hosts and not is_loopback(self.host):
            return None
        names = frozenset(h.lower() for h in self.allowed_hosts)

        def allowed(name: str) -> bool:  # loopback names are always safe to serve
            return name in names or is_loopback(name)

        return allowed

    @property
    def jobs_dir(self) -> Path:
        """The folder holding one sub-folder per job."""
        return self.store / "jobs"

    @classmethod
    def build(cls, **values) -> ApiSettings:
        """Validate ``values``; a :class:`SettingsError` names every wrong setting."""
        try:
            return cls(**values)
        except ValidationError as exc:
            lines = []
            for err in exc.errors():
                where = ".".join(str(p) for p in err["loc"])
                msg = err["msg"].removeprefix("Value error, ")
                lines.append(f"{where}: {msg}" if where else msg)
            raise SettingsError("; ".join(lines)) from None

    @classmethod
    def from_args(cls, args, environ=None) -> ApiSettings:
        """Settings from the parsed ``fe2dem api`` arguments and the environment.

        The token is the content of ``--token-file`` when given, else ``$FE2DEM_API_TOKEN``.
        """
        environ = os.environ if environ is None else environ
        token = None
        if args.token_file is not None:
            try:
                token = Path(args.token_file).read_text().strip()
            except OSError as exc:
                raise SettingsError(
                    f"--token-file: cannot read {args.token_file} ({exc.strerror or exc})"
                ) from None
            if not token:
                raise SettingsError(f"--token-file: {args.token_file} is empty")
        elif environ.get(TOKEN_ENV):
            token = environ[TOKEN_ENV].strip()
        values = dict(
            store=args.store,
            host=args.host,
            port=args.port,
            token=token,
            connect=tuple(args.connect or ()),
            listen=tuple(args.listen or ()),
            zenoh_config=args.zenoh_config,
            namespace=args.namespace,
            workers=args.workers,
            log_level=args.log_level,
            allowed_hosts=tuple(getattr(args, "allowed_host", None) or ()),
            allowed_origins=tuple(getattr(args, "allowed_origin", None) or ()),
            root_path=getattr(args, "root_path", None) or "",
        )
        if args.max_body_bytes is not None:
            values["max_body_bytes"] = args.max_body_bytes
        if args.max_job_size is not None:
            values["max_job_size"] = args.max_job_size
        if getattr(args, "max_job_memory_mb", None) is not None:
            values["max_job_memory_mb"] = args.max_job_memory_mb
        return cls.build(**values)
