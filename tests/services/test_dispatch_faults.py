"""Faults of the dispatcher over real zenoh that a real worker cannot easily be made to
show: a worker that fails every batch at once (its store lags), one that takes batches and
never answers; the worker's SIGTERM with batches queued; how fast a cancel ends a call; the
field an error reply names.  The fake workers are zenoh sessions of this test (a liveliness
token and a solve queryable), next to real worker processes."""

import threading
import time

import numpy as np
import pytest
from test_services import (
    _FakeSession,
    _job,
    _numbers,
    _wait_alive,
    deployment,
    reference,
    solve_builders,
)

from macro_server.distributed.dispatch import Dispatcher, DispatchSettings
from macro_server.job import RemoteContext, run_job
from micro_worker.service import wire
from micro_worker.service.keys import Keys
from micro_worker.service.transport import ZenohSettings, open_session

_FIXTURES = (deployment, reference)  # test_services' fixtures, used here by name

# ------------------------------------------------------------------ placement, no transport
_LAGGING = "store: /lagging/rve/steps.json: missing"


class _FailingSession(_FakeSession):
    """The fake session of test_services with workers that answer every query at once with
    the retryable error of a lagging store (``failing``), and workers that join later
    (``join(worker)``)."""

    class _Err:
        def __init__(self, payload):
            self.ok, self.err = None, type("Err", (), {"payload": payload})()

    def __init__(self, keys, delays, failing=(), later=()):
        super().__init__(keys, {w: d for w, d in delays.items() if w not in later})
        self.all_delays, self.failing = dict(delays), set(failing)
        self.sent: list[tuple[str, int]] = []  # (worker, first point) of every query

    def liveliness(self):
        session, inner = self, super().liveliness()

        class _Liveliness:
            def declare_subscriber(self, key, callback, history=True):
                session.callback = callback
                return inner.declare_subscriber(key, callback, history)

        return _Liveliness()

    def join(self, worker):
        self.delays[worker] = self.all_delays[worker]
        self.callback(_FakeSession._Sample(self.keys.worker_alive(worker)))

    def get(self, key, payload=None, timeout=None):
        worker = key.split("/")[-2]
        msg = wire.decode(payload)
        self.sent.append((worker, int(msg["points"][0])))
        if worker in self.failing:
            return [
                self._Err(
                    wire.encode(
                        "error",
                        request=msg["request"],
                        worker=worker,
                        error=_LAGGING,
                        field=None,
                        retry=True,
                    )
                )
            ]
        return super().get(key, payload, timeout)


def test_a_resent_batch_never_goes_back_to_a_worker_that_failed_it():
    """Workers a and b fail every batch at once, c answers in 20 ms (quarantine off, to see
    the placement rule alone): a batch failed by a and then by b waits for c instead of
    going back to a — on the old rule (not the worker of the *last* failure) it went
    a, b, a, b, a and failed the call after five sends."""
    keys = Keys("fake")
    session = _FailingSession(keys, {"a": 0.0, "b": 0.0, "c": 0.02}, failing={"a", "b"})
    disp = Dispatcher(session, keys, DispatchSettings(max_in_flight=1, quarantine_after=1000))
    try:
        replies = disp.run(solve_builders(6))
    finally:
        disp.close()
    assert [int(r["points"][0]) for r in replies] == list(range(6))
    assert {r["worker"] for r in replies} == {"c"}
    for g in range(6):  # each failing worker saw each batch at most once
        sent = [w for w, p in session.sent if p == g]
        assert sent.count("a") <= 1 and sent.count("b") <= 1, (g, sent)
    assert disp.last_stats.failed == disp.workers["a"].failures + disp.workers["b"].failures


