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
from micro_worker.service.store import RVEStore, StoreError
from micro_worker.service.worker import Worker

from helpers import job_toml, set_setup_mu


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
    set_setup_mu(store.setup_file, 0.4)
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


def test_a_store_of_another_job_is_refused_on_resume_naming_what_differs(tmp_path, reference):
    """The store of a job with another seed (same relaxation settings: other packings) in
    the job's folder: before, only the relaxation settings were compared and the resume
    ran on the other job's RVEs; now it refuses, naming setup.h5 and the first item that
    differs. The job's own store resumes to the uninterrupted result."""
    import shutil

    ctx, _ = remote(tmp_path)
    other = parse_job(tomllib.loads(job_toml(steps=3).replace("seed = 0", "seed = 1")))
    assert other.material.seed == 1
    assert run_job(other, tmp_path / "other", remote=ctx, stop_after=1)["status"] == "interrupted"
    out = tmp_path / "job"
    assert run_job(_job(), out, remote=ctx, stop_after=1)["status"] == "interrupted"
    shutil.move(out / "rve", tmp_path / "own")
    shutil.copytree(tmp_path / "other" / "rve", out / "rve")
    setup = out / "rve" / "setup.h5"
    with pytest.raises(
        JobFailed,
        match=f"cannot resume: {setup}: the store's set-up differs from the job's: "
        f"the initial state of Gauss point 0",
    ):
        run_job(_job(), out, remote=ctx, resume=True)
    shutil.rmtree(out / "rve")
    shutil.move(tmp_path / "own", out / "rve")
    resumed = run_job(_job(), out, remote=ctx, resume=True)
    ctx.dispatcher.close()
    assert resumed["status"] == "done"
    assert _numbers(resumed) == _numbers(reference)


# ------------------------------------------------------------------ files that cannot be written
NEO_HOOKE = """
name = "nh"
[mesh]
type = "rectangle"
nx = 2
ny = 1
element = "tri3"
[[bc.displacement]]
set = "bottom"
component = "x"
[[bc.displacement]]
set = "bottom"
component = "y"
[[bc.displacement]]
set = "top"
component = "x"
value = 0.2
[material]
type = "neo_hooke"
mu = 1.0
lam = 2.0
[solver]
steps = 4
rtol = 1e-10
utol = 1e-10
[output]
figures = false
"""


def _fe2dem(*argv):
    """``fe2dem`` in this process: (exit status, stdout, stderr)."""
    import contextlib
    import io

    from services.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def read_only_mount(tmp_path):
    """A tmpfs at tmp_path/ro, remounted read-only by ``seal()`` (root writes through
    chmod, not through a read-only mount); unmounted at the end."""
    import subprocess

    point = tmp_path / "ro"
    point.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(point)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield point, lambda: subprocess.run(["mount", "-o", "remount,ro", str(point)], check=True)
    finally:
        subprocess.run(["umount", "-l", str(point)], check=True)


def test_a_read_only_job_folder_ends_fe2dem_run_with_one_line_naming_the_path(
    tmp_path, read_only_mount
):
    """Before: a traceback ending in OSError. Now one line "fe2dem: …" naming the path the
    run could not write, exit status 1 — for a folder holding a finished run (with and
    without --resume), an empty one, and one that cannot be created."""
    point, make_read_only = read_only_mount
    job = tmp_path / "nh.toml"
    job.write_text(NEO_HOOKE)
    code, _, _ = _fe2dem("run", job, "--workers", "0", "--out", point / "done", "--quiet")
    assert code == 0
    (point / "empty").mkdir()
    make_read_only()
    cases = [
        (["--out", point / "done"], point / "done" / "checkpoint.h5"),  # removed first
        (["--out", point / "done", "--resume"], point / "done" / "fields.xdmf"),
        (["--out", point / "empty"], point / "empty" / "fields"),
        (["--out", point / "new"], point / "new"),
    ]
    for options, path in cases:
        code, out, err = _fe2dem("run", job, "--workers", "0", "--quiet", *options)
        assert code == 1, (options, out, err)
        assert err == f"fe2dem: cannot write the job's files: {path}: Read-only file system; " \
            f"no step was committed\n", (options, err)  # fmt: skip
        assert out == ""
    # an RVE job run the default way (embedded workers): refused before any worker starts
    rve = tmp_path / "rve.toml"
    rve.write_text(job_toml())
    code, out, err = _fe2dem("run", rve, "--out", point / "new", "--quiet")
    assert (code, out) == (1, "")
    assert err == f"fe2dem: cannot write the job's files: {point / 'new'}: Read-only file system\n"


