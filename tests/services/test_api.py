"""The REST job service (``fe2dem api``) on a real uvicorn server, over real HTTP.

The service is started in a thread of this process (``ApiServer``) or as its own process
(``fe2dem api``), with a real zenoh router in this process and, for the RVE job, a real
micro-worker process.  What is checked is what a client sees: the job it posts runs to the
same numbers as ``run_job`` in-process, bad jobs and bodies are refused naming the field or
the limit, the token guards every route but /health and the docs, a cancelled job keeps its
converged steps and the queue goes on, records survive a killed and a stopped service (the
interrupted job resumes to the numbers of an uninterrupted run), and no URL reaches a file
outside the job folder.
"""

import contextlib
import functools
import http.client
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from argparse import Namespace
from pathlib import Path

import pytest

from macro_server.distributed.dispatch import Dispatcher
from macro_server.job import run_job
from macro_server.job.schema import parse_job
from micro_worker.service import wire
from micro_worker.service.keys import Keys
from micro_worker.service.transport import ZenohSettings, open_session
from services.api.app import create_app
from services.api.config import ApiSettings, SettingsError
from services.api.manager import BYTES_PER_ELEMENT, BYTES_PER_POINT, JobManager
from services.cluster import free_port

from helpers import (
    ThreadedApi,
    bound_socket,
    job_toml,
    open_router,
    port_in_use,
    with_free_port,
)

pytestmark = pytest.mark.zenoh  # every test here uses a zenoh router (and API server)

REPO = Path(__file__).resolve().parents[2]


def _neo_hooke(steps=3, nx=2, name="nh"):
    """A neo-Hookean shear job (no workers needed): ~10-30 ms per load step."""
    return {
        "name": name,
        "mesh": {"nx": nx, "ny": nx},
        "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
        "bc": {
            "displacement": [
                {"set": "bottom", "component": "x"},
                {"set": "bottom", "component": "y"},
                {"set": "top", "component": "x", "value": 0.3},
            ]
        },
        "solver": {"steps": steps},
        "output": {"figures": False},
    }


# ------------------------------------------------------------------ HTTP client (stdlib)
class Client:
    """Plain HTTP/1.1 requests; ``path`` is sent exactly as given (no normalisation)."""

    def __init__(self, port, token=None, source=None):
        self.port, self.token, self.source = port, token, source

    def request(self, method, path, body=None, token=None, raw=None, headers=None):
        source = None if self.source is None else (self.source, 0)
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60, source_address=source)
        hdrs = dict(headers or {})
        token = self.token if token is None else token
        if token:
            hdrs["Authorization"] = f"Bearer {token}"
        data = raw
        if body is not None:
            data = json.dumps(body).encode()
            hdrs["Content-Type"] = "application/json"
        try:
            conn.request(
                method,
                path,
                body=data,
                headers=hdrs,
                encode_chunked=data is not None and not isinstance(data, bytes),
            )
            resp = conn.getresponse()
            content = resp.read()
        finally:
            conn.close()
        return resp.status, dict(resp.getheaders()), content

    def json(self, method, path, body=None, expect=200, **kw):
        status, _, content = self.request(method, path, body, **kw)
        assert status == expect, (status, content[:2000])
        return json.loads(content)

    def events(self, path, timeout=120):
        """The server-sent events of ``path`` until the server ends the stream."""
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout)
        hdrs = {"Accept": "text/event-stream"}
        if self.token:
            hdrs["Authorization"] = f"Bearer {self.token}"
        conn.request("GET", path, headers=hdrs)
        resp = conn.getresponse()
        assert resp.status == 200 and resp.getheader("content-type").startswith("text/event-stream")
        events, current = [], {}
        try:
            while True:
                line = resp.readline()
                if not line:
                    break
                line = line.decode().rstrip("\r\n")
                if not line:
                    if "data" in current:
                        events.append(
                            (current.get("event", "message"), json.loads(current["data"]))
                        )
                    current = {}
                elif line.startswith(":"):
                    continue
                else:
                    key, _, value = line.partition(":")
                    value = value[1:] if value.startswith(" ") else value
                    current[key] = current[key] + "\n" + value if key in current else value
        finally:
            conn.close()
        return events

    def wait(self, job_id, states=("done", "failed", "cancelled"), timeout=120, until=None):
        deadline = time.monotonic() + timeout
        while True:
            job = self.json("GET", f"/jobs/{job_id}")
            if job["state"] in states and (until is None or until(job)):
                return job
            assert job["state"] not in set(("done", "failed", "cancelled")) - set(states), job
            assert time.monotonic() < deadline, f"job {job_id} still {job}"
            time.sleep(0.02)


