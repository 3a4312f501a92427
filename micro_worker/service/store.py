"""The RVE state store of one job (h5py files on a filesystem every process shares).

Layout under the job's folder ``<store root>/<job>/rve/``::

    setup.h5                     per-point relaxation settings, frames, tangent settings,
                                 the digests of the initial states (a resume compares all)
    committed/step_<k>/          the committed RVE states of converged step k:
        manifest.json            {"step": k, "points": {gp: [file, sha256]}}
        *.h5                     state files (hard links of the accepted trial files)
    trial/<request>-<worker>.h5  trial states written by workers (one file per batch)
    steps.json                   the commit record: {"committed": [0, 1, ...]}

Writes are atomic: a temporary file in the same folder, ``fsync``, then ``os.replace``
(readers never see a torn file).  Every state file is checksummed (SHA-256 of its bytes,
kept in the manifest or the reply) and verified on every read — the bytes hashed are the
bytes parsed, read once, so there is no window between the check and the read and no
cache of earlier checks to outlive a change of the file — so a corrupt or truncated file
is reported (:class:`StoreError`, naming the file) rather than relaxed.  ``setup.h5`` is
sealed with the SHA-256 of its content (:func:`micro_worker.files.atomic_h5`) and verified
the same way; one written before the seal is read with a warning.  All checksumming is
:mod:`micro_worker.files`'.  Trial files live
under ``trial/`` with the request id and the worker id in their name and can never
overwrite a committed file.  A step is committed by (1) hard-linking the accepted trial
files into ``committed/step_<k>/``, (2) writing its manifest, (3) rewriting ``steps.json``
— only (3) makes it visible, so a crash at any point leaves the last committed step
readable and a half-written step is discarded on resume (:meth:`RVEStore.discard_after`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np

from micro_worker import files
from micro_worker.dem.frame import Frame
from micro_worker.dem.relax import (
    RelaxParams,
)
from micro_worker.dem.state import (
    RVEState,
    StateFormatError,
    load_state,
    load_states,
    save_state,
    save_states,
)
from micro_worker.service.batch import TangentSettings

STORE_FORMAT = 1
_TRIAL_NAME = re.compile(r"^trial/[0-9a-f]{8,64}-[A-Za-z0-9_-]{1,64}\.h5$")


class StoreError(RuntimeError):
    """A store file is missing, corrupt, truncated or of another format (the message names it).

    ``retry``: the file may yet appear (a step or state not visible here — on a shared
    filesystem another worker may see it); a corrupt or foreign file fails anywhere.
    """

    def __init__(self, message: str, retry: bool = False):
        super().__init__(message)
        self.retry = retry


# ------------------------------------------------------------------ small helpers
sha256_of = files.sha256_of  # (kept under its old name: the store's checksum of a file)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise StoreError(f"{path}: missing", retry=True) from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"{path}: unreadable ({exc})") from None


def params_to_dict(params: RelaxParams) -> dict:
    """The set-up file's form of ``params`` (:meth:`RelaxParams.to_dict`)."""
    return params.to_dict()


def params_from_dict(data: dict) -> RelaxParams:
    """``RelaxParams`` from the set-up file's form (:meth:`RelaxParams.from_dict`)."""
    return RelaxParams.from_dict(data)


_FRAME_ARRAYS = (
    "copy_of",
    "offset",
    "reference",
    "reference_rotation",
    "slaved",
    "loose",
    "frame",
    "area_normal",
    "ties",
    "polygon",
    "H",
    "realized",
)


def _save_frame(group, frame: Frame) -> None:
    for name in _FRAME_ARRAYS:
        value = getattr(frame, name)
        if value is not None:
            group.create_dataset(name, data=value)
    group.attrs["pin"] = int(frame.pin)
    group.attrs["volume"] = float(frame.volume)
    if frame.reference_state is not None:
        save_state(group.create_group("reference_state"), frame.reference_state)


def _load_frame(group) -> Frame:
    arrays = {name: np.array(group[name]) for name in _FRAME_ARRAYS if name in group}
    arrays.setdefault("realized", None)
    ref = load_state(group["reference_state"]) if "reference_state" in group else None
    return Frame(
        pin=int(group.attrs["pin"]),
        volume=float(group.attrs["volume"]),
        reference_state=ref,
        **arrays,
    )


