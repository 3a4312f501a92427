"""HDF5 round trip of the RVE state is bitwise; restart equals an uninterrupted run; bad files are
named."""

import h5py
import numpy as np
import pytest

from micro_worker.dem.loading import simple_shear_path
from micro_worker.dem.relax import relax
from micro_worker.dem.state import (
    FORMAT_VERSION,
    RVEState,
    StateFormatError,
    load_state,
    save_state,
)


@pytest.fixture
def loaded_state(packing64, frictional):
    state = packing64
    for F in simple_shear_path(3e-3, 3)[1:]:
        res = relax(state, F, frictional)
        assert res.converged
        state = res.state
    assert len(state.contact_pairs) > 50 and np.any(state.contact_spring != 0)
    return state


def test_round_trip_is_bitwise(tmp_path, loaded_state):
    path = tmp_path / "s.h5"
    with h5py.File(path, "w") as fh:
        save_state(fh.create_group("rve/0"), loaded_state)
    with h5py.File(path, "r") as fh:
        back = load_state(fh["rve/0"])
        assert fh["rve/0"].attrs["format_version"] == FORMAT_VERSION
    assert back.equals(loaded_state)
    for name in ("positions", "contact_spring", "contact_normal", "contact_pairs", "F", "H"):
        assert getattr(back, name).tobytes() == getattr(loaded_state, name).tobytes()


def test_restart_equals_uninterrupted(tmp_path, loaded_state, frictional):
    path = simple_shear_path(6e-3, 6)[4:]
    straight = loaded_state
    for F in path:
        straight = relax(straight, F, frictional).state
    file = tmp_path / "restart.h5"
    with h5py.File(file, "w") as fh:
        save_state(fh.create_group("rve"), loaded_state)
    with h5py.File(file, "r") as fh:
        restarted = load_state(fh["rve"])
    for F in path:
        res = relax(restarted, F, frictional)
        assert res.converged
        restarted = res.state
    assert restarted.equals(straight)


def test_state_is_immutable(loaded_state):
    with pytest.raises(ValueError):
        loaded_state.positions[0, 0] = 1.0
    with pytest.raises(AttributeError):
        loaded_state.F = np.eye(2)


def _write(tmp_path, state, mutate):
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as fh:
        g = fh.create_group("rve")
        save_state(g, state)
        mutate(g)
    return path


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda g: g.__delitem__("contact_spring"), "contact_spring"),
        (lambda g: g.attrs.__setitem__("format_version", 99), "format_version"),
        (lambda g: g.attrs.__delitem__("format"), "format"),
        (lambda g: (g.__delitem__("radii"), g.create_dataset("radii", data=np.ones(3))), "radii"),
        (
            lambda g: (
                g.__delitem__("positions"),
                g.create_dataset("positions", data=np.ones((64, 2), np.float32)),
            ),
            "positions",
        ),
        (
            lambda g: (
                g.__delitem__("F"),
                g.create_dataset("F", data=np.array([[1.0, 0], [0, -1.0]])),
            ),
            "F",
        ),
        (
            lambda g: (
                g.__delitem__("contact_pairs"),
                g.create_dataset(
                    "contact_pairs", data=np.zeros((g["contact_spring"].shape[0], 2), np.int64)
                ),
            ),
            "contact_pairs",
        ),
        (
            lambda g: (
                g.__delitem__("rotations"),
                g.create_dataset("rotations", data=np.full(64, np.nan)),
            ),
            "rotations",
        ),
    ],
)
def test_malformed_group_is_named(tmp_path, loaded_state, mutate, message):
    path = _write(tmp_path, loaded_state, mutate)
    with h5py.File(path, "r") as fh, pytest.raises(StateFormatError, match=message):
        load_state(fh["rve"])


def test_missing_group(tmp_path):
    with h5py.File(tmp_path / "empty.h5", "w") as fh:
        with pytest.raises(StateFormatError, match="missing"):
            load_state(fh.get("rve"))
        with pytest.raises(StateFormatError, match="format"):
            load_state(fh.create_group("other"))


@pytest.mark.parametrize(
    "name, garbage",
    [("radii", -1.0), ("rotations", np.nan), ("masses", 0.0), ("contact_normal", np.inf)],
)
def test_bytes_overwritten_in_a_real_file_are_named(tmp_path, loaded_state, name, garbage):
    """A state file whose data bytes are overwritten on disk (h5py still opens it): load_state
    rejects it with its own error, naming the file and the dataset."""
    path = tmp_path / "c.h5"
    with h5py.File(path, "w") as fh:
        save_state(fh.create_group("rve"), loaded_state)
        offset = fh["rve"][name].id.get_offset()  # contiguous raw data: file position
    assert offset is not None
    with open(path, "r+b") as raw:
        raw.seek(offset)
        raw.write(np.float64(garbage).tobytes())
    with h5py.File(path, "r") as fh, pytest.raises(StateFormatError, match=name) as info:
        load_state(fh["rve"])
    assert str(info.value).startswith(f"{path}: ")


