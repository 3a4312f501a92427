"""Atomic, durable file writes: the one helper every writer of results, records,
checkpoints and states uses.

A file is written to a temporary name in its own folder, flushed to disk (``fsync``),
renamed over the final name (``os.replace``, atomic on POSIX) and the folder is synced so
that the rename itself survives a power cut. A reader therefore sees the old file or the
new one, never a half-written one; a crash leaves at most a ``.<name>.<id>.tmp`` file.
Figures go the same way (:func:`save_figure`; matplotlib is imported only there).
"""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from collections.abc import Iterator
from pathlib import Path


def fsync_folder(folder: str | os.PathLike) -> None:
    """Flush a folder's entries (renames, new links) to disk."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``, on error it is removed.

    >>> with atomic_path(out / "checkpoint.h5") as tmp:   # doctest: +SKIP
    ...     with h5py.File(tmp, "w") as f: ...
    """
    tmp = temporary_name(path)
    try:
        yield tmp
        commit(tmp, path, durable=durable)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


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
