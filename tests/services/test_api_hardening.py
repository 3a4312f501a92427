"""Defects of the REST job service (issue 13, items 1, 7, 8, 9), each reproduced over real
HTTP on a real uvicorn server in a thread of this process (no zenoh: the manager has no
dispatcher, and only neo-Hookean jobs run).

What a client must see: a bad request is refused naming the field, header or path and the
admissible values, never a bare-text 5xx, and it never breaks the service for the other
clients; after a failed store write the state in memory is the state on disk.
"""

import collections
import errno
import http.client
import json
import os
import socket
import subprocess
import time
from pathlib import Path

import pytest
from test_api import Client, _neo_hooke

import micro_worker.files
from macro_server.job.schema import JobError, parse_job
from services.api.app import create_app
from services.api.config import ApiSettings, SettingsError
from services.api.manager import JobManager
from services.cli import build_parser

from helpers import ThreadedApi, bound_socket


class LocalApi:
    """``fe2dem api``'s application and uvicorn configuration (``serve.uvicorn_config``) in
    a thread, on a socket bound here; the manager has no dispatcher."""

    def __init__(self, store, **settings):
        self.store = Path(store)
        self.socket = bound_socket()
        self.port = self.socket.getsockname()[1]
        settings.setdefault("connect", ("tcp/127.0.0.1:7447",))  # never opened
        self.settings = ApiSettings.build(store=self.store, port=self.port, **settings)
        self.thread = None

    def __enter__(self):
        self.manager = JobManager(self.store, publish_interval_s=0.05)
        self.api = ThreadedApi(create_app(self.settings, self.manager), self.settings, self.socket)
        self.api.start()
        self.thread = self.api.thread
        token = self.settings.token
        self.client = Client(self.port, token=token and token.get_secret_value())
        return self

    def __exit__(self, *exc):
        if self.thread is not None:
            self.manager.end_streams()
            self.api.stop()
        self.socket.close()
        return False


def _problem(content) -> dict:
    """A JSON error body (never bare text)."""
    body = json.loads(content)
    assert isinstance(body, dict) and "detail" in body, body
    return body


def _record(store, job_id) -> dict:
    return json.loads((Path(store) / "jobs" / job_id / "record.json").read_text())


# ------------------------------------------------------------------ item 1: job names
BAD_NAMES = (
    ("\ud800", "U+D800"),  # a lone surrogate: no UTF-8 for it
    ("a\udfffb", "U+DFFF"),
    ("tab\there", "U+0009"),
    ("nul\x00", "U+0000"),
    ("bell\x07", "U+0007"),
    ("line\u2028sep", "U+2028"),
    ("", "empty"),
    ("x" * 201, "at most 200"),
)


@pytest.mark.parametrize("name, words", BAD_NAMES)
def test_bad_job_names_are_refused_by_the_schema(name, words):
    """The schema (job files and REST bodies alike) takes names of 1-200 printable
    characters; the error names the field, the admissible values and the offending
    character, escaped."""
    with pytest.raises(JobError) as info:
        parse_job({**_neo_hooke(), "name": name})
    message = str(info.value)
    assert "name" in message and words in message, message
    assert "1 to 200 printable characters" in message, message
    message.encode("utf-8")  # the message itself is printable
    assert len(message) < 600, message  # the value is not echoed in full
    for good in ("job", "ψ-shear №3 (ε = 1 %)", "a b", "x" * 200, "日本語"):
        assert parse_job({**_neo_hooke(), "name": good}).name == good


