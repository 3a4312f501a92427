"""The RVE material evaluated by micro workers over zenoh, with its states in the job store.

Same constitutive map as :class:`macro_server.rve.material.RVEMaterial` (every evaluation
relaxes each RVE from its committed state with :func:`micro_worker.service.batch.evaluate_points`),
but the states never travel: the solver holds *references* —

* :class:`StoredState` (step k, Gauss point g): the committed state of g at step k in the
  store, restored by whichever worker gets the point;
* :class:`TrialState`: the trial state of g — held in the memory of the worker that
  computed it (under its request id), or written by it to a trial file.

:meth:`RemoteRVEMaterial.commit` (called by the solver when a load step converges) has the
workers write the accepted trial states (``persist``), recomputes — deterministically, from
the committed state and the trial's F — any a worker no longer holds (evicted, killed), and
promotes the files to the next committed step of the store; a rejected step's trial states
are never written.  Each batch carries an affinity key (its job and points): the
dispatcher sends it to the worker that served it last, whose cache then holds the states
the batch starts from (the trial states of the iteration before; at a step's first
iteration the committed states that worker wrote at the commit).
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from macro_server.rve.material import RVEResponse, check_deformation_gradients, gather_response
from micro_worker.service import wire
from micro_worker.service.store import RVEStore

if TYPE_CHECKING:  # the dispatcher needs zenoh; the remote material only calls it
    from macro_server.distributed.dispatch import Dispatcher

log = logging.getLogger("fe2dem.remote")


@dataclass(frozen=True)
class StoredState:
    """The committed state of Gauss point ``gp`` at store step ``step``."""

    step: int
    gp: int


@dataclass(frozen=True, eq=False)
class TrialState:
    """The trial state of Gauss point ``gp``: relaxed from committed step ``step`` to ``F``
    (2, 2) by ``worker`` for ``request``; ``file`` (relative to the store) and ``sha256``
    once written, None while the worker holds it in memory."""

    gp: int
    step: int
    F: np.ndarray
    worker: str
    request: str
    file: str | None = None
    sha256: str | None = None


class RemoteRVEMaterial:
    """RVE material on remote workers.

    store : the job's :class:`RVEStore` (created, with the set-up and step 0, by the caller);
    job : the job's folder relative to the workers' store root (their ``--store``);
    dispatcher : a :class:`Dispatcher`;  batch_points : Gauss points per batch (None: about
    four batches per live worker, at most 64 points);  keep_steps : committed steps the store
    keeps (None: all);  timeout_s : a worker's deadline for one batch or persist (None: the
    dispatcher's).
    """

    name = "rve"
    holds_rve_states = True  # see macro_server.fe.material
    states_in_store = True  # the committed states are StoredState references into the store

    def __init__(
        self,
        store: RVEStore,
        job: str,
        dispatcher: Dispatcher,
        n_points: int,
        params: list,
        batch_points: int | None = None,
        keep_steps: int | None = None,
        progress=None,
        cancel=None,
        timeout_s: float | None = None,
    ):
        self.store = store
        self.job = wire.job_name(job)
        self.dispatcher = dispatcher
        self.n = n_points
        self.params = params  # per point, for figures (the workers read the store)
        self.batch_points = batch_points
        self.keep_steps = keep_steps
        self.progress = progress  # progress(done, total) after each batch
        self.cancel = cancel  # threading.Event: abandon a call (DispatchCancelled)
        self.timeout_s = timeout_s

    # -- states
    def initial_states(self, n_gp: int) -> list:
        if n_gp != self.n:
            raise ValueError(f"the RVE material has {self.n} RVEs, the mesh {n_gp} Gauss points")
        return self.states_at(0)

    def states_at(self, step: int) -> list:
        return [StoredState(step, g) for g in range(self.n)]

    def rewind(self, step: int) -> list:
        """Drop the store's committed steps after ``step`` (a resume); the states at it.

        Raises :class:`~micro_worker.service.store.StoreError` if ``step`` is not kept.
        """
        self.store.discard_after(step)
        return self.states_at(step)

    def commit(self, trial_states) -> list:
        """Promote the accepted trial states to the next committed step; new references."""
        step = self.store.latest_step() + 1
        self.store.commit(step, self._written(list(trial_states)), keep=self.keep_steps)
        return self.states_at(step)

    def _written(self, trials: list[TrialState]) -> dict[int, tuple[str, str]]:
        """{gp: (trial file, sha256)} for every trial state: held ones are written by their
        workers (one ``persist`` each, concurrently); those no worker holds any more are
        recomputed with ``persist`` set."""
        files = {t.gp: (t.file, t.sha256) for t in trials if t.file is not None}
        held = defaultdict(set)
        for t in trials:
            if t.file is None:
                held[t.worker].add(t.request)
        workers = sorted(held)
        answers = self.dispatcher.ask(
            [(w, wire.encode("persist", job=self.job, requests=sorted(held[w]))) for w in workers],
            timeout_s=self.timeout_s,
        )
        written = {}
        for worker, (outcome, message) in zip(workers, answers):
            if outcome == "ok" and message.get("kind") == "persist_reply":
                written.update(
                    {r: tuple(f) for r, f in message["files"].items() if r in held[worker]}
                )
            else:
                reason = message if isinstance(message, str) else message.get("error", message)
                log.warning(
                    "persist on worker %s: %s (%s); recomputing its trial states",
                    worker,
                    outcome,
                    reason,
                )
        lost = []
        for t in trials:
            if t.file is None:
                if t.request in written:
                    files[t.gp] = written[t.request]
                else:
                    lost.append(t)
        if lost:
            log.info("recomputing %d trial states no worker holds", len(lost))
            files.update(self._recompute(lost))
        return files

    def _recompute(self, trials: list[TrialState]) -> dict[int, tuple[str, str]]:
        """Relax the lost trial states again (same committed state, same F: same numbers)
        and have them written at once."""
        steps = {t.step for t in trials}
        if len(steps) != 1:
            raise ValueError("commit: the trial states come from more than one committed step")
        step = steps.pop()
        by_gp = {t.gp: t for t in trials}
        gps = np.array(sorted(by_gp), np.int64)
        batches = [gps[b] for b in self._batches(len(gps))]
        replies = self.dispatcher.run(
            [
                self._solve_builder(
                    step, b, np.array([by_gp[g].F for g in b]), tangent=False, persist=True
                )
                for b in batches
            ],
            cancel=self.cancel,
            expect=[(b, False) for b in batches],
            timeout_s=self.timeout_s,
        )
        files = {}
        for points, reply in zip(batches, replies):
            if reply["trial"] is None:
                raise ValueError(
                    f"worker {reply['worker']} did not write the trial states it "
                    f"was asked to persist"
                )
            files.update({int(g): (reply["trial"], reply["trial_sha256"]) for g in points})
        return files

    def _solve_builder(
        self, step: int, points: np.ndarray, F: np.ndarray, tangent: bool, persist: bool
    ):
        """``build(request_id) -> payload`` of a ``solve`` for one batch (the dispatcher
        calls it once per send, with a fresh request id)."""

        def build(request):
            return wire.encode(
                "solve",
                job=self.job,
                request=request,
                step=step,
                points=points.astype(np.int64),
                F=F,
                tangent=bool(tangent),
                persist=persist,
            )

        return build

    def affinity_key(self, points: np.ndarray) -> tuple:
        """The dispatcher's affinity key of a batch: the same points of the same job go to
        the worker that served them last (it holds their trial states and, after a
        commit, their committed states in memory)."""
        return (self.job, np.asarray(points, np.int64).tobytes())

    def load_state(self, state: StoredState):
        """The RVEState a reference stands for (figures)."""
        return self.store.read_committed(state.step, [state.gp])[0]

    def close(self):
        pass

    # -- evaluation
    def _batches(self, n: int) -> list[np.ndarray]:
        size = self.batch_points
        if size is None:
            workers = max(1, len(self.dispatcher.alive()))
            size = int(min(64, max(1, np.ceil(n / (4 * workers)))))
        return [np.arange(a, min(a + size, n)) for a in range(0, n, size)]

    def evaluate(
        self, F: np.ndarray, committed_states: list, need_tangent: bool = True
    ) -> RVEResponse:
        t0 = time.perf_counter()
        F = check_deformation_gradients(F, len(committed_states))
        n = F.shape[0]
        steps = {s.step for s in committed_states}
        if len(steps) != 1 or any(s.gp != g for g, s in enumerate(committed_states)):
            raise ValueError(
                "evaluate: the committed states must be one store step, in point order"
            )
        step = steps.pop()
        batches = self._batches(n)

        done = [0]

        def on_done(i, reply):
            done[0] += len(batches[i])
            if self.progress is not None:
                self.progress(done[0], n)

        replies = self.dispatcher.run(
            [self._solve_builder(step, b, F[b], need_tangent, persist=False) for b in batches],
            on_done=on_done,
            cancel=self.cancel,
            expect=[(b, need_tangent) for b in batches],
            affinity=[self.affinity_key(b) for b in batches],
            timeout_s=self.timeout_s,
        )
        # the solver commits the trial states of its last call only: older trial files
        # (earlier iterations, re-sent batches, failed attempts) can go
        self.store.clear_trials(keep={r["trial"] for r in replies if r["trial"] is not None})
        # (the dispatcher has checked that each reply answers its batch's points)
        return gather_response(
            n,
            need_tangent,
            [
                (
                    points,
                    reply,
                    [
                        TrialState(
                            int(g),
                            step,
                            F[g].copy(),
                            reply["worker"],
                            reply["request"],
                            reply["trial"],
                            reply["trial_sha256"],
                        )
                        for g in points
                    ],
                )
                for points, reply in zip(batches, replies)
            ],
            t0,
        )