def test_a_worker_failing_in_a_row_is_quarantined_named_and_tried_again():
    """Only "bad" is alive at first (it fails every batch at once); "good" joins 0.5 s
    later.  The old dispatcher sent every batch to bad five times and failed the call in
    milliseconds; now bad is put aside after three failures in a row (named in the stats,
    the waiting status and its WorkerInfo), the call waits, and good answers everything.
    Its quarantine over, bad is given a chance again, and one failure puts it aside again."""
    keys = Keys("fake")
    session = _FailingSession(keys, {"bad": 0.0, "good": 0.01}, failing={"bad"}, later={"good"})
    disp = Dispatcher(session, keys, DispatchSettings(quarantine_s=0.6))
    seen = []
    disp.status = seen.append
    timer = threading.Timer(0.5, session.join, ["good"])
    timer.start()
    try:
        replies = disp.run(solve_builders(8))
        assert {r["worker"] for r in replies} == {"good"}
        assert list(disp.last_stats.quarantined) == ["bad"]
        assert "steps.json: missing" in disp.last_stats.quarantined["bad"]
        assert any("quarantined: bad" in text for text in seen), seen
        bad = disp.workers["bad"]
        assert bad.served == 0 and 3 <= bad.failures <= 4 and bad.streak == bad.failures
        assert "bad" in disp.quarantined()
        # after its quarantine, bad gets one batch again; failing it, it is put aside again
        time.sleep(0.7)
        assert disp.quarantined() == {}
        before = bad.failures
        replies = disp.run(solve_builders(8))
        assert {r["worker"] for r in replies} == {"good"}
        assert 1 <= bad.failures - before <= 2 and "bad" in disp.quarantined()
    finally:
        timer.cancel()
        disp.close()


def test_a_stuck_send_is_sent_again_at_the_tail_and_its_late_answer_harms_nothing():
    """Worker "slow" answers in 0.6 s, "fast" in 10 ms; stuck after 0.1 s (floor) here.
    While batches wait for a slot nothing is sent twice (slow's two batches cost no one
    capacity); at the tail slow's two are sent again to fast, whose answers win: the call
    ends long before slow answers, each batch answered once (``on_done`` once, its own
    points).  Slow's late answers come during the next call, which they do not disturb."""
    keys = Keys("fake")
    session = _FailingSession(keys, {"slow": 0.6, "fast": 0.01})
    disp = Dispatcher(session, keys, DispatchSettings(stuck_floor_s=0.1, stuck_factor=4.0))
    try:
        done = []
        t0 = time.monotonic()
        replies = disp.run(solve_builders(12), on_done=lambda i, r: done.append(i))
        took = time.monotonic() - t0
        assert sorted(done) == list(range(12))
        assert [int(r["points"][0]) for r in replies] == list(range(12))
        assert {r["worker"] for r in replies} == {"fast"} and took < 0.5, took
        assert disp.last_stats.stuck == 2 and disp.last_stats.sends == 14
        assert disp.workers["slow"].streak == 2 and disp.quarantined() == {}
        session.delays["fast"] = 0.1  # (the next call still runs when slow answers)
        replies = disp.run(solve_builders(12))
        assert [int(r["points"][0]) for r in replies] == list(range(12))
        time.sleep(0.7)
        slow = disp.workers["slow"]
        assert slow.in_flight == 0 and slow.served >= 2 and slow.streak == 0
    finally:
        disp.close()


def test_a_quarantined_worker_is_named_in_the_progress_and_on_get_workers():
    """The progress message (``workers_quarantined``) and ``GET /workers`` (its quarantine
    left and last error) name the worker put aside."""
    from macro_server.distributed.progress import ProgressPublisher
    from macro_server.job import Progress
    from services.api.routes import workers

    keys = Keys("fake")
    session = _FailingSession(keys, {"bad": 0.0, "good": 0.01}, failing={"bad"})
    sent = []
    session.declare_publisher = lambda key: type(
        "Pub", (), {"put": lambda self, b: sent.append(b), "undeclare": lambda self: None}
    )()
    disp = Dispatcher(session, keys, DispatchSettings(quarantine_after=1))
    try:
        disp.run(solve_builders(4))
        publisher = ProgressPublisher(session, keys, "j", disp)
        publisher(Progress(phase="solving"))
        assert wire.decode(sent[-1])["workers_quarantined"] == ["bad"]
        manager = type("M", (), {"workers": lambda self: disp.report()})()
        report = {w.worker: w for w in workers(manager)["workers"]}
        assert report["bad"].quarantined_s > 0 and "steps.json" in report["bad"].last_error
        assert report["good"].quarantined_s == 0 and report["good"].last_error is None
    finally:
        disp.close()