def test_a_lone_surrogate_name_is_a_422_and_the_service_keeps_serving(tmp_path):
    """Reproduction: POST {"name": "\\ud800", ...} was 201, then every GET /jobs,
    GET /jobs/{id}, /result and DELETE answered 500 for every client (also after a restart).
    Now: 422 naming `name`, nothing stored, and the other routes answer."""
    with LocalApi(tmp_path / "s") as api:
        c = api.client
        ok = c.json("POST", "/jobs", _neo_hooke(), expect=201)["id"]
        body = json.dumps({**_neo_hooke(), "name": "NAME"}).encode()
        raw = body.replace(b'"NAME"', b'"\\ud800"')  # a lone surrogate, as JSON writes it
        status, _, content = c.request(
            "POST", "/jobs", raw=raw, headers={"Content-Type": "application/json"}
        )
        assert status == 422, content
        problem = _problem(content)
        assert [d["loc"] for d in problem["detail"]] == [["name"]], problem
        assert "U+D800" in problem["message"] and "printable" in problem["message"]
        # 30 names of 990 kB each made GET /jobs 29.8 MB: now refused, 422, short answer
        status, _, content = c.request("POST", "/jobs", {**_neo_hooke(), "name": "n" * 990_000})
        assert status == 422 and len(content) < 2000, (status, len(content))
        assert "at most 200" in _problem(content)["message"]
        assert [j["id"] for j in c.json("GET", "/jobs")["jobs"]] == [ok]
        assert c.wait(ok)["state"] == "done"
        assert c.json("GET", f"/jobs/{ok}/result")["state"] == "done"
        assert sorted(p.name for p in (tmp_path / "s" / "jobs").iterdir()) == [ok]


def _write_old_record(store, job_id, name, state, job=None):
    """A record as an old version of the service wrote it (json.dumps escapes the lone
    surrogate as \\ud800, which json.loads turns back into one)."""
    folder = Path(store) / "jobs" / job_id
    folder.mkdir(parents=True)
    job = {**(job or _neo_hooke()), "name": name}
    record = {
        "format": "fe2dem.api.record",
        "format_version": 1,
        "id": job_id,
        "state": state,
        "submitted": f"2026-12-01T00:00:0{len(list(folder.parent.iterdir()))}.000+00:00",
        "started": None,
        "finished": None,
        "message": f"old message {name[:20]}",
        "runs": 0,
        "progress": {"phase": name[:10]},
        "job": job,
    }
    (folder / "record.json").write_text(json.dumps(record))
    return folder


def test_old_records_with_bad_names_do_not_break_the_listing(tmp_path):
    """Records written by an old version with a lone surrogate, control characters or a
    990 kB name: the service lists them with the name escaped (and cut), answers every
    route, and a queued one fails at its turn with the schema's message (disk agrees)."""
    store = tmp_path / "s"
    # the runner is busy with this one while the others wait in the queue
    _write_old_record(store, "a-long", "long", "queued", _neo_hooke(steps=5000, nx=4))
    _write_old_record(store, "old-done", "\ud800", "done")
    (store / "jobs" / "old-done" / "result.json").write_text(
        json.dumps({"status": "done", "message": "ok \udc80", "job": "\ud800", "steps": []})
    )
    _write_old_record(store, "old-queued", "bad\x07\ud801", "queued")
    _write_old_record(store, "old-cancel", "\ud802", "queued")
    _write_old_record(store, "old-long", "L" * 990_000, "failed")
    with LocalApi(store) as api:
        c = api.client
        gone = c.json("DELETE", "/jobs/old-cancel")  # before the runner reaches it
        assert gone["state"] == "cancelled" and gone["name"] == "\\ud802"
        status, _, content = c.request("GET", "/jobs")
        assert status == 200, content
        jobs = {j["id"]: j for j in json.loads(content)["jobs"]}
        assert jobs["old-done"]["name"] == "\\ud800"
        assert len(jobs["old-long"]["name"]) <= 201 and jobs["old-long"]["name"].endswith("…")
        assert len(content) < 20_000
        assert c.json("GET", "/jobs/old-done")["name"] == "\\ud800"
        assert c.json("DELETE", "/jobs/a-long")["cancel_requested"]
        result = c.json("GET", "/jobs/old-done/result")["result"]
        assert result["job"] == "\\ud800" and result["message"] == "ok \\udc80"
        failed = c.wait("old-queued")
        assert failed["state"] == "failed" and "name" in failed["message"], failed
        assert "U+0007" in failed["message"]
        assert _record(store, "old-queued")["state"] == "failed"
        assert _record(store, "old-cancel")["state"] == "cancelled"
        assert c.request("DELETE", "/jobs/old-done")[0] == 409
        ok = c.json("POST", "/jobs", _neo_hooke(), expect=201)["id"]
        assert c.wait(ok)["state"] == "done"
        assert c.json("GET", "/health")["status"] == "ok"


