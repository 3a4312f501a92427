"""Wire schema (msgpack, versioned), key expressions, and the HDF5 RVE store."""

import json
import os
import uuid

import msgpack
import numpy as np
import pytest

from micro_worker.dem.frame import build_frame
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, relax
from micro_worker.service import wire
from micro_worker.service.batch import TangentSettings
from micro_worker.service.keys import Keys
from micro_worker.service.store import RVEStore, StoreError, params_from_dict, params_to_dict

from helpers import set_setup_mu, shear


def _solve(**changes):
    fields = dict(
        job="jobs/a1",
        request=uuid.uuid4().hex,
        step=3,
        points=np.array([4, 0, 7], np.int64),
        F=np.stack([np.eye(2), shear(0.01), np.diag([1.01, 0.99])]),
        tangent=True,
        persist=False,
    )
    fields.update(changes)
    return fields


# ------------------------------------------------------------------ wire
def test_arrays_round_trip_bitwise():
    fields = _solve()
    message = wire.decode(wire.encode("solve", **fields))
    assert message["kind"] == "solve" and message["v"] == wire.WIRE_VERSION
    np.testing.assert_array_equal(message["F"], fields["F"])
    assert message["F"].dtype == np.float64 and message["points"].dtype == np.int64
    assert message["F"].flags.writeable  # a copy, not a view into the message buffer


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"job": "../etc"}, "job"),
        ({"job": "/abs"}, "job"),
        ({"job": "a//b"}, "job"),
        ({"request": "XYZ"}, "request"),
        ({"step": -1}, "step"),
        ({"step": True}, "step"),
        ({"points": np.array([1, 1, 2])}, "points"),
        ({"points": np.array([0.5, 1, 2])}, "points"),
        ({"F": np.zeros((3, 2, 2))}, "F"),
        ({"F": np.ones((2, 2, 2))}, "F"),
        ({"F": np.full((3, 2, 2), np.nan)}, "F"),
        ({"tangent": 1}, "tangent"),
        ({"persist": None}, "persist"),
    ],
)
def test_bad_solve_fields_are_named(changes, field):
    with pytest.raises(wire.WireError) as info:
        wire.decode(wire.encode("solve", **_solve(**changes)))
    assert info.value.field == field


def test_missing_field_version_kind_and_garbage():
    fields = _solve()
    del fields["F"]
    with pytest.raises(wire.WireError, match="F: missing"):
        wire.decode(wire.encode("solve", **fields))
    with pytest.raises(wire.WireError, match="wire version 99"):
        wire.decode(msgpack.packb({"v": 99, "kind": "solve"}))
    with pytest.raises(wire.WireError, match="kind"):
        wire.decode(msgpack.packb({"v": wire.WIRE_VERSION, "kind": "launch"}))
    for garbage in (b"", b"\xc1\xc1", b"\x93\x01\x02\x03", "text"):
        with pytest.raises(wire.WireError, match="payload"):
            wire.decode(garbage)
    bad_array = {"__nd__": 1, "dtype": "<f8", "shape": [3], "data": b"\0" * 7}
    with pytest.raises(wire.WireError, match="array.data"):
        wire.decode(msgpack.packb({"v": wire.WIRE_VERSION, "kind": "solve", "F": bad_array}))
    with pytest.raises(wire.WireError, match="array.dtype"):
        wire.decode(
            msgpack.packb(
                {"v": wire.WIRE_VERSION, "kind": "solve", "F": {**bad_array, "dtype": "|O"}}
            )
        )


