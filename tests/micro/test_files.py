import hashlib
import json
import os

import pytest

from micro_worker import files


def test_write_json_replaces_atomically_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "result.json"
    files.write_json(path, {"a": 1})
    files.write_json(path, {"a": 2}, indent=1)
    assert json.loads(path.read_text()) == {"a": 2}
    assert os.listdir(tmp_path) == ["result.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    path = tmp_path / "record.json"
    files.write_json(path, {"state": "committed"})
    with pytest.raises(TypeError):
        files.write_json(path, {"bad": object()})
    assert json.loads(path.read_text()) == {"state": "committed"}
    assert os.listdir(tmp_path) == ["record.json"]
    with pytest.raises(RuntimeError), files.atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash while writing")
    assert json.loads(path.read_text()) == {"state": "committed"}
    assert os.listdir(tmp_path) == ["record.json"]


def test_commit_into_a_missing_folder_fails_loudly(tmp_path):
    with pytest.raises(FileNotFoundError):
        files.write_text(tmp_path / "missing" / "x.txt", "x")


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    return plt, fig


def test_save_figure_writes_a_png_atomically(tmp_path):
    plt, fig = _figure()
    try:
        path = files.save_figure(fig, tmp_path / "curve.png", dpi=50)
        assert path == tmp_path / "curve.png"
        # no suffix: PNG, with ".png" appended as savefig does
        assert files.save_figure(fig, tmp_path / "plain") == tmp_path / "plain.png"
    finally:
        plt.close(fig)
    for name in ("curve.png", "plain.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC
    assert sorted(os.listdir(tmp_path)) == ["curve.png", "plain.png"]


def test_save_figure_bytes_are_those_of_savefig(tmp_path):
    plt, fig = _figure()
    try:
        fig.savefig(tmp_path / "direct.png", dpi=50)
        files.save_figure(fig, tmp_path / "atomic.png", dpi=50)
    finally:
        plt.close(fig)
    assert (tmp_path / "atomic.png").read_bytes() == (tmp_path / "direct.png").read_bytes()


def test_a_failing_savefig_keeps_the_old_figure(tmp_path):
    plt, fig = _figure()
    path = tmp_path / "curve.png"
    try:
        files.save_figure(fig, path)
        old = path.read_bytes()

        def broken_savefig(fname, **kwargs):
            with open(fname, "wb") as fh:
                fh.write(b"half a figure")
            raise RuntimeError("renderer failed")

        fig.savefig = broken_savefig
        with pytest.raises(RuntimeError, match="renderer failed"):
            files.save_figure(fig, path)
    finally:
        plt.close(fig)
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["curve.png"]


# ------------------------------------------------------------------ checksums
def _sealed(path, value=1.0):
    import numpy as np

    with files.atomic_h5(path) as fh:
        fh.attrs["mu"] = 0.5
        fh.create_dataset("u", data=np.full(16, value))


def test_a_sealed_h5_file_reads_back_and_any_changed_byte_is_refused(tmp_path):
    import h5py
    import numpy as np

    path = tmp_path / "c.h5"
    _sealed(path)
    with files.open_h5(path) as fh:
        assert fh.attrs["mu"] == 0.5 and np.array_equal(fh["u"], np.ones(16))
    with h5py.File(path, "r") as fh:  # any HDF5 reader skips the user block
        assert fh.attrs["mu"] == 0.5
    data = path.read_bytes()
    assert data.startswith(files.SEAL_MAGIC) and os.listdir(tmp_path) == ["c.h5"]
    for k in [0, 20, files.SEAL_SIZE, files.SEAL_SIZE + 3, len(data) // 2, len(data) - 1]:
        bad = bytearray(data)
        bad[k] ^= 0x04
        path.write_bytes(bytes(bad))
        with pytest.raises(files.ChecksumError, match=f"{path}: .*altered or is corrupt"):
            files.open_h5(path)
    path.write_bytes(data[:-100])  # truncated
    with pytest.raises(files.ChecksumError, match="altered or is corrupt"):
        files.open_h5(path)
    path.write_bytes(b"garbage" * 100)
    with pytest.raises(files.ChecksumError, match="altered or is corrupt: neither"):
        files.open_h5(path)
    # an attribute rewritten in place by h5py (mu = 0.4) is caught too
    path.write_bytes(data)
    with h5py.File(path, "a") as fh:
        fh.attrs["mu"] = 0.4
    with pytest.raises(files.ChecksumError, match="altered"):
        files.open_h5(path)


def test_an_identified_read_names_the_version_it_read(tmp_path):
    """open_h5_identified's identity is of the file whose bytes it verified (a cache key):
    the same until the file is replaced (a rename, as every writer here does)."""
    import numpy as np

    path = tmp_path / "c.h5"
    _sealed(path)
    fh, first = files.open_h5_identified(path)
    with fh:
        assert np.array_equal(fh["u"], np.ones(16))
    assert first == files.file_identity(os.stat(path))
    assert files.read_sealed_identified(path)[2] == first
    _sealed(path, value=2.0)  # the atomic rename: another file
    fh, second = files.open_h5_identified(path)
    with fh:
        assert np.array_equal(fh["u"], np.full(16, 2.0))
    assert second != first and second == files.file_identity(os.stat(path))
    data = path.read_bytes()
    bad = bytearray(data)
    bad[len(data) // 2] ^= 0x04
    path.write_bytes(bytes(bad))  # in place: still verified on every read
    with pytest.raises(files.ChecksumError, match="altered or is corrupt"):
        files.open_h5_identified(path)


def test_a_rewrite_of_the_same_size_with_its_mtime_put_back_is_a_new_version(tmp_path):
    """Same inode, same size, the mtime restored (as ``cp -p`` / ``rsync -t`` or a reused
    inode can make it): the ctime, which user space cannot set back, tells the versions
    apart."""
    import time

    path = tmp_path / "c.h5"
    _sealed(path)
    before = os.stat(path)
    first = files.file_identity(before)
    time.sleep(0.05)  # past the kernel's coarse clock tick (ctime granularity)
    _sealed(tmp_path / "other.h5", value=2.0)
    with open(path, "r+b") as f:  # in place: the same inode
        f.write((tmp_path / "other.h5").read_bytes())
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = os.stat(path)
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (
        before.st_ino,
        before.st_size,
        before.st_mtime_ns,
    )
    assert files.file_identity(after) != first


def test_an_unsealed_h5_file_of_the_previous_version_is_read_with_a_warning(tmp_path, caplog):
    import h5py

    path = tmp_path / "old.h5"
    with h5py.File(path, "w") as fh:
        fh.attrs["mu"] = 0.5
    with files.open_h5(path) as fh:
        assert fh.attrs["mu"] == 0.5
    assert f"{path}: written without a checksum" in caplog.text


def _copied(path, keep=None):
    """Rewrite ``path`` by an h5py copy (its attributes and objects; no user block), as a
    copy or ``h5repack`` does; ``keep`` filters the root attributes kept."""
    import h5py

    tmp = path.with_name(path.name + ".copy")
    with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
        dst.attrs.update({k: v for k, v in src.attrs.items() if keep is None or keep(k)})
        for name in src:
            src.copy(src[name], dst, name=name)
    os.replace(tmp, path)


def test_a_sealed_file_whose_seal_was_stripped_is_refused_naming_it(tmp_path, caplog):
    """A sealed file altered (mu = 0.4) and then copied without its user block: before, it
    read as a file of the previous version (a warning) with the altered value; the mark
    every sealed file carries (a root attribute, which a copy keeps) tells it apart."""
    import h5py

    path = tmp_path / "c.h5"
    _sealed(path)
    with h5py.File(path, "a") as fh:
        fh.attrs["mu"] = 0.4
    _copied(path)
    assert not path.read_bytes().startswith(files.SEAL_MAGIC)
    with pytest.raises(files.ChecksumError, match=f"{path}: its checksum seal was removed"):
        files.open_h5(path)
    with pytest.raises(files.ChecksumError, match="seal was removed"):
        files.read_sealed(path)
    assert "written without a checksum" not in caplog.text
    # without the mark (a file of the previous version) it reads, with the warning
    _copied(path, keep=lambda k: k != files.SEAL_ATTRIBUTE)
    with files.open_h5(path) as fh:
        assert fh.attrs["mu"] == 0.4
    assert f"{path}: written without a checksum" in caplog.text


def test_a_sealed_file_carries_the_mark(tmp_path):
    path = tmp_path / "c.h5"
    _sealed(path)
    with files.open_h5(path) as fh:
        assert fh.attrs[files.SEAL_ATTRIBUTE] == 1


def test_read_checked_verifies_the_bytes_it_returns(tmp_path):
    path = tmp_path / "s.bin"
    path.write_bytes(b"state" * 10)
    sha = files.sha256_of(path)
    assert files.read_checked(path, sha) == b"state" * 10
    path.write_bytes(b"stale" * 10)
    with pytest.raises(files.ChecksumError, match=f"{path}: checksum mismatch"):
        files.read_checked(path, sha)
    assert files.sha256_of(path, offset=5) == hashlib.sha256(b"stale" * 9).hexdigest()


def test_a_failed_write_names_the_final_file_not_the_temporary(tmp_path, monkeypatch):
    import errno

    path = tmp_path / "checkpoint.h5"

    def read_only(src, dst):
        raise OSError(errno.EROFS, "Read-only file system", str(src))

    monkeypatch.setattr(files.os, "replace", read_only)
    with pytest.raises(OSError, match="Read-only file system") as info:
        _sealed(path)
    assert info.value.filename == str(path) and info.value.errno == errno.EROFS
    assert os.listdir(tmp_path) == []