def test_a_corrupt_record_or_result_is_never_a_bare_text_500(tmp_path):
    """Progress values of the wrong type in an old record are dropped; a result.json that
    is not JSON is a JSON error naming the problem, and the service keeps serving."""
    store = tmp_path / "s"
    folder = _write_old_record(store, "odd", "odd", "done")
    record = _record(store, "odd")
    record["progress"] = {"step": "three", "residual": None, "load": 1, "phase": 7}
    record["started"] = 12
    (folder / "record.json").write_text(json.dumps(record))
    (folder / "result.json").write_text("{not json")
    with LocalApi(store) as api:
        c = api.client
        job = c.json("GET", "/jobs/odd")
        assert job["progress"]["step"] == 0 and job["progress"]["load"] == 1.0
        assert job["progress"]["phase"] == "setup" and job["started"] == "12"
        status, _, content = c.request("GET", "/jobs/odd/result")
        assert status == 500 and "JSONDecodeError" in _problem(content)["detail"], content
        assert c.json("GET", "/jobs")["jobs"][0]["id"] == "odd"


# ------------------------------------------------------------------ item 7: store failures
class FailingWrites:
    """Fault injection: every atomic write under ``root`` (``micro_worker.files``, which the
    records go through) raises OSError(code) naming the path, while ``on``."""

    def __init__(self, monkeypatch, root, code=errno.EROFS):
        self.root, self.code, self.on = str(root), code, False
        real = micro_worker.files.write_bytes

        def write_bytes(path, data, durable=True):
            if self.on and str(path).startswith(self.root):
                raise OSError(self.code, os.strerror(self.code), str(path))
            return real(path, data, durable=durable)

        monkeypatch.setattr(micro_worker.files, "write_bytes", write_bytes)


def _same_in_memory_and_on_disk(c, store):
    """Every job's state in GET /jobs is the state of its record.json."""
    jobs = c.json("GET", "/jobs")["jobs"]
    for job in jobs:
        assert job["state"] == _record(store, job["id"])["state"], job
    folders = sorted(p.name for p in (Path(store) / "jobs").iterdir() if p.is_dir())
    assert folders == sorted(j["id"] for j in jobs)
    return {j["id"]: j["state"] for j in jobs}


@pytest.mark.parametrize(
    "code, status, words", ((errno.EROFS, 503, "Read-only"), (errno.ENOSPC, 507, "No space"))
)
def test_store_write_failures_are_json_errors_and_memory_agrees_with_disk(
    tmp_path, monkeypatch, code, status, words
):
    """Reproduction: with an unwritable store DELETE of a queued job answered 500 and
    marked it cancelled in memory only (it ran again after a restart), and POST answered a
    bare-text 500. Now: 503 (read-only) or 507 (no space) as JSON naming the path; nothing
    changes in memory; /health says degraded with the path until the store is writable."""
    store = tmp_path / "s"
    faults = FailingWrites(monkeypatch, store, code)
    with LocalApi(store) as api:
        c = api.client
        long_id = c.json("POST", "/jobs", _neo_hooke(steps=5000, nx=4, name="long"), expect=201)[
            "id"
        ]
        queued = c.json("POST", "/jobs", _neo_hooke(name="queued"), expect=201)["id"]
        c.wait(long_id, ("running",))
        faults.on = True
        status_, headers, content = c.request("DELETE", f"/jobs/{queued}")
        assert status_ == status, content
        detail = _problem(content)["detail"]
        assert str(store / "jobs" / queued) in detail and words in detail, detail
        status_, _, content = c.request("POST", "/jobs", _neo_hooke(name="new"))
        assert status_ == status, content
        assert str(store / "jobs") in _problem(content)["detail"]
        assert c.json("GET", f"/jobs/{queued}")["state"] == "queued"
        states = _same_in_memory_and_on_disk(c, store)
        assert states == {long_id: "running", queued: "queued"}
        health = c.json("GET", "/health")
        assert health["status"] == "degraded" and str(store) in health["store"], health
        # the running job fails at its next step (its files cannot be written either) and
        # its record cannot be written: the runner waits for the store (memory keeps the
        # state on disk) and records the end once it can
        time.sleep(1.0)
        assert _same_in_memory_and_on_disk(c, store)[long_id] == "running"
        faults.on = False
        failed = c.wait(long_id)
        assert failed["state"] == "failed" and str(store / "jobs" / long_id) in failed["message"]
        assert words in failed["message"], failed
        assert c.wait(queued)["state"] == "done"
        assert _same_in_memory_and_on_disk(c, store) == {long_id: "failed", queued: "done"}
        assert c.json("GET", "/health") == {"status": "ok", "runner": True, "store": None}
        assert c.json("POST", "/jobs", _neo_hooke(name="after"), expect=201)["state"] == "queued"
    # a restart sees what the clients saw
    with LocalApi(store) as api:
        states = _same_in_memory_and_on_disk(api.client, store)
        assert states[long_id] == "failed" and states[queued] == "done"