def test_persist_messages_are_validated():
    ids = [uuid.uuid4().hex, uuid.uuid4().hex]
    assert wire.decode(wire.encode("persist", job="a", requests=ids))["requests"] == ids
    for fields, field in (
        ({"job": "a", "requests": []}, "requests"),
        ({"job": "a", "requests": ["nothex!"]}, "requests[0]"),
        ({"job": "../a", "requests": ids}, "job"),
    ):
        with pytest.raises(wire.WireError) as info:
            wire.decode(wire.encode("persist", **fields))
        assert info.value.field == field
    reply = wire.decode(
        wire.encode(
            "persist_reply", worker="w", files={ids[0]: ["trial/x.h5", "ab"]}, missing=[ids[1]]
        )
    )
    assert reply["files"][ids[0]] == ["trial/x.h5", "ab"] and reply["missing"] == [ids[1]]
    with pytest.raises(wire.WireError, match="files"):
        wire.decode(wire.encode("persist_reply", worker="w", files={ids[0]: "x"}, missing=[]))
    with pytest.raises(wire.WireError, match="trial"):  # a file without its checksum
        wire.decode(
            wire.encode(
                "solve_reply",
                request=ids[0],
                worker="w",
                points=np.array([0], np.int64),
                P=np.zeros((1, 2, 2)),
                sigma=np.zeros((1, 2, 2)),
                A=None,
                **{
                    k: np.zeros(1, np.int64)
                    for k in ("status", "iterations", "contacts", "n_particles")
                },
                fallbacks=np.zeros(1, bool),
                trial="trial/x.h5",
                trial_sha256=None,
                timing={},
            )
        )


def test_keys_are_validated():
    keys = Keys("test-ns")
    assert keys.worker_solve("w1") == "test-ns/worker/w1/solve"
    assert keys.worker_of(keys.worker_alive("w_2")) == "w_2"
    for bad in ("a/b", "*", "", "x" * 65):
        with pytest.raises(ValueError, match="worker id"):
            keys.worker_solve(bad)
    with pytest.raises(ValueError):
        Keys("a/b")


# ------------------------------------------------------------------ store
@pytest.fixture
def relaxed_pair(packing64, frictional):
    """Two distinct relaxed states of the 64-disk packing (sheared to 0.2 % and 0.4 %)."""
    a = relax(packing64, shear(0.002), frictional)
    b = relax(a.state, shear(0.004), frictional)
    assert a.converged and b.converged
    return a.state, b.state


def test_params_serialize_exactly(frictional):
    p = frictional.with_(
        fallback="damped",
        boundary=BoundaryParams(bc="S", s_support_contacts=4),
        contact=LinearCoulomb(kn=2e5, kt=7e4, mu=0.3),
    )
    assert params_from_dict(json.loads(json.dumps(params_to_dict(p)))) == p


