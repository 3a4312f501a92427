"""checkpoint.h5: the dataclass reads files in the layout the runner has always written
(format_version 1), so a run checkpointed before the Checkpoint class resumes unchanged."""

import json
import math

import h5py
import numpy as np
import pytest

from macro_server.job import JobFailed, run_job
from macro_server.job.checkpoint import Checkpoint, CheckpointError, read_point_state
from macro_server.job.runner import job_digest
from macro_server.job.schema import parse_job
from macro_server.rve.remote import StoredState
from micro_worker.files import SEAL_ATTRIBUTE

JOB = {
    "name": "checkpoint",
    "mesh": {"type": "rectangle", "nx": 2, "ny": 1, "element": "tri3"},
    "bc": {
        "displacement": [
            {"set": "bottom", "component": "x"},
            {"set": "bottom", "component": "y"},
            {"set": "top", "component": "x", "value": 0.2},
        ]
    },
    "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
    "solver": {"steps": 4, "rtol": 1e-10, "utol": 1e-10},
    "output": {"figures": False},
}


def write_v1(path, digest, lam, next_step, u, steps, store_step=None):
    """A checkpoint exactly as the runner wrote it before job/checkpoint.py existed."""
    with h5py.File(path, "w") as fh:
        fh.attrs["format"] = "fe2dem.checkpoint"
        fh.attrs["format_version"] = 1
        fh.attrs["job_digest"] = digest
        fh.attrs["lam"] = lam
        fh.attrs["next_step"] = next_step
        fh.attrs["steps"] = json.dumps(steps)
        fh.create_dataset("u", data=u)
        if store_step is not None:
            fh.attrs["store_step"] = store_step


def without_wall(result):
    return [{k: v for k, v in s.items() if k != "wall_s"} for s in result["steps"]]


def test_a_run_checkpointed_in_the_old_layout_resumes_to_the_uninterrupted_result(tmp_path):
    job = parse_job(JOB)
    full = run_job(job, out=tmp_path / "full", workers=0)
    part = run_job(job, out=tmp_path / "part", workers=0, stop_after=2)
    assert part["status"] == "interrupted" and len(part["steps"]) == 3
    path = tmp_path / "part" / "checkpoint.h5"
    new = Checkpoint.read(path, job_digest(job), n_points=4, stateful=False)
    write_v1(path, new.job_digest, new.lam, new.next_step, new.u, new.steps)  # rewrite it
    resumed = run_job(job, out=tmp_path / "part", workers=0, resume=True)
    assert resumed["status"] == "done"
    assert without_wall(resumed) == without_wall(full)
    assert resumed["gauss"] == full["gauss"]


def test_checkpoint_round_trip_and_remote_layout(tmp_path):
    u = np.linspace(-1.0, 1.0, 6)
    steps = [{"load": 0.0}, {"load": 0.25}]
    Checkpoint("abc", 0.25, 0.125, u, steps, [StoredState(7, k) for k in range(3)]).write(
        tmp_path / "new.h5"
    )
    write_v1(tmp_path / "old.h5", "abc", 0.25, 0.125, u, steps, store_step=7)
    for name in ("new.h5", "old.h5"):
        cp = Checkpoint.read(tmp_path / name, "abc", n_points=3, stateful=True)
        assert (cp.lam, cp.next_step, cp.steps, cp.store_step) == (0.25, 0.125, steps, 7)
        assert np.array_equal(cp.u, u) and cp.rve_states == [StoredState(7, k) for k in range(3)]
        assert read_point_state(tmp_path / name, 2) == StoredState(7, 2)
    with h5py.File(tmp_path / "new.h5") as fh:  # the same layout: nothing but these
        assert sorted(fh.attrs) == sorted(
            ["format", "format_version", "job_digest", "lam", "next_step", "steps", "store_step"]
            + [SEAL_ATTRIBUTE]  # the seal's mark (micro_worker.files)
        )
        assert list(fh) == ["u"]
    stateless = Checkpoint("abc", 1.0, math.nan, u, steps)
    stateless.write(tmp_path / "plain.h5")
    assert math.isnan(Checkpoint.read(tmp_path / "plain.h5", "abc", 3, False).next_step)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.h5", "old.h5", "plain.h5"]


