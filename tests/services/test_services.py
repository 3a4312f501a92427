"""The distributed architecture over real zenoh on loopback: workers in their own processes,
the macro server in this one (or its own), the RVE store on disk.

The distributed result must equal the in-process one to the last bit, whatever the number of
workers, the batch size, the order of the answers, or a worker killed mid-iteration."""

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
import uuid

import numpy as np
import pytest

from macro_server.distributed.dispatch import Dispatcher, DispatchError, DispatchSettings
from macro_server.job import RemoteContext, run_job
from macro_server.job.schema import parse_job
from micro_worker.service import wire
from micro_worker.service.batch import TangentSettings, evaluate_points
from micro_worker.service.keys import Keys
from micro_worker.service.store import RVEStore
from micro_worker.service.transport import ZenohSettings, open_session
from micro_worker.service.worker import Worker

from helpers import job_toml, open_router, shear, with_free_port


def _job(**kw):
    return parse_job(tomllib.loads(job_toml(**kw)))


def _numbers(result):
    return (
        [s["reactions"] for s in result["steps"]],
        result["gauss"]["P"],
        [s["load"] for s in result["steps"]],
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The in-process run of the test job (the numbers every distributed run must give)."""
    return run_job(_job(), tmp_path_factory.mktemp("local"), workers=0)


@pytest.fixture
def deployment(tmp_path):
    """A router in this process, a client session for the server, and worker spawning."""
    keys = Keys(f"t{uuid.uuid4().hex[:10]}")
    root = tmp_path / "store"
    root.mkdir()
    endpoint, router = open_router()
    session = open_session(ZenohSettings(mode="client", connect=(endpoint,)))
    procs = []

    class D:
        pass

    d = D()
    d.endpoint, d.keys, d.root, d.session, d.procs = endpoint, keys, root, session, procs

    def spawn(worker_id, *options):
        env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "worker",
                "--connect",
                endpoint,
                "--store",
                str(root),
                "--namespace",
                keys.ns,
                "--id",
                worker_id,
                "--log-level",
                "WARNING",
                *options,
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        procs.append(proc)
        return proc

    d.spawn = spawn
    dispatchers = []

    def dispatcher(**settings):
        disp = Dispatcher(session, keys, DispatchSettings(**settings))
        dispatchers.append(disp)
        return disp

    d.dispatcher = dispatcher
    try:
        yield d
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        for disp in dispatchers:
            disp.close()
        session.close()
        router.close()


def _wait_alive(dispatcher, n, timeout=120):
    alive = dispatcher.wait_for_workers(n, timeout)
    assert len(alive) >= n, f"only {alive} workers up"
    return alive


# ------------------------------------------------------------------ worker without transport
def test_worker_answers_like_evaluate_points_and_rejects_bad_requests(
    tmp_path, packing64, frictional
):
    store = RVEStore(tmp_path / "jobs" / "j1" / "rve")
    store.create(
        [frictional, frictional.with_(contact=frictional.contact.__class__(mu=0.2))],
        None,
        TangentSettings(),
        [packing64, packing64],
    )
    worker = Worker(tmp_path, "w0")
    F = np.stack([shear(0.002), np.diag([1.001, 0.998])])

    def request(**changes):
        fields = dict(
            job="jobs/j1",
            request=uuid.uuid4().hex,
            step=0,
            points=np.array([1, 0], np.int64),
            F=F[::-1],
            tangent=False,
            persist=False,
        )
        fields.update(changes)
        return wire.encode("solve", **fields)

    ok, raw = worker.handle(request())
    reply = wire.decode(raw)
    assert ok and reply["kind"] == "solve_reply" and reply["cache_misses"] == 2
    assert reply["trial"] is None and not list(store.trial_folder.glob("*.h5"))  # held
    params, _, tangent = store.read_setup()
    direct = evaluate_points([packing64] * 2, F[::-1], [params[1], params[0]], None, False, tangent)
    np.testing.assert_array_equal(reply["P"], direct.P)
    np.testing.assert_array_equal(reply["status"], direct.status)
    ok, raw = worker.handle(request())  # from the cache: the same answer
    again = wire.decode(raw)
    assert ok and again["cache_hits"] == 2
    np.testing.assert_array_equal(again["P"], reply["P"])
    # persist: the held states of the named requests are written (bitwise those of the
    # direct call), an unknown request is reported missing, and the job's others forgotten
    unknown = uuid.uuid4().hex
    ok, raw = worker.handle(
        wire.encode("persist", job="jobs/j1", requests=[reply["request"], unknown])
    )
    persisted = wire.decode(raw)
    assert (
        ok and persisted["missing"] == [unknown] and list(persisted["files"]) == [reply["request"]]
    )
    trial = store.read_trial(*persisted["files"][reply["request"]], [1, 0])
    for got, expected in zip(trial, direct.trial_states):
        assert got.equals(expected)
    assert worker.held.count == 0
    # the written states are cached under the file's checksum: once the server has
    # committed that file, a request for the new step is answered without reading it
    store.commit(
        1,
        {
            1: tuple(persisted["files"][reply["request"]]),
            0: tuple(persisted["files"][reply["request"]]),
        },
    )
    ok, raw = worker.handle(request(step=1))
    assert ok and wire.decode(raw)["cache_misses"] == 0
    hot = wire.decode(raw)
    cold = wire.decode(Worker(tmp_path, "w8").handle(request(step=1))[1])
    assert cold["cache_misses"] == 2
    np.testing.assert_array_equal(hot["P"], cold["P"])
    ok, raw = worker.handle(wire.encode("persist", job="jobs/j1", requests=[again["request"]]))
    assert ok and wire.decode(raw)["missing"] == [again["request"]]
    # persist = true (the server recomputing a lost state) writes at once, the same states
    ok, raw = worker.handle(request(persist=True))
    written = wire.decode(raw)
    assert ok and written["trial"] is not None
    for got, expected in zip(
        store.read_trial(written["trial"], written["trial_sha256"], [1, 0]), direct.trial_states
    ):
        assert got.equals(expected)
    # a worker holding nothing (hold_states = 0) writes every batch at once
    ok, raw = Worker(tmp_path, "w9", hold_states=0).handle(request())
    assert ok and wire.decode(raw)["trial"] is not None
    # a step not (yet) visible may appear to another worker on a shared filesystem: retried
    for bad, words, retry in (
        (b"\x00garbage", "payload", False),
        (request(job="../outside"), "job", False),
        (request(step=4), "step 4 is not committed", True),
        (request(points=np.array([5], np.int64), F=F[:1]), "outside the job", False),
        (wire.encode("progress", job="x"), "kind", False),
    ):
        ok, raw = worker.handle(bad)
        err = wire.decode(raw)
        assert not ok and err["kind"] == "error" and words in err["error"]
        assert err["retry"] is retry
    # a corrupt committed file: reported with its name (a fresh worker, no cache)
    name, _ = store.manifest(0)[0]
    path = store.step_folder(0) / name
    path.write_bytes(path.read_bytes()[:-100])
    ok, raw = Worker(tmp_path, "w1").handle(request())
    assert not ok and f"{name}: checksum mismatch" in wire.decode(raw)["error"]


# ------------------------------------------------------------------ over zenoh
@pytest.mark.zenoh
@pytest.mark.slow
def test_two_process_job_equals_the_in_process_run(deployment, reference):
    """The local two-process integration test: one worker process, the server here."""
    deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    out = deployment.root / "jobs" / "a"
    result = run_job(_job(), out, remote=RemoteContext(disp, deployment.root))
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    assert RVEStore(out / "rve").committed_steps() == list(range(len(result["steps"])))


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_predictor_and_per_increment_springs_over_zenoh_equal_in_process(deployment, tmp_path):
    """With ``predictor = true`` and ``spring_update = "increment"`` (their settings reach the
    worker through the set-up file, their counts come back on the wire) a worker process gives
    the in-process run's numbers and counts, bit for bit."""
    extra = 'predictor = true\nspring_update = "increment"'
    job = parse_job(tomllib.loads(job_toml(steps=2, material=extra)))
    local = run_job(job, tmp_path / "local", workers=0)
    assert local["status"] == "done", local["message"]
    deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    remote = run_job(
        job, deployment.root / "jobs" / "p", remote=RemoteContext(disp, deployment.root)
    )
    assert remote["status"] == "done", remote["message"]
    assert _numbers(remote) == _numbers(local)
    for key in ("rve_solves_avoided", "rve_iterations", "rve_path_springs"):
        assert [s[key] for s in remote["steps"]] == [s[key] for s in local["steps"]], key
    assert local["rve_iterations"] > 0


@pytest.mark.zenoh
@pytest.mark.slow
def test_two_workers_one_point_batches_and_a_killed_worker(deployment, reference):
    """Two workers, batches of one point (answers arrive in any order); worker w0 is
    killed with SIGKILL in the middle of the second step: its batches are re-sent."""
    victim = deployment.spawn("w0")
    deployment.spawn("w1")
    disp = deployment.dispatcher(timeout_s=60)
    _wait_alive(disp, 2)
    killed = {}

    def on_progress(p):
        if p.step >= 1 and p.points_done >= 2 and not killed:
            victim.send_signal(signal.SIGKILL)
            killed["at"] = (p.step, p.iteration, p.points_done)

    out = deployment.root / "b"
    result = run_job(
        _job(),
        out,
        remote=RemoteContext(disp, deployment.root, batch_points=1),
        on_progress=on_progress,
    )
    assert killed, "the worker was not killed during the run"
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    assert disp.workers["w0"].failures >= 1  # its in-flight batch came back empty: re-sent
    assert not disp.workers["w0"].alive and disp.workers["w1"].served > disp.workers["w0"].served


@pytest.mark.zenoh
def test_trial_states_no_worker_holds_are_recomputed_at_commit(deployment, reference, caplog):
    """w0 holds only its last two 1-point batches (the others are evicted before the
    step is accepted), w1 holds none (it writes every batch at once): at each commit the
    server recomputes what w0 lost — and the result is the in-process one, bit for bit.
    A trial state credited to a worker that does not exist is recomputed too."""
    from macro_server.rve.remote import RemoteRVEMaterial, TrialState

    deployment.spawn("w0", "--hold-states", "2")
    deployment.spawn("w1", "--hold-states", "0")
    disp = deployment.dispatcher(timeout_s=60)
    _wait_alive(disp, 2)
    out = deployment.root / "c"
    with caplog.at_level("INFO", logger="fe2dem.remote"):
        result = run_job(_job(), out, remote=RemoteContext(disp, deployment.root, batch_points=1))
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    assert any("recomputing" in r.getMessage() for r in caplog.records)
    store = RVEStore(out / "rve")
    material = RemoteRVEMaterial(store, "c", disp, 8, [None] * 8)
    ghost = [TrialState(g, 0, np.eye(2), "ghost", uuid.uuid4().hex) for g in range(8)]
    files = material._written(ghost)
    assert sorted(files) == list(range(8))
    params, frames, tangent = store.read_setup()
    direct = evaluate_points(
        store.read_committed(0, range(8)),
        np.tile(np.eye(2), (8, 1, 1)),
        params,
        frames,
        False,
        tangent,
    )
    for g, (name, sha) in files.items():
        assert store.read_trial(name, sha, [g])[0].equals(direct.trial_states[g])


@pytest.mark.zenoh
def test_a_worker_started_mid_job_joins_the_work(deployment, reference):
    deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    joined = {}

    def on_progress(p):
        if p.step >= 1 and not joined:
            deployment.spawn("late")
            joined["alive"] = _wait_alive(disp, 2)  # the job pauses here until it is up

    result = run_job(
        _job(),
        deployment.root / "join",
        remote=RemoteContext(disp, deployment.root, batch_points=1),
        on_progress=on_progress,
    )
    assert joined["alive"] == ["late", "w0"]
    assert result["status"] == "done" and _numbers(result) == _numbers(reference)
    assert disp.workers["late"].served >= 1


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_hung_worker_times_out_and_its_batches_go_elsewhere(deployment, reference):
    """SIGSTOP one of two workers in the middle of a step: its queries time out (timeout_s = 3)
    or end when its link lease expires; the batches are re-sent, the result is unchanged."""
    victim = deployment.spawn("w0")
    deployment.spawn("w1")
    disp = deployment.dispatcher()
    _wait_alive(disp, 2)
    # warm both workers (imports, numba caches) with the default timeout first: a 3 s
    # deadline on a worker's first batch would time out a compiling, not a hung, worker
    for attempt in range(5):
        run_job(
            _job(steps=1, name=f"warm{attempt}"),
            deployment.root / f"warm{attempt}",
            remote=RemoteContext(disp, deployment.root, batch_points=1),
        )
        if all(disp.workers[w].served >= 1 for w in ("w0", "w1")):
            break
    assert all(disp.workers[w].served >= 1 for w in ("w0", "w1"))
    disp.settings = DispatchSettings(timeout_s=3.0, quarantine_s=60.0)
    stopped = {}

    def on_progress(p):
        if p.step >= 1 and p.points_done >= 2 and not stopped:
            victim.send_signal(signal.SIGSTOP)
            stopped["at"] = p.step

    try:
        result = run_job(
            _job(),
            deployment.root / "hung",
            remote=RemoteContext(disp, deployment.root, batch_points=1),
            on_progress=on_progress,
        )
    finally:
        victim.send_signal(signal.SIGCONT)
    assert stopped and result["status"] == "done"
    assert _numbers(result) == _numbers(reference)
    assert disp.workers["w0"].failures >= 1


@pytest.mark.zenoh
def test_malformed_messages_do_not_harm_a_worker_and_sigterm_leaves_cleanly(deployment, reference):
    proc = deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    key = deployment.keys.worker_solve("w0")
    for garbage in (b"", b"\xff\xfe", wire.encode("solve", job="x"), json.dumps({"v": 1}).encode()):
        replies = list(deployment.session.get(key, payload=garbage, timeout=30))
        assert len(replies) == 1 and replies[0].ok is None
        err = wire.decode(replies[0].err.payload)
        assert err["kind"] == "error" and err["worker"] == "w0"
    out = deployment.root / "c"
    result = run_job(_job(steps=1), out, remote=RemoteContext(disp, deployment.root))
    assert result["status"] == "done"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    assert "served" in proc.stdout.read()
    deadline = time.monotonic() + 10
    while disp.alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert disp.alive() == []


@pytest.mark.zenoh
def test_no_worker_waits_then_fails_clearly(deployment):
    disp = deployment.dispatcher(wait_for_workers_s=1.0)
    seen = []
    disp.status = seen.append
    t0 = time.monotonic()
    with pytest.raises(DispatchError, match="no micro worker alive"):
        disp.run([lambda request: b""])
    assert 1.0 <= time.monotonic() - t0 < 10 and seen and "waiting for workers" in seen[0]


@pytest.mark.zenoh
def test_a_dispatcher_serves_the_next_job_after_one_was_cancelled_mid_step(deployment, reference):
    """Cancel while batches are in flight; the same dispatcher then runs another job to the
    in-process result (no worker left looking busy)."""
    import threading

    deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    cancel = threading.Event()

    def on_progress(p):
        if p.step >= 1 and p.points_done >= 1:
            cancel.set()

    first = run_job(
        _job(),
        deployment.root / "first",
        remote=RemoteContext(disp, deployment.root, batch_points=1),
        on_progress=on_progress,
        cancel=cancel,
    )
    assert first["status"] == "cancelled"
    second = run_job(
        _job(), deployment.root / "second", remote=RemoteContext(disp, deployment.root)
    )
    assert second["status"] == "done" and _numbers(second) == _numbers(reference)
    assert all(info.in_flight == 0 for info in disp.workers.values())


@pytest.mark.zenoh
def test_a_job_waiting_for_workers_can_be_cancelled(deployment):
    """No worker alive: the job waits (up to wait_for_workers_s = 600 s) — cancel ends it
    within a second as "cancelled" (before any step: nothing to resume), and runs once a
    worker is there."""
    import threading

    disp = deployment.dispatcher(wait_for_workers_s=600.0)
    cancel = threading.Event()
    waits = []

    def status(text):  # cancel once the dispatcher is seen waiting
        waits.append(text)
        cancel.set()

    disp.status = status
    out = deployment.root / "waiting"
    t0 = time.monotonic()
    result = run_job(_job(steps=1), out, remote=RemoteContext(disp, deployment.root), cancel=cancel)
    assert result["status"] == "cancelled" and time.monotonic() - t0 < 30 and waits
    assert json.loads((out / "result.json").read_text())["status"] == "cancelled"
    deployment.spawn("w0")
    _wait_alive(disp, 1)
    again = run_job(_job(steps=1), out, remote=RemoteContext(disp, deployment.root))
    assert again["status"] == "done"


@pytest.mark.zenoh
@pytest.mark.slow
def test_server_killed_mid_job_resumes_to_the_same_result(deployment, tmp_path):
    """The macro server in its own process (fe2dem run --connect), killed with SIGKILL after
    its second converged step, then resumed: the same numbers as an undisturbed run."""
    job_file = tmp_path / "job.toml"
    job_file.write_text(job_toml(steps=8, name="resumable"))
    job = _job(steps=8, name="resumable")
    deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    out = deployment.root / "server"
    cmd = [
        sys.executable,
        "-m",
        "services.cli",
        "run",
        str(job_file),
        "--out",
        str(out),
        "--connect",
        deployment.endpoint,
        "--store",
        str(deployment.root),
        "--namespace",
        deployment.keys.ns,
        "--quiet",
    ]
    progress = []
    listener = deployment.session.declare_subscriber(
        deployment.keys.all_progress, lambda sample: progress.append(wire.decode(sample.payload))
    )
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and server.poll() is None:
        csv = out / "load_displacement.csv"
        if csv.exists() and len(csv.read_text().splitlines()) >= 4:  # header + λ=0 + 2 steps
            break
        time.sleep(0.02)
    assert server.poll() is None, f"the server ended before it was killed: {server.stdout.read()}"
    server.kill()
    server.wait()
    assert not (out / "result.json").exists()
    resumed = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=240)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    result = json.loads((out / "result.json").read_text())
    undisturbed = run_job(job, tmp_path / "undisturbed", workers=0)
    assert _numbers(result) == _numbers(undisturbed)
    # the server published its progress on zenoh: the job's key, steps, the live worker
    listener.undeclare()
    solving = [m for m in progress if m["phase"] == "solving"]
    assert solving and all(m["job"] == "server" for m in progress)
    assert max(m["step"] for m in solving) >= 2 and solving[-1]["workers_alive"] == 1
    assert any(m["eta_s"] is not None for m in solving)