def test_a_write_failing_mid_run_fails_the_job_naming_the_file_and_resume_continues(
    tmp_path, monkeypatch
):
    """The third checkpoint write fails (EROFS, injected at the rename): the run fails with
    the file named, the steps in result.json are those of the checkpoint (memory and disk
    agree), and --resume then ends where an undisturbed run ends. Before, the step not
    committed stayed in fields/, fields.xdmf and load_displacement.csv (until a resume):
    now those agree with result.json at once."""
    import errno

    from micro_worker import files

    job = tmp_path / "nh.toml"
    job.write_text(NEO_HOOKE)
    assert _fe2dem("run", job, "--workers", "0", "--out", tmp_path / "full", "--quiet")[0] == 0
    replace, calls = files.os.replace, []

    def failing(src, dst):
        if str(dst).endswith("checkpoint.h5"):
            calls.append(dst)
            if len(calls) == 3:
                raise OSError(errno.EROFS, "Read-only file system", str(src))
        return replace(src, dst)

    monkeypatch.setattr(files.os, "replace", failing)
    out = tmp_path / "part"
    code, stdout, err = _fe2dem("run", job, "--workers", "0", "--out", out, "--quiet")
    monkeypatch.undo()
    assert code == 1 and err == ""
    assert stdout.startswith(
        f"failed: cannot write the job's files: {out / 'checkpoint.h5'}: Read-only file system"
    )
    result = json.loads((out / "result.json").read_text())
    from macro_server.job.checkpoint import Checkpoint

    cp = Checkpoint.read(out / "checkpoint.h5", result_digest(job), 4, False)
    assert result["status"] == "failed" and result["steps"] == cp.steps and len(cp.steps) == 2
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    steps = [f"step_{k:05d}.h5" for k in range(len(cp.steps))]
    assert sorted(p.name for p in (out / "fields").iterdir()) == ["mesh.h5"] + steps
    xdmf = (out / "fields.xdmf").read_text()
    assert [name for name in steps + ["step_00002.h5"] if name in xdmf] == steps
    assert xdmf.count('GridType="Uniform"') == len(cp.steps)
    rows = (out / "load_displacement.csv").read_text().splitlines()[1:]
    assert [float(r.split(",")[1]) for r in rows] == [s["load"] for s in result["steps"]]
    code, _, _ = _fe2dem("run", job, "--workers", "0", "--out", out, "--quiet", "--resume")
    assert code == 0
    full = json.loads((tmp_path / "full" / "result.json").read_text())
    resumed = json.loads((out / "result.json").read_text())
    assert _without_wall(resumed) == _without_wall(full) and resumed["gauss"] == full["gauss"]


def result_digest(job_file):
    from macro_server.job.runner import job_digest
    from macro_server.job.schema import load_job

    return job_digest(load_job(job_file))


def _without_wall(result):
    return [{k: v for k, v in s.items() if k != "wall_s"} for s in result["steps"]]