def test_foreign_or_newer_checkpoints_are_refused_by_name(tmp_path):
    u = np.zeros(4)
    write_v1(tmp_path / "c.h5", "abc", 0.5, math.nan, u, [])
    with pytest.raises(CheckpointError, match="belongs to another job"):
        Checkpoint.read(tmp_path / "c.h5", "xyz", 2, False)
    with h5py.File(tmp_path / "c.h5", "a") as fh:
        fh.attrs["format_version"] = 2
    with pytest.raises(CheckpointError, match="format_version 2 is not 1"):
        Checkpoint.read(tmp_path / "c.h5", "abc", 2, False)
    with pytest.raises(CheckpointError, match="cannot resume"):  # in-file RVE states missing
        write_v1(tmp_path / "d.h5", "abc", 0.5, math.nan, u, [])
        Checkpoint.read(tmp_path / "d.h5", "abc", 2, True)
    job = parse_job(JOB)
    (tmp_path / "run").mkdir()
    write_v1(tmp_path / "run" / "checkpoint.h5", "abc", 0.5, math.nan, u, [])
    with pytest.raises(JobFailed, match="belongs to another job"):
        run_job(job, out=tmp_path / "run", workers=0, resume=True)


def _flip_u(path, k=1):
    """Flip one bit of u[k] in place (the file keeps its size)."""
    with h5py.File(path, "r") as fh:
        offset = fh["u"].id.get_offset()
    data = bytearray(path.read_bytes())
    data[offset + 8 * k + 6] ^= 0x10
    path.write_bytes(bytes(data))


