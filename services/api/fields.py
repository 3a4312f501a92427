"""The dashboard's views of a job folder: the mesh, the converged steps' fields, one Gauss
point's path, one RVE and the solver's messages (the routes ``/jobs/{id}/mesh``, ``/fields``,
``/fields/{step}``, ``/gauss/{point}``, ``/rve/{point}``, ``/messages``).

Everything is read from the files the run writes (:mod:`macro_server.job.output`'s field
files, ``checkpoint.h5``, the RVE store ``rve/``), through their checked readers: the
sealed HDF5 files are verified (:func:`micro_worker.files.open_h5`), the store's states
against their manifest (:meth:`~micro_worker.service.store.RVEStore.read_committed`). No
path comes from the request: a step and a point are integers checked against the job's
ranges, and the file names are made here. A file that is missing, altered or unreadable is
a :class:`JobFileError` naming it (the route answers it; the service goes on).

What the files say is memoised (:class:`ViewCache`, bounded, one entry per file) on the
identity of the file read (device, inode, size, mtime, ctime:
:func:`micro_worker.files.file_identity`): the checkpoint's step list and store step (a
memo of their own), the step files' per-point path quantities. Every
writer renames a new file into place, which moves the ctime (the inode may be one the
file system hands out again), so a committed step is seen at once; a view then reads and
verifies only the files that changed since it last did (the checkpoint of an in-process
RVE run holds every RVE's state: ~130 MB for 512 elements of 400 particles, which a
request would otherwise hash in full). What a view shows was verified when it was read; a
file altered in place, even with its size and mtime restored, has a new ctime and is read
and refused again (the run's own reads, resume, never use the cache).

Steps are numbered as the field files are: step k is ``fields/step_<k>.h5``, the k-th
converged step (0: the unloaded state), the k-th entry of the checkpoint's step list.
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from pathlib import Path
from types import MappingProxyType

import numpy as np

from macro_server.fe.element_types import element_type
from macro_server.job.output import (
    RVE_STATUS_CATEGORIES,
    accepted_message,
    fallback_message,
    hencky_strains,
    rejected_message,
    rve_snapshot,
    stress_invariants,
)
from micro_worker.dem.state import StateFormatError, load_state
from micro_worker.files import ChecksumError, file_identity, open_h5_identified
from micro_worker.service.store import RVEStore, StoreError

FIELDS = (
    ("dev_strain", "deviatoric strain ε_d", "real"),
    ("dev_strain_increment", "deviatoric strain increment Δε_d", "real"),
    ("vol_strain", "volumetric strain ε_v", "real"),
    ("pressure", "pressure p = −tr σ / 2", "real"),
    ("q", "deviatoric stress q = √(3/2) |dev σ|", "real"),
    ("sigma_xx", "Cauchy stress σ_xx", "real"),
    ("sigma_yy", "Cauchy stress σ_yy", "real"),
    ("sigma_xy", "Cauchy stress σ_xy", "real"),
    ("rve_iterations", "RVE relaxation iterations", "real"),
    ("coordination", "coordination number Z", "real"),
    ("status", "RVE status", "category"),
)
"""(name, label, kind) of every field of ``/fields/{step}``, in the order listed."""

RVE_FIELDS = {"rve_iterations": "iterations", "coordination": "coordination", "status": "status"}
"""The RVE fields and the Gauss-point datasets of the step files they are."""

LARGEST_PER_ELEMENT = ("status", "rve_iterations")
"""Fields whose element value is the largest of its Gauss points (the worst), not the mean."""

PATH_FIELDS = ("sigma_xx", "sigma_yy", "sigma_xy", "pressure", "q", "dev_strain", "vol_strain")
"""The quantities of ``/gauss/{point}`` (and ``rve_iterations`` for RVE jobs)."""


def _stress_fields(sigma: np.ndarray) -> dict:
    """The stress fields of Cauchy stresses σ (n, 2, 2), each (n,): σxx, σyy, σxy, p, q
    (:func:`~macro_server.job.output.stress_invariants`), for the step's fields and the
    Gauss-point path alike."""
    p, q = stress_invariants(sigma)
    return {
        "sigma_xx": sigma[:, 0, 0].copy(),
        "sigma_yy": sigma[:, 1, 1].copy(),
        "sigma_xy": sigma[:, 0, 1].copy(),
        "pressure": p,
        "q": q,
    }


def _frozen(value):
    """``value`` (parsed JSON) as a read-only view: dicts as MappingProxyType, lists as
    tuples, all the way down (a memoised step list is shared by every request's thread:
    no caller can change it for the others)."""
    if isinstance(value, dict):
        return MappingProxyType({k: _frozen(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_frozen(v) for v in value)
    return value


class _Memo:
    """A least-recently-used memo of what verified files said, one entry per key (a file),
    bounded by the bytes of its values (``max_bytes``); thread-safe (the routes run in a
    thread pool).

    Each entry keeps the :func:`~micro_worker.files.file_identity` of the version it was
    read from; :meth:`get` returns it only for that identity, and the next version read
    replaces it (so old versions do not pile up as entries of their own)."""

    LOCK_STRIPES = 64  # locks of the loads in flight, shared by the keys of one hash stripe

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._entries: OrderedDict = OrderedDict()  # key: (identity, value, size)
        self._bytes = 0
        self._lock = threading.Lock()
        self._loading = [threading.Lock() for _ in range(self.LOCK_STRIPES)]

    def get(self, key, identity):
        """The value stored under ``key`` if read from the version ``identity``, or None."""
        if identity is None:
            return None
        with self._lock:
            entry = self._entries.get(key)
            if entry is None or entry[0] != identity:
                return None
            self._entries.move_to_end(key)
            return entry[1]

    def put(self, key, identity, value, nbytes: int = 0) -> None:
        """Store ``value`` (about ``nbytes`` large), read from version ``identity``, under
        ``key``; the least recently used entries go while the total is over ``max_bytes``
        (the newest always stays)."""
        size = int(nbytes) + 256  # (the key and the containers)
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= old[2]
            self._entries[key] = (identity, value, size)
            self._bytes += size
            while self._bytes > self.max_bytes and len(self._entries) > 1:
                _, (_, _, gone) = self._entries.popitem(last=False)
                self._bytes -= gone

    def load(self, key, identify, read):
        """The value of ``key`` for the version ``identify()`` names, read by ``read()``
        (which returns (value, identity of the version read, nbytes)) on a miss, one load
        per key at a time: the page asks /fields, /messages and /gauss at once after every
        accepted step, and each would otherwise read and hash the same new checkpoint."""
        value = self.get(key, identify())
        if value is not None:
            return value
        with self._loading[hash(key) % self.LOCK_STRIPES]:
            value = self.get(key, identify())  # loaded by the request that held the lock?
            if value is not None:
                return value
            value, identity, nbytes = read()
            self.put(key, identity, value, nbytes)
            return value

    @property
    def nbytes(self) -> int:
        """The bytes the entries are counted as (their estimates and 256 each)."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)