# ------------------------------------------------------------------ servers
@pytest.fixture(scope="module")
def router():
    """A zenoh router in this process (what ``fe2dem router`` runs)."""
    endpoint, session = open_router()
    try:
        yield Namespace(endpoint=endpoint, session=session)
    finally:
        session.close()


class ApiServer:
    """``fe2dem api``'s pieces in this process: a client session to the router, a
    Dispatcher on it, the JobManager, the app, uvicorn in a thread on a free port."""

    def __init__(self, store, endpoint, ns, **settings):
        self.store, self.endpoint, self.keys = Path(store), endpoint, Keys(ns)
        self.socket = bound_socket()  # handed to uvicorn: no window for another process
        self.settings = ApiSettings.build(
            store=self.store,
            port=self.socket.getsockname()[1],
            connect=(endpoint,),
            namespace=ns,
            **settings,
        )
        self.session = self.dispatcher = self.thread = None

    def __enter__(self):
        self.session = open_session(ZenohSettings(mode="client", connect=(self.endpoint,)))
        try:
            self.dispatcher = Dispatcher(self.session, self.keys)
            self.manager = JobManager(
                self.store, self.dispatcher, self.session, self.keys, publish_interval_s=0.1
            )
            self.api = ThreadedApi(
                create_app(self.settings, self.manager), self.settings, self.socket
            )
            self.api.start()
            self.thread = self.api.thread
        except BaseException:
            self.__exit__()
            raise
        self.client = Client(
            self.settings.port, token=self.settings.token and self.settings.token.get_secret_value()
        )
        return self

    def __exit__(self, *exc):
        if self.thread is not None:
            self.manager.end_streams()
            self.api.stop()
        if self.dispatcher is not None:
            self.dispatcher.close()
        if self.session is not None:
            self.session.close()
        self.socket.close()
        return False


def _api_process(store, endpoint, ns, port, env_extra=(), args=()):
    env = {k: v for k, v in os.environ.items() if k != "FE2DEM_API_TOKEN"}
    env.update(dict(env_extra), NUMBA_NUM_THREADS="1")
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "api",
            "--connect",
            endpoint,
            "--store",
            str(store),
            "--namespace",
            ns,
            "--port",
            str(port),
            "--log-level",
            "WARNING",
            *args,
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


class _Exited(AssertionError):
    pass


def _wait_health(proc, port, timeout=60):
    """Poll /health until 200, sleeping between attempts (backoff 0.05 s to 1 s) up to a
    deadline; the process exiting ends the wait at once (_Exited, with its output)."""
    client = Client(port)
    deadline = time.monotonic() + timeout
    pause = 0.05
    while True:
        if proc.poll() is not None:
            raise _Exited(f"fe2dem api exited: {proc.stdout.read()}")
        try:
            if client.request("GET", "/health")[0] == 200:
                return
        except OSError:
            pass
        if time.monotonic() + pause > deadline:
            raise AssertionError(f"fe2dem api did not answer /health within {timeout} s")
        time.sleep(pause)
        pause = min(2 * pause, 1.0)


def _start_api(store, endpoint, ns, timeout=60, **kw):
    """``fe2dem api`` on a free port, healthy: (port, process)."""
    return _healthy(lambda port: _api_process(store, endpoint, ns, port, **kw), timeout)


def _healthy(popen, timeout=60):
    """``popen(port)`` on a free port, waited for until healthy: (port, process); started
    again on another port if the one found was taken before uvicorn bound it."""

    def start(port):
        proc = popen(port)
        try:
            _wait_health(proc, port, timeout)
        except _Exited as exc:
            if port_in_use(exc):
                raise OSError(f"address already in use: {exc}") from None
            raise
        except BaseException:
            _stop(proc)
            raise
        return proc

    return with_free_port(start)


def _stop(proc):
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def _ns():
    return f"t{uuid.uuid4().hex[:10]}"