def test_truncated_state_file_is_named(tmp_path, loaded_state, frictional):
    """A truncated RVE-states file (its checksum made to match, so the HDF5 reader itself
    meets the truncation) fails with the store's error naming the file, not an OSError."""
    from micro_worker.service.batch import TangentSettings
    from micro_worker.service.store import RVEStore, StoreError, sha256_of

    store = RVEStore(tmp_path / "rve")
    store.create([frictional], None, TangentSettings(), [loaded_state])
    name, sha = store.write_trial("0" * 32, "w1", [0], [loaded_state])
    assert store.read_trial(name, sha, [0])[0].equals(loaded_state)
    path = store.folder / name
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(StoreError, match=f"{path}: unreadable") as info:
        store.read_trial(name, sha256_of(path), [0])
    assert not isinstance(info.value, OSError) and not info.value.retry


def test_constructor_validates():
    with pytest.raises(StateFormatError, match="radii"):
        RVEState(
            positions=np.zeros((2, 2)),
            rotations=np.zeros(2),
            radii=[1.0, -1.0],
            masses=np.ones(2),
            inertias=np.ones(2),
            H=np.eye(2) * 10,
            F=np.eye(2),
        )


def test_packed_states_round_trip_bitwise(tmp_path, packing64):
    """save_states/load_states: several states (with and without contacts, disks and an
    ellipse state) in one group, read back in any order, bitwise."""
    import h5py

    from micro_worker.dem.relax import LinearCoulomb, RelaxParams, relax
    from micro_worker.dem.state import ellipse_state, load_states, save_states

    sheared = relax(
        packing64, np.array([[1.0, 0.002], [0.0, 1.0]]), RelaxParams(contact=LinearCoulomb(mu=0.5))
    ).state
    lone = ellipse_state(
        [[0.5, 0.5], [2.0, 2.0]], [0.6, 0.5], [0.3, 0.4], [0.1, 1.2], np.eye(2) * 4
    )
    states = [packing64, sheared, lone]
    with h5py.File(tmp_path / "s.h5", "w") as fh:
        save_states(fh.create_group("g"), states)
    with h5py.File(tmp_path / "s.h5", "r") as fh:
        back = load_states(fh["g"], [2, 0, 1])
        assert all(b.equals(s) for b, s in zip(back, [lone, packing64, sheared]))
        with pytest.raises(StateFormatError, match="state 3 of 3"):
            load_states(fh["g"], [3])
    with h5py.File(tmp_path / "s.h5", "a") as fh:
        rves = fh["g"]["rves"][()]
        rves["n_contacts"][1] += 1  # the counts no longer match the contacts table
        del fh["g"]["rves"]
        fh["g"].create_dataset("rves", data=rves)
        with pytest.raises(StateFormatError, match="contact counts"):
            load_states(fh["g"])
        del fh["g"]["particles"]
        with pytest.raises(StateFormatError, match="particles"):
            load_states(fh["g"])


def test_packed_states_of_format_version_1_are_still_read(tmp_path, packing64):
    """Stores written before the compound tables (one dataset per field with offsets)."""
    import h5py

    from micro_worker.dem.state import _ARRAY_FIELDS, load_states

    states = [packing64, packing64.replace(F=np.array([[1.0, 0.01], [0.0, 1.0]]))]
    with h5py.File(tmp_path / "v1.h5", "w") as fh:
        g = fh.create_group("g")
        g.attrs.update({"format": "fe2dem.RVEStates", "format_version": 1, "count": 2})
        for kind, rows in (
            ("particle", [s.n_particles for s in states]),
            ("contact", [s.contact_pairs.shape[0] for s in states]),
        ):
            g.create_dataset(f"{kind}_offsets", data=np.concatenate([[0], np.cumsum(rows)]))
        for name in _ARRAY_FIELDS:
            g.create_dataset(name, data=np.concatenate([getattr(s, name) for s in states]))
        for name in ("H", "F"):
            g.create_dataset(name, data=np.array([getattr(s, name) for s in states]))
    with h5py.File(tmp_path / "v1.h5", "r") as fh:
        back = load_states(fh["g"], [1, 0])
    assert back[0].equals(states[1]) and back[1].equals(states[0])
    with h5py.File(tmp_path / "v1.h5", "a") as fh:
        fh["g"].attrs["format_version"] = 7
        with pytest.raises(StateFormatError, match="version 7"):
            load_states(fh["g"])