class ViewCache:
    """The memos of the views: ``checkpoints``, each job's checkpoint index (step list and
    store step, one entry per checkpoint file, bounded by ``checkpoint_bytes``), apart from
    ``arrays``, the step files' per-point path quantities (bounded by ``max_bytes``).

    Apart, so that a /gauss request of a large job cannot evict the entry that saves
    re-hashing a checkpoint of ~130 MB (an in-process RVE run's); and /gauss caches a
    path's steps only when all of them fit in half of ``max_bytes`` (a path that does not
    would evict itself step by step, and everything else with it, on every request)."""

    def __init__(self, max_bytes: int = 64 << 20, checkpoint_bytes: int = 8 << 20):
        self.arrays = _Memo(max_bytes)
        self.checkpoints = _Memo(checkpoint_bytes)

    @property
    def max_bytes(self) -> int:
        return self.arrays.max_bytes


VIEW_CACHE = ViewCache()
"""The service's memo of the views (every JobFiles shares it unless given its own)."""


class JobFileError(Exception):
    """A view of a job that cannot be given; ``status`` the HTTP status, the message names
    the parameter and its range, or the file."""

    status = 409

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class NotFound(JobFileError):
    """Not (yet) there: no mesh, no RVEs, a step the RVE store no longer keeps."""

    status = 404


class OutOfRange(JobFileError):
    """A step or point outside the job's range (the message names the parameter)."""

    status = 422


class Unreadable(JobFileError):
    """A file that is altered (its checksum does not match), corrupt or unreadable."""

    status = 409


