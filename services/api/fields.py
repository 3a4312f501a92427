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

Steps are numbered as the field files are: step k is ``fields/step_<k>.h5``, the k-th
converged step (0: the unloaded state), the k-th entry of the checkpoint's step list.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from macro_server.fe.element_types import element_type
from macro_server.job.checkpoint import read_point_state
from macro_server.job.output import (
    RVE_STATUS_CATEGORIES,
    hencky_strains,
    rve_snapshot,
    stress_invariants,
)
from micro_worker.dem.state import StateFormatError
from micro_worker.files import ChecksumError, open_h5
from micro_worker.service.store import RVEStore, StoreError

FIELDS = (
    ("dev_strain", "deviatoric strain ε_d", "real"),
    ("dev_strain_increment", "deviatoric strain increment Δε_d", "real"),
    ("vol_strain", "volumetric strain ε_v", "real"),
    ("pressure", "pressure p = −tr σ / 2", "real"),
    ("q", "deviatoric stress q", "real"),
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


def _read(path: Path, what: str):
    """``path`` opened on its verified bytes; Unreadable / NotFound naming it."""
    try:
        return open_h5(path)
    except FileNotFoundError:
        raise NotFound(f"{path.name}: missing ({what})") from None
    except ChecksumError as exc:
        raise Unreadable(f"{exc}; not shown") from None
    except OSError as exc:
        raise Unreadable(f"{path}: unreadable ({exc})") from None


class JobFiles:
    """The output files of one job in ``folder``; ``job_id`` names it in the messages,
    ``job`` is its job (the REST body, as its record keeps it)."""

    def __init__(self, folder: Path, job_id: str, job: dict):
        self.folder = Path(folder)
        self.job_id = job_id
        self.job = job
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

    def gauss_per_element(self) -> int:
        return self.mesh()["gauss_per_element"]

    # -------------------------------------------------------------- steps
    def steps(self) -> list[dict]:
        """The converged steps' records (the checkpoint's step list; [] before step 0)."""
        path = self.folder / "checkpoint.h5"
        if not path.is_file():
            return []
        try:
            with _read(path, "the run's checkpoint") as fh:
                return json.loads(fh.attrs["steps"])
        except (KeyError, ValueError) as exc:
            raise Unreadable(f"{path}: no step list ({exc})") from None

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

    def _gauss_arrays(self, step: int) -> tuple[float, np.ndarray, dict]:
        """(load, u, {dataset: array}) of the field file of ``step``."""
        path = self._step_file(step)
        try:
            with _read(path, f"the fields of step {step}") as fh:
                g = fh["gauss"]
                return (
                    float(fh.attrs["load"]),
                    np.array(fh["u"], float),
                    {name: np.array(g[name]) for name in g},
                )
        except (KeyError, ValueError) as exc:
            raise Unreadable(f"{path}: not a field file ({exc})") from None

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
        sigma = datasets["sigma"]
        if previous_F is None:
            increment = F
        else:  # ΔF = F_k F_{k-1}⁻¹: the deformation of the step, from the step before
            increment = np.einsum("nij,njk->nik", F, np.linalg.inv(previous_F))
        p, q = stress_invariants(sigma)
        out = {
            "dev_strain": datasets["dev_strain"],
            "dev_strain_increment": hencky_strains(increment).deviatoric,
            "vol_strain": datasets["vol_strain"],
            "pressure": p,
            "q": q,
            "sigma_xx": sigma[:, 0, 0],
            "sigma_yy": sigma[:, 1, 1],
            "sigma_xy": sigma[:, 0, 1],
        }
        for name, dataset in RVE_FIELDS.items():
            if dataset in datasets:
                out[name] = datasets[dataset]
        return out

    def step_fields(self, step: int) -> dict:
        steps = self.steps()
        step = self._checked_step(step, len(steps))
        load, u, datasets = self._gauss_arrays(step)
        previous = self._gauss_arrays(step - 1)[2]["F"] if step > 0 else None
        per_point = self._per_point(datasets, previous)
        k = self.gauss_per_element()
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
        names = ("sigma_xx", "sigma_yy", "sigma_xy", "pressure", "q", "dev_strain", "vol_strain")
        path = {name: [] for name in names}
        loads = []
        for k in range(len(steps)):
            load, _, datasets = self._gauss_arrays(k)
            one = {key: value[g : g + 1] for key, value in datasets.items()}
            values = self._per_point(one, None)
            loads.append(load)
            for name in names:
                path[name].append(float(values[name][0]))
            if "rve_iterations" in values:
                path.setdefault("rve_iterations", []).append(int(values["rve_iterations"][0]))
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
        steps = self.steps()
        step = self._checked_step(step, len(steps))
        store = RVEStore(self.folder / "rve")
        try:
            if store.steps_file.is_file():
                state, contact, frame, bc = self._store_state(store, g, step, len(steps))
                source = "store"
            else:
                state, contact, frame, bc = self._checkpoint_state(g, step, len(steps))
                source = "checkpoint"
        except StoreError as exc:
            raise Unreadable(str(exc)) from None
        load, _, datasets = self._gauss_arrays(step)
        return {
            "point": g,
            "step": step,
            "load": load,
            "source": source,
            **rve_snapshot(state, contact, frame=frame, constraint=bc),
            "sigma": datasets["sigma"][g].tolist(),
        }

    def _store_state(self, store: RVEStore, g: int, step: int, n_steps: int):
        """The state of point ``g`` after converged ``step`` from the RVE store.

        The store step of a field step is found from the checkpoint, which records the
        store step of the latest converged step (store step 0 holds the initial states,
        which the unloaded step 0 keeps: the store steps then follow the converged steps
        one to one)."""
        path = self.folder / "checkpoint.h5"
        try:
            with _read(path, "the run's checkpoint") as fh:
                latest = int(fh.attrs["store_step"])
        except KeyError:
            raise Unreadable(f"{path}: names no RVE store step") from None
        offset = latest - (n_steps - 1)
        kept = [s - offset for s in store.committed_steps() if 0 <= s - offset < n_steps]
        if step not in kept:
            raise NotFound(
                f"step {step}: the RVE store of job {self.job_id} keeps the states of steps "
                f"{kept} only"
            )
        state = store.read_committed(step + offset, [g])[0]
        params, frames, _ = store.read_setup()
        frame = None if frames is None else frames[g]
        return state, params[g].contact, frame, params[g].boundary.bc

    def _checkpoint_state(self, g: int, step: int, n_steps: int):
        """The state of point ``g`` from ``checkpoint.h5`` (the latest step only). Its
        contact law and constraint come from the job's recipe; an in-process run keeps no
        frame in its files (frame: None)."""
        if step != n_steps - 1:
            raise NotFound(
                f"step {step}: job {self.job_id} keeps its RVE states in checkpoint.h5, of "
                f"its latest step {n_steps - 1} only"
            )
        path = self.folder / "checkpoint.h5"
        try:
            state = read_point_state(path, g)
        except ChecksumError as exc:
            raise Unreadable(f"{exc}; not shown") from None
        except (KeyError, OSError, StateFormatError) as exc:
            raise Unreadable(f"{path}: no RVE state of Gauss point {g} ({exc})") from None
        if not hasattr(state, "positions"):  # a StoredState: its store is gone
            raise NotFound(f"job {self.job_id}: its RVE store rve/ is missing")
        return state, *self._recipe(g)

    def _recipe(self, g: int):
        """(contact law, frame None, constraint) from the job's recipe: the normal stiffness
        is every point's (an imperfection changes the friction only)."""
        from macro_server.job.schema import parse_job
        from macro_server.rve.setup import relax_params  # (the packing code: on first use)

        params = relax_params(parse_job(self.job, f"job {self.job_id}").material)
        return params.contact, None, params.boundary.bc

    # -------------------------------------------------------------- messages
    def messages(self) -> dict:
        out = []
        for k, s in enumerate(self.steps()):
            for r in s.get("rejected", ()):
                out.append(
                    {
                        "step": k,
                        "load": float(r["lam_to"]),
                        "kind": "rejected",
                        "text": f"step {k} rejected at λ {r['lam_from']:.6g} → "
                        f"{r['lam_to']:.6g} after {r['iterations']} iteration(s): "
                        f"{r['message']}",
                    }
                )
            if s.get("rve_fallbacks"):
                out.append(
                    {
                        "step": k,
                        "load": float(s["load"]),
                        "kind": "fallback",
                        "text": f"step {k}: {s['rve_fallbacks']} RVE relaxation(s) took "
                        "their stress from the fallback method",
                    }
                )
            out.append(
                {
                    "step": k,
                    "load": float(s["load"]),
                    "kind": "accepted",
                    "text": f"step {k} accepted at λ {s['load']:.6g} after "
                    f"{s.get('iterations', 0)} iteration(s), {s.get('attempts', 1)} attempt(s)",
                }
            )
        return {"messages": out}


__all__ = ["FIELDS", "JobFileError", "JobFiles", "NotFound", "OutOfRange", "Unreadable"]