@pytest.mark.zenoh
def test_corrupt_committed_state_fails_the_job_with_the_file_named(deployment):
    """A committed file corrupted on disk is named when a worker reads it. (The resumed run
    uses a new worker, as a resume after a crash of the whole deployment does; a worker
    that cached the file's states reads it again too once the file changed:
    tests/services/test_affinity.py.)"""
    first_worker = deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    out = deployment.root / "corrupt"
    first = run_job(_job(), out, remote=RemoteContext(disp, deployment.root), stop_after=1)
    assert first["status"] == "interrupted"
    first_worker.send_signal(signal.SIGTERM)
    assert first_worker.wait(30) == 0
    deployment.spawn("w1")
    deadline = time.monotonic() + 60
    while disp.alive() != ["w1"]:
        assert time.monotonic() < deadline, disp.alive()
        time.sleep(0.05)
    store = RVEStore(out / "rve")
    step = store.latest_step()
    name, _ = store.manifest(step)[3]
    path = store.step_folder(step) / name
    data = bytearray(path.read_bytes())
    data[100] ^= 0x55
    path.write_bytes(bytes(data))
    result = run_job(_job(), out, remote=RemoteContext(disp, deployment.root), resume=True)
    assert result["status"] == "failed"
    assert "checksum mismatch" in result["message"] and name in result["message"]
    assert store.committed_steps()[-1] == step  # nothing committed over it