# ------------------------------------------------------------------ over zenoh
class _FakeWorker:
    """A worker of the test's own making on the deployment's router: ``mode`` "fail"
    answers every solve at once with the retryable error of a lagging store; "silent"
    takes every query and never answers (its token stays: alive, never answering)."""

    def __init__(self, deployment, worker_id, mode):
        self.worker_id, self.mode = worker_id, mode
        self.seen = 0
        self.held = []  # (a query dropped is answered with zero replies: keep them)
        self.session = open_session(ZenohSettings(mode="client", connect=(deployment.endpoint,)))
        keys = deployment.keys
        self.queryable = self.session.declare_queryable(
            keys.worker_solve(worker_id), self._on_query
        )
        self.token = self.session.liveliness().declare_token(keys.worker_alive(worker_id))

    def _on_query(self, query):
        self.seen += 1
        if self.mode == "silent":
            self.held.append(query)
            return
        try:
            request = wire.decode(query.payload).get("request")
        except wire.WireError:
            request = None
        with query:
            query.reply_err(
                wire.encode(
                    "error",
                    request=request,
                    worker=self.worker_id,
                    error="store: /lagging/rve/steps.json: missing",
                    field=None,
                    retry=True,
                )
            )

    def close(self):
        self.token.undeclare()
        self.queryable.undeclare()
        self.held.clear()
        self.session.close()


@pytest.fixture
def fake_workers():
    made = []

    def make(deployment, worker_id, mode):
        made.append(_FakeWorker(deployment, worker_id, mode))
        return made[-1]

    yield make
    for fake in made:
        fake.close()


@pytest.mark.zenoh
def test_a_worker_failing_every_batch_at_once_is_put_aside_and_named(
    deployment, reference, fake_workers
):
    """Two healthy workers and one that answers every batch at once with a retryable
    store error: it is always the least loaded, but re-sends go to the healthy ones, it
    is quarantined after a few failures in a row, the job completes to the in-process
    result, and the stats name it."""
    deployment.spawn("w0")
    deployment.spawn("w1")
    bad = fake_workers(deployment, "bad", "fail")
    disp = deployment.dispatcher()
    _wait_alive(disp, 3)
    t0 = time.monotonic()
    result = run_job(
        _job(),
        deployment.root / "j",
        remote=RemoteContext(disp, deployment.root, batch_points=1),
    )
    took = time.monotonic() - t0
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    # it saw a send per failure before its quarantine (3 in a row, and the one in flight
    # beside), and two more per 30 s quarantine over: not one per batch and iteration (on
    # the old dispatcher: 78 in this job)
    assert 3 <= bad.seen <= 4 + 2 * int(took / 30), (bad.seen, took)
    assert "bad" in disp.stats.quarantined
    assert disp.workers["bad"].served == 0


@pytest.mark.zenoh
def test_a_worker_that_never_answers_does_not_stall_the_job(deployment, reference, fake_workers):
    """A worker that holds its token and takes batches but never answers, next to a
    healthy one: its batches are re-sent once they are outstanding far longer than the
    others take, and the job ends long before the absolute timeout (600 s)."""
    deployment.spawn("w0")
    silent = fake_workers(deployment, "silent", "silent")
    disp = deployment.dispatcher()
    _wait_alive(disp, 2)
    t0 = time.monotonic()
    result = run_job(
        _job(),
        deployment.root / "j",
        remote=RemoteContext(disp, deployment.root, batch_points=1),
    )
    took = time.monotonic() - t0
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    assert silent.seen >= 1 and disp.stats.stuck >= 1
    assert took < 120, took  # (measured: 18 s, of which 10 s is stuck_floor_s)
    print(f"job with a silent worker: {took:.1f} s; stuck after {disp.stuck_after_s():.1f} s")


# ------------------------------------------------------------------ the absolute timeout
def test_the_batch_timeout_is_a_job_field_left_out_of_the_digest():
    """``[dispatch] batch_timeout`` (TOML, and so the REST body): validated with the field
    named; it changes no number, so the digest (checkpoints) ignores it."""
    from macro_server.job.runner import job_digest
    from macro_server.job.schema import JobError, parse_job

    supports = [{"set": "bottom", "component": "y"}, {"set": "bottom_left", "component": "x"}]
    base = {
        "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
        "bc": {"displacement": supports},  # no rigid-body motion free (else refused)
    }
    timed = parse_job({**base, "dispatch": {"batch_timeout": 5}})
    assert timed.dispatch.batch_timeout == 5.0
    assert parse_job(base).dispatch.batch_timeout is None
    assert job_digest(timed) == job_digest(parse_job(base))
    for bad in (0, -1, "soon", float("inf")):
        with pytest.raises(JobError, match="dispatch.batch_timeout"):
            parse_job({**base, "dispatch": {"batch_timeout": bad}})
    with pytest.raises(JobError, match="dispatch.deadline"):
        parse_job({**base, "dispatch": {"deadline": 5}})


