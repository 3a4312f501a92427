"""The RVE material evaluated by micro workers over zenoh, with its states in the job store.

Same constitutive map as :class:`macro_server.rve_material.RVEMaterial` (every evaluation
relaxes each RVE from its committed state with :func:`micro_worker.batch.evaluate_points`),
but the states never travel: the solver holds *references* —

* :class:`StoredState` (step k, Gauss point g): the committed state of g at step k in the
  store, restored by whichever worker gets the point;
* :class:`TrialState` (g, file, sha256): the trial state a worker wrote for g.

:meth:`RemoteRVEMaterial.commit` (called by the solver when a load step converges) promotes
the accepted trial files to the next committed step of the store and returns the new
references; a rejected step's trial files are never promoted.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from micro_worker import wire
from micro_worker.store import RVEStore

from .dispatch import Dispatcher
from .rve_material import RVEResponse, check_deformation_gradients, gather_response


@dataclass(frozen=True)
class StoredState:
    """The committed state of Gauss point ``gp`` at store step ``step``."""

    step: int
    gp: int


@dataclass(frozen=True)
class TrialState:
    """A trial state written by a worker: Gauss point ``gp`` in ``file`` (relative to the store)."""

    gp: int
    file: str
    sha256: str


class RemoteRVEMaterial:
    """RVE material on remote workers.

    store : the job's :class:`RVEStore` (created, with the set-up and step 0, by the caller);
    job : the job's folder relative to the workers' store root (their ``--store``);
    dispatcher : a :class:`Dispatcher`;  batch_points : Gauss points per batch (None: about
    four batches per live worker, at most 64 points);  keep_steps : committed steps the store
    keeps (None: all).
    """

    name = "rve"

    def __init__(self, store: RVEStore, job: str, dispatcher: Dispatcher, n_points: int,
                 params: list, batch_points: int | None = None, keep_steps: int | None = None,
                 progress=None, cancel=None):
        self.store = store
        self.job = wire.job_name(job)
        self.dispatcher = dispatcher
        self.n = n_points
        self.params = params            # per point, for figures (the workers read the store)
        self.batch_points = batch_points
        self.keep_steps = keep_steps
        self.progress = progress        # progress(done, total) after each batch
        self.cancel = cancel            # threading.Event: abandon a call (DispatchCancelled)

    # -- states
    def initial_states(self, n_gp: int) -> list:
        if n_gp != self.n:
            raise ValueError(f"the RVE material has {self.n} RVEs, the mesh {n_gp} Gauss points")
        return self.states_at(0)

    def states_at(self, step: int) -> list:
        return [StoredState(step, g) for g in range(self.n)]

    def commit(self, trial_states) -> list:
        """Promote the accepted trial states to the next committed step; new references."""
        step = self.store.latest_step() + 1
        self.store.commit(step, {t.gp: (t.file, t.sha256) for t in trial_states},
                          keep=self.keep_steps)
        return self.states_at(step)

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

    def evaluate(self, F: np.ndarray, committed_states: list, need_tangent: bool = True) -> RVEResponse:
        t0 = time.perf_counter()
        F = check_deformation_gradients(F, len(committed_states))
        n = F.shape[0]
        steps = {s.step for s in committed_states}
        if len(steps) != 1 or any(s.gp != g for g, s in enumerate(committed_states)):
            raise ValueError("evaluate: the committed states must be one store step, in point order")
        step = steps.pop()
        batches = self._batches(n)

        def builder(points):
            def build(request):
                return wire.encode("solve", job=self.job, request=request, step=step,
                                   points=points.astype(np.int64), F=F[points],
                                   tangent=bool(need_tangent))
            return build

        done = [0]

        def on_done(i, reply):
            done[0] += len(batches[i])
            if self.progress is not None:
                self.progress(done[0], n)

        replies = self.dispatcher.run([builder(b) for b in batches], on_done=on_done,
                                      cancel=self.cancel)
        # the solver commits the trial states of its last call only: older trial files
        # (earlier iterations, re-sent batches, failed attempts) can go
        self.store.clear_trials(keep={r["trial"] for r in replies})
        # (the dispatcher has checked that each reply answers its batch's points)
        return gather_response(
            n, need_tangent,
            [(points, reply, [TrialState(int(g), reply["trial"], reply["trial_sha256"])
                              for g in points])
             for points, reply in zip(batches, replies)], t0)