def test_a_worker_on_another_store_root_is_named_and_keeps_serving(tmp_path):
    """A worker whose --store is not the server's: before, the job failed with "internal
    error (FileNotFoundError)" (a worker with a stale copy of the job) or only the job folder;
    now the error names the missing store path and the worker's root, and the worker
    serves the next request."""
    import shutil

    server, other = tmp_path / "server", tmp_path / "other"
    server.mkdir()
    other.mkdir()
    ctx, _ = remote(server)
    assert run_job(_job(), server / "job", remote=ctx, stop_after=1)["status"] == "interrupted"
    # a worker on an empty root: its error reply names the store path it looked for
    ctx, session = remote(other)
    ctx.root = server
    result = run_job(_job(), server / "job", remote=ctx, resume=True)
    assert result["status"] == "failed"
    missing = other / "job" / "rve"
    assert f"{missing}: missing: no RVE store for job 'job' under this worker's store root " \
        f"{other}" in result["message"]  # fmt: skip
    assert session.errors and not session.errors[0]["retry"]
    # ... and serves a job of its own root
    ctx2, _ = remote(other)
    ctx2.dispatcher = Dispatcher(session, session.keys, DispatchSettings())
    assert run_job(_job(), other / "mine", remote=ctx2, stop_after=1)["status"] == "interrupted"
    # a worker on a root holding a stale copy of the job: the commit names the file it
    # did not find here
    shutil.copytree(server / "job", other / "job")
    ctx, _ = remote(other)
    ctx.root = server
    result = run_job(_job(), server / "job", remote=ctx, resume=True)
    assert result["status"] == "failed"
    assert f"{server / 'job' / 'rve' / 'trial'}/" in result["message"]
    assert "missing; worker w0 reported writing it" in result["message"]
    assert RVEStore(server / "job" / "rve").committed_steps() == [0, 1]  # nothing lost


# ------------------------------------------------------------------ crashes and --keep-steps
class Crash(BaseException):
    """The process dies here (nothing in the runner catches it, as nothing outlives a kill)."""


def _writes(monkeypatch, crash_at=None):
    """Record every file write's rename (``files.commit``) and every hard link of the store's
    commit, in order, as (kind, path); ``crash_at`` = (index, "before" | "after") raises
    :class:`Crash` at that event."""
    import os

    from micro_worker import files

    events = []
    commit, link = files.commit, os.link

    def event(kind, path, act):
        k = len(events)
        events.append((kind, Path(path)))
        if crash_at == (k, "before"):
            raise Crash(f"before {kind} {path}")
        result = act()
        if crash_at == (k, "after"):
            raise Crash(f"after {kind} {path}")
        return result

    monkeypatch.setattr(
        files, "commit", lambda tmp, path, durable=True: event(
            "write", path, lambda: commit(tmp, path, durable=durable)
        )
    )  # fmt: skip
    monkeypatch.setattr(os, "link", lambda src, dst: event("link", dst, lambda: link(src, dst)))
    if crash_at is not None:  # a killed process rolls nothing back: a failed commit's rollback
        from macro_server.job.runner import JobRun  # (an error, not a crash) does not run

        monkeypatch.setattr(JobRun, "_roll_back", lambda self, committed: None)
    return events


from pathlib import Path  # noqa: E402


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """A remote run (keep_steps=2) with the order of its writes."""
    root = tmp_path_factory.mktemp("uninterrupted")
    with pytest.MonkeyPatch.context() as mp:
        events = _writes(mp)
        ctx, _ = remote(root, keep_steps=2)
        result = run_job(_job(), root / "job", remote=ctx)
        ctx.dispatcher.close()
    assert result["status"] == "done"
    return result, events, RVEStore(root / "job" / "rve").committed_steps()


def _label(path):
    """A written file's name; a state file's folder (its name holds the request id)."""
    return path.parent.name if "rve" in path.parts and path.suffix == ".h5" else path.name


def _step_window(events):
    """The events of the second loaded step: after step 1's checkpoint, to step 2's."""
    marks = [k for k, (kind, p) in enumerate(events) if p.name == "checkpoint.h5"]
    return list(range(marks[1] + 1, marks[2] + 1))


def test_the_writes_of_a_step_are_those_the_crash_test_covers(uninterrupted):
    result, events, steps = uninterrupted
    names = [(kind, _label(p)) for kind, p in (events[k] for k in _step_window(events))]
    assert names == [
        ("write", "trial"),  # the worker's persist
        ("link", "step_000002"),  # the store's commit: the state file linked, ...
        ("write", "manifest.json"),  # ... the manifest, ...
        ("write", "steps.json"),  # ... the commit record (the step is now committed) ...
        ("write", "steps.json"),  # ... and pruned to two steps (keep_steps = 2)
        ("write", "step_00002.h5"),  # the runner: the step's fields, ...
        ("write", "fields.xdmf"),
        ("write", "load_displacement.csv"),
        ("write", "checkpoint.h5"),  # ... and the checkpoint (the step is resumable from)
    ]
    assert steps == [0, 2, 3]