def test_an_altered_checkpoint_is_refused_on_resume_with_the_file_named(tmp_path):
    """One flipped bit of ``u`` in checkpoint.h5: before checksums the resumed run ended
    "done" from the altered displacements; now the resume refuses, naming the file, and
    keeps the checkpoint as it is."""
    job = parse_job(JOB)
    part = run_job(job, out=tmp_path / "part", workers=0, stop_after=2)
    assert part["status"] == "interrupted"
    path = tmp_path / "part" / "checkpoint.h5"
    _flip_u(path)
    altered = path.read_bytes()
    with pytest.raises(JobFailed, match=f"{path}: checksum mismatch: the file was altered"):
        run_job(job, out=tmp_path / "part", workers=0, resume=True)
    assert path.read_bytes() == altered  # nothing recomputed over it
    with pytest.raises(CheckpointError, match="altered or is corrupt"):
        read_point_state(path, 0)
    # a checkpoint truncated or overwritten with garbage is refused the same way
    path.write_bytes(altered[: len(altered) // 2])
    with pytest.raises(JobFailed, match=f"{path}: checksum mismatch"):
        run_job(job, out=tmp_path / "part", workers=0, resume=True)


def test_a_checkpoint_of_the_previous_version_resumes_with_a_warning(tmp_path, caplog):
    """Unsealed checkpoints (written before checksums) are accepted, with a warning naming
    the file: refusing them would strand every job checkpointed before."""
    job = parse_job(JOB)
    full = run_job(job, out=tmp_path / "full", workers=0)
    run_job(job, out=tmp_path / "part", workers=0, stop_after=1)
    path = tmp_path / "part" / "checkpoint.h5"
    cp = Checkpoint.read(path, job_digest(job), n_points=4, stateful=False)
    write_v1(path, cp.job_digest, cp.lam, cp.next_step, cp.u, cp.steps)
    assert not path.read_bytes().startswith(b"fe2dem-sha256")
    resumed = run_job(job, out=tmp_path / "part", workers=0, resume=True)
    assert f"{path}: written without a checksum" in caplog.text
    assert without_wall(resumed) == without_wall(full)
    assert (tmp_path / "part" / "checkpoint.h5").read_bytes().startswith(b"fe2dem-sha256")


def test_an_altered_checkpoint_copied_without_its_seal_is_refused_on_resume(tmp_path):
    """u altered, then checkpoint.h5 copied by h5py (no user block, as h5repack): before,
    the resume took it for a checkpoint of the previous version and went on from the
    altered u with a warning; the seal's mark the copy keeps makes it a refusal."""
    import os

    job = parse_job(JOB)
    run_job(job, out=tmp_path / "part", workers=0, stop_after=2)
    path = tmp_path / "part" / "checkpoint.h5"
    with h5py.File(path, "a") as fh:
        fh["u"][1] += 1e-3
    tmp = path.with_name("copy.h5")
    with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
        dst.attrs.update(src.attrs)
        for name in src:
            src.copy(src[name], dst, name=name)
    os.replace(tmp, path)
    with pytest.raises(JobFailed, match=f"{path}: its checksum seal was removed"):
        run_job(job, out=tmp_path / "part", workers=0, resume=True)


def _flip_dataset(path, name, k=0):
    """Flip one bit of element k of dataset ``name`` in place (same size)."""
    with h5py.File(path, "r") as fh:
        offset = fh[name].id.get_offset()
    data = bytearray(path.read_bytes())
    data[offset + 8 * k + 3] ^= 0x01
    path.write_bytes(bytes(data))


def test_an_altered_field_file_read_back_is_refused_naming_it(tmp_path):
    """result.json's Gauss-point block comes from the last step's field file, read back:
    before, one flipped bit of its P went into the result of a resumed run; now the run
    refuses, naming the file. A fresh run in the folder rewrites it."""
    job = parse_job(JOB)
    full = run_job(job, out=tmp_path / "run", workers=0)
    last = tmp_path / "run" / "fields" / f"step_{len(full['steps']) - 1:05d}.h5"
    _flip_dataset(last, "gauss/P")
    with pytest.raises(JobFailed, match=f"{last}: checksum mismatch: the file was altered"):
        run_job(job, out=tmp_path / "run", workers=0, resume=True)
    again = run_job(job, out=tmp_path / "run", workers=0)
    assert again["gauss"] == full["gauss"]


def test_a_fresh_run_drops_the_fields_of_an_earlier_longer_run(tmp_path):
    """Before, a fresh run in the folder of a longer one left the old later steps in
    fields/ and in fields.xdmf (and the old mesh.h5)."""
    run_job(parse_job({**JOB, "solver": {**JOB["solver"], "steps": 6}}), tmp_path, workers=0)
    result = run_job(parse_job(JOB), tmp_path, workers=0)
    files = sorted(p.name for p in (tmp_path / "fields").iterdir())
    assert files == ["mesh.h5"] + [f"step_{k:05d}.h5" for k in range(len(result["steps"]))]
    assert (tmp_path / "fields.xdmf").read_text().count('GridType="Uniform"') == 5


def test_field_files_of_the_previous_version_resume_with_a_warning(tmp_path, caplog):
    import os

    job = parse_job(JOB)
    full = run_job(job, out=tmp_path / "full", workers=0)
    run_job(job, out=tmp_path / "part", workers=0, stop_after=2)
    for path in (tmp_path / "part" / "fields").glob("step_*.h5"):  # as written before seals
        tmp = path.with_name("old.h5")
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            dst.attrs.update({k: v for k, v in src.attrs.items() if k != SEAL_ATTRIBUTE})
            for name in src:
                src.copy(src[name], dst, name=name)
        os.replace(tmp, path)
    resumed = run_job(job, out=tmp_path / "part", workers=0, resume=True)
    assert "step_00001.h5: written without a checksum" in caplog.text
    assert without_wall(resumed) == without_wall(full) and resumed["gauss"] == full["gauss"]


def test_an_interrupted_fresh_run_never_leaves_a_checkpoint_whose_fields_are_gone(
    tmp_path, monkeypatch
):
    """Before, a fresh run in a finished run's folder unlinked the old fields/step_*.h5 at
    once while the old checkpoint.h5 and result.json stayed until its first checkpoint: one
    interrupted early left only fields/mesh.h5 beside the old checkpoint, and --resume then
    failed for good ("cannot write the job's files: …/step_00004.h5: No such file"). Now
    the checkpoint and result.json go first, so nothing is left to resume from a
    checkpoint without its fields (a fresh run starts over), and a field file missing
    when read back is reported as a read."""
    from macro_server.job import runner

    job = parse_job(JOB)
    full = run_job(job, out=tmp_path, workers=0)

    def crash(self, start):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(runner.JobRun, "_unloaded_step", crash)
    with pytest.raises(RuntimeError, match="interrupted"):
        run_job(job, out=tmp_path, workers=0)
    monkeypatch.undo()
    assert not (tmp_path / "checkpoint.h5").exists()
    assert not (tmp_path / "result.json").exists()
    assert sorted(p.name for p in (tmp_path / "fields").iterdir()) == ["mesh.h5"]
    assert 'GridType="Uniform"' not in (tmp_path / "fields.xdmf").read_text()
    with pytest.raises(JobFailed, match="--resume: no checkpoint"):
        run_job(job, out=tmp_path, workers=0, resume=True)
    again = run_job(job, out=tmp_path, workers=0)
    assert without_wall(again) == without_wall(full) and again["gauss"] == full["gauss"]


def test_a_field_file_missing_when_read_back_is_named_as_a_read(tmp_path):
    """A resume whose last field file is gone: "cannot read …", not "cannot write"."""
    job = parse_job(JOB)
    full = run_job(job, out=tmp_path, workers=0)
    last = tmp_path / "fields" / f"step_{len(full['steps']) - 1:05d}.h5"
    last.unlink()
    with pytest.raises(JobFailed) as failed:
        run_job(job, out=tmp_path, workers=0, resume=True)
    assert str(failed.value) == (
        f"cannot read the job's files: {last}: No such file or directory; "
        f"the committed steps are kept"
    )


def test_a_failed_first_commit_leaves_no_step_in_the_fields_or_the_csv(tmp_path, monkeypatch):
    """The checkpoint of step 0 cannot be written: before, step_00000.h5 stayed in fields/,
    fields.xdmf and load_displacement.csv though no step was committed."""
    import errno

    from macro_server.job import runner

    def failing(self, lam, next_step, u, states):
        raise OSError(errno.EROFS, "Read-only file system", str(self.checkpoint_path))

    monkeypatch.setattr(runner.JobRun, "checkpoint", failing)
    with pytest.raises(JobFailed, match="checkpoint.h5: Read-only file system; no step was"):
        run_job(parse_job(JOB), out=tmp_path, workers=0)
    assert sorted(p.name for p in (tmp_path / "fields").iterdir()) == ["mesh.h5"]
    assert 'GridType="Uniform"' not in (tmp_path / "fields.xdmf").read_text()
    assert len((tmp_path / "load_displacement.csv").read_text().splitlines()) == 1


def test_an_error_after_the_checkpoint_is_in_place_keeps_the_committed_step(tmp_path, monkeypatch):
    """The checkpoint's rename done, the folder's fsync fails: the step is committed, so
    its field file, XDMF entry and CSV row stay and result.json lists it as the checkpoint
    does (a rollback of its files would leave a checkpoint whose fields are gone)."""
    import errno

    from micro_worker import files

    job = parse_job(JOB)
    sync, replace, renamed = files.fsync_folder, files.os.replace, []

    def rename(src, dst):
        replace(src, dst)
        if str(dst).endswith("checkpoint.h5"):
            renamed.append(dst)

    def failing(folder):
        if len(renamed) == 3:  # step 2's checkpoint renamed: its folder's fsync fails
            renamed.append(None)
            raise OSError(errno.EIO, "Input/output error", str(folder))
        return sync(folder)

    monkeypatch.setattr(files.os, "replace", rename)
    monkeypatch.setattr(files, "fsync_folder", failing)
    result = run_job(job, out=tmp_path, workers=0)
    monkeypatch.undo()
    assert result["status"] == "failed", result["message"]
    cp = Checkpoint.read(tmp_path / "checkpoint.h5", job_digest(job), 4, False)
    assert result["steps"] == cp.steps
    n = len(cp.steps)
    assert sorted(p.name for p in (tmp_path / "fields").iterdir()) == ["mesh.h5"] + [
        f"step_{k:05d}.h5" for k in range(n)
    ]
    assert (tmp_path / "fields.xdmf").read_text().count('GridType="Uniform"') == n
    assert len((tmp_path / "load_displacement.csv").read_text().splitlines()) == 1 + n
    resumed = run_job(job, out=tmp_path, workers=0, resume=True)
    assert resumed["status"] == "done"