@pytest.fixture
def tmpfs(tmp_path):
    """A 2 MB tmpfs mounted for the test (root only; skipped where mount is not allowed)."""
    point = tmp_path / "mnt"
    point.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m", "none", str(point)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield point
    finally:
        subprocess.run(["umount", "-l", str(point)], check=False)


def _remount(point, mode):
    """``mount -o remount,<mode>``, tried again while the file system is busy (a file
    open for writing at that instant)."""
    for _ in range(200):
        if subprocess.run(["mount", "-o", f"remount,{mode}", str(point)]).returncode == 0:
            return
        time.sleep(0.01)
    raise AssertionError(f"cannot remount {point} {mode}")


def test_a_really_read_only_or_full_store(tmpfs):
    """The same on a real file system: the store is a tmpfs remounted read-only, then
    filled up. POST and DELETE answer 503 / 507 as JSON naming the path, memory agrees
    with disk, and the service goes on once the store is writable."""
    store = tmpfs / "s"
    with LocalApi(store) as api:
        c = api.client
        long_id = c.json("POST", "/jobs", _neo_hooke(steps=5000, nx=4, name="long"), expect=201)[
            "id"
        ]
        queued = c.json("POST", "/jobs", _neo_hooke(name="queued"), expect=201)["id"]
        c.wait(long_id, ("running",))
        _remount(tmpfs, "ro")
        try:
            status, _, content = c.request("DELETE", f"/jobs/{queued}")
            assert status == 503 and "Read-only" in _problem(content)["detail"], content
            assert str(store / "jobs" / queued / "record.json") in _problem(content)["detail"]
            status, _, content = c.request("POST", "/jobs", _neo_hooke())
            assert status == 503 and "Read-only" in _problem(content)["detail"], content
            assert str(store / "jobs") in _problem(content)["detail"]
            time.sleep(0.5)
            states = _same_in_memory_and_on_disk(c, store)
            assert states == {long_id: "running", queued: "queued"}, states
            assert c.json("GET", "/health")["status"] == "degraded"
        finally:
            _remount(tmpfs, "rw")
        assert c.wait(long_id)["state"] == "failed"
        assert c.wait(queued)["state"] == "done"
        _fill(tmpfs)
        status, _, content = c.request("POST", "/jobs", _neo_hooke())
        assert status == 507 and "No space" in _problem(content)["detail"], content
        assert _same_in_memory_and_on_disk(c, store) == {long_id: "failed", queued: "done"}
        (tmpfs / "filler").unlink()
        assert c.json("POST", "/jobs", _neo_hooke(), expect=201)
        assert c.json("GET", "/health")["status"] == "ok"