def _crash_points():
    # (k-th event of the step's window, when): the link only before (its "after" is the
    # manifest's "before"); k = 9: the end's result.json, the last write of the run
    points = []
    for k in range(10):
        points.append((k, "before"))
        if k != 1:
            points.append((k, "after"))
    return points


@pytest.mark.slow
@pytest.mark.parametrize("k, when", _crash_points())
def test_a_crash_at_any_write_of_a_commit_resumes_to_the_uninterrupted_result(
    tmp_path, monkeypatch, uninterrupted, k, when
):
    """The server dies before or after each write of a step's commit (the worker's trial
    file, the store's link, manifest, commit record and prune, the runner's fields, XDMF,
    CSV and checkpoint) or of the final result.json: --resume, on fresh workers, continues
    from the last committed step and ends with the numbers and the store of the
    uninterrupted run."""
    reference_result, events, reference_steps = uninterrupted
    index = _step_window(events)[k] if k < 9 else len(events) - 1
    assert k < 9 or events[index][1].name == "result.json"
    kind, path = events[index]
    crashing = _writes(monkeypatch, crash_at=(index, when))
    ctx, _ = remote(tmp_path, keep_steps=2)
    with pytest.raises(Crash):
        run_job(_job(), tmp_path / "job", remote=ctx)
    ctx.dispatcher.close()
    monkeypatch.undo()
    assert [_label(p) for _, p in crashing] == [_label(p) for _, p in events[: index + 1]]
    assert (tmp_path / "job" / "result.json").exists() == (k == 9 and when == "after")
    ctx, _ = remote(tmp_path, keep_steps=2)  # a new server process and new workers
    resumed = run_job(_job(), tmp_path / "job", remote=ctx, resume=True)
    ctx.dispatcher.close()
    assert resumed["status"] == "done", resumed["message"]
    assert _numbers(resumed) == _numbers(reference_result)
    assert _without_wall(resumed) == _without_wall(reference_result)
    assert RVEStore(tmp_path / "job" / "rve").committed_steps() == reference_steps
    assert not list((tmp_path / "job").rglob("*.tmp"))


def test_keep_steps_never_prunes_below_two_steps_or_step_0(tmp_path, reference):
    """--keep-steps below 2 is refused on the command line; below it through the API
    (RemoteContext) it is clamped to 2 and step 0 stays: the store of a 3-step job keeps
    [0, 2, 3], and a run stopped after its second step resumes to the same numbers."""
    job = tmp_path / "job.toml"
    job.write_text(job_toml())
    for bad in ("1", "0", "-3"):
        code, _, err = _fe2dem("run", job, "--keep-steps", bad, "--quiet")
        assert code == 2 and f"--keep-steps must be >= 2, got {bad}" in err, err
    for keep in (1, 0, -1, 2):
        root = tmp_path / f"keep{keep}"
        ctx, _ = remote(root, keep_steps=keep)
        first = run_job(_job(), root / "job", remote=ctx, stop_after=2)
        assert first["status"] == "interrupted"
        store = RVEStore(root / "job" / "rve")
        assert store.committed_steps() == [0, 1, 2]
        assert sorted(p.name for p in (store.folder / "committed").iterdir()) == [
            "step_000000",
            "step_000001",
            "step_000002",
        ]
        ctx, _ = remote(root, keep_steps=keep)
        resumed = run_job(_job(), root / "job", remote=ctx, resume=True)
        assert resumed["status"] == "done" and _numbers(resumed) == _numbers(reference)
        assert store.committed_steps() == [0, 2, 3]
        assert sorted(p.name for p in (store.folder / "committed").iterdir()) == [
            "step_000000",
            "step_000002",
            "step_000003",
        ]