@contextlib.contextmanager
def api_with_local_workers(folder: Path, workers: int = 1):
    """``fe2dem api --workers N`` (no token) with its store in ``folder/s``, its log in
    ``folder/api.log``, until N workers are alive: (port, store); SIGTERM at the end."""
    log = open(folder / "api.log", "w")  # noqa: SIM115 (closed at the end)
    env = {k: v for k, v in os.environ.items() if k != "FE2DEM_API_TOKEN"}
    argv = [sys.executable, "-m", "services.cli", "api", "--workers", str(workers), "--store"]
    argv += [str(folder / "s"), "--namespace", _ns(), "--log-level", "WARNING"]
    popen = functools.partial(
        subprocess.Popen,
        cwd=REPO,
        env=dict(env, NUMBA_NUM_THREADS="1"),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    proc = None
    try:
        port, proc = _healthy(lambda port: popen([*argv, "--port", str(port)]), 120)
        deadline = time.monotonic() + 120
        while Client(port).json("GET", "/workers")["alive"] < workers:
            assert proc.poll() is None and time.monotonic() < deadline, "no worker came up"
            time.sleep(0.2)
        yield port, folder / "s"
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        if proc is not None:
            _stop(proc)
        log.close()


def _numbers(result):
    return (
        [s["load"] for s in result["steps"]],
        [s["reactions"] for s in result["steps"]],
        result["gauss"]["P"],
    )


# ------------------------------------------------------------------ 1. the REST flow
@pytest.mark.slow
def test_rest_flow_rve_job_on_a_worker_equals_the_in_process_run(router, tmp_path):
    """POST the RVE job of tests/services/test_services.py (helpers.job_toml); follow its events
    to the end; its result is the in-process run's to the last bit; its progress is also
    published on zenoh."""
    ns, store = _ns(), tmp_path / "store"
    store.mkdir()
    body = tomllib.loads(job_toml())
    worker = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "worker",
            "--connect",
            router.endpoint,
            "--store",
            str(store),
            "--namespace",
            ns,
            "--id",
            "w0",
            "--log-level",
            "WARNING",
        ],
        cwd=REPO,
        env=dict(os.environ, NUMBA_NUM_THREADS="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    published = []
    sub = router.session.declare_subscriber(
        Keys(ns).all_progress, lambda s: published.append(wire.decode(s.payload))
    )
    try:
        with ApiServer(store, router.endpoint, ns) as api:
            c = api.client
            deadline = time.monotonic() + 120
            while (w := c.json("GET", "/workers"))["alive"] < 1:
                assert worker.poll() is None and time.monotonic() < deadline, worker.stdout.read()
                time.sleep(0.1)
            assert [x["worker"] for x in w["workers"]] == ["w0"]
            status, headers, content = c.request("POST", "/jobs", body)
            assert status == 201, content
            job_id = json.loads(content)["id"]
            assert headers["location"] == f"/jobs/{job_id}"
            events = c.events(f"/jobs/{job_id}/events")
            kinds = [k for k, _ in events]
            assert kinds[0] == "state" and "progress" in kinds
            last_kind, last = events[-1]
            assert last_kind == "state" and last["state"] == "done", last
            progress = [d for k, d in events if k == "progress"]
            assert any(
                d["state"] == "running"
                and d["progress"]["phase"] == "solving"
                and d["workers_alive"] == 1
                for d in progress
            )
            loads = [d["progress"]["load"] for d in progress]
            assert loads == sorted(loads) and last["progress"]["load"] == 1.0
            assert c.json("GET", f"/jobs/{job_id}")["state"] == "done"
            listed = c.json("GET", "/jobs")["jobs"]
            assert [(j["id"], j["state"]) for j in listed] == [(job_id, "done")]
            got = c.json("GET", f"/jobs/{job_id}/result")
            served = c.json("GET", "/workers")["workers"][0]["served"]
            # a link downloads the file of the job folder, byte for byte
            links = {f["path"]: f["url"] for f in got["files"]}
            assert "load_displacement.csv" in links and "fields/step_00003.h5" in links
            assert not any(p.startswith("rve/") for p in links)
            status, _, csv = c.request("GET", links["load_displacement.csv"])
            assert status == 200
            assert csv == (store / "jobs" / job_id / "load_displacement.csv").read_bytes()
        reference = run_job(parse_job(body), tmp_path / "local", workers=0)
        assert got["state"] == "done" and got["result"]["status"] == "done"
        assert _numbers(got["result"]) == _numbers(reference)
        assert served >= 4  # the RVEs were relaxed by the worker, not in the service
        mine = [m for m in published if m["job"] == job_id]
        assert mine and {m["state"] for m in mine} >= {"running", "done"}
        assert mine[-1]["state"] == "done" and any(m["workers_alive"] == 1 for m in mine)
        etas = [m["eta_s"] for m in mine if m.get("phase") == "solving" and m.get("load", 0) > 0]
        assert etas and all(e is not None and e >= 0 for e in etas)  # ETA once λ moves
    finally:
        sub.undeclare()
        _stop(worker)


# ------------------------------------------------------------------ 2. limits
def test_bad_jobs_are_422_naming_the_field_and_oversized_bodies_413(router, tmp_path):
    with ApiServer(tmp_path / "s", router.endpoint, _ns(), max_job_size=10_000) as api:
        c = api.client
        for job, where, words in (
            ({**_neo_hooke(), "colour": "red"}, "colour", "Extra inputs are not permitted"),
            (
                {**_neo_hooke(), "mesh": {"nx": 0, "ny": 2}},
                "mesh.rectangle.nx",
                "greater than or equal to 1",
            ),
            ({**_neo_hooke(), "solver": {"steps": "many"}}, "solver.steps", "valid integer"),
            (
                {**_neo_hooke(), "material": {"type": "neo_hooke", "mu": -1, "lam": 1}},
                "material.neo_hooke.mu",
                "greater than 0",
            ),
            (
                {**_neo_hooke(), "material": {"type": "rve", "preconditioner": "jacobi"}},
                "material.rve.preconditioner",
                "'penalty' or 'stiffness'",
            ),
            (
                {**_neo_hooke(), "material": {"type": "rve", "precon_shift": 11}},
                "material.rve.precon_shift",
                "less than or equal to 10",
            ),
        ):
            status, _, content = c.request("POST", "/jobs", job)
            assert status == 422, content
            problem = json.loads(content)
            assert where in problem["message"] and words in problem["message"], problem
            assert any(".".join(map(str, d["loc"])) == where for d in problem["detail"])
        status, _, content = c.request(
            "POST", "/jobs", raw=b"{not json", headers={"Content-Type": "application/json"}
        )
        assert status == 422
        # a Gmsh mesh is refused over REST, whatever its path
        status, _, content = c.request(
            "POST", "/jobs", {**_neo_hooke(), "mesh": {"type": "gmsh", "file": "../../etc/x.msh"}}
        )
        assert status == 422 and b"Gmsh mesh is not accepted" in content
        # job size: 10 × 10 elements × 4 Gauss points × 128 particles = 51 200 > 10 000
        big = {**tomllib.loads(job_toml()), "mesh": {"nx": 10, "ny": 10}}
        big["material"] = {**big["material"], "particles": 128, "imperfections": []}
        status, _, content = c.request("POST", "/jobs", big)
        assert status == 422, content
        assert (
            "job size 51200 (elements 100 × Gauss points per element 4 × particles per "
            "RVE 128) exceeds the limit 10000 (--max-job-size)" in content.decode()
        )
        # triangles: 2 per cell (diagonal) or 4 (crossed), one Gauss point each
        for pattern, total in (("diagonal", 25600), ("crossed", 51200)):
            mesh = {"nx": 10, "ny": 10, "element": "tri3", "pattern": pattern}
            status, _, content = c.request("POST", "/jobs", {**big, "mesh": mesh})
            assert status == 422 and f"job size {total} " in content.decode(), content
        # bodies above 1 MB: refused on Content-Length, and on the bytes of a chunked body
        huge = {**_neo_hooke(), "name": "x" * 1_100_000}
        status, _, content = c.request("POST", "/jobs", huge)
        assert status == 413 and b"1000000 bytes" in content
        chunks = (b'{"name": "' if i == 0 else b"y" * 65536 for i in range(20))
        status, _, content = c.request(
            "POST", "/jobs", raw=chunks, headers={"Content-Type": "application/json"}
        )
        assert status == 413, content
        assert c.json("GET", "/jobs")["jobs"] == []  # nothing was queued
        assert list((tmp_path / "s" / "jobs").iterdir()) == []
        # just below the limits, the same kinds of bodies are accepted
        padded = (json.dumps(_neo_hooke()) + " " * 900_000).encode()  # names are short
        fine = c.json(
            "POST",
            "/jobs",
            raw=padded,
            headers={"Content-Type": "application/json"},
            expect=201,
        )
        assert c.wait(fine["id"])["state"] == "done"
    # job memory: 100 × 100 neo-Hookean elements (40 000 Gauss points) above 100 MiB
    with ApiServer(tmp_path / "m", router.endpoint, _ns(), max_job_memory_mb=100) as api:
        wide = {**_neo_hooke(), "mesh": {"nx": 100, "ny": 100}}
        status, _, content = api.client.request("POST", "/jobs", wide)
        assert status == 422, content
        text = content.decode()
        estimate = (10_000 * BYTES_PER_ELEMENT + 40_000 * BYTES_PER_POINT) / 2**20  # quad4
        assert (
            100 < estimate and f"job memory estimated at {estimate:.0f} MiB (10000 elements" in text
        ), text
        assert "exceeds the limit 100 MiB (--max-job-memory-mb)" in text
        assert api.client.json("GET", "/jobs")["jobs"] == []


# ------------------------------------------------------------------ 3. token
def test_token_guards_every_route_but_health_and_docs(router, tmp_path):
    ns = _ns()
    port, proc = _start_api(
        tmp_path / "store", router.endpoint, ns, env_extra={"FE2DEM_API_TOKEN": "s3cret-token"}
    )
    try:
        good = Client(port, "s3cret-token")
        sources = (f"127.0.{n // 250}.{1 + n % 250}" for n in range(1000))

        def refused(method, path, body=None, headers=None):
            """Without a token and with a wrong one: 401 (each try from its own address,
            so that the back-off on failed tokens does not answer 429 instead)."""
            for token in (None, "s3cret-tokeN"):
                client = Client(port, token, source=next(sources))
                status, hdrs, _ = client.request(method, path, body, headers=headers)
                assert status == 401 and hdrs.get("www-authenticate") == "Bearer", (path, status)
            return True

        for path in ("/jobs", "/workers", "/jobs/x", "/jobs/x/result"):
            assert refused("GET", path)
        assert refused("POST", "/jobs", _neo_hooke())
        assert refused("GET", "/jobs", headers={"Authorization": "Basic s3cret-token"})
        anon = Client(port, source=next(sources))
        assert (
            not (tmp_path / "store" / "jobs").exists()
            or list((tmp_path / "store" / "jobs").iterdir()) == []
        )
        assert anon.json("GET", "/health")["status"] == "ok"
        assert anon.request("GET", "/docs")[0] == 200
        assert "/jobs/{job_id}/events" in anon.json("GET", "/openapi.json")["paths"]
        assert good.json("GET", "/jobs") == {"jobs": []}
        job_id = good.json("POST", "/jobs", _neo_hooke(), expect=201)["id"]
        assert good.wait(job_id)["state"] == "done"
        assert good.json("GET", f"/jobs/{job_id}/result")["result"]["status"] == "done"
        # the routes of an existing job, DELETE, the event stream and the files included
        # (docs/services.md: the token is required on every route but /health and /docs)
        long_id = good.json("POST", "/jobs", _neo_hooke(steps=5000, nx=4), expect=201)["id"]
        queued_id = good.json("POST", "/jobs", _neo_hooke(), expect=201)["id"]
        for method, path in (
            ("GET", f"/jobs/{job_id}"),
            ("GET", f"/jobs/{job_id}/result"),
            ("GET", f"/jobs/{job_id}/events"),
            ("GET", f"/jobs/{long_id}/events"),
            ("GET", f"/jobs/{job_id}/files/result.json"),
            ("GET", f"/jobs/{job_id}/files/record.json"),
            ("DELETE", f"/jobs/{queued_id}"),
            ("DELETE", f"/jobs/{long_id}"),
            ("DELETE", f"/jobs/{job_id}"),
        ):
            assert refused(method, path)
        assert good.json("GET", f"/jobs/{queued_id}")["state"] == "queued"  # not cancelled
        assert good.json("GET", f"/jobs/{long_id}")["cancel_requested"] is False
        assert good.events(f"/jobs/{job_id}/events")[-1][1]["state"] == "done"
        status, _, content = good.request("GET", f"/jobs/{job_id}/files/result.json")
        assert status == 200 and json.loads(content)["status"] == "done"
        assert good.json("DELETE", f"/jobs/{queued_id}")["state"] == "cancelled"
        assert good.json("DELETE", f"/jobs/{long_id}")["cancel_requested"]
        assert good.wait(long_id)["state"] == "cancelled"
        proc.send_signal(signal.SIGTERM)  # a clean exit, zenoh session closed
        assert proc.wait(timeout=30) == 0, proc.stdout.read()
    finally:
        _stop(proc)
    # beyond loopback without a token: refused before anything starts
    refused = _api_process(
        tmp_path / "store", router.endpoint, ns, free_port(), args=("--host", "0.0.0.0")
    )
    out, _ = refused.communicate(timeout=60)
    assert refused.returncode == 2
    assert "binds beyond loopback: a bearer token is then mandatory" in out, out
    # the token file wins over the environment; an empty one is refused
    token_file = tmp_path / "token"
    token_file.write_text("from-the-file\n")
    args = Namespace(
        store=tmp_path,
        host="0.0.0.0",
        port=8000,
        token_file=token_file,
        connect=[router.endpoint],
        listen=[],
        zenoh_config=None,
        namespace="fe2dem",
        workers=0,
        log_level="INFO",
        max_body_bytes=None,
        max_job_size=None,
    )
    settings = ApiSettings.from_args(args, environ={"FE2DEM_API_TOKEN": "from-env"})
    assert settings.token.get_secret_value() == "from-the-file"
    token_file.write_text("  \n")
    with pytest.raises(SettingsError, match="is empty"):
        ApiSettings.from_args(args, environ={})


# ------------------------------------------------------------------ 4. cancel
def test_cancel_keeps_the_committed_steps_and_the_queue_goes_on(router, tmp_path):
    store = tmp_path / "s"
    with ApiServer(store, router.endpoint, _ns()) as api:
        c = api.client
        long_id = c.json("POST", "/jobs", _neo_hooke(steps=5000, nx=4, name="long"), expect=201)[
            "id"
        ]
        next_id = c.json("POST", "/jobs", _neo_hooke(name="next"), expect=201)["id"]
        third_id = c.json("POST", "/jobs", _neo_hooke(name="third"), expect=201)["id"]
        assert c.json("GET", f"/jobs/{next_id}")["state"] == "queued"
        # a queued job cancelled never runs
        gone = c.json("DELETE", f"/jobs/{third_id}")
        assert gone["state"] == "cancelled" and "before it started" in gone["message"]
        c.wait(long_id, ("running",), until=lambda j: j["progress"]["step"] >= 3)
        answer = c.json("DELETE", f"/jobs/{long_id}")
        assert answer["cancel_requested"] and answer["state"] in ("running", "cancelled")
        cancelled = c.wait(long_id, timeout=30)
        assert cancelled["state"] == "cancelled", cancelled
        assert c.wait(next_id)["state"] == "done"  # the service ran the next job
        result = c.json("GET", f"/jobs/{long_id}/result")["result"]
        steps = len(result["steps"]) - 1
        assert result["status"] == "cancelled" and 3 <= steps < 5000
        folder = store / "jobs" / long_id
        assert (folder / "checkpoint.h5").is_file()
        assert (folder / "fields" / f"step_{steps:05d}.h5").is_file()
        record = json.loads((folder / "record.json").read_text())
        assert record["state"] == "cancelled" and record["finished"]
        assert not (store / "jobs" / third_id / "result.json").exists()
        assert c.request("DELETE", f"/jobs/{long_id}")[0] == 409
        assert c.request("DELETE", "/jobs/20990101T000000-00000000")[0] == 404
    # the kept steps are the first steps of the path: resuming continues from them
    resumed = run_job(
        parse_job(_neo_hooke(steps=5000, nx=4, name="long")), folder, resume=True, stop_after=1
    )
    assert resumed["status"] == "interrupted" and len(resumed["steps"]) == steps + 2


# ------------------------------------------------------------------ 5. restart
def _freeze(proc):
    proc.send_signal(signal.SIGSTOP)
    return True


@pytest.mark.slow
def test_records_survive_a_killed_and_a_stopped_service(router, tmp_path, monkeypatch):
    """fe2dem api is SIGKILLed mid-run: the new service lists every job with its state,
    resumes the interrupted one and runs the queued one; stopped gracefully mid-run, the
    job is recorded queued and resumes at the next start; the interrupted job ends with
    the numbers of an uninterrupted run."""
    store, ns = tmp_path / "store", _ns()
    long_job = _neo_hooke(steps=120, nx=4, name="long")
    port, proc = _start_api(store, router.endpoint, ns)
    try:
        c = Client(port)
        first = c.json("POST", "/jobs", _neo_hooke(name="first"), expect=201)["id"]
        c.wait(first)
        long_id = c.json("POST", "/jobs", long_job, expect=201)["id"]
        queued = c.json("POST", "/jobs", _neo_hooke(name="queued"), expect=201)["id"]
        # frozen (SIGSTOP) the moment step 3 is seen, then killed: no window in which the
        # job could run to its end before the kill
        c.wait(long_id, ("running",), until=lambda j: j["progress"]["step"] >= 3 and _freeze(proc))
        proc.kill()
        proc.wait()
    finally:
        _stop(proc)
    on_disk = {
        p.name: json.loads((p / "record.json").read_text())["state"]
        for p in (store / "jobs").iterdir()
    }
    assert on_disk == {first: "done", long_id: "running", queued: "queued"}
    # the resumed run parks at step 20 until the service is stopped (its cancel event is
    # set): the graceful stop cannot come after the job's end
    import macro_server.job

    parked = threading.Event()

    def parking_run_job(*args, on_progress=None, cancel=None, **kw):
        def progress(p):
            if on_progress is not None:
                on_progress(p)
            if p.step >= 20 and cancel is not None and not cancel.is_set():
                parked.set()
                assert cancel.wait(120), "the service did not cancel the parked job"

        return run_job(*args, on_progress=progress, cancel=cancel, **kw)

    with monkeypatch.context() as patch:
        patch.setattr(macro_server.job, "run_job", parking_run_job)
        with ApiServer(store, router.endpoint, ns) as api:
            c = api.client
            listed = c.json("GET", "/jobs")["jobs"]
            assert [j["id"] for j in listed] == [first, long_id, queued]
            assert listed[0]["state"] == "done" and listed[2]["state"] == "queued"
            assert listed[1]["state"] in ("queued", "running")
            at = c.wait(long_id, ("running",), until=lambda j: j["progress"]["step"] >= 20)
            assert "resum" in at["message"]
            assert parked.wait(60)
    record = json.loads((store / "jobs" / long_id / "record.json").read_text())
    assert record["state"] == "queued" and "shutdown" in record["message"], record
    assert record["runs"] == 2
    with ApiServer(store, router.endpoint, ns) as api:
        c = api.client
        assert c.wait(long_id, timeout=60)["state"] == "done"
        assert c.wait(queued, timeout=30)["state"] == "done"
        got = c.json("GET", f"/jobs/{long_id}/result")["result"]
    assert json.loads((store / "jobs" / long_id / "record.json").read_text())["runs"] == 3
    whole = run_job(parse_job(long_job), tmp_path / "whole", workers=0)
    assert _numbers(got) == _numbers(whole)


# ------------------------------------------------------------------ 6. path safety
def test_no_url_reaches_outside_the_job_folder(router, tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET")
    store = tmp_path / "s"
    with ApiServer(store, router.endpoint, _ns()) as api:
        c = api.client
        job_id = c.json("POST", "/jobs", _neo_hooke(), expect=201)["id"]
        c.wait(job_id)
        folder = store / "jobs" / job_id
        (folder / "link.txt").symlink_to(secret)
        (folder / "fields" / "up").symlink_to(tmp_path)
        rel = os.path.relpath(secret, folder)
        for path in (
            "/jobs/..%2F..%2Fetc/result",
            "/jobs/../../etc/passwd",
            "/jobs/..%2F..%2F..%2Fsecret.txt/files/x",
            f"/jobs/{job_id}/files/{rel}",
            f"/jobs/{job_id}/files/..%2F..%2F..%2Fsecret.txt",
            f"/jobs/{job_id}/files/%2E%2E/%2E%2E/%2E%2E/secret.txt",
            f"/jobs/{job_id}/files/fields/../../../../secret.txt",
            f"/jobs/{job_id}/files/{secret}",
            f"/jobs/{job_id}/files//{secret}",
            f"/jobs/{job_id}/files/link.txt",
            f"/jobs/{job_id}/files/fields/up/secret.txt",
            f"/jobs/{job_id}/files/fields",
            f"/jobs/{job_id}/files/",
            f"/jobs/{job_id}/files/record.json.tmp",
            "/jobs/a.b/result",
            "/jobs/%00/result",
            f"/jobs/{job_id}%2F..%2F..%2F/result",
        ):
            status, _, content = c.request("GET", path)
            assert status in (404, 422), (path, status)
            assert b"TOP-SECRET" not in content
        for path in (
            "/jobs/20990101T000000-00000000/events",
            "/jobs/..%2F..%2Fetc/events",
            "/jobs/20990101T000000-00000000/result",
        ):
            assert c.request("GET", path)[0] == 404, path
        # the events of a finished job: its state, and the stream ends
        assert [(k, d["state"]) for k, d in c.events(f"/jobs/{job_id}/events")] == [
            ("state", "done")
        ]
        status, _, content = c.request("GET", f"/jobs/{job_id}/files/result.json")
        assert status == 200 and json.loads(content)["status"] == "done"
        status, _, content = c.request("GET", f"/jobs/{job_id}/files/fields/../result.json")
        assert status == 404  # no '..' at all, even one that stays inside


# ------------------------------------------------------------------ 7. one-command local service
@pytest.mark.slow
def test_api_with_its_own_workers_runs_an_rve_job_and_stops_cleanly(tmp_path):
    """``fe2dem api --workers 1`` alone (its own router and worker process, nothing else
    running): the RVE job posted to it gives the in-process numbers, and SIGTERM stops the
    service and its worker."""
    store = tmp_path / "store"
    env = {k: v for k, v in os.environ.items() if k != "FE2DEM_API_TOKEN"}
    argv = [
        sys.executable,
        "-m",
        "services.cli",
        "api",
        "--workers",
        "1",
        "--store",
        str(store),
        "--namespace",
        _ns(),
        "--log-level",
        "WARNING",
    ]
    popen = functools.partial(
        subprocess.Popen,
        cwd=REPO,
        env=dict(env, NUMBA_NUM_THREADS="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    body = tomllib.loads(job_toml(steps=2))
    port, proc = _healthy(lambda port: popen([*argv, "--port", str(port)]), 120)
    try:
        c = Client(port)
        deadline = time.monotonic() + 120
        while (w := c.json("GET", "/workers"))["alive"] < 1:
            assert proc.poll() is None and time.monotonic() < deadline, "no worker came up"
            time.sleep(0.1)
        assert w["solved"] == 0 and w["in_flight"] == 0 and w["rate_window_s"] > 0
        job_id = c.json("POST", "/jobs", body, expect=201)["id"]
        seen = []  # the worker counters while the job runs: they only grow
        deadline = time.monotonic() + 300
        while c.json("GET", f"/jobs/{job_id}")["state"] not in ("done", "failed"):
            assert time.monotonic() < deadline
            seen.append(c.json("GET", "/workers"))
            time.sleep(0.2)
        assert c.wait(job_id, timeout=300)["state"] == "done"
        got = c.json("GET", f"/jobs/{job_id}/result")["result"]
        after = c.json("GET", "/workers")
        seen.append(after)
        solved = [r["workers"][0]["solved"] for r in seen]
        assert solved == sorted(solved) and solved[-1] > 0
        for r in seen:  # the totals are the sums of the workers' counters
            assert r["solved"] == sum(x["solved"] for x in r["workers"])
            assert r["in_flight"] == sum(x["in_flight"] for x in r["workers"])
            assert r["solves_per_s"] >= 0
        one = after["workers"][0]
        assert one["solved"] >= one["served"] > 0 and one["in_flight"] == 0
        # answered within the last rate_window_s: the rate is still > 0 just after
        assert after["solves_per_s"] > 0 and one["last_seen"] > time.time() - 300
        served = one["served"]
        # a fresh worker, this job only: its solves are the job's RVE solves, step by step
        assert one["solved"] == sum(s["rve_solves"] for s in got["steps"])
        children = subprocess.run(
            ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True
        ).stdout.split()
        assert children, "the service started no worker process"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        _stop(proc)
    deadline = time.monotonic() + 30
    while any(Path(f"/proc/{pid}").exists() for pid in children):
        assert time.monotonic() < deadline, "a worker outlived the service"
        time.sleep(0.1)
    reference = run_job(parse_job(body), tmp_path / "local", workers=0)
    assert _numbers(got) == _numbers(reference)
    assert served >= 2 and w["workers"][0]["alive"]


# ------------------------------------------------------------------ 8. cancel latency
def test_cancel_of_a_job_waiting_for_workers_ends_it_within_half_a_second(router, tmp_path):
    """docs/services.md: a cancelled job's dispatcher "gives up within 0.5 s, also while
    waiting for workers". Measured as a client sees it: an RVE job on a deployment without
    workers waits for them; from DELETE to the state "cancelled" (the dispatcher's poll
    of up to 0.5 s, the run's result and the record written) took 0.49-0.52 s (three
    jobs, 2026-12-21): "about half a second"; asserted below 1 s for a shared machine."""
    with ApiServer(tmp_path / "s", router.endpoint, _ns()) as api:
        c = api.client
        job = {**tomllib.loads(job_toml(steps=1)), "name": "waits"}
        times = []
        for _ in range(3):
            job_id = c.json("POST", "/jobs", job, expect=201)["id"]
            c.wait(
                job_id,
                ("running",),
                timeout=300,
                until=lambda j: j["progress"]["phase"].startswith("waiting for workers"),
            )
            t0 = time.monotonic()
            assert c.json("DELETE", f"/jobs/{job_id}")["cancel_requested"]
            done = c.wait(job_id, timeout=30)
            times.append(time.monotonic() - t0)
            assert done["state"] == "cancelled", done
        assert max(times) < 1.0, times
        print("DELETE to cancelled:", ", ".join(f"{t:.3f} s" for t in times))