def _fill(folder):
    """Fill the file system of ``folder`` (a file ``filler``)."""
    with open(folder / "filler", "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC


# ------------------------------------------------------------------ item 8: web hardening
def _call(port, method, path, token=None, headers=None, source="127.0.0.1", body=None):
    """One request from the loopback address ``source`` (127.0.0.0/8: distinct client
    addresses on one machine); ``headers`` may set Host and Origin. (status, headers,
    body)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30, source_address=(source, 0))
    hdrs = dict(headers or {})
    if token is not None:
        hdrs["Authorization"] = f"Bearer {token}"
    data = None
    if body is not None:
        data = json.dumps(body).encode()
        hdrs["Content-Type"] = "application/json"
    try:
        conn.request(method, path, body=data, headers=hdrs)
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


def test_dns_rebinding_and_cross_origin_requests_are_refused_on_loopback(tmp_path):
    """Reproduction: on loopback without a token any Host and Origin were served, so a page
    whose DNS name rebinds to 127.0.0.1 could queue jobs from a browser. Now: only
    loopback Host names (any port), and no foreign Origin; 403 naming the header."""
    store = tmp_path / "s"
    with LocalApi(store) as api:
        port = api.port
        for host in (f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}", "localhost"):
            for path in ("/health", "/jobs"):
                status, _, content = _call(port, "GET", path, headers={"Host": host})
                assert status == 200, (host, content)
        for host in (
            f"evil.example:{port}",
            "attacker.com",
            f"localhost.evil.example:{port}",
            f"127.0.0.1.nip.io:{port}",
            "localhost:80x",
            "",
        ):
            for method, path in (("GET", "/jobs"), ("POST", "/jobs"), ("GET", "/health")):
                body = _neo_hooke() if method == "POST" else None
                status, _, content = _call(port, method, path, headers={"Host": host}, body=body)
                assert status == 403, (host, path, content)
                assert "Host header" in _problem(content)["detail"], content
                assert "localhost, 127.0.0.1, [::1]" in _problem(content)["detail"]
        own = f"http://127.0.0.1:{port}"
        for origin in (
            "http://evil.example",
            "null",
            f"http://localhost:{port}",
            "http://127.0.0.1",
        ):
            status, _, content = _call(
                port, "POST", "/jobs", headers={"Origin": origin}, body=_neo_hooke()
            )
            assert status == 403 and "Origin header" in _problem(content)["detail"], content
        assert (store / "jobs").exists() and list((store / "jobs").iterdir()) == []
        status, _, content = _call(
            port, "POST", "/jobs", headers={"Origin": own}, body=_neo_hooke()
        )
        assert status == 201, content
        # an HTTP/1.0 request without a Host header
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            sock.sendall(b"GET /jobs HTTP/1.0\r\n\r\n")
            answer = _read_all(sock)
        assert answer.startswith(b"HTTP/1.1 403") and b"missing" in answer, answer


def test_allowed_hosts_and_origins_are_configurable(tmp_path):
    """A deployment names the hosts (``--allowed-host``) and browser origins
    (``--allowed-origin``) it serves; loopback names stay served. Beyond loopback (a token
    is then mandatory) without ``--allowed-host`` any Host is served."""
    with LocalApi(
        tmp_path / "s",
        allowed_hosts=("api.example.org", "10.0.0.5"),
        allowed_origins=("https://app.example.org",),
    ) as api:
        port = api.port
        for host, expect in (
            ("api.example.org:8000", 200),
            ("API.example.org", 200),
            ("10.0.0.5:80", 200),
            (f"localhost:{port}", 200),
            ("evil.example", 403),
            ("api.example.org.evil.example", 403),
        ):
            assert _call(port, "GET", "/jobs", headers={"Host": host})[0] == expect, host
        hdrs = {"Host": "api.example.org", "Origin": "https://app.example.org"}
        assert _call(port, "GET", "/jobs", headers=hdrs)[0] == 200
        hdrs["Origin"] = "https://other.example.org"
        assert _call(port, "GET", "/jobs", headers=hdrs)[0] == 403
    with LocalApi(tmp_path / "t", host="0.0.0.0", token="tok") as api:
        assert (
            _call(api.port, "GET", "/jobs", "tok", headers={"Host": "anything.example"})[0] == 200
        )
    with pytest.raises(SettingsError, match="--allowed-host 'http://x.org'"):
        ApiSettings.build(store=tmp_path, workers=1, allowed_hosts=("http://x.org",))
    with pytest.raises(SettingsError, match="--allowed-origin 'x.org'"):
        ApiSettings.build(store=tmp_path, workers=1, allowed_origins=("x.org",))
    args = build_parser().parse_args(
        ["api", "--store", str(tmp_path), "--workers", "1", "--allowed-host", "a.org",
         "--allowed-host", "b.org", "--allowed-origin", "https://c.org"]
    )  # fmt: skip
    settings = ApiSettings.from_args(args, environ={})
    assert settings.allowed_hosts == ("a.org", "b.org")
    assert settings.allowed_origins == ("https://c.org",)


def test_failed_tokens_back_off_per_client_address(tmp_path):
    """Reproduction: 1 200 token guesses/s were answered 401 without limit. Now, after
    ``token_failures`` failed tokens one address is answered 429 with Retry-After for a
    back-off that doubles with every further failure (its token is not even compared);
    a correct token from another address is unaffected, and a correct one after the
    back-off clears the count."""
    with LocalApi(tmp_path / "s", token="right", token_failures=3, token_backoff_s=1.0) as api:
        port = api.port
        assert [_call(port, "GET", "/jobs", "wrong")[0] for _ in range(2)] == [401, 401]
        status, headers, content = _call(port, "GET", "/jobs", "wrong")
        assert status == 429 and headers["retry-after"] == "1", (status, headers)
        assert "too many failed bearer tokens" in _problem(content)["detail"]
        # while it backs off even the right token from that address waits, on every route
        assert _call(port, "GET", "/jobs", "right")[0] == 429
        assert _call(port, "DELETE", "/jobs/x", "right")[0] == 429
        assert _call(port, "GET", "/jobs", None)[0] == 429
        assert _call(port, "GET", "/health")[0] == 200  # open route: no token involved
        # another client address is not affected
        assert _call(port, "GET", "/jobs", "right", source="127.0.0.2")[0] == 200
        assert _call(port, "GET", "/jobs", "wrong", source="127.0.0.2")[0] == 401
        time.sleep(1.05)
        status, headers, _ = _call(port, "GET", "/jobs", "wrong")  # the 4th failure: 2 s
        assert status == 429 and headers["retry-after"] == "2", headers
        time.sleep(1.05)
        assert _call(port, "GET", "/jobs", "right")[0] == 429  # still backing off
        time.sleep(1.0)
        assert _call(port, "GET", "/jobs", "right")[0] == 200  # after it: served, cleared
        assert _call(port, "GET", "/jobs", "wrong")[0] == 401
        # a guessing loop gets almost no answers it can use
        t0, answers = time.monotonic(), collections.Counter()
        while time.monotonic() - t0 < 1.0:
            answers[_call(port, "GET", "/jobs", "guess")[0]] += 1
        assert answers[401] <= 2 and answers[429] >= 10, answers


def _read_all(sock) -> bytes:
    """Everything the server sends until it closes the connection."""
    data = b""
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            return data
        data += chunk


def test_half_open_connections_are_closed_and_others_are_served(tmp_path):
    """Reproduction: 1 100 connections that sent nothing were held open for ever. Now a
    connection whose request has not arrived whole within ``request_timeout_s`` gets a
    408 and is closed (nothing sent, half the headers, half the body), an idle keep-alive
    connection is closed after ``keep_alive_s``, and meanwhile others are served."""
    with LocalApi(tmp_path / "s", request_timeout_s=1.0, keep_alive_s=1) as api:
        port = api.port
        partial = (
            b"",
            b"GET /jobs HTTP/1.1\r\nHost: localhost\r\n",
            b"POST /jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
            b'Content-Length: 100\r\n\r\n{"name": ',
        )
        t0 = time.monotonic()
        socks = []
        for data in partial * 10:
            sock = socket.create_connection(("127.0.0.1", port), timeout=10)
            sock.sendall(data)
            socks.append(sock)
        # the service answers others meanwhile
        assert _call(port, "GET", "/health")[0] == 200
        assert _call(port, "GET", "/jobs")[0] == 200
        for sock in socks:
            answer = _read_all(sock)
            assert answer.startswith(b"HTTP/1.1 408"), answer
            assert b"within 1 s" in answer, answer
            sock.close()
        elapsed = time.monotonic() - t0
        assert 0.9 < elapsed < 3.0, elapsed
        # keep-alive: a connection idle after its answer is closed after keep_alive_s
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            sock.sendall(b"GET /health HTTP/1.1\r\nHost: localhost\r\n\r\n")
            t0 = time.monotonic()
            answer = _read_all(sock)
            assert answer.startswith(b"HTTP/1.1 200") and 0.9 < time.monotonic() - t0 < 3.0


def test_connections_beyond_the_limit_get_a_503(tmp_path):
    """At most ``max_connections`` connections are open at once: one more is answered 503
    (JSON) and closed; once the idle ones time out the service answers again."""
    with LocalApi(tmp_path / "s", request_timeout_s=1.0, max_connections=8) as api:
        port = api.port
        idle = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(8)]
        time.sleep(0.2)
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            answer = _read_all(sock)  # answered at once, before any request
        assert answer.startswith(b"HTTP/1.1 503"), answer
        head, _, body = answer.partition(b"\r\n\r\n")
        assert "at most 8" in json.loads(body)["detail"]
        for sock in idle:
            assert _read_all(sock).startswith(b"HTTP/1.1 408")
            sock.close()
        assert _call(port, "GET", "/health")[0] == 200


# ------------------------------------------------------------------ item 8d: rigid modes
SUPPORT_WORDS = "the stiffness is singular and the job cannot run"


@pytest.mark.parametrize(
    "displacement, free",
    (
        ([], "there is no [[bc.displacement]]"),
        ([{"set": "bottom", "component": "y"}], "translation in x free"),
        ([{"set": "left", "component": "x"}], "translation in y free"),
        (
            [{"set": "bottom", "component": "x"}, {"set": "bottom_left", "component": "y"}],
            "rotation free",
        ),
        (
            [{"set": "top_right", "component": "x"}, {"set": "top_right", "component": "y"}],
            "rotation free",
        ),
    ),
)
def test_jobs_with_a_free_rigid_body_motion_are_refused_by_the_schema(displacement, free):
    """Reproduction: ``{}`` was accepted (201): a default 1×1 rectangle of RVEs without any
    displacement condition, whose run fails after its packings (190 s here) with "tangent
    singular". The schema refuses every job whose displacement conditions leave a rigid
    translation or rotation free, saying which, for job files and REST alike."""
    body = {**_neo_hooke(), "bc": {"displacement": displacement}}
    with pytest.raises(JobError) as info:
        parse_job(body)
    message = str(info.value)
    assert "job: bc: " in message and free in message and SUPPORT_WORDS in message, message
    if not displacement:
        with pytest.raises(JobError, match="there is no"):
            parse_job({})
    for fine in (
        [{"set": "bottom", "component": "y"}, {"set": "bottom_left", "component": "x"}],
        [{"set": "left", "component": "x"}, {"set": "bottom", "component": "y"}],
        [{"set": "bottom", "component": "x"}, {"set": "bottom", "component": "y"}],
        [{"set": "top_left", "component": "x"}, {"set": "bottom_left", "component": "x"}]
        + [{"set": "top_right", "component": "y"}],
    ):
        parse_job({**_neo_hooke(), "bc": {"displacement": fine}})


def test_an_empty_job_is_a_422_naming_what_is_missing(tmp_path):
    with LocalApi(tmp_path / "s") as api:
        status, _, content = api.client.request("POST", "/jobs", {})
        assert status == 422, content
        problem = _problem(content)
        assert [d["loc"] for d in problem["detail"]] == [["bc"]], problem
        assert "there is no [[bc.displacement]]" in problem["message"]
        assert "u_x on at least one node set and u_y on at least one" in problem["message"]
        assert api.client.json("GET", "/jobs")["jobs"] == []


def test_a_gmsh_job_with_a_free_rotation_fails_before_anything_runs(tmp_path):
    """A Gmsh mesh's sets are known only once the mesh is read: the runner checks the
    rotation then, before the material is built, and names it."""
    import meshio

    from macro_server.job import JobFailed, run_job

    from helpers import two_quads_meshio

    meshio.write(tmp_path / "two.msh", two_quads_meshio(), file_format="gmsh22", binary=False)
    job = {
        **_neo_hooke(),
        "mesh": {"type": "gmsh", "file": "two.msh"},
        "bc": {
            "displacement": [
                {"set": "bottom", "component": "x"},
                {"set": "anchor", "component": "y"},
            ]
        },
    }
    with pytest.raises(JobFailed, match="rigid-body rotation free on this mesh"):
        run_job(parse_job(job), tmp_path / "out", base=tmp_path)
    job["bc"]["displacement"].append({"set": "bottom", "component": "y"})
    assert run_job(parse_job(job), tmp_path / "ok", base=tmp_path)["status"] == "done"
