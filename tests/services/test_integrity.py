"""What the runner and the workers read back is verified, and a crash anywhere in a commit
leaves a resumable job: remote jobs run here on in-process workers (the real dispatcher
and :class:`~micro_worker.service.worker.Worker`, no zenoh), so faults can be injected at
every write."""

import json
import threading
import tomllib

import numpy as np
import pytest

from macro_server.distributed.dispatch import Dispatcher, DispatchSettings
from macro_server.job import JobFailed, RemoteContext, run_job
from macro_server.job.schema import parse_job
from micro_worker.service import wire
from micro_worker.service.keys import Keys
from micro_worker.service.store import RVEStore
from micro_worker.service.worker import Worker

from helpers import job_toml


def _job(steps=3, **kw):
    return parse_job(tomllib.loads(job_toml(steps=steps, **kw)))


def _numbers(result):
    return (
        [s["reactions"] for s in result["steps"]],
        result["gauss"]["P"],
        [s["load"] for s in result["steps"]],
    )


class LocalSession:
    """Just enough of a zenoh session for the dispatcher: each query is answered by an
    in-process :class:`Worker` (one at a time per worker, as a worker process serves)."""

    class _Sample:
        def __init__(self, key):
            import zenoh

            self.key_expr, self.kind = key, zenoh.SampleKind.PUT

    class _Reply:
        def __init__(self, ok, payload):
            body = type("Body", (), {"payload": payload})()
            self.ok, self.err = (body, None) if ok else (None, body)

    def __init__(self, keys, workers: dict):
        self.keys, self.workers = keys, workers
        self.locks = {w: threading.Lock() for w in workers}
        self.errors = []  # the error replies, decoded

    def liveliness(self):
        session = self

        class _Liveliness:
            def declare_subscriber(self, key, callback, history=True):
                for worker in session.workers:
                    callback(LocalSession._Sample(session.keys.worker_alive(worker)))
                return type("Sub", (), {"undeclare": lambda self: None})()

        return _Liveliness()

    def get(self, key, payload=None, timeout=None):
        name = key.split("/")[-2]
        with self.locks[name]:
            ok, reply = self.workers[name].handle(payload)
        if not ok:
            self.errors.append(wire.decode(reply))
        return [self._Reply(ok, reply)]


def remote(root, worker_ids=("w0",), keep_steps=None, **settings):
    """(RemoteContext, session) on in-process workers serving store ``root``."""
    keys = Keys("local")
    workers = {w: Worker(root, w) for w in worker_ids}
    session = LocalSession(keys, workers)
    disp = Dispatcher(session, keys, DispatchSettings(**settings))
    return RemoteContext(disp, root, keep_steps=keep_steps), session


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The in-process run of the 3-step test job (what every remote run must give)."""
    return run_job(_job(), tmp_path_factory.mktemp("local"), workers=0)


def test_a_remote_run_on_in_process_workers_equals_the_in_process_run(tmp_path, reference):
    ctx, _ = remote(tmp_path)
    result = run_job(_job(), tmp_path / "job", remote=ctx)
    ctx.dispatcher.close()
    assert result["status"] == "done"
    assert _numbers(result) == _numbers(reference)


def _set_mu(path, mu):
    import h5py

    with h5py.File(path, "r+") as fh:
        groups = [json.loads(g) for g in json.loads(fh.attrs["params"])]
        for g in groups:
            g["contact"]["mu"] = mu
        fh.attrs["params"] = json.dumps([json.dumps(g) for g in groups])


def test_an_altered_set_up_file_makes_resume_refuse_naming_it(tmp_path, reference):
    """μ 0.5 → 0.4 in the job's rve/setup.h5, then --resume: before checksums the job ended
    "done" with other numbers; now the resume refuses and names the file, and a worker
    asked anyway answers an error naming it (and goes on serving)."""
    ctx, session = remote(tmp_path)
    out = tmp_path / "job"
    first = run_job(_job(), out, remote=ctx, stop_after=1)
    assert first["status"] == "interrupted"
    store = RVEStore(out / "rve")
    original = store.setup_file.read_bytes()
    _set_mu(store.setup_file, 0.4)
    ctx, session = remote(tmp_path)  # fresh workers, as after a restart of the deployment
    with pytest.raises(JobFailed, match=f"{store.setup_file}: checksum mismatch: the file was"):
        run_job(_job(), out, remote=ctx, resume=True)
    assert store.committed_steps() == [0, 1]  # nothing committed or discarded
    # a worker asked anyway answers an error naming the file (not retried elsewhere), and
    # serves the same request once the file is put back
    solve = wire.encode(
        "solve",
        job="job",
        request="ab" * 8,
        step=1,
        points=np.array([0], np.int64),
        F=np.eye(2)[None],
        tangent=False,
        persist=False,
    )
    worker = session.workers["w0"]
    ok, raw = worker.handle(solve)
    err = wire.decode(raw)
    assert not ok and f"{store.setup_file}: checksum mismatch" in err["error"]
    assert not err["retry"]
    store.setup_file.write_bytes(original)
    ok, raw = worker.handle(solve)
    assert ok and wire.decode(raw)["kind"] == "solve_reply"
    ctx.dispatcher.close()
