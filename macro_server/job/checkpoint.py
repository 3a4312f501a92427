"""The committed state of a run after a converged step: ``<out>/checkpoint.h5``.

Layout (``format = "fe2dem.checkpoint"``, ``format_version = 1``)::

    attrs   format, format_version, job_digest, lam, next_step (NaN: the nominal step),
            steps (result.json's step list as JSON), store_step (remote runs only)
    u       (n_dofs,) displacements of the converged step
    rve/<k> the RVE state of Gauss point k (micro_worker.dem.state), in-process runs only

A run whose RVEs live on remote workers keeps their states in the job's RVE store; its
checkpoint then names the committed store step (``store_step``) instead of holding them.
The file is written through :func:`micro_worker.files.atomic_h5` (temporary file, fsync,
rename), so an interruption at any moment leaves the previous checkpoint readable, and the
HDF5 round trip of the states is bitwise, so a resumed run takes the same steps as an
uninterrupted one. The file is sealed with the SHA-256 of its content (the HDF5 user block,
:mod:`micro_worker.files`) and every read verifies it: an altered or corrupt checkpoint is
refused (:class:`CheckpointError` naming the file), never resumed from. A checkpoint
written before the seal existed is read with a warning.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from macro_server.rve.remote import StoredState
from micro_worker.dem.state import StateFormatError, load_state, save_state
from micro_worker.files import ChecksumError, atomic_h5, open_h5

FORMAT = "fe2dem.checkpoint"
CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from (missing, foreign, corrupt); says why."""


@dataclass
class Checkpoint:
    """The committed state of a run.

    Attributes
    ----------
    job_digest : str
        :func:`macro_server.job.runner.job_digest` of the job that wrote it.
    lam : float
        Load factor λ of the last converged step.
    next_step : float
        The stepper's next Δλ after a cut-back, NaN where the nominal step applies.
    u : ndarray, shape (n_dofs,)
        Displacements of the last converged step.
    steps : list of dict
        The converged steps so far (``result.json``'s ``steps``).
    rve_states : list or None
        The committed material state of every Gauss point: RVE states (in-process runs),
        :class:`~macro_server.rve.remote.StoredState` references into the job's RVE store
        at one committed step (remote runs), or None for a material without states.
    """

    job_digest: str
    lam: float
    next_step: float
    u: np.ndarray
    steps: list = field(default_factory=list)
    rve_states: list | None = None

    @property
    def store_step(self) -> int | None:
        """The RVE store step the states refer to (remote runs), else None."""
        if self.rve_states and isinstance(self.rve_states[0], StoredState):
            return self.rve_states[0].step
        return None

    def write(self, path: Path) -> None:
        """Write atomically and durably to ``path``."""
        with atomic_h5(path) as fh:
            fh.attrs["format"] = FORMAT
            fh.attrs["format_version"] = CHECKPOINT_FORMAT
            fh.attrs["job_digest"] = self.job_digest
            fh.attrs["lam"] = self.lam
            fh.attrs["next_step"] = self.next_step
            fh.attrs["steps"] = json.dumps(self.steps)
            fh.create_dataset("u", data=self.u)
            if self.store_step is not None:
                fh.attrs["store_step"] = self.store_step
            elif self.rve_states is not None:
                g = fh.create_group("rve")
                for k, state in enumerate(self.rve_states):
                    save_state(g.create_group(str(k)), state)

    @classmethod
    def read(cls, path: Path, digest: str, n_points: int, stateful: bool) -> Checkpoint:
        """Read ``path`` written for the job with ``digest`` and ``n_points`` Gauss points.

        stateful : the material holds RVE states (read them, or the store step).
        Raises :class:`CheckpointError` naming the file and the problem.
        """
        path = Path(path)
        try:
            with _open(path) as fh:
                if fh.attrs.get("format") != FORMAT:
                    raise CheckpointError(f"{path}: not an fe2dem checkpoint")
                if int(fh.attrs.get("format_version", -1)) != CHECKPOINT_FORMAT:
                    raise CheckpointError(
                        f"{path}: checkpoint format_version "
                        f"{fh.attrs.get('format_version')} is not {CHECKPOINT_FORMAT}"
                    )
                if fh.attrs["job_digest"] != digest:
                    raise CheckpointError(
                        f"{path}: the checkpoint belongs to another job (the job file "
                        f"changed); remove it or run without --resume"
                    )
                states = None
                if stateful and "store_step" in fh.attrs:
                    step = int(fh.attrs["store_step"])
                    states = [StoredState(step, k) for k in range(n_points)]
                elif stateful:
                    g = fh["rve"]
                    if len(g) != n_points:
                        raise CheckpointError(
                            f"{path}: {len(g)} RVE states for {n_points} Gauss points"
                        )
                    states = [load_state(g[str(k)]) for k in range(n_points)]
                return cls(
                    job_digest=str(fh.attrs["job_digest"]),
                    lam=float(fh.attrs["lam"]),
                    next_step=float(fh.attrs["next_step"]),
                    u=np.array(fh["u"]),
                    steps=json.loads(fh.attrs["steps"]),
                    rve_states=states,
                )
        except (OSError, KeyError, StateFormatError) as exc:
            raise CheckpointError(f"{path}: cannot resume from this checkpoint ({exc})") from None


def _open(path: Path):
    """The checkpoint opened on its verified bytes; CheckpointError naming it otherwise."""
    try:
        return open_h5(path)
    except ChecksumError as exc:
        raise CheckpointError(f"{exc}; refusing to resume from it") from None


def read_point_state(path: Path, k: int):
    """The committed state of Gauss point ``k`` in checkpoint ``path``: its RVE state, or a
    :class:`~macro_server.rve.remote.StoredState` naming it in the job's RVE store."""
    with _open(Path(path)) as fh:
        if "store_step" in fh.attrs:
            return StoredState(int(fh.attrs["store_step"]), k)
        return load_state(fh["rve"][str(k)])
