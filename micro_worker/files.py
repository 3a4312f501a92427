"""Atomic, durable file writes: the one helper every writer of results, records,
checkpoints and states uses.

A file is written to a temporary name in its own folder, flushed to disk (``fsync``),
renamed over the final name (``os.replace``, atomic on POSIX) and the folder is synced so
that the rename itself survives a power cut. A reader therefore sees the old file or the
new one, never a half-written one; a crash leaves at most a ``.<name>.<id>.tmp`` file.
Figures go the same way (:func:`save_figure`; matplotlib is imported only there).

Checksums live here too (one place): :func:`sha256_of` (SHA-256 of a file's bytes, the RVE
store keeps it in its manifests), :func:`read_checked` (a file's bytes, verified against a
known checksum), and the *sealed* HDF5 files that carry their own checksum
(:func:`atomic_h5` writes, :func:`open_h5` reads and verifies): the file starts with a
512-byte HDF5 user block (which HDF5 readers skip) holding the SHA-256 of every byte after
it, so the checksum is renamed into place with the file, never apart from it. A read
verifies the very bytes it parses (read once, hashed, then opened from memory), so a file
altered between a check and a read cannot slip through. Every sealed file also carries the
root attribute ``fe2dem_sealed = 1`` (:data:`SEAL_ATTRIBUTE`), which a rewrite that drops
the user block keeps (an h5py copy, ``h5repack``): such a file is refused, naming it ("its
checksum seal was removed"), as an altered one is. An HDF5 file with neither (written
before checksums existed) is read with a warning naming it.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import re
import uuid
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger("fe2dem.files")

SEAL_SIZE = 512  # the HDF5 user block of a sealed file (a power of two, at least 512)
SEAL_MAGIC = b"fe2dem-sha256 "
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
SEAL_ATTRIBUTE = "fe2dem_sealed"


class ChecksumError(ValueError):
    """A file whose bytes do not match its checksum: altered or corrupt (names the file)."""


def fsync_folder(folder: str | os.PathLike) -> None:
    """Flush a folder's entries (renames, new links) to disk."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def reading() -> Iterator[None]:
    """Mark an ``OSError`` raised inside as one of a file being read (a file read back that
    is missing or unreadable), so that a message can say "cannot read" (:func:`was_read`)."""
    try:
        yield
    except OSError as exc:
        exc.fe2dem_read = True
        raise


def was_read(exc: OSError) -> bool:
    """Whether ``exc`` was raised reading a file (:func:`reading`), not writing one."""
    return bool(getattr(exc, "fe2dem_read", False))


