"""Errors of the distributed RVE evaluation, importable without zenoh.

The job runner and the remote material catch these; keeping them apart from
:mod:`macro_server.distributed.dispatch` (which needs zenoh) lets the FE core and in-process
RVE jobs run on a machine where zenoh is not installed.
"""

from __future__ import annotations


class DispatchError(RuntimeError):
    """A batch could not be computed (the message says why and by which worker)."""


class DispatchCancelled(DispatchError):
    """The call was cancelled (its ``cancel`` event was set) before every batch came back."""