def _identity(path: Path) -> tuple | None:
    """The :func:`~micro_worker.files.file_identity` of ``path`` now, None when missing or
    unreadable (the read that follows a cache miss says why)."""
    try:
        return file_identity(os.stat(path))
    except OSError:
        return None


def _read(path: Path, what: str):
    """``path`` opened on its verified bytes; Unreadable / NotFound naming it."""
    return _read_identified(path, what)[0]


def _read_identified(path: Path, what: str):
    """(``path`` opened on its verified bytes, the identity of the file read); Unreadable /
    NotFound naming it."""
    try:
        return open_h5_identified(path)
    except FileNotFoundError:
        raise NotFound(f"{path.name}: missing ({what})") from None
    except ChecksumError as exc:
        raise Unreadable(f"{exc}; not shown") from None
    except OSError as exc:
        raise Unreadable(f"{path}: unreadable ({exc})") from None


class JobFiles:
    """The output files of one job in ``folder``; ``job_id`` names it in the messages,
    ``job`` is its job (the REST body, as its record keeps it); ``cache`` the memo of what
    the files said (default: the service's, :data:`VIEW_CACHE`)."""

    def __init__(self, folder: Path, job_id: str, job: dict, cache: ViewCache | None = None):
        self.folder = Path(folder)
        self.job_id = job_id
        self.job = job
        self.cache = VIEW_CACHE if cache is None else cache
        material = job.get("material") if isinstance(job, dict) else None
        self.material = material.get("type") if isinstance(material, dict) else None

    # -------------------------------------------------------------- the mesh
    def mesh(self) -> dict:
        path = self.folder / "fields" / "mesh.h5"
        if not path.is_file():
            raise NotFound(f"job {self.job_id} has no mesh yet")
        try:
            with _read(path, "the job's mesh") as fh:
                nodes = np.array(fh["nodes"], float)
                elements = np.array(fh["elements"], np.int64)
                kind = str(fh.attrs["kind"])
        except (KeyError, ValueError) as exc:
            raise Unreadable(f"{path}: not a mesh file ({exc})") from None
        etype = element_type(kind)
        N = etype.shape_functions(etype.gauss_points)  # (n_gauss, n_nodes)
        gauss = np.einsum("gn,enj->egj", N, nodes[elements]).reshape(-1, 2)
        return {
            "kind": kind,
            "nodes": nodes.tolist(),
            "elements": elements.tolist(),
            # the linear elements' nodes are their corners, counter-clockwise
            "outline": elements.tolist(),
            "gauss_per_element": etype.n_gauss,
            "gauss": gauss.tolist(),
        }

    # -------------------------------------------------------------- steps
    @property
    def checkpoint_path(self) -> Path:
        return self.folder / "checkpoint.h5"

    def steps(self) -> tuple:
        """The converged steps' records (the checkpoint's step list; () before step 0), as
        read-only mappings (shared with the memo)."""
        return self._checkpoint_index()[0]

    def _checkpoint_index(self) -> tuple[tuple, int | None]:
        """(step list, store step or None) of ONE version of the checkpoint: both from the
        same read (a step committed between two reads would pair the step list of one
        version with the store step of the next); memoised on the file's identity, one
        read at a time."""
        path = self.checkpoint_path
        if _identity(path) is None and not path.exists():
            return (), None

        def read():
            fh, identity = _read_identified(path, "the run's checkpoint")
            with fh:
                index, nbytes = self._parsed_index(path, fh)
            return index, identity, nbytes

        try:
            return self.cache.checkpoints.load(str(path), lambda: _identity(path), read)
        except NotFound:  # removed meanwhile (a job deleted, or before its first step)
            return (), None

    @staticmethod
    def _parsed_index(path: Path, fh) -> tuple[tuple[tuple, int | None], int]:
        """((step list, store step), its size estimate) of the open checkpoint ``fh``."""
        try:
            text = fh.attrs["steps"]
            steps = _frozen(json.loads(text))
            store_step = int(fh.attrs["store_step"]) if "store_step" in fh.attrs else None
        except (KeyError, ValueError) as exc:
            raise Unreadable(f"{path}: no step list ({exc})") from None
        if not isinstance(steps, tuple):
            raise Unreadable(f"{path}: its step list is not a list")
        # parsed, the list takes ~3.3 times its JSON's length (dicts, floats, strings)
        return (steps, store_step), 4 * len(text)

    def _index_of(self, path: Path, fh, identity) -> tuple[tuple, int | None]:
        """The (step list, store step) of the open checkpoint ``fh`` (version
        ``identity``), memoised."""
        index, nbytes = self._parsed_index(path, fh)
        self.cache.checkpoints.put(str(path), identity, index, nbytes)
        return index

    def _checked_step(self, step: int | None, n: int) -> int:
        if n == 0:
            raise NotFound(f"job {self.job_id} has no converged step yet")
        if step is None:
            return n - 1
        if not 0 <= step < n:
            raise OutOfRange(
                f"step {step} is not a converged step of job {self.job_id}: its steps are "
                f"0..{n - 1}"
            )
        return step

    def _step_file(self, step: int) -> Path:
        return self.folder / "fields" / f"step_{int(step):05d}.h5"

    def _gauss_arrays(self, step: int) -> tuple[float, np.ndarray, dict, int]:
        """(load, u, {dataset: array}, Gauss points per element) of the field file of
        ``step`` (the points per element: its Gauss points over its element means)."""
        path = self._step_file(step)
        try:
            with _read(path, f"the fields of step {step}") as fh:
                g = fh["gauss"]
                datasets = {name: np.array(g[name]) for name in g}
                per_element = len(datasets["F"]) // max(len(fh["cell"]["dev_strain"]), 1)
                return (
                    float(fh.attrs["load"]),
                    np.array(fh["u"], float),
                    datasets,
                    per_element,
                )
        except (KeyError, ValueError) as exc:
            raise Unreadable(f"{path}: not a field file ({exc})") from None

    def _path_arrays(self, step: int, cache: bool = True) -> tuple[float, dict]:
        """(load, {PATH_FIELDS (and rve_iterations): (n_gp,) array}) of step ``step``,
        memoised on the step file's identity (``cache``: whether a read is kept): a
        repeated ``/gauss/{point}`` (the page asks after every accepted step) reads only
        the step files that are new."""
        path = self._step_file(step)
        key = ("path", str(path))
        cached = self.cache.arrays.get(key, _identity(path))
        if cached is not None:
            return cached
        try:
            fh, identity = _read_identified(path, f"the fields of step {step}")
            with fh:
                g = fh["gauss"]
                load = float(fh.attrs["load"])
                values = {
                    **_stress_fields(np.array(g["sigma"], float)),
                    "dev_strain": np.array(g["dev_strain"], float),
                    "vol_strain": np.array(g["vol_strain"], float),
                }
                if RVE_FIELDS["rve_iterations"] in g:
                    values["rve_iterations"] = np.array(g[RVE_FIELDS["rve_iterations"]])
        except (KeyError, ValueError) as exc:
            raise Unreadable(f"{path}: not a field file ({exc})") from None
        for array in values.values():  # shared by every request: read-only
            array.setflags(write=False)
        entry = (load, values)
        if cache:
            nbytes = sum(v.nbytes for v in values.values())
            self.cache.arrays.put(key, identity, entry, nbytes)
        return entry

    def _field_names(self, datasets: dict) -> list[str]:
        """The fields of FIELDS a step file with ``datasets`` gives (RVE ones if present)."""
        return [
            name for name, _, _ in FIELDS if name not in RVE_FIELDS or RVE_FIELDS[name] in datasets
        ]

    def fields(self) -> dict:
        steps = self.steps()
        names = self._field_names(self._gauss_arrays(0)[2]) if steps else []
        listed = []
        for name, label, kind in FIELDS:
            if name not in names:
                continue
            entry = {"name": name, "label": label, "kind": kind}
            if kind == "category":
                entry["categories"] = {str(k): v for k, v in RVE_STATUS_CATEGORIES.items()}
            listed.append(entry)
        return {
            "steps": [
                {
                    "step": k,
                    "load": float(s["load"]),
                    "attempts": int(s.get("attempts", 1)),
                    "rejected": len(s.get("rejected", ())),
                }
                for k, s in enumerate(steps)
            ],
            "fields": listed,
        }

    def _per_point(self, datasets: dict, previous_F: np.ndarray | None) -> dict:
        """Every field of a step per Gauss point (n_gp,) from its datasets; the increment
        against the previous step's F (None at step 0: of F itself)."""
        F = datasets["F"]
        sigma = np.asarray(datasets["sigma"], float)
        if previous_F is None:
            increment = F
        else:  # ΔF = F_k F_{k-1}⁻¹: the deformation of the step, from the step before
            increment = np.einsum("nij,njk->nik", F, np.linalg.inv(previous_F))
        out = {
            "dev_strain": datasets["dev_strain"],
            "dev_strain_increment": hencky_strains(increment).deviatoric,
            "vol_strain": datasets["vol_strain"],
            **_stress_fields(sigma),
        }
        for name, dataset in RVE_FIELDS.items():
            if dataset in datasets:
                out[name] = datasets[dataset]
        return out

    def step_fields(self, step: int) -> dict:
        steps = self.steps()
        step = self._checked_step(step, len(steps))
        load, u, datasets, k = self._gauss_arrays(step)  # k: from the file, not the mesh
        previous = self._gauss_arrays(step - 1)[2]["F"] if step > 0 else None
        per_point = self._per_point(datasets, previous)
        element = {
            name: (values.reshape(-1, k).max(1) if name in LARGEST_PER_ELEMENT
                   else values.reshape(-1, k).mean(1))
            for name, values in per_point.items()
        }  # fmt: skip
        return {
            "step": step,
            "load": load,
            "u": u.reshape(-1, 2).tolist(),
            "gauss": {name: np.asarray(v).tolist() for name, v in per_point.items()},
            "element": {name: v.tolist() for name, v in element.items()},
        }

    # -------------------------------------------------------------- one Gauss point
    def _checked_point(self, point: int) -> tuple[dict, int]:
        mesh = self.mesh()
        n = len(mesh["gauss"])
        if not 0 <= point < n:
            raise OutOfRange(
                f"point {point} is not a Gauss point of job {self.job_id}: its points are "
                f"0..{n - 1}"
            )
        return mesh, point

    def gauss_path(self, point: int) -> dict:
        mesh, g = self._checked_point(point)
        steps = self.steps()
        if not steps:
            raise NotFound(f"job {self.job_id} has no converged step yet")
        path = {name: [] for name in PATH_FIELDS}
        loads = []
        # the path's entries: (PATH_FIELDS and rve_iterations) × n_gp × 8 bytes a step;
        # kept only if all fit in half the bound (else each would evict the one before)
        per_step = (len(PATH_FIELDS) + 1) * 8 * len(mesh["gauss"]) + 256
        cache = len(steps) * per_step <= self.cache.max_bytes // 2
        for k in range(len(steps)):
            load, values = self._path_arrays(k, cache=cache)
            loads.append(load)
            for name in PATH_FIELDS:
                path[name].append(float(values[name][g]))
            if "rve_iterations" in values:
                path.setdefault("rve_iterations", []).append(int(values["rve_iterations"][g]))
        x, y = mesh["gauss"][g]
        return {
            "point": g,
            "element": g // mesh["gauss_per_element"],
            "x": x,
            "y": y,
            "steps": list(range(len(steps))),
            "load": loads,
            **path,
        }

    # -------------------------------------------------------------- one RVE
    def rve(self, point: int, step: int | None = None) -> dict:
        if self.material != "rve":
            raise NotFound(f"job {self.job_id} has no RVEs (material {self.material})")
        _, g = self._checked_point(point)
        store = RVEStore(self.folder / "rve")
        # the step list, the store step and (in-process) the state: of one checkpoint read,
        # so that a step committed meanwhile cannot shift the state by a step
        try:
            if store.steps_file.is_file():
                steps, latest = self._checkpoint_index()
                step = self._checked_step(step, len(steps))
                state, contact, frame, bc = self._store_state(store, g, step, len(steps), latest)
                source = "store"
            else:
                step, state, contact, frame, bc = self._checkpoint_state(g, step)
                source = "checkpoint"
        except StoreError as exc:
            raise Unreadable(str(exc)) from None
        load, _, datasets, _ = self._gauss_arrays(step)
        return {
            "point": g,
            "step": step,
            "load": load,
            "source": source,
            **rve_snapshot(state, contact, frame=frame, constraint=bc),
            "sigma": datasets["sigma"][g].tolist(),
        }

    def _store_state(self, store: RVEStore, g: int, step: int, n_steps: int, latest: int | None):
        """The state of point ``g`` after converged ``step`` from the RVE store.

        The store step of a field step is found from the checkpoint, which records the
        store step ``latest`` of its latest converged step (of the same read as its
        ``n_steps``; store step 0 holds the initial states, which the unloaded step 0 keeps:
        the store steps then follow the converged steps one to one)."""
        if latest is None:
            raise Unreadable(f"{self.checkpoint_path}: names no RVE store step")
        offset = latest - (n_steps - 1)

        def kept() -> list[int]:
            return [s - offset for s in store.committed_steps() if 0 <= s - offset < n_steps]

        def not_kept(steps: list[int]) -> NotFound:
            return NotFound(
                f"step {step}: the RVE store of job {self.job_id} keeps the states of steps "
                f"{steps} only"
            )

        if step not in (steps := kept()):
            raise not_kept(steps)
        try:
            state = store.read_committed(step + offset, [g])[0]
        except StoreError as exc:
            if not exc.retry:  # altered or corrupt: the 409 naming the file
                raise
            # missing: pruned meanwhile (keep_steps) is a 404, as a step the store never
            # kept; a step the store still lists as committed has lost a file (its manifest
            # or a state file): the 409 naming it, not a 404 that contradicts the list
            if step in (steps := kept()):
                raise Unreadable(
                    f"step {step}: {exc} (the RVE store of job {self.job_id} lists the "
                    f"step as kept: the file was lost)"
                ) from None
            raise not_kept(steps) from None
        params, frames, _ = store.read_setup()
        frame = None if frames is None else frames[g]
        return state, params[g].contact, frame, params[g].boundary.bc

    def _checkpoint_state(self, g: int, step: int | None):
        """(step, state of point ``g``, contact law, frame, constraint) from
        ``checkpoint.h5`` (the latest step only), the step list and the state from one read
        of its verified bytes. The contact law and constraint come from the job's recipe; an
        in-process run keeps no frame in its files (frame: None)."""
        path = self.checkpoint_path
        if not path.exists():
            raise NotFound(f"job {self.job_id} has no converged step yet")
        fh, identity = _read_identified(path, "the run's checkpoint")  # Unreadable: 409
        with fh:
            steps, store_step = self._index_of(path, fh, identity)
            n_steps = len(steps)
            step = self._checked_step(step, n_steps)
            if step != n_steps - 1:
                raise NotFound(
                    f"step {step}: job {self.job_id} keeps its RVE states in checkpoint.h5, "
                    f"of its latest step {n_steps - 1} only"
                )
            if store_step is not None:  # a remote run's: its store is gone
                raise NotFound(f"job {self.job_id}: its RVE store rve/ is missing")
            try:
                state = load_state(fh["rve"][str(g)])
            except (KeyError, OSError, StateFormatError) as exc:
                raise Unreadable(f"{path}: no RVE state of Gauss point {g} ({exc})") from None
        return step, state, *self._recipe(g)

    def _recipe(self, g: int):
        """(contact law, frame None, constraint) from the job's recipe: the normal stiffness
        is every point's (an imperfection changes the friction only)."""
        from macro_server.job.schema import parse_job
        from macro_server.rve.setup import relax_params  # (the packing code: on first use)

        params = relax_params(parse_job(self.job, f"job {self.job_id}").material)
        return params.contact, None, params.boundary.bc

    # -------------------------------------------------------------- messages
    def messages(self) -> dict:
        """The messages of the step list, worded as the running job's progress message
        (:func:`~macro_server.job.output.rejected_message` and its kin)."""
        out = []
        for k, s in enumerate(self.steps()):
            for r in s.get("rejected", ()):
                out.append(
                    {
                        "step": k,
                        "load": float(r["lam_to"]),
                        "kind": "rejected",
                        "text": rejected_message(k, r),
                    }
                )
            if s.get("rve_fallbacks"):
                out.append(
                    {
                        "step": k,
                        "load": float(s["load"]),
                        "kind": "fallback",
                        "text": fallback_message(k, s),
                    }
                )
            out.append(
                {
                    "step": k,
                    "load": float(s["load"]),
                    "kind": "accepted",
                    "text": accepted_message(k, s),
                }
            )
        return {"messages": out}


__all__ = [
    "FIELDS",
    "VIEW_CACHE",
    "JobFileError",
    "JobFiles",
    "NotFound",
    "OutOfRange",
    "Unreadable",
    "ViewCache",
]
