"""Processes of a deployment: the zenoh router, micro workers, and the embedded local one.

``fe2dem router``  — a zenoh session in router mode (no ``zenohd`` binary is installable from
the package registries; a Python router serves), listening on the given endpoints.
``fe2dem worker``  — :func:`micro_worker.service.worker.serve` until SIGTERM/SIGINT.
:class:`LocalDeployment` — what ``fe2dem run JOB --workers N`` starts: a router in this
process on a free loopback port, N worker processes connected to it, and a
:class:`macro_server.distributed.dispatch.Dispatcher` on the router's session — the real
architecture, on one machine.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from micro_worker.service.keys import Keys
from micro_worker.service.transport import ZenohSettings, open_session

log = logging.getLogger("fe2dem.cluster")


def stop_on_signals() -> threading.Event:
    """An event set by SIGTERM or SIGINT (the process then winds down cleanly)."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def run_router(settings: ZenohSettings, stop: threading.Event, on_ready=None) -> None:
    with open_session(settings):
        log.info("router listening on %s", ", ".join(settings.listen) or "zenoh's default")
        if on_ready is not None:
            on_ready()
        while not stop.wait(0.5):
            pass


def free_port() -> int:
    """A loopback TCP port free at this moment (it is released again: see
    :func:`with_free_port` for binding it without a race)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_in_use(exc) -> bool:
    """``exc`` (or a process's output) says the address was taken: the OS's EADDRINUSE, as
    Python's OSError words it (``[Errno 98] Address already in use``) or as zenoh's
    ``ZError`` does (``... Address already in use (os error 98) ...``)."""
    text = str(exc).lower()
    return "address already in use" in text or "errno 98" in text or "os error 98" in text


def with_free_port(start, attempts: int = 5):
    """``(port, start(port))`` on a free loopback port.

    :func:`free_port` releases the port it found before ``start`` binds it, so another
    process may take it in between (zenoh cannot listen on port 0 and report the port it
    got); ``start`` is then called again with another port when it fails with "address
    already in use" (:func:`port_in_use`), up to ``attempts`` times. Other errors pass.
    """
    for attempt in range(attempts):
        port = free_port()
        try:
            return port, start(port)
        except Exception as exc:
            if attempt == attempts - 1 or not port_in_use(exc):
                raise
            log.info("port %d was taken before it could be bound; trying another", port)
    raise AssertionError("unreachable")


def open_local_router(host: str = "127.0.0.1") -> tuple[str, object]:
    """A zenoh router session in this process listening on a free TCP port of ``host``:
    ``(endpoint, session)`` (:func:`with_free_port`)."""

    def start(port):
        endpoint = f"tcp/{host}:{port}"
        return endpoint, open_session(ZenohSettings(mode="router", listen=(endpoint,)))

    return with_free_port(start)[1]


def warm_numba_cache() -> None:
    """Compile the relaxation kernels once (numba's on-disk cache) before workers start, so
    that N workers do not each compile them at the same time."""
    import numpy as np

    from micro_worker.dem.packing import generate_packing
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams, relax

    state, _ = generate_packing(16, 0.5, 0.7, pressure=100.0, seed=0)
    relax(
        state,
        np.array([[1.0, 1e-4], [0.0, 1.0]]),
        RelaxParams(contact=LinearCoulomb(), max_iter=2000),
    )


class LocalDeployment:
    """Router (in this process) + ``workers`` worker processes + a dispatcher, on loopback.

    root : the store root the workers serve;  namespace : key namespace (default: a fresh
    one, so that concurrent deployments on one router cannot meet);  start_timeout_s : how
    long to wait for every worker's liveliness token.
    """

    def __init__(
        self,
        workers: int,
        root,
        namespace: str | None = None,
        dispatch_settings=None,
        start_timeout_s: float = 180.0,
        quiet: bool = True,
    ):
        if workers < 1:
            raise ValueError(f"workers = {workers}: a local deployment needs at least 1")
        self.n_workers = workers
        self.root = Path(root).resolve()
        self.keys = Keys(namespace or f"fe2dem-{uuid.uuid4().hex[:8]}")
        self.dispatch_settings = dispatch_settings
        self.start_timeout_s = start_timeout_s
        self.quiet = quiet
        self.endpoint = None
        self.session = None
        self.dispatcher = None
        self.processes: list[subprocess.Popen] = []

    def worker_command(self, index: int) -> list[str]:
        return [
            sys.executable,
            "-m",
            "services.cli",
            "worker",
            "--connect",
            self.endpoint,
            "--store",
            str(self.root),
            "--namespace",
            self.keys.ns,
            "--id",
            f"local-{index}-{os.getpid()}",
            "--parent-pid",
            str(os.getpid()),
        ]

    def start_worker(self, index: int) -> subprocess.Popen:
        env = dict(
            os.environ,
            NUMBA_NUM_THREADS="1",
            OMP_NUM_THREADS="1",
            OPENBLAS_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
        )
        out = subprocess.DEVNULL if self.quiet else None
        proc = subprocess.Popen(self.worker_command(index), env=env, stdout=out, stderr=out)
        self.processes.append(proc)
        return proc

    def __enter__(self):
        from macro_server.distributed.dispatch import Dispatcher, DispatchSettings

        self.root.mkdir(parents=True, exist_ok=True)
        self.endpoint, self.session = open_local_router()
        try:
            self.dispatcher = Dispatcher(
                self.session, self.keys, self.dispatch_settings or DispatchSettings()
            )
            warm_numba_cache()
            for i in range(self.n_workers):
                self.start_worker(i)
            deadline = time.monotonic() + self.start_timeout_s
            while len(self.dispatcher.alive()) < self.n_workers:
                dead = [p.args[-1] for p in self.processes if p.poll() is not None]
                if dead:
                    raise RuntimeError(f"worker process(es) {dead} exited at start-up")
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"{len(self.dispatcher.alive())} of {self.n_workers} "
                        f"workers up after {self.start_timeout_s:.0f} s"
                    )
                self.dispatcher.wait_for_workers(self.n_workers, 0.5)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        for proc in self.processes:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.processes:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self.dispatcher is not None:
            self.dispatcher.close()
        if self.session is not None:
            self.session.close()
        return False