def _feed(h, value) -> None:
    """Hash ``value`` (an RVE state, a frame, an array, a number, None) into ``h``: the
    numbers, bitwise, with dtypes normalized (int64, float64, bool) so that a value read
    back from HDF5 hashes as the one written."""
    if value is None:
        h.update(b"N;")
    elif dataclasses.is_dataclass(value):
        h.update(type(value).__name__.encode() + b"{")
        for f in dataclasses.fields(value):
            h.update(f.name.encode() + b"=")
            _feed(h, getattr(value, f.name))
        h.update(b"}")
    else:
        a = np.asarray(value)
        kind = {"i": np.int64, "u": np.int64, "f": np.float64, "b": np.bool_}.get(a.dtype.kind)
        if kind is None:
            raise TypeError(f"cannot digest a value of dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype=kind)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())


def content_digest(value) -> bytes:
    """SHA-256 (32 bytes) of the numbers of an RVE state or a frame (:func:`_feed`)."""
    h = hashlib.sha256()
    _feed(h, value)
    return h.digest()


def _digests(values) -> list[bytes]:
    """:func:`content_digest` of each of ``values``, each distinct object hashed once (most
    points share one packing and one frame)."""
    done: dict[int, bytes] = {}
    return [
        done[id(v)] if id(v) in done else done.setdefault(id(v), content_digest(v)) for v in values
    ]


def _first_difference(a: list, b: list) -> int | None:
    """The first index where the (equally long) lists differ, None if they are equal."""
    return next((k for k, (x, y) in enumerate(zip(a, b, strict=True)) if x != y), None)


# ------------------------------------------------------------------ the store
class RVEStore:
    """The RVE states of one job, in ``folder`` (normally ``<store root>/<job>/rve``)."""

    def __init__(self, folder):
        self.folder = Path(folder)

    # paths
    @property
    def setup_file(self) -> Path:
        return self.folder / "setup.h5"

    @property
    def steps_file(self) -> Path:
        return self.folder / "steps.json"

    def step_folder(self, step: int) -> Path:
        return self.folder / "committed" / f"step_{step:06d}"

    @property
    def trial_folder(self) -> Path:
        return self.folder / "trial"

    # ---------------------------------------------------------------- set-up (server)
    def create(
        self,
        params: list[RelaxParams],
        frames: list | None,
        tangent: TangentSettings,
        initial_states: list[RVEState],
    ) -> None:
        """Write the set-up and the initial states as committed step 0 (a new store)."""
        n = len(initial_states)
        if len(params) != n or (frames is not None and len(frames) != n):
            raise ValueError(
                f"create: {len(params)} params and "
                f"{None if frames is None else len(frames)} frames for {n} RVEs"
            )
        if self.steps_file.exists():
            raise StoreError(f"{self.folder}: a store already exists here")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.trial_folder.mkdir(exist_ok=True)
        groups, index = [], []
        for p in params:  # one entry per distinct parameter set (shared by most points)
            key = json.dumps(params_to_dict(p), sort_keys=True)
            if key not in groups:
                groups.append(key)
            index.append(groups.index(key))
        with files.atomic_h5(self.setup_file) as fh:
            fh.attrs["format"] = "fe2dem.rve_store"
            fh.attrs["format_version"] = STORE_FORMAT
            fh.attrs["n_points"] = n
            fh.attrs["params"] = json.dumps(groups)
            fh.attrs["tangent"] = json.dumps(dataclasses.asdict(tangent))
            fh.create_dataset("params_index", data=np.array(index, np.int64))
            # what the job's initial states are (a resume compares them: check_setup)
            digests = np.frombuffer(b"".join(_digests(initial_states)), np.uint8)
            fh.create_dataset("initial_digests", data=digests.reshape(n, 32))
            if frames is not None:
                unique, frame_index = [], []
                for f in frames:
                    k = next((i for i, u in enumerate(unique) if u is f), None)
                    if k is None:
                        unique.append(f)
                        k = len(unique) - 1
                    frame_index.append(k)
                fh.create_dataset("frame_index", data=np.array(frame_index, np.int64))
                g = fh.create_group("frames")
                for k, f in enumerate(unique):
                    _save_frame(g.create_group(str(k)), f)
        folder = self.step_folder(0)
        folder.mkdir(parents=True, exist_ok=True)
        name = "initial.h5"
        sha = self._write_states(folder / name, range(n), initial_states)
        files.write_json(
            folder / "manifest.json",
            {"step": 0, "points": {str(gp): [name, sha] for gp in range(n)}},
        )
        files.write_json(self.steps_file, {"format": STORE_FORMAT, "committed": [0]})

    def setup_version(self):
        """What tells the set-up file's content apart, cheaply (a cache key, not a check):
        the checksum its seal records; for an unsealed one (the previous version) its
        (device, inode, size, mtime). StoreError when it is missing."""
        path = self.setup_file
        try:
            sealed = files.seal_of(path)
            if sealed is not None:
                return sealed
            st = os.stat(path)
        except FileNotFoundError:
            raise StoreError(f"{path}: missing (the RVE store's set-up file)") from None
        return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)

    def read_setup(self) -> tuple[list[RelaxParams], list | None, TangentSettings]:
        """(params per point, frames per point or None, tangent settings)."""
        params, frames, tangent, _ = self._read_setup()
        return params, frames, tangent

    def check_setup(
        self,
        params: list[RelaxParams],
        frames: list | None,
        tangent: TangentSettings,
        initial_states: list[RVEState],
    ) -> None:
        """StoreError naming ``setup.h5`` and the first item in which the store's set-up
        differs from the given one (the job's, as :meth:`create` was given it): the number
        of points, the relaxation settings, the tangent settings, the frames, the initial
        states (their digests recorded in the set-up; a store written before them: the
        states of committed step 0). A store of another job, or rewritten, is refused so.

        A store that recorded no tangent method (written before the condensed tangent)
        keeps its FD tangent: the method is then not compared."""
        mine, my_frames, my_tangent, extra = self._read_setup()

        def differs(item: str):
            return StoreError(
                f"{self.setup_file}: the store's set-up differs from the job's: {item} (the "
                f"store belongs to another job or was rewritten)"
            )

        n = len(initial_states)
        if len(params) != n or (frames is not None and len(frames) != n):
            raise ValueError(
                f"check_setup: {len(params)} params and "
                f"{None if frames is None else len(frames)} frames for {n} RVEs"
            )
        if len(mine) != n:
            raise differs(f"the number of Gauss points ({len(mine)} in the store, {n} in the job)")
        k = _first_difference(mine, params)
        if k is not None:
            raise differs(f"the relaxation settings of Gauss point {k}")
        stored, given = dataclasses.asdict(my_tangent), dataclasses.asdict(tangent)
        if not extra["tangent_method"]:
            del stored["method"], given["method"]
        name = next((f for f in stored if stored[f] != given[f]), None)
        if name is not None:
            raise differs(
                f"the tangent settings ({name}: {stored[name]!r} in the store, "
                f"{given[name]!r} in the job)"
            )
        if (my_frames is None) != (frames is None):
            where = "the store" if my_frames is None else "the job"
            raise differs(f"the frames (none in {where})")
        if frames is not None:
            k = _first_difference(_digests(my_frames), _digests(frames))
            if k is not None:
                raise differs(f"the frame of Gauss point {k}")
        recorded = extra["initial_digests"]
        if recorded is None:  # written before the set-up recorded them: step 0's states
            recorded = _digests(self.read_committed(0, range(n)))
        k = _first_difference(recorded, _digests(initial_states))
        if k is not None:
            raise differs(f"the initial state of Gauss point {k}")

    def _read_setup(self):
        """read_setup's three, and {"tangent_method": whether the file records the tangent
        method, "initial_digests": the initial states' digests per point or None}."""
        path = self.setup_file
        try:
            with files.open_h5(path) as fh:  # checksum verified (or unsealed: a warning)
                if fh.attrs.get("format") != "fe2dem.rve_store":
                    raise StoreError(f"{path}: not an fe2dem RVE store set-up file")
                if int(fh.attrs.get("format_version", -1)) != STORE_FORMAT:
                    raise StoreError(
                        f"{path}: format_version {fh.attrs.get('format_version')} "
                        f"is not {STORE_FORMAT}"
                    )
                groups = [params_from_dict(json.loads(g)) for g in json.loads(fh.attrs["params"])]
                params = [groups[i] for i in np.array(fh["params_index"])]
                # a store written before the condensed tangent kept the FD one
                recorded = json.loads(fh.attrs["tangent"])
                tangent = TangentSettings(**{"method": "fd", **recorded})
                digests = None
                if "initial_digests" in fh:
                    table = np.array(fh["initial_digests"], np.uint8)
                    if table.shape != (len(params), 32):
                        raise ValueError(f"initial_digests: shape {table.shape}")
                    digests = [row.tobytes() for row in table]
                extra = {"tangent_method": "method" in recorded, "initial_digests": digests}
                frames = None
                if "frame_index" in fh:
                    unique = [_load_frame(fh["frames"][str(k)]) for k in range(len(fh["frames"]))]
                    frames = [unique[i] for i in np.array(fh["frame_index"])]
        except StoreError:
            raise
        except files.ChecksumError as exc:
            raise StoreError(str(exc)) from None
        except FileNotFoundError:
            raise StoreError(f"{path}: missing (the RVE store's set-up file)") from None
        except (OSError, KeyError, ValueError, TypeError, StateFormatError) as exc:
            raise StoreError(
                f"{path}: unreadable or corrupt ({type(exc).__name__}: {exc})"
            ) from None
        return params, frames, tangent, extra

    # ---------------------------------------------------------------- states
    @staticmethod
    def _write_states(path: Path, points, states, durable: bool = True) -> str:
        """Write atomically; ``durable=False`` skips the fsync (trial files: most are never
        committed, and :meth:`commit` syncs the ones it promotes)."""
        with files.atomic_path(path, durable=durable) as tmp:
            with h5py.File(tmp, "w") as fh:
                fh.attrs["format"] = "fe2dem.rve_states"
                fh.create_dataset("points", data=np.asarray(list(points), np.int64))
                save_states(fh.create_group("states"), states)
            sha = sha256_of(tmp)
        return sha

    @staticmethod
    def _read_states(path: Path, sha: str, points) -> list[RVEState]:
        """The states of ``points`` in ``path``, from its bytes verified against ``sha``.

        Every read hashes what it parses (no cache of earlier checks: a file altered in
        place, even to the same size with its mtime restored, is caught on the next read;
        the cost is one SHA-256 of the file per read, about 1 ms per MB)."""
        try:
            data = files.read_checked(path, sha)
        except FileNotFoundError:
            raise StoreError(f"{path}: missing", retry=True) from None
        except files.ChecksumError as exc:
            raise StoreError(str(exc)) from None
        try:
            with h5py.File(io.BytesIO(data), "r") as fh:
                row = {int(gp): k for k, gp in enumerate(np.array(fh["points"]))}
                missing = [int(gp) for gp in points if int(gp) not in row]
                if missing:
                    raise StoreError(f"{path}: holds no state of Gauss points {missing[:5]}")
                return load_states(fh["states"], [row[int(gp)] for gp in points])
        except (OSError, KeyError, StateFormatError) as exc:
            raise StoreError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None

    def write_trial(self, request: str, worker: str, points, states) -> tuple[str, str]:
        """Write a batch's trial states; returns (file name relative to the store, sha256)."""
        name = f"trial/{request}-{worker}.h5"
        sha = self._write_states(self.folder / name, points, states, durable=False)
        return name, sha

    def read_trial(self, name: str, sha: str, points) -> list[RVEState]:
        return self._read_states(self._inside(name), sha, points)

    def _inside(self, name: str) -> Path:
        path = (self.folder / name).resolve()
        if self.folder.resolve() not in path.parents:
            raise StoreError(f"{name!r}: outside the store {self.folder}")
        return path

    def manifest(self, step: int) -> dict:
        """{gp: (file, sha256)} of committed step ``step``."""
        data = _read_json(self.step_folder(step) / "manifest.json")
        try:
            return {int(gp): (str(f), str(s)) for gp, (f, s) in data["points"].items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{self.step_folder(step)}/manifest.json: malformed ({exc})") from None

    def committed_manifest(self, step: int) -> dict:
        """The manifest of ``step``; StoreError unless the step is committed."""
        steps = self.committed_steps()
        if step not in steps:
            raise StoreError(
                f"{self.folder}: step {step} is not committed (committed: {steps[-3:]}...)",
                retry=True,
            )
        return self.manifest(step)

    def read_committed(self, step: int, points, manifest: dict | None = None) -> list[RVEState]:
        """The committed states of ``points`` at ``step`` (checksums verified); ``manifest``:
        that of :meth:`committed_manifest`, when the caller already has it."""
        manifest = self.committed_manifest(step) if manifest is None else manifest
        by_file: dict[tuple, list] = {}
        for gp in points:
            if int(gp) not in manifest:
                raise StoreError(f"{self.step_folder(step)}: no state of Gauss point {gp}")
            by_file.setdefault(manifest[int(gp)], []).append(int(gp))
        out = {}
        for (name, sha), gps in by_file.items():
            for gp, state in zip(gps, self._read_states(self.step_folder(step) / name, sha, gps)):
                out[gp] = state
        return [out[int(gp)] for gp in points]

    # ---------------------------------------------------------------- commit (server)
    def committed_steps(self) -> list[int]:
        data = _read_json(self.steps_file)
        try:
            return [int(k) for k in data["committed"]]
        except (KeyError, TypeError, ValueError):
            raise StoreError(f"{self.steps_file}: malformed commit record") from None

    def latest_step(self) -> int:
        return self.committed_steps()[-1]

    def commit(self, step: int, trial: dict[int, tuple[str, str]], keep: int | None = None) -> None:
        """Promote the accepted trial states ``{gp: (trial file, sha256)}`` to step ``step``.

        ``step`` must follow the latest committed one.  ``keep``: committed steps to keep
        (None: all; at least 2, so that a checkpoint one step behind stays resumable).
        """
        steps = self.committed_steps()
        if step != steps[-1] + 1:
            raise StoreError(
                f"commit: step {step} does not follow the latest committed {steps[-1]}"
            )
        n = len(self.manifest(steps[-1]))
        if sorted(trial) != list(range(n)):
            raise StoreError(f"commit: trial states of {len(trial)} points for {n} RVEs")
        folder = self.step_folder(step)
        if folder.exists():  # left over by a crash before the commit record: redo it
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        points, promoted = {}, {}
        for gp, (name, sha) in trial.items():
            # once per file, not per point: a worker's persist puts all its points in one
            # file, and resolving and checking its path per point cost more than the file
            if (name, sha) not in promoted:
                promoted[(name, sha)] = self._promote(folder, name, sha)
            points[str(gp)] = [promoted[(name, sha)], sha]
        files.fsync_folder(folder)  # the links, before the manifest that names them
        files.write_json(folder / "manifest.json", {"step": step, "points": points})
        files.write_json(self.steps_file, {"format": STORE_FORMAT, "committed": steps + [step]})
        self.clear_trials()
        if keep is not None:
            self.prune(max(2, keep))

    def _promote(self, folder: Path, name: str, sha: str) -> str:
        """Link trial file ``name`` (checked against ``sha``, synced) into ``folder``;
        its name there."""
        if not _TRIAL_NAME.match(name):  # only workers' trial files can be promoted
            raise StoreError(
                f"commit: {name!r} is not a trial file name (trial/<request>-<worker>.h5)"
            )
        source = self._inside(name)
        target = folder / source.name
        if target.exists():  # (the same file named with another checksum: refused below)
            raise StoreError(f"commit: {name!r} is named with two checksums")
        try:
            matches = sha256_of(source) == sha
        except FileNotFoundError:
            worker = source.stem.split("-", 1)[1]
            raise StoreError(
                f"commit: {source}: missing; worker {worker} reported writing it, so it "
                f"writes to another folder: is its --store the folder this store lies in?"
            ) from None
        if not matches:  # a torn or forged file never becomes committed
            raise StoreError(f"commit: {source} does not match its checksum")
        with open(source, "rb") as f:  # the worker did not sync it: do it now
            os.fsync(f.fileno())
        try:
            os.link(source, target)
        except OSError:  # a filesystem without hard links
            shutil.copy2(source, target)
        return source.name

    def clear_trials(self, keep: set | None = None) -> None:
        """Delete the trial files (and workers' leftover temporaries) except ``keep`` names."""
        for f in self.trial_folder.glob("*"):
            if keep is None or f"trial/{f.name}" not in keep:
                f.unlink(missing_ok=True)

    def prune(self, keep: int) -> None:
        steps = self.committed_steps()
        kept = [k for k in steps if k == 0 or k in steps[-keep:]]
        # the record first: a crash in between leaves folders nobody lists, never the reverse
        files.write_json(self.steps_file, {"format": STORE_FORMAT, "committed": kept})
        for k in steps:
            if k not in kept:
                shutil.rmtree(self.step_folder(k), ignore_errors=True)

    def discard_after(self, step: int) -> None:
        """Forget every step after ``step`` (a resume from an older checkpoint) and the trials."""
        steps = self.committed_steps()
        if step not in steps:
            raise StoreError(f"{self.folder}: cannot resume from step {step}; committed: {steps}")
        files.write_json(
            self.steps_file, {"format": STORE_FORMAT, "committed": [k for k in steps if k <= step]}
        )
        for folder in (self.folder / "committed").glob("step_*"):
            if int(folder.name.split("_")[1]) > step:
                shutil.rmtree(folder, ignore_errors=True)
        self.clear_trials()
