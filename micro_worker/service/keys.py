"""The zenoh key expressions of fe2dem, all in one place.

Scheme (``<ns>`` is the deployment's namespace, default ``fe2dem``, so that several
deployments or test runs can share a router without seeing each other)::

    <ns>/worker/<worker>/solve       queryable of one worker: wire "solve" → "solve_reply"
    <ns>/alive/worker/<worker>       liveliness token of a worker (present while it serves)
    <ns>/job/<job>/progress          progress of a job (wire "progress", published)

Work is addressed to *one* worker's key: several queryables on one key do not balance
load in zenoh (every one computes, or ``complete=True`` pins all work to one), so the
macro server discovers workers through their liveliness tokens and schedules itself.
``<job>`` may contain ``/`` (a nested store folder); it is validated by
:func:`micro_worker.service.wire.job_name`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_SEGMENT = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _segment(value: str, what: str) -> str:
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ValueError(f"{what}: {value!r} must be 1–64 letters, digits, '_' or '-'")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions under the namespace ``ns``."""

    ns: str = "fe2dem"

    def __post_init__(self):
        _segment(self.ns, "namespace")

    def worker_solve(self, worker: str) -> str:
        return f"{self.ns}/worker/{_segment(worker, 'worker id')}/solve"

    def worker_alive(self, worker: str) -> str:
        return f"{self.ns}/alive/worker/{_segment(worker, 'worker id')}"

    @property
    def workers_alive(self) -> str:
        """Pattern of all workers' liveliness tokens."""
        return f"{self.ns}/alive/worker/*"

    def worker_of(self, alive_key: str) -> str:
        """The worker id of a liveliness key."""
        prefix = f"{self.ns}/alive/worker/"
        if not str(alive_key).startswith(prefix):
            raise ValueError(f"{alive_key!r} is not a worker liveliness key under {prefix}")
        return _segment(str(alive_key)[len(prefix) :], "worker id")

    def job_progress(self, job: str) -> str:
        return f"{self.ns}/job/{job}/progress"

    @property
    def all_progress(self) -> str:
        return f"{self.ns}/job/**/progress"
