"""Web hardening of the REST job service: Host and Origin checks, the back-off on failed
tokens, and uvicorn's HTTP protocol with a request-read timeout and a connection limit.

* :class:`HostOriginMiddleware` (pure ASGI): 403 naming the header when the ``Host``
  header is not served (on loopback: only loopback names, so that a page that rebinds its
  DNS name to 127.0.0.1 cannot reach the service from a browser) or when a browser's
  ``Origin`` is neither the service's own (``http(s)://<Host>``) nor an allowed one.
* :class:`TokenLimiter`: after ``failures`` wrong bearer tokens from one client address,
  429 with ``Retry-After`` for a back-off that doubles with every further failure; the
  tokens of other addresses are unaffected, a correct one ends it.
* :func:`guarded_h11`: uvicorn's h11 protocol that closes a connection whose request has
  not arrived whole within ``request_timeout_s`` (408; a client that connects and sends
  nothing, or half a request, is disconnected) and answers 503 to a connection beyond
  ``max_connections``. Both answers are JSON, like every other error of the service.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Callable

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


def _raw_response(status: int, reason: str, detail: str) -> bytes:
    body = json.dumps({"detail": detail}).encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode("latin-1") + body


def split_host(value: str) -> str | None:
    """The name of a Host header value (lower case, port removed; ``[::1]`` kept in
    brackets), or None when it is not of the form ``name[:port]``."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[: end + 1], value[end + 1 :]
    else:
        name, _, port = value.partition(":")
        rest = f":{port}" if _ else ""
    if rest and not (rest.startswith(":") and rest[1:].isdigit()):
        return None
    if not name or any(c in name for c in "/@ \\"):
        return None
    return name


class HostOriginMiddleware:
    """403 for a ``Host`` header the service does not serve and for a cross-origin browser
    request. ``host_allowed``: :attr:`ApiSettings.host_allowed` (None: any host)."""

    def __init__(self, app, host_allowed: Callable[[str], bool] | None, origins=()):
        self.app = app
        self.host_allowed = host_allowed
        self.origins = frozenset(o.lower().rstrip("/") for o in origins)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = origin = None
        for name, value in scope.get("headers", ()):
            if name == b"host":
                host = value.decode("latin-1")
            elif name == b"origin":
                origin = value.decode("latin-1")
        problem = self._problem(host, origin)
        if problem is not None:
            body = json.dumps({"detail": problem}).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 403,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"content-length", str(len(body)).encode()),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        await self.app(scope, receive, send)

    def _problem(self, host: str | None, origin: str | None) -> str | None:
        if self.host_allowed is not None:
            name = split_host(host) if host is not None else None
            if name is None or not self.host_allowed(name):
                shown = "missing" if host is None else repr(host[:100])
                return (
                    f"Host header {shown} is not served: this service accepts the loopback "
                    "names (localhost, 127.0.0.1, [::1], with any port) and the names given "
                    "with --allowed-host"
                )
        if origin is not None:
            given = origin.strip().lower().rstrip("/")
            own = (
                {f"http://{host.strip().lower()}", f"https://{host.strip().lower()}"}
                if host
                else set()
            )
            if given not in own and given not in self.origins:
                return (
                    f"Origin header {origin[:100]!r} is not this service's origin "
                    f"({'http://' + host if host else 'unknown'}): cross-origin browser "
                    "requests are refused unless the origin is given with --allowed-origin"
                )
        return None


class TokenLimiter:
    """Failed bearer tokens per client address, and the back-off they earn.

    The first ``failures - 1`` failures of an address are plain failures (401); the
    ``failures``-th and every later one starts a back-off of ``backoff_s`` · 2^(n −
    ``failures``) seconds (at most ``backoff_max_s``), during which that address is
    answered 429 whatever its token (its token is not even compared). A correct token
    clears the address; an address without a failure for ``forget_s`` is forgotten. At
    most ``max_addresses`` are tracked (the longest quiet first dropped)."""

    def __init__(
        self,
        failures: int = 5,
        backoff_s: float = 1.0,
        backoff_max_s: float = 300.0,
        forget_s: float = 3600.0,
        max_addresses: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.failures, self.backoff_s, self.backoff_max_s = failures, backoff_s, backoff_max_s
        self.forget_s, self.max_addresses, self.clock = forget_s, max_addresses, clock
        self._lock = threading.Lock()
        # address → [failures, blocked until, last failure]
        self._seen: collections.OrderedDict[str, list] = collections.OrderedDict()

    def blocked(self, address: str) -> float:
        """Seconds the address must still wait (0: it may try)."""
        with self._lock:
            entry = self._seen.get(address)
            if entry is None:
                return 0.0
            now = self.clock()
            if now - entry[2] > self.forget_s:
                del self._seen[address]
                return 0.0
            return max(0.0, entry[1] - now)

    def failed(self, address: str) -> float:
        """Count a failure; returns the back-off it starts (0: none yet)."""
        with self._lock:
            now = self.clock()
            entry = self._seen.pop(address, None)
            if entry is None or now - entry[2] > self.forget_s:
                entry = [0, 0.0, now]
            entry[0] += 1
            entry[2] = now
            wait = 0.0
            if entry[0] >= self.failures:
                wait = min(self.backoff_max_s, self.backoff_s * 2 ** (entry[0] - self.failures))
                entry[1] = now + wait
            self._seen[address] = entry
            while len(self._seen) > self.max_addresses:
                self._seen.popitem(last=False)
            return wait

    def succeeded(self, address: str) -> None:
        with self._lock:
            self._seen.pop(address, None)


def retry_after(seconds: float) -> str:
    """A ``Retry-After`` value: whole seconds, rounded up, at least 1."""
    return str(max(1, math.ceil(seconds)))


def guarded_h11(request_timeout_s: float, max_connections: int) -> type:
    """uvicorn's :class:`H11Protocol` with a request-read timeout and a connection limit.

    The timer runs from the connection's opening, and after a response from the first byte
    of the next request, until the request (headers and body) has arrived whole; on
    expiry the connection gets a 408 and is closed (an idle keep-alive connection is
    uvicorn's ``timeout_keep_alive`` business). A connection opened while
    ``max_connections`` are open gets a 503 and is closed at once."""

    class GuardedH11Protocol(H11Protocol):
        def connection_made(self, transport):
            super().connection_made(transport)
            self._read_timer = None
            if len(self.connections) > max_connections:
                transport.write(
                    _raw_response(
                        503,
                        "Service Unavailable",
                        f"too many open connections (at most {max_connections}); retry later",
                    )
                )
                transport.close()
                return
            self._start_read_timer()

        def _start_read_timer(self):
            if self._read_timer is None:
                self._read_timer = self.loop.call_later(request_timeout_s, self._read_timeout)

        def _stop_read_timer(self):
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def data_received(self, data: bytes) -> None:
            if self.conn.their_state is not h11.DONE:
                self._start_read_timer()
            super().data_received(data)
            if self.conn.their_state in (h11.DONE, h11.MUST_CLOSE, h11.CLOSED, h11.ERROR):
                self._stop_read_timer()

        def connection_lost(self, exc):
            self._stop_read_timer()
            super().connection_lost(exc)

        def _read_timeout(self):
            self._read_timer = None
            if self.transport.is_closing():
                return
            if self.cycle is None or not self.cycle.response_started:
                self.transport.write(
                    _raw_response(
                        408,
                        "Request Timeout",
                        f"the request did not arrive whole within {request_timeout_s:g} s",
                    )
                )
            if self.cycle is not None:
                self.cycle.disconnected = True
                self.cycle.message_event.set()
            self.transport.close()

    return GuardedH11Protocol