def test_preconditioner_round_trips_through_the_set_up_file(tmp_path, packing64, frictional):
    """RelaxParams.preconditioner and precon_shift survive setup.h5 (to_dict / from_dict);
    at their defaults they are not written (set-up files of earlier stores stay identical);
    a resume whose job changed them is refused naming the relaxation settings."""
    stiff = frictional.with_(preconditioner="stiffness", precon_shift=0.5)
    data = params_to_dict(stiff)
    assert (data["preconditioner"], data["precon_shift"]) == ("stiffness", 0.5)
    assert params_from_dict(json.loads(json.dumps(data))) == stiff
    assert not {"preconditioner", "precon_shift"} & set(params_to_dict(frictional))
    assert params_from_dict(params_to_dict(frictional)).preconditioner == "penalty"
    store = RVEStore(tmp_path / "job" / "rve")
    store.create([stiff, frictional], None, TangentSettings(), [packing64] * 2)
    read, _, _ = store.read_setup()
    assert read == [stiff, frictional]
    assert (read[0].preconditioner, read[0].precon_shift) == ("stiffness", 0.5)
    with pytest.raises(StoreError, match="the relaxation settings of Gauss point 0"):
        store.check_setup([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    with pytest.raises(ValueError, match=r"preconditioner: 'jacobi' is not one of"):
        RelaxParams.from_dict({**data, "preconditioner": "jacobi"})
    with pytest.raises(ValueError, match=r"precon_shift = 0.0 is outside .*\[1e-06, 10.0\]"):
        RelaxParams.from_dict({**data, "precon_shift": 0.0})


def test_store_commit_cycle(tmp_path, packing64, frictional, relaxed_pair):
    store = RVEStore(tmp_path / "job" / "rve")
    params = [frictional] * 3
    store.create(params, None, TangentSettings(), [packing64] * 3)
    assert store.committed_steps() == [0]
    read_params, frames, tangent = store.read_setup()
    assert read_params == params and frames is None and tangent == TangentSettings()
    s0 = store.read_committed(0, [2, 0])
    np.testing.assert_array_equal(s0[0].positions, packing64.positions)
    # two batches of trial states; one of them is re-sent and answered twice
    a, b = relaxed_pair
    req1, req2 = uuid.uuid4().hex, uuid.uuid4().hex
    f1 = store.write_trial(req1, "w1", [0, 1], [a, b])
    f2 = store.write_trial(req2, "w2", [2], [b])
    store.write_trial(req2, "w1", [2], [a])  # a late answer of another worker: another file
    store.commit(1, {0: f1, 1: f1, 2: f2})
    assert store.committed_steps() == [0, 1]
    got = store.read_committed(1, [0, 1, 2])
    for state, want in zip(got, (a, b, b)):
        np.testing.assert_array_equal(state.positions, want.positions)
        np.testing.assert_array_equal(state.contact_spring, want.contact_spring)
    assert not list(store.trial_folder.glob("*.h5"))  # obsolete trials removed
    with pytest.raises(StoreError, match="does not follow"):
        store.commit(3, {0: f1, 1: f1, 2: f2})
    # only trial files can be promoted, and only when they match their checksum
    name, sha = store.manifest(1)[0]
    with pytest.raises(StoreError, match="not a trial file name"):
        store.commit(2, {0: (f"committed/step_000001/{name}", sha), 1: f1, 2: f2})
    forged = store.write_trial(uuid.uuid4().hex, "w3", [0, 1, 2], [a, b, b])
    with pytest.raises(StoreError, match="does not match its checksum"):
        store.commit(2, {0: (forged[0], "0" * 64), 1: forged, 2: forged})
    assert store.committed_steps() == [0, 1]


def test_store_detects_corruption_and_never_leaves_a_torn_step(
    tmp_path, packing64, frictional, relaxed_pair
):
    store = RVEStore(tmp_path / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    a, b = relaxed_pair
    f = store.write_trial(uuid.uuid4().hex, "w1", [0, 1], [a, b])
    store.commit(1, {0: f, 1: f})
    # a crash after the files of step 2 were linked but before its commit record:
    g = store.write_trial(uuid.uuid4().hex, "w1", [0, 1], [b, a])
    store.step_folder(2).mkdir(parents=True)
    (store.step_folder(2) / "junk.h5").write_bytes(b"partial")
    assert store.latest_step() == 1
    np.testing.assert_array_equal(store.read_committed(1, [1])[0].positions, b.positions)
    with pytest.raises(StoreError, match="step 2 is not committed"):
        store.read_committed(2, [0])
    store.commit(2, {0: g, 1: g})  # redone cleanly over the leftover
    assert not (store.step_folder(2) / "junk.h5").exists()
    # flip one byte in a committed file: detected, named
    name, _ = store.manifest(2)[0]
    path = store.step_folder(2) / name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(StoreError, match=f"{name}: checksum mismatch"):
        store.read_committed(2, [0])
    path.write_bytes(bytes(data[: len(data) // 3]))  # truncated
    with pytest.raises(StoreError, match="checksum mismatch"):
        store.read_committed(2, [1])
    (store.folder / "steps.json").write_text("{not json")
    with pytest.raises(StoreError, match="steps.json"):
        store.committed_steps()


def test_store_resume_discards_later_steps_and_prunes(
    tmp_path, packing64, frictional, relaxed_pair
):
    store = RVEStore(tmp_path / "rve")
    store.create([frictional], None, TangentSettings(), [packing64])
    a, b = relaxed_pair
    for step, state in enumerate((a, b, a, b), start=1):
        store.commit(step, {0: store.write_trial(uuid.uuid4().hex, "w", [0], [state])})
    store.discard_after(2)
    assert store.committed_steps() == [0, 1, 2]
    assert not store.step_folder(3).exists()
    np.testing.assert_array_equal(store.read_committed(2, [0])[0].positions, b.positions)
    store.commit(3, {0: store.write_trial(uuid.uuid4().hex, "w", [0], [a])}, keep=2)
    assert store.committed_steps() == [0, 2, 3]
    assert not store.step_folder(1).exists()
    with pytest.raises(StoreError, match="cannot resume from step 1"):
        store.discard_after(1)


def test_frames_round_trip(tmp_path, packing64, frictional):
    state, frame = build_frame(packing64)
    params = frictional.with_(boundary=BoundaryParams(bc="P"))
    store = RVEStore(tmp_path / "rve")
    store.create([params] * 2, [frame, frame], TangentSettings(), [state, state])
    _, frames, _ = store.read_setup()
    assert frames[0] is frames[1]  # one shared frame stays one
    direct = relax(state, shear(0.002), params, frame=frame)
    restored = relax(store.read_committed(0, [1])[0], shear(0.002), params, frame=frames[1])
    assert direct.converged
    np.testing.assert_array_equal(restored.sigma, direct.sigma)


def test_check_setup_names_the_first_item_that_differs_from_the_job(
    tmp_path, packing64, frictional
):
    """A resume compares everything of setup.h5 that the job determines: the relaxation
    settings, the tangent settings, the frames and the initial states (per point)."""
    import dataclasses

    state, frame = build_frame(packing64)
    params = frictional.with_(boundary=BoundaryParams(bc="P"))
    tangent = TangentSettings()
    store = RVEStore(tmp_path / "rve")
    store.create([params] * 2, [frame, frame], tangent, [state, state])
    job = dict(params=[params] * 2, frames=[frame, frame], tangent=tangent)
    store.check_setup(**job, initial_states=[state, state])  # the same job: passes
    _, frames, _ = store.read_setup()  # equal, not the same objects
    again = state.replace(positions=np.array(state.positions))
    store.check_setup(**{**job, "frames": frames}, initial_states=[state, again])
    other_state = state.replace(rotations=state.rotations + 1e-3)
    other_frame = dataclasses.replace(frame, volume=frame.volume * (1 + 1e-12))
    cases = [
        (dict(initial_states=[state, other_state]), "the initial state of Gauss point 1"),
        (dict(frames=[frame, other_frame]), "the frame of Gauss point 1"),
        (dict(frames=None), r"the frames \(none in the job\)"),
        (dict(tangent=TangentSettings(step=2e-5)), r"tangent settings \(step: 1e-05 in the"),
        (dict(tangent=TangentSettings(method="fd")), r"tangent settings \(method: 'condensed'"),
        (dict(params=[params, frictional]), "the relaxation settings of Gauss point 1"),
        (
            dict(params=[params] * 3, frames=[frame] * 3, initial_states=[state] * 3),
            r"number of Gauss points \(2 in the store, 3 in the job",
        ),
    ]
    for changes, item in cases:
        given = {**job, "initial_states": [state, state], **changes}
        with pytest.raises(StoreError, match=f"setup.h5: .*differs from the job's.*{item}"):
            store.check_setup(**given)


def test_check_setup_of_a_store_without_the_initial_digests_reads_step_0(
    tmp_path, packing64, frictional
):
    """A store written before the set-up recorded its initial states' digests: the states of
    committed step 0 are compared instead; an unrecorded tangent method is the FD one the
    store keeps (not a difference)."""
    import h5py

    other = packing64.replace(rotations=packing64.rotations + 1e-3)
    store = RVEStore(tmp_path / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64, packing64])
    as_written_before_checksums(store.setup_file)
    with h5py.File(store.setup_file, "r+") as fh:
        del fh["initial_digests"]
        old = json.loads(fh.attrs["tangent"])
        del old["method"]
        fh.attrs["tangent"] = json.dumps(old)
    store.check_setup([frictional] * 2, None, TangentSettings(), [packing64, packing64])
    with pytest.raises(StoreError, match="setup.h5: .*the initial state of Gauss point 0"):
        store.check_setup([frictional] * 2, None, TangentSettings(), [other, packing64])


def test_a_store_written_before_the_condensed_tangent_keeps_the_fd_one(tmp_path, packing64):
    """Stores of earlier versions have no tangent method: they were FD stores and stay so
    (a resumed job does not change its tangent); a new store records its method."""
    import h5py

    store = RVEStore(tmp_path / "rve")
    store.create([RelaxParams()], None, TangentSettings(step=2e-5), [packing64])
    assert store.read_setup()[2].method == "condensed"
    as_written_before_checksums(store.setup_file)
    with h5py.File(store.setup_file, "r+") as fh:
        old = json.loads(fh.attrs["tangent"])
        del old["method"]
        fh.attrs["tangent"] = json.dumps(old)
    assert store.read_setup()[2] == TangentSettings(step=2e-5, method="fd")


def as_written_before_checksums(path, mark=False):
    """Rewrite HDF5 file ``path`` as the previous version wrote it: no sealed user block and
    no seal mark. ``mark=True`` keeps the mark: a sealed file copied without its user block
    (an h5py copy, ``h5repack``)."""
    import h5py

    from micro_worker.files import SEAL_ATTRIBUTE

    tmp = path.with_name(path.name + ".old")
    with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
        dst.attrs.update({k: v for k, v in src.attrs.items() if mark or k != SEAL_ATTRIBUTE})
        for name in src:
            src.copy(src[name], dst, name=name)
    os.replace(tmp, path)


def test_an_altered_set_up_file_is_refused_naming_it(tmp_path, packing64, frictional, caplog):
    """μ = 0.5 rewritten to 0.4 in setup.h5: before checksums every worker relaxed with the
    altered friction; now a read is refused, naming the file. A set-up file written before
    the seal is read with a warning naming it."""
    store = RVEStore(tmp_path / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    assert frictional.contact.mu == 0.5
    original = store.setup_file.read_bytes()
    set_setup_mu(store.setup_file, 0.4)
    with pytest.raises(StoreError, match=r"setup.h5: checksum mismatch: the file was altered"):
        store.read_setup()
    store.setup_file.write_bytes(original[: len(original) - 10])  # truncated
    with pytest.raises(StoreError, match=r"setup.h5: checksum mismatch"):
        store.read_setup()
    store.setup_file.unlink()
    with pytest.raises(StoreError, match=r"setup.h5: missing"):
        store.read_setup()
    store.setup_file.write_bytes(original)
    as_written_before_checksums(store.setup_file)
    assert store.read_setup()[0] == [frictional] * 2
    assert f"{store.setup_file}: written without a checksum" in caplog.text


def test_an_altered_set_up_file_copied_without_its_seal_is_refused(
    tmp_path, packing64, frictional, caplog
):
    """μ altered, then the file copied (h5py copy, h5repack: no user block): before, it read
    as a file of the previous version, with a warning, and every worker relaxed with the
    altered μ; the seal mark the copy keeps makes it a refusal naming the file."""
    store = RVEStore(tmp_path / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    set_setup_mu(store.setup_file, 0.4)
    as_written_before_checksums(store.setup_file, mark=True)
    with pytest.raises(StoreError, match=r"setup.h5: its checksum seal was removed"):
        store.read_setup()
    assert "written without a checksum" not in caplog.text


def test_a_same_size_corruption_with_its_mtime_restored_is_caught_on_the_next_read(
    tmp_path, packing64, frictional, relaxed_pair
):
    """The store used to remember a verified file by (inode, mtime, size) and skip the hash
    while they were unchanged: a byte changed in place with the mtime put back was read,
    unverified, by the process that had checked it once. Every read now hashes the bytes it
    parses."""
    store = RVEStore(tmp_path / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    a, b = relaxed_pair
    store.commit(1, {0: (f := store.write_trial(uuid.uuid4().hex, "w", [0, 1], [a, b])), 1: f})
    name, _ = store.manifest(1)[0]
    path = store.step_folder(1) / name
    np.testing.assert_array_equal(store.read_committed(1, [0])[0].positions, a.positions)
    before = os.stat(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    with open(path, "r+b") as f:  # in place: same inode, same size
        f.write(bytes(data))
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = os.stat(path)
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (
        before.st_ino,
        before.st_size,
        before.st_mtime_ns,
    )
    with pytest.raises(StoreError, match=f"{name}: checksum mismatch"):
        store.read_committed(1, [1])
    with pytest.raises(StoreError, match=f"{name}: checksum mismatch"):
        store.read_committed(1, [0])