@pytest.mark.zenoh
def test_the_jobs_batch_timeout_reaches_the_dispatcher(deployment, reference, fake_workers):
    """The job's ``dispatch.batch_timeout = 3`` is the deadline of its sends: the silent
    worker's batches time out before the stuck detection's 10 s floor and are re-sent, and the
    job ends equal to the in-process run.  A deadline shorter than the dispatcher's own is the
    job's choice, not evidence against a worker: nobody is quarantined for it (found in
    review: ``batch_timeout = 0.1`` in a REST job quarantined every healthy worker of the
    service for 30 s)."""
    import tomllib

    from macro_server.job.schema import parse_job

    from helpers import job_toml

    deployment.spawn("w0")
    fake_workers(deployment, "silent", "silent")
    disp = deployment.dispatcher()
    _wait_alive(disp, 2)
    job = parse_job(tomllib.loads(job_toml() + "\n[dispatch]\nbatch_timeout = 3\n"))
    result = run_job(
        job, deployment.root / "j", remote=RemoteContext(disp, deployment.root, batch_points=1)
    )
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    assert disp.stats.failed > 0 and disp.stats.stuck == 0  # the silent sends timed out
    assert "silent" not in disp.stats.quarantined and "w0" not in disp.stats.quarantined


@pytest.mark.zenoh
def test_fe2dem_run_batch_timeout_overrides_the_job(deployment, tmp_path, monkeypatch):
    """``fe2dem run --batch-timeout S`` reaches the run's RemoteContext (and wins over the
    job's value); 0 is refused with exit status 2."""
    import signal

    import macro_server.job
    from services.cli import main

    from helpers import job_toml

    seen = {}

    def fake_run_job(job, out, remote=None, **kw):
        seen.update(cli=remote.batch_timeout_s, job=job.dispatch.batch_timeout)
        return {"status": "done", "message": "", "steps": [{}], "gauss_points": 8}

    monkeypatch.setattr(macro_server.job, "run_job", fake_run_job)
    path = tmp_path / "job.toml"
    path.write_text(job_toml() + "\n[dispatch]\nbatch_timeout = 99\n")
    common = ["run", str(path), "--connect", deployment.endpoint, "--store"]
    common += [str(deployment.root), "--namespace", deployment.keys.ns, "--quiet"]
    handler = signal.getsignal(signal.SIGTERM)
    try:
        out = str(deployment.root / "x")
        assert main([*common, "--out", out, "--batch-timeout", "7.5"]) == 0
        assert seen == {"cli": 7.5, "job": 99.0}
        assert main([*common, "--out", out]) == 0
        assert seen == {"cli": None, "job": 99.0}
        with pytest.raises(SystemExit) as exit_:
            main([*common, "--out", out, "--batch-timeout", "0"])
        assert exit_.value.code == 2
    finally:
        signal.signal(signal.SIGTERM, handler)


# ------------------------------------------------------------------ claims of docs/services.md
def _solve(points, F, tangent=False):
    import uuid

    return wire.encode(
        "solve",
        job="j",
        request=uuid.uuid4().hex,
        step=0,
        points=np.asarray(points, np.int64),
        F=np.asarray(F, float),
        tangent=tangent,
        persist=False,
    )


def _store(root, n, packing, params):
    from micro_worker.service.batch import TangentSettings
    from micro_worker.service.store import RVEStore

    RVEStore(root / "j" / "rve").create([params] * n, None, TangentSettings(), [packing] * n)


@pytest.mark.zenoh
def test_an_error_reply_over_zenoh_names_the_field(deployment, packing64, frictional):
    """A solve with det F < 0, one with a repeated point and one beyond the job's points:
    each error reply names the field (``field`` and the message), and the worker goes on
    serving (a good request after them is answered)."""
    _store(deployment.root, 2, packing64, frictional)
    deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    key = deployment.keys.worker_solve("w0")
    flip = np.array([[[1.0, 0.0], [0.0, -1.0]]])
    for payload, field in (
        (_solve([0], flip), "F"),
        (_solve([1, 1], np.stack([np.eye(2)] * 2)), "points"),
        (_solve([5], np.eye(2)[None]), "points"),
        (b"\x93garbage", "payload"),
    ):
        replies = list(deployment.session.get(key, payload=payload, timeout=60))
        assert len(replies) == 1 and replies[0].ok is None
        err = wire.decode(replies[0].err.payload)
        assert err["kind"] == "error" and err["field"] == field and not err["retry"], err
        assert f"{field}: " in err["error"], err
    replies = list(deployment.session.get(key, payload=_solve([0], np.eye(2)[None]), timeout=120))
    assert replies[0].ok is not None