def temporary_name(path: str | os.PathLike) -> Path:
    """A unique temporary name beside ``path`` (same folder, so the rename is atomic)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")


def commit(tmp: str | os.PathLike, path: str | os.PathLike, durable: bool = True) -> None:
    """Rename the finished ``tmp`` over ``path``; ``durable`` fsyncs the file and the folder.

    ``durable=False`` keeps the atomic rename but skips both fsyncs (files that are cheap
    to recompute and usually discarded, such as a step's trial states).
    """
    path = Path(path)
    if durable:
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        fsync_folder(path.parent)


def named_error(exc: OSError, path: str | os.PathLike) -> OSError:
    """``exc`` (raised while writing ``path`` through a temporary name) as an error of the
    same kind that names ``path`` itself: "[Errno 30] Read-only file system: '<path>'"."""
    # h5py's errors bury the system's in their message: "errno = 30, error message = '…'"
    found = re.search(r"errno = (\d+), error message = '([^']*)'", str(exc))
    if found:
        return OSError(int(found[1]), found[2], str(path))
    if exc.errno is not None:
        return OSError(exc.errno, exc.strerror or str(exc), str(path))
    new = OSError(f"{path}: {exc}")
    new.filename = str(path)
    return new


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``, on error it is removed.

    An ``OSError`` of the temporary file (a read-only or full disk, a missing folder) is
    raised as one of the same kind naming ``path`` (:func:`named_error`).

    >>> with atomic_path(out / "checkpoint.h5") as tmp:   # doctest: +SKIP
    ...     with h5py.File(tmp, "w") as f: ...
    """
    tmp = temporary_name(path)
    try:
        yield tmp
        commit(tmp, path, durable=durable)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename in (None, str(tmp)):
            raise named_error(exc, path) from exc
        raise


# ------------------------------------------------------------------ checksums
def sha256_of(path: str | os.PathLike, offset: int = 0) -> str:
    """SHA-256 (hex) of the bytes of ``path`` from ``offset`` on."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        f.seek(offset)
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_checked(path: str | os.PathLike, sha256: str) -> bytes:
    """The bytes of ``path``, verified against ``sha256``: ChecksumError on a mismatch (a
    corrupt, truncated or altered file), FileNotFoundError when it is missing."""
    with reading():
        data = Path(path).read_bytes()
    if hashlib.sha256(data).hexdigest() != sha256:
        raise ChecksumError(f"{path}: checksum mismatch (corrupt or truncated file)")
    return data


def _seal(data: bytes) -> bytes:
    digest = hashlib.sha256(memoryview(data)[SEAL_SIZE:]).hexdigest().encode()
    return (SEAL_MAGIC + digest + b"\n").ljust(SEAL_SIZE, b"\0")


@contextlib.contextmanager
def atomic_h5(path: str | os.PathLike, durable: bool = True) -> Iterator:
    """Yield a new HDF5 file (``h5py.File`` open for writing) that replaces ``path``
    atomically, sealed with the SHA-256 of its content (see the module's docstring).

    >>> with atomic_h5(out / "checkpoint.h5") as fh:   # doctest: +SKIP
    ...     fh.create_dataset("u", data=u)
    """
    import h5py

    with atomic_path(path, durable=durable) as tmp:
        with h5py.File(tmp, "w", userblock_size=SEAL_SIZE) as fh:
            fh.attrs[SEAL_ATTRIBUTE] = 1  # kept by a copy that drops the user block
            yield fh
        with open(tmp, "r+b") as f:
            block = _seal(f.read())
            f.seek(0)
            f.write(block)


def seal_of(path: str | os.PathLike) -> str | None:
    """The SHA-256 a sealed file says its content has (not verified: a key of what the file
    holds, cheap to read), None for an unsealed file; FileNotFoundError when missing."""
    with open(path, "rb") as f:
        head = f.read(len(SEAL_MAGIC) + 64)
    if head.startswith(SEAL_MAGIC) and len(head) == len(SEAL_MAGIC) + 64:
        return head[len(SEAL_MAGIC) :].decode("ascii", "replace")
    return None


def file_identity(st: os.stat_result) -> tuple:
    """(device, inode, size, mtime in ns, ctime in ns) of a stat: what tells one version of
    a file from another cheaply, a cache key; not a check of the content.

    The inode alone does not: every writer here renames a new file into place, but ext4
    hands a freed inode out again at once (successive atomic writes alternate between two
    inodes), step files are often of one size, and an mtime can be coarse or put back (``cp
    -p``, ``rsync -t``, ``os.utime``). The ctime is what user space cannot set: a rename, a
    write or a ``utime`` moves it to now. (Two versions within one tick of the kernel's
    coarse clock, a few ms, can still collide in ctime: the inode, size and mtime then have
    to as well.)"""
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def read_sealed(path: str | os.PathLike) -> tuple[bytes, bool]:
    """(the bytes of HDF5 file ``path``, whether they carried a checksum), verified.

    ChecksumError names the file when its content does not match its seal, when its seal
    was removed (unsealed, but marked as written sealed: :data:`SEAL_ATTRIBUTE`), or when
    it is neither sealed nor HDF5; an unsealed, unmarked HDF5 file (written before
    checksums) is returned with a warning naming it; FileNotFoundError when it is missing
    (marked as a read: :func:`was_read`).  Every reader of a sealed file (setup.h5,
    checkpoint.h5, the field files) goes through here (:func:`open_h5`)."""
    data, sealed, _ = read_sealed_identified(path)
    return data, sealed


def read_sealed_identified(path: str | os.PathLike) -> tuple[bytes, bool, tuple]:
    """:func:`read_sealed` and the :func:`file_identity` of the very file read (taken from
    the open descriptor: a rename over ``path`` meanwhile cannot pair the bytes of one
    version with the identity of another)."""
    with reading(), open(path, "rb") as f:
        identity = file_identity(os.fstat(f.fileno()))
        data = f.read()
    return data, _verified(path, data), identity


def _verified(path, data: bytes) -> bool:
    """Whether ``data`` (of ``path``) is sealed; ChecksumError as :func:`read_sealed` says."""
    head = data[: len(SEAL_MAGIC)]
    if head == SEAL_MAGIC:
        if len(data) < SEAL_SIZE or data[:SEAL_SIZE] != _seal(data):
            raise ChecksumError(
                f"{path}: checksum mismatch: the file was altered or is corrupt "
                f"(its bytes do not match the SHA-256 it was written with)"
            )
        return True
    if data.startswith(HDF5_SIGNATURE):
        if _marked(data):
            raise ChecksumError(
                f"{path}: its checksum seal was removed (a sealed fe2dem file rewritten "
                f"without its HDF5 user block, e.g. by a copy or h5repack): refusing to "
                f"read it unverified"
            )
        log.warning("%s: written without a checksum (before fe2dem checksummed it); not verified",
                    path)  # fmt: skip
        return False
    raise ChecksumError(
        f"{path}: the file was altered or is corrupt: neither a checksummed fe2dem file nor HDF5"
    )


def _marked(data: bytes) -> bool:
    """Whether the unsealed HDF5 ``data`` carries the mark :func:`atomic_h5` gives every
    sealed file (the root attribute SEAL_ATTRIBUTE); ChecksumError-free: an unreadable
    file is left to its reader, which reports it."""
    import h5py

    try:
        with h5py.File(io.BytesIO(data), "r") as fh:
            return SEAL_ATTRIBUTE in fh.attrs
    except (OSError, ValueError):
        return False


def open_h5(path: str | os.PathLike):
    """``h5py.File`` (read-only) on the verified bytes of ``path`` (:func:`read_sealed`):
    what is parsed is what was checked."""
    import h5py

    data, _ = read_sealed(path)
    return h5py.File(io.BytesIO(data), "r")


def open_h5_identified(path: str | os.PathLike):
    """(:func:`open_h5` of ``path``, the :func:`file_identity` of the file read): a cache
    keyed on the identity holds what these verified bytes say."""
    import h5py

    data, _, identity = read_sealed_identified(path)
    return h5py.File(io.BytesIO(data), "r"), identity


def write_bytes(path: str | os.PathLike, data: bytes, durable: bool = True) -> None:
    """Atomically replace ``path`` with ``data``."""
    with atomic_path(path, durable=durable) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str, durable: bool = True) -> None:
    """Atomically replace ``path`` with ``text`` (UTF-8)."""
    write_bytes(path, text.encode("utf-8"), durable=durable)


def write_json(path: str | os.PathLike, data, durable: bool = True, **dumps) -> None:
    """Atomically replace ``path`` with ``json.dumps(data, **dumps)``."""
    write_text(path, json.dumps(data, **dumps), durable=durable)


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> Path:
    """Atomically write a matplotlib figure: ``fig.savefig(path, **savefig_kwargs)`` through a
    temporary file (the figure stays open; the caller closes it). Returns the final path.

    Without ``format=`` the format is named by the final name's suffix, as ``savefig`` would
    take it (the temporary name ends in ``.tmp``); a name without one gets matplotlib's
    ``savefig.format`` (PNG) and that suffix appended, as ``savefig`` does.
    """
    import matplotlib

    path = Path(path)
    fmt = savefig_kwargs.pop("format", None)
    if fmt is None:
        fmt = path.suffix[1:]
        if not fmt:
            fmt = matplotlib.rcParams["savefig.format"]
            path = path.with_name(path.name.rstrip(".") + "." + fmt)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, **savefig_kwargs)
    return path
