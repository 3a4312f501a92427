"""zenoh sessions from fe2dem's configuration (``--connect`` / ``--listen`` / a JSON5 file).

Multicast scouting and gossip are off unless a configuration file turns them on: a
deployment names its endpoints (a router, normally ``fe2dem router``), so that test runs and
neighbouring deployments on one network never discover each other by accident.  The link
lease decides how fast a hung peer's liveliness tokens disappear (zenoh's default is 10 s;
:data:`DEFAULT_LEASE_MS`).

Authentication (zenoh's user/password, ``transport/auth/usrpwd``): every session of a
deployment presents the credentials of the environment, ``FE2DEM_ZENOH_USER`` and
``FE2DEM_ZENOH_PASSWORD`` (never on a command line, where ``ps`` shows them); a router — and
any session with ``listen`` endpoints of its own — admits the users of its ``users_file``
(lines ``user:password``), or, without one, the environment's user alone.  A session without
the credentials of a router that has them cannot connect: it cannot declare a worker, answer
solves or read progress.  Without credentials (the default)
nothing is authenticated, which ``fe2dem router`` allows on loopback only.

Every session must be closed (``with open_session(...) as s``): zenoh's callback threads are
not daemons, and a process with an open session hangs at exit.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

DEFAULT_LEASE_MS = 3000
MODES = ("peer", "client", "router")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream|ws)/\S+$")
USER_ENV = "FE2DEM_ZENOH_USER"
PASSWORD_ENV = "FE2DEM_ZENOH_PASSWORD"
_CREDENTIAL = re.compile(r"^[^:\s]{1,128}$")


def credentials_from_env(environ=None) -> tuple[str, str] | None:
    """(user, password) from :data:`USER_ENV` and :data:`PASSWORD_ENV`, or None when neither
    is set; ValueError naming the variable when only one is, or a value is not 1–128
    characters without ':' and whitespace."""
    environ = os.environ if environ is None else environ
    user, password = environ.get(USER_ENV), environ.get(PASSWORD_ENV)
    if user is None and password is None:
        return None
    for name, value in ((USER_ENV, user), (PASSWORD_ENV, password)):
        if value is None:
            raise ValueError(f"{name}: not set, but the other of {USER_ENV}/{PASSWORD_ENV} is")
        if not _CREDENTIAL.match(value):
            raise ValueError(f"{name}: must be 1–128 characters without ':' or whitespace")
    return user, password


def read_users_file(path) -> list[tuple[str, str]]:
    """The (user, password) of a router's users file (lines ``user:password``, blank lines and
    ``#`` comments allowed); ValueError naming the file and line otherwise."""
    users = []
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--users-file: cannot read {path} ({exc})") from None
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not _CREDENTIAL.match(user) or not _CREDENTIAL.match(password):
            raise ValueError(f"--users-file: {path} line {number} is not user:password")
        users.append((user, password))
    if not users:
        raise ValueError(f"--users-file: {path} names no user (lines user:password)")
    return users


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a zenoh endpoint (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``,
    ``tcp/localhost:7447``) is reachable from this host only (unix sockets count)."""
    proto, _, address = endpoint.partition("/")
    if proto == "unixsock-stream":
        return True
    host = address.rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


@dataclass(frozen=True)
class ZenohSettings:
    """mode : "peer" | "client" | "router";  connect, listen : endpoints such as
    ``tcp/127.0.0.1:7447``;  config_file : a zenoh JSON5 configuration (its settings win
    over everything here but ``connect``/``listen`` given explicitly);  lease_ms : link lease;
    users_file : a router's users (lines ``user:password``);  credentials : (user, password)
    this session presents — None: those of the environment (module docstring), if any."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lease_ms: int = DEFAULT_LEASE_MS
    extra: dict = field(default_factory=dict)
    users_file: str | None = None
    credentials: tuple[str, str] | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode: {self.mode!r} is not one of {list(MODES)}")
        for name in ("connect", "listen"):
            for endpoint in getattr(self, name):
                if not _ENDPOINT.match(endpoint):
                    raise ValueError(
                        f"--{name}: {endpoint!r} is not a zenoh endpoint like tcp/127.0.0.1:7447"
                    )
        if not (100 <= self.lease_ms <= 600_000):
            raise ValueError(
                f"lease_ms = {self.lease_ms} is outside the admissible range [100, 600000]"
            )
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"--zenoh-config: {self.config_file} is not a file")
        if self.users_file is not None:
            read_users_file(self.users_file)
        if self.credentials is None:
            object.__setattr__(self, "credentials", credentials_from_env())

    @property
    def authenticated(self) -> bool:
        """Whether the session presents credentials (a router: admits only known users)."""
        return self.credentials is not None or self.users_file is not None

    def config(self, dictionary_file: str | None = None) -> zenoh.Config:
        """The zenoh configuration; ``dictionary_file``: a router's users as zenoh reads them
        (:func:`open_session` writes it from ``users_file`` or the credentials)."""
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        if not self.config_file:
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("scouting/gossip/enabled", "false")
            conf.insert_json5("transport/link/tx/lease", str(int(self.lease_ms)))
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        auth = {}
        if self.credentials is not None:
            auth["user"], auth["password"] = self.credentials
        if dictionary_file is not None:
            auth["dictionary_file"] = dictionary_file
        if auth:
            conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
        for key, value in self.extra.items():
            conf.insert_json5(key, json.dumps(value))
        return conf


@contextlib.contextmanager
def _dictionary_file(users: list[tuple[str, str]]):
    """zenoh's dictionary file (bare ``user:password`` lines: it reads no comments) for
    ``users``: mode 0600 in the temporary folder, deleted as soon as the session has read it
    (the passwords never stay on disk)."""
    fd, path = tempfile.mkstemp(prefix="fe2dem-zenoh-users-", suffix=".txt")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            out.writelines(f"{user}:{password}\n" for user, password in users)
        yield path
    finally:
        os.unlink(path)


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session (use it as a context manager, or close it in ``finally``).

    A session that authenticates and accepts connections (a router, or a peer with ``listen``
    endpoints: a worker's own endpoint must not be a way around the router's check) gets its
    users as zenoh's dictionary file, read when the session opens and deleted right after."""
    accepts = settings.mode == "router" or bool(settings.listen)
    if accepts and settings.authenticated:
        users = (
            read_users_file(settings.users_file) if settings.users_file else [settings.credentials]
        )
        with _dictionary_file(users) as path:
            return zenoh.open(settings.config(dictionary_file=path))
    return zenoh.open(settings.config())