@pytest.mark.zenoh
def test_a_worker_stopped_by_sigterm_answers_its_queued_batches_retry(
    deployment, packing64, frictional
):
    """A batch in hand (400 RVEs with tangents, seconds of work) and two queued behind it
    when SIGTERM comes: the one in hand is answered, the queued ones at once with a
    retryable "worker leaving" error, and the worker exits 0."""
    import signal

    from helpers import shear

    n = 402
    _store(deployment.root, n, packing64, frictional)
    proc = deployment.spawn("w0")
    disp = deployment.dispatcher()
    _wait_alive(disp, 1)
    key = deployment.keys.worker_solve("w0")
    warm = list(deployment.session.get(key, payload=_solve([0], np.eye(2)[None]), timeout=120))
    assert warm[0].ok is not None
    big = _solve(range(n - 2), np.stack([shear(0.05)] * (n - 2)), tangent=True)
    small = [_solve([g], shear(0.001)[None]) for g in (n - 2, n - 1)]
    answers = {}

    def ask(name, payload):
        t0 = time.monotonic()
        answers[name] = (list(deployment.session.get(key, payload=payload, timeout=120)), t0)

    threads = [threading.Thread(target=ask, args=("big", big))]
    threads += [threading.Thread(target=ask, args=(k, p)) for k, p in enumerate(small)]
    for t in threads:
        t.start()
        time.sleep(0.05)  # (in this order)
    time.sleep(0.5)
    t_term = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    for t in threads:
        t.join(timeout=180)
    assert proc.wait(timeout=60) == 0
    replies, _ = answers["big"]
    assert len(replies) == 1 and replies[0].ok is not None, "the batch in hand is answered"
    assert wire.decode(replies[0].ok.payload)["timing"]["wall_s"] > 0.6  # (SIGTERM came mid-batch)
    for k in range(2):
        replies, _ = answers[k]
        assert len(replies) == 1 and replies[0].ok is None, f"queued batch {k} was served"
        err = wire.decode(replies[0].err.payload)
        assert err["retry"] is True and "worker leaving" in err["error"], err
    wall = wire.decode(answers["big"][0][0].ok.payload)["timing"]["wall_s"]
    print(f"batch in hand {wall:.1f} s; SIGTERM to exit {time.monotonic() - t_term:.1f} s")


def _cancel_time(disp, delay=0.7) -> float:
    """Seconds from setting the cancel event (``delay`` s into a call of four batches) to
    the call's DispatchCancelled."""
    from macro_server.distributed.dispatch import DispatchCancelled

    cancel = threading.Event()
    at = {}

    def fire():
        at["t"] = time.monotonic()
        cancel.set()

    timer = threading.Timer(delay, fire)
    timer.start()
    try:
        with pytest.raises(DispatchCancelled):
            disp.run(solve_builders(4), cancel=cancel)
        return time.monotonic() - at["t"]
    finally:
        timer.cancel()


@pytest.mark.zenoh
def test_a_cancelled_call_gives_up_within_half_a_second(deployment, fake_workers):
    """docs/services.md: a cancelled call ends within 0.5 s, while it waits for workers
    and with batches in flight (on a worker that never answers); asserted with a margin
    of two for a loaded machine."""
    delays = (0.71, 0.74, 0.77, 0.79)  # (the cancel at several phases of the call's polling)
    took = {}
    waiting = deployment.dispatcher()  # no worker yet: the call waits
    took["waiting"] = max(_cancel_time(waiting, d) for d in delays)
    fake_workers(deployment, "silent", "silent")
    in_flight = deployment.dispatcher()
    _wait_alive(in_flight, 1)
    took["in flight"] = max(_cancel_time(in_flight, d) for d in delays)
    print("cancel to DispatchCancelled, at most:", {k: f"{v:.3f} s" for k, v in took.items()})
    assert all(v < 1.0 for v in took.values()), took
