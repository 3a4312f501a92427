"""zenoh sessions from fe2dem's configuration (``--connect`` / ``--listen`` / a JSON5 file).

Multicast scouting and gossip are off unless a configuration file turns them on: a
deployment names its endpoints (a router, normally ``fe2dem router``), so that test runs and
neighbouring deployments on one network never discover each other by accident.  The link
lease decides how fast a hung peer's liveliness tokens disappear (zenoh's default is 10 s;
:data:`DEFAULT_LEASE_MS`).

Every session must be closed (``with open_session(...) as s``): zenoh's callback threads are
not daemons, and a process with an open session hangs at exit.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

DEFAULT_LEASE_MS = 3000
MODES = ("peer", "client", "router")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream|ws)/\S+$")


@dataclass(frozen=True)
class ZenohSettings:
    """mode : "peer" | "client" | "router";  connect, listen : endpoints such as
    ``tcp/127.0.0.1:7447``;  config_file : a zenoh JSON5 configuration (its settings win
    over everything here but ``connect``/``listen`` given explicitly);  lease_ms : link lease."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lease_ms: int = DEFAULT_LEASE_MS
    extra: dict = field(default_factory=dict)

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

    def config(self) -> zenoh.Config:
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
        for key, value in self.extra.items():
            conf.insert_json5(key, json.dumps(value))
        return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session (use it as a context manager, or close it in ``finally``)."""
    return zenoh.open(settings.config())