@pytest.mark.slow
@pytest.mark.parametrize("k", range(5))
@pytest.mark.parametrize("when", ["before", "after"])
def test_a_crash_at_any_write_of_an_in_process_commit_resumes_to_the_same_result(
    tmp_path, monkeypatch, reference, k, when
):
    """The same for a run with its RVEs in this process (their states in checkpoint.h5):
    before or after the second loaded step's fields, XDMF, CSV and checkpoint, and the
    final result.json."""
    with pytest.MonkeyPatch.context() as mp:
        events = _writes(mp)
        run_job(_job(), tmp_path / "count", workers=0)
    window = _step_window(events)
    assert [_label(events[i][1]) for i in window] == [
        "step_00002.h5",
        "fields.xdmf",
        "load_displacement.csv",
        "checkpoint.h5",
    ]
    assert events[-1][1].name == "result.json"
    index = window[k] if k < 4 else len(events) - 1
    _writes(monkeypatch, crash_at=(index, when))
    with pytest.raises(Crash):
        run_job(_job(), tmp_path / "job", workers=0)
    monkeypatch.undo()
    resumed = run_job(_job(), tmp_path / "job", workers=0, resume=True)
    assert resumed["status"] == "done", resumed["message"]
    assert _numbers(resumed) == _numbers(reference)
    assert _without_wall(resumed) == _without_wall(reference)


# ------------------------------------------------------------------ what the workers keep in memory
def _in_place(path, data, like):
    """Write ``data`` into ``path``'s own inode and put back the times of stat ``like``."""
    import os

    with open(path, "r+b") as f:
        f.write(data)
        f.truncate()
    os.utime(path, ns=(like.st_atime_ns, like.st_mtime_ns))


def test_a_worker_serves_only_states_it_verified_and_a_fresh_reader_catches_the_file(
    tmp_path, reference
):
    """The decision on the caches: a worker keeps the states it read (verified) or wrote
    and serves them while the manifest names the same checksum and the file keeps its
    identity — also when the file was changed in place to the same size with its mtime
    put back. The numbers stay right (the copy in memory is the verified one); every
    process that reads the file again (a resume, another worker) reports it."""
    import os

    ctx, session = remote(tmp_path)
    out = tmp_path / "job"
    assert run_job(_job(), out, remote=ctx, stop_after=1)["status"] == "interrupted"
    store = RVEStore(out / "rve")
    name, _ = store.manifest(1)[0]
    path = store.step_folder(1) / name
    before = os.stat(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    _in_place(path, bytes(data), before)
    after = os.stat(path)
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (
        before.st_ino,
        before.st_size,
        before.st_mtime_ns,
    )
    fresh, _ = remote(tmp_path)  # a new worker reads the file: refused, named
    result = run_job(_job(), out, remote=fresh, resume=True)
    assert result["status"] == "failed" and f"{name}: checksum mismatch" in result["message"]
    assert store.committed_steps() == [0, 1]
    # the worker that wrote it serves its verified copy: the uninterrupted numbers
    same = RemoteContext(Dispatcher(session, session.keys, DispatchSettings()), tmp_path)
    result = run_job(_job(), out, remote=same, resume=True)
    assert result["status"] == "done" and _numbers(result) == _numbers(reference)


def test_a_worker_reads_a_new_set_up_even_in_the_old_files_inode_and_mtime(
    tmp_path, packing64, frictional
):
    """A job re-created in the same folder can get the old set-up file's inode back (and
    its mtime on a coarse clock): the worker used to key the set-up it had read by
    (inode, mtime) and went on relaxing with the old friction. It now keys it by the
    checksum the file's seal records."""
    import dataclasses
    import os

    from micro_worker.service.batch import TangentSettings

    weak = dataclasses.replace(frictional, contact=dataclasses.replace(frictional.contact, mu=0.4))
    a, b = RVEStore(tmp_path / "a" / "rve"), RVEStore(tmp_path / "b" / "rve")
    a.create([frictional], None, TangentSettings(), [packing64])
    b.create([weak], None, TangentSettings(), [packing64])
    worker = Worker(tmp_path, "w0")
    assert worker._setup(a)[0][0].contact.mu == 0.5
    _in_place(a.setup_file, b.setup_file.read_bytes(), os.stat(a.setup_file))
    assert worker._setup(a)[0][0].contact.mu == 0.4
    data = bytearray(a.setup_file.read_bytes())  # and an altered one is refused
    data[-1] ^= 0x01
    _in_place(a.setup_file, bytes(data), os.stat(a.setup_file))
    assert worker._setup(a)[0][0].contact.mu == 0.4  # (the verified copy in memory)
    with pytest.raises(StoreError, match="setup.h5: checksum mismatch"):
        Worker(tmp_path, "w1")._setup(a)  # ... and any other reader refuses the file