def _children_of(pid):
    """Worker processes started with --parent-pid pid (from /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = open(f"/proc/{entry}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"--parent-pid" in cmd and cmd[cmd.index(b"--parent-pid") + 1] == str(pid).encode():
            found.append(int(entry))
    return found


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL])
@pytest.mark.zenoh
def test_embedded_run_stopped_leaves_no_worker_behind(tmp_path, signum):
    """fe2dem run --workers 2 (router in-process, two worker processes): SIGTERM stops it
    like Ctrl-C (status "interrupted", resumable); after SIGKILL its workers notice the
    parent is gone and leave."""
    job_file = tmp_path / "job.toml"
    job_file.write_text(job_toml(steps=40, name="long"))
    out = tmp_path / "long"
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "run",
            str(job_file),
            "--out",
            str(out),
            "--workers",
            "2",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and run.poll() is None:
        csv = out / "load_displacement.csv"
        if csv.exists() and len(csv.read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    workers = _children_of(run.pid)
    assert run.poll() is None and len(workers) == 2
    run.send_signal(signum)
    run.wait(timeout=60)
    if signum == signal.SIGTERM:
        result = json.loads((out / "result.json").read_text())
        assert result["status"] == "interrupted" and (out / "checkpoint.h5").exists()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and any(
        os.path.exists(f"/proc/{p}")
        and b"zombie" not in open(f"/proc/{p}/status", "rb").read().lower()
        for p in workers
    ):
        time.sleep(0.1)
    left = [
        p
        for p in workers
        if os.path.exists(f"/proc/{p}")
        and b"zombie" not in open(f"/proc/{p}/status", "rb").read().lower()
    ]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived fe2dem run"


@pytest.mark.zenoh
def test_fe2dem_router_process_serves_a_job_and_stops_on_sigterm(tmp_path, reference):
    """The router as its own process (fe2dem router), a worker and this server as clients."""
    keys = Keys(f"r{uuid.uuid4().hex[:10]}")
    root = tmp_path / "store"
    root.mkdir()

    def start_router(port):
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "router",
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--log-level",
                "WARNING",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        first = proc.stdout.readline()
        if "router listening" not in first:
            rest = proc.communicate(timeout=30)[0]
            raise RuntimeError(f"fe2dem router did not start: {first}{rest}")
        return proc

    port, router = with_free_port(start_router)
    endpoint = f"tcp/127.0.0.1:{port}"
    worker = None
    try:
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "worker",
                "--connect",
                endpoint,
                "--store",
                str(root),
                "--namespace",
                keys.ns,
                "--id",
                "w0",
                "--log-level",
                "WARNING",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        with open_session(ZenohSettings(mode="client", connect=(endpoint,))) as session:
            disp = Dispatcher(session, keys)
            try:
                _wait_alive(disp, 1)
                result = run_job(_job(), root / "j", remote=RemoteContext(disp, root))
            finally:
                disp.close()
        assert result["status"] == "done" and _numbers(result) == _numbers(reference)
    finally:
        for proc in (worker, router):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        assert router.wait(timeout=20) == 0
        if worker is not None:
            assert worker.wait(timeout=20) == 0


def solve_builders(n, tangent=False):
    """Request builders of n one-point solve batches (points 0 … n−1, F = 1) of job "j"."""
    return [
        (
            lambda request, g=g: wire.encode(
                "solve",
                job="j",
                request=request,
                step=0,
                points=np.array([g], np.int64),
                F=np.eye(2)[None],
                tangent=tangent,
                persist=False,
            )
        )
        for g in range(n)
    ]


class _FakeSession:
    """Just enough of a zenoh session for the dispatcher: two workers that answer every
    query after their own delay (the scheduling policy, without the transport)."""

    class _Sample:
        def __init__(self, key):
            import zenoh

            self.key_expr, self.kind = key, zenoh.SampleKind.PUT

    class _Reply:
        def __init__(self, payload):
            self.ok = type("Ok", (), {"payload": payload})()
            self.err = None

    def __init__(self, keys, delays, liars=()):
        self.keys, self.delays, self.liars = keys, delays, set(liars)

    def liveliness(self):
        session = self

        class _Liveliness:
            def declare_subscriber(self, key, callback, history=True):
                for worker in session.delays:
                    callback(_FakeSession._Sample(session.keys.worker_alive(worker)))
                return type("Sub", (), {"undeclare": lambda self: None})()

        return _Liveliness()

    def get(self, key, payload=None, timeout=None):
        worker = key.split("/")[-2]
        time.sleep(self.delays[worker])
        msg = wire.decode(payload)
        k = len(msg["points"])
        zeros = np.zeros((k, 2, 2))
        points = msg["points"] + (1000 if worker in self.liars else 0)
        reply = wire.encode(
            "solve_reply",
            request=msg["request"],
            worker=worker,
            points=points,
            P=zeros,
            sigma=zeros,
            A=None,
            status=np.zeros(k, np.int64),
            iterations=np.zeros(k, np.int64),
            contacts=np.zeros(k, np.int64),
            n_particles=np.zeros(k, np.int64),
            fallbacks=np.zeros(k, bool),
            trial="trial/x.h5",
            trial_sha256="0",
            timing={},
        )
        return [self._Reply(reply)]


def test_faster_workers_get_more_batches():
    """Worker "fast" answers in 10 ms, "slow" in 40 ms; 60 batches: the pull scheduling gives
    the fast one about four times as many (measured 47 : 13; with equal delays 30 : 30), and
    every batch comes back once, in order."""
    keys = Keys("fake")
    disp = Dispatcher(
        _FakeSession(keys, {"fast": 0.01, "slow": 0.04}), keys, DispatchSettings(max_in_flight=1)
    )
    try:
        replies = disp.run(solve_builders(60))
    finally:
        disp.close()
    assert [int(r["points"][0]) for r in replies] == list(range(60))
    fast, slow = disp.workers["fast"].served, disp.workers["slow"].served
    assert fast + slow == 60 and fast >= 2.5 * slow, (fast, slow)


def test_a_reply_for_other_points_or_without_the_tangent_is_sent_again():
    """Worker "liar" answers every batch with other points: with the batches' expectations
    given, each of its replies is refused and its batch re-sent, so every batch comes back
    from "honest" with its own points; a tangent asked for and missing (both workers answer
    without A) fails the call after max_attempts."""
    keys = Keys("fake")

    def builders(tangent):
        return solve_builders(12, tangent)

    expect = [(np.array([g], np.int64), False) for g in range(12)]
    disp = Dispatcher(
        _FakeSession(keys, {"liar": 0.001, "honest": 0.001}, liars={"liar"}),
        keys,
        DispatchSettings(max_in_flight=1, quarantine_s=0.0, max_attempts=100),
    )
    try:
        replies = disp.run(builders(False), expect=expect)
        assert [int(r["points"][0]) for r in replies] == list(range(12))
        assert all(r["worker"] == "honest" for r in replies)
        assert disp.workers["liar"].failures >= 1 and disp.workers["liar"].served == 0
    finally:
        disp.close()
    disp = Dispatcher(_FakeSession(keys, {"w": 0.001}), keys, DispatchSettings(max_attempts=2))
    try:
        with pytest.raises(DispatchError, match="no tangent although one was asked for"):
            disp.run(builders(True), expect=[(e[0], True) for e in expect])
    finally:
        disp.close()


# ------------------------------------------------------------------ affinity over zenoh
# (the placement rules and the worker's cache: tests/services/test_affinity.py)
def _recording(disp):
    """Wrap ``disp.run`` to keep (affinity keys, replies) of every call."""
    calls = []
    run = disp.run

    def recorded(builders, *args, affinity=None, **kw):
        replies = run(builders, *args, affinity=affinity, **kw)
        calls.append((affinity, replies))
        return replies

    disp.run = recorded
    return calls


@pytest.mark.zenoh
@pytest.mark.slow
def test_affinity_holds_over_a_job_and_first_iterations_read_nothing(deployment, reference):
    """Two workers, 4 batches of 2 points (all in flight at once): after the first call
    every batch goes to the same worker for the whole job, and no solve reads a state from
    the store after the first (a step's first iteration included: the worker cached the
    states it wrote at the commit).  The result is the in-process one, bit for bit."""
    deployment.spawn("w0")
    deployment.spawn("w1")
    disp = deployment.dispatcher(timeout_s=60)
    _wait_alive(disp, 2)
    calls = _recording(disp)
    result = run_job(
        _job(),
        deployment.root / "aff",
        remote=RemoteContext(disp, deployment.root, batch_points=2),
    )
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    owner = {}
    for affinity, replies in calls:
        assert affinity is not None and len(affinity) == 4
        for key, reply in zip(affinity, replies):
            owner.setdefault(key, set()).add(reply["worker"])
    assert all(len(w) == 1 for w in owner.values()), owner
    assert set().union(*owner.values()) == {"w0", "w1"}
    assert disp.stats.unplaced == 4 and disp.stats.gone == disp.stats.busy == 0
    assert disp.stats.preferred == disp.stats.sends - 4 > 0
    assert sum(r["cache_misses"] for r in calls[0][1]) == 8
    misses = [r["cache_misses"] for _, replies in calls[1:] for r in replies]
    assert len(misses) > 8 and sum(misses) == 0, misses


@pytest.mark.zenoh
@pytest.mark.slow
def test_batches_fall_back_when_the_preferred_worker_is_killed(deployment, reference):
    """w0 is killed (SIGKILL) in the second step: its batches go to w1 ('gone'), the
    states it held are read or recomputed there, and the result is the in-process one."""
    victim = deployment.spawn("w0")
    deployment.spawn("w1")
    disp = deployment.dispatcher(timeout_s=60)
    _wait_alive(disp, 2)
    calls = _recording(disp)
    killed = {}

    def on_progress(p):
        if p.step >= 1 and p.points_done >= 2 and not killed:
            victim.send_signal(signal.SIGKILL)
            victim.wait()
            killed["calls"] = len(calls)

    result = run_job(
        _job(),
        deployment.root / "kill",
        remote=RemoteContext(disp, deployment.root, batch_points=2),
        on_progress=on_progress,
    )
    assert killed, "the worker was not killed during the run"
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    assert disp.stats.gone >= 1
    later = [r["worker"] for _, replies in calls[killed["calls"] + 1 :] for r in replies]
    assert later and set(later) == {"w1"}
