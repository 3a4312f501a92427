"""Outputs of a macro job: per-step fields (HDF5 + an XDMF index ParaView opens), the
load–displacement CSV and the figures.

Strain measures at a Gauss point (from the Hencky strain H = ½ ln C, C = FᵀF):
volumetric ε_v = tr H = ln J; deviatoric ε_d = √2 |dev H| (2D deviator), which is the
engineering shear strain γ for a small simple shear.

Field files (folder ``fields/``)::

    fields/mesh.h5            /nodes (n_nodes, 2), /elements (n_el, k), attrs kind
    fields/step_<k>.h5        attrs load, step;  u (n_nodes, 2), u3 (n_nodes, 3) (zero z, for
                              XDMF);  gauss/{x (n_gp, 2), F, P, sigma (n_gp, 2, 2), vol_strain,
                              dev_strain (n_gp,), contacts, iterations, coordination,
                              status (n_gp,) (RVE materials; status: the category of
                              RVE_STATUS_CATEGORIES)};
                              cell/{dev_strain, vol_strain, pressure, q (n_el,)} element averages
    fields.xdmf               the temporal collection of all steps (ParaView, meshio)

One file per converged step, written to a temporary name and renamed: an interruption never
leaves a half-written step, and the cost of a step does not grow with the number of steps
(HDF5 files are not safe to append to across a crash). The HDF5 files are sealed with the
SHA-256 of their content (:func:`micro_worker.files.atomic_h5`; any HDF5 reader skips the
seal) and the runner verifies the step files it reads back (the step index of a resumed
run, result.json's Gauss-point block).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np

from macro_server.fe.element_types import ELEMENT_TYPES, element_type
from micro_worker.files import atomic_h5, atomic_path, open_h5, save_figure, write_text

XDMF_TOPOLOGY = {name: (t.xdmf_topology, t.n_nodes) for name, t in ELEMENT_TYPES.items()}
"""XDMF topology name and nodes per element of every kind (from the element registry)."""


class HenckyStrains(NamedTuple):
    """Volumetric ε_v = ln J and deviatoric ε_d = √2 |dev ½ ln C| strains, each (n,)."""

    volumetric: np.ndarray
    deviatoric: np.ndarray


def hencky_strains(F: np.ndarray) -> HenckyStrains:
    """(ε_v, ε_d) of deformation gradients F (n, 2, 2): ε_v = ln J, ε_d = √2 |dev ½ ln C|."""
    C = np.einsum("nki,nkj->nij", F, F)
    w, V = np.linalg.eigh(C)
    logs = 0.5 * np.log(w)
    H = np.einsum("nij,nj,nkj->nik", V, logs, V)
    vol = np.trace(H, axis1=1, axis2=2)
    dev = H - 0.5 * vol[:, None, None] * np.eye(2)
    return HenckyStrains(vol, np.sqrt(2.0) * np.linalg.norm(dev, axis=(1, 2)))


def stress_invariants(sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p, q) of Cauchy stresses σ (n, 2, 2): the pressure p = −tr σ / 2 and the deviatoric
    stress q = √(3/2) |σ + p I| (the fields' and the dashboard's measures)."""
    sigma = np.asarray(sigma)
    p = -0.5 * np.trace(sigma, axis1=1, axis2=2)
    dev = sigma + p[:, None, None] * np.eye(2)
    return p, np.sqrt(1.5) * np.linalg.norm(dev, axis=(1, 2))


RVE_STATUS_CATEGORIES = {0: "relaxed", 1: "predicted", 2: "fallback", 3: "flagged"}
"""The per-Gauss-point ``status`` field of an RVE job's step files: how each RVE's stress of
the step came about — relaxed; its linearized predictor accepted without a relaxation
iteration (``material.predictor``); by the relaxation's fallback method
(``material.fallback_method``); any other outcome flag (:class:`micro_worker.status.Status`;
a converged step normally has none: a flagged RVE fails the attempt)."""


def rve_status_category(response) -> np.ndarray:
    """The :data:`RVE_STATUS_CATEGORIES` code of every Gauss point of an RVE response (n_gp,)
    int8: a flag wins over the fallback, the fallback over the predictor."""
    n = len(np.asarray(response.P))

    def flags(name):
        value = getattr(response, name, None)
        return np.zeros(n, bool) if value is None else np.asarray(value).astype(bool)

    category = np.zeros(n, np.int8)
    category[flags("predicted")] = 1
    category[flags("fallbacks")] = 2
    category[flags("status")] = 3
    return category


class FieldWriter:
    """Writes each converged step to ``fields/step_<k>.h5`` and rewrites ``fields.xdmf``."""

    def __init__(self, folder: Path, mesh, fresh: bool = False):
        """``fresh``: a new run, which drops the fields of an earlier run in ``folder``
        (the step files, then the XDMF index is rewritten without them; the caller has
        removed the earlier run's checkpoint first: :meth:`JobRun.forget_earlier_run`);
        otherwise (a resume) the existing step files are read, their checksums verified
        (:class:`micro_worker.files.ChecksumError` names a file that does not match)."""
        self.folder = Path(folder)
        self.dir = self.folder / "fields"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.xdmf = self.folder / "fields.xdmf"
        self.mesh = mesh
        self._loads = {}  # step -> load factor, so the XDMF index is rebuilt without re-reading
        for step in sorted(int(p.stem.split("_")[1]) for p in self.dir.glob("step_*.h5")):
            if fresh:
                self.step_file(step).unlink()
                continue
            with self.read_step(step) as fh:
                self._loads[step] = float(fh.attrs["load"])
        mesh_file = self.dir / "mesh.h5"
        if fresh or not mesh_file.exists():
            with atomic_h5(mesh_file) as fh:
                fh.create_dataset("nodes", data=np.asarray(mesh.nodes))
                fh.create_dataset("elements", data=np.asarray(mesh.elements))
                fh.attrs["kind"] = mesh.kind
        if fresh:
            self._write_xdmf()

    def step_file(self, step: int) -> Path:
        return self.dir / f"step_{step:05d}.h5"

    def read_step(self, step: int):
        """The field file of ``step``, open read-only on its verified bytes."""
        return open_h5(self.step_file(step))

    def steps(self) -> list[int]:
        return sorted(self._loads)

    def truncate(self, n_steps: int):
        """Drop steps numbered >= n_steps (resume from an earlier checkpoint)."""
        for step in self.steps():
            if step >= n_steps:
                self.step_file(step).unlink()
                del self._loads[step]
        self._write_xdmf()

    def write_step(
        self, step: int, load: float, u: np.ndarray, gauss: dict, points_per_element: int
    ):
        with atomic_h5(self.step_file(step)) as g:
            g.attrs["load"] = float(load)
            g.attrs["step"] = int(step)
            u2 = np.asarray(u).reshape(-1, 2)
            g.create_dataset("u", data=u2)
            # XDMF vectors have three components (ParaView reads "Vector" as 3-vectors)
            g.create_dataset("u3", data=np.column_stack([u2, np.zeros(len(u2))]))
            gg = g.create_group("gauss")
            for key, value in gauss.items():
                gg.create_dataset(key, data=np.asarray(value))
            cell = g.create_group("cell")
            k = points_per_element
            sigma = np.asarray(gauss["sigma"])
            cell.create_dataset(
                "dev_strain", data=np.asarray(gauss["dev_strain"]).reshape(-1, k).mean(1)
            )
            cell.create_dataset(
                "vol_strain", data=np.asarray(gauss["vol_strain"]).reshape(-1, k).mean(1)
            )
            p, q = stress_invariants(sigma)
            cell.create_dataset("pressure", data=p.reshape(-1, k).mean(1))
            cell.create_dataset("q", data=q.reshape(-1, k).mean(1))
        self._loads[step] = float(load)
        self._write_xdmf()

    def _write_xdmf(self):
        etype = element_type(self.mesh.kind)
        topo, k = etype.xdmf_topology, etype.n_nodes
        n_nodes = len(self.mesh.nodes)
        n_el = len(self.mesh.elements)
        mesh_ref = f"{self.dir.name}/mesh.h5"
        grids = []
        for step, load in sorted(self._loads.items()):
            ref = f"{self.dir.name}/{self.step_file(step).name}"
            cells = "".join(
                f'<Attribute Name="{a}" AttributeType="Scalar" Center="Cell">'
                f'<DataItem Dimensions="{n_el}" Format="HDF" NumberType="Float" Precision="8">'
                f"{ref}:/cell/{a}</DataItem></Attribute>"
                for a in ("dev_strain", "vol_strain", "pressure", "q")
            )
            grids.append(
                f'<Grid Name="step {step}" GridType="Uniform"><Time Value="{load:.12g}"/>'
                f'<Topology TopologyType="{topo}" NumberOfElements="{n_el}">'
                f'<DataItem Dimensions="{n_el} {k}" Format="HDF" NumberType="Int" Precision="8">'
                f"{mesh_ref}:/elements</DataItem></Topology>"
                f'<Geometry GeometryType="XY"><DataItem Dimensions="{n_nodes} 2" Format="HDF" '
                f'NumberType="Float" Precision="8">{mesh_ref}:/nodes</DataItem></Geometry>'
                f'<Attribute Name="displacement" AttributeType="Vector" Center="Node">'
                f'<DataItem Dimensions="{n_nodes} 3" Format="HDF" NumberType="Float" Precision="8">'
                f"{ref}:/u3</DataItem></Attribute>{cells}</Grid>"
            )
        text = (
            '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
            '<Grid Name="fe2dem" GridType="Collection" CollectionType="Temporal">'
            + "\n".join(grids)
            + "</Grid></Domain></Xdmf>\n"
        )
        write_text(self.xdmf, text)


def write_load_csv(path: Path, steps: list[dict]):
    """One row per converged step: step, load, iterations, rve_solves, wall_s, then
    R_<set>_x, R_<set>_y and u_<set>_x, u_<set>_y of every node set with a reaction."""
    sets = sorted({name for s in steps for name in s["reactions"]})
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["step", "load", "iterations", "rve_solves", "wall_s"]
            + [f"R_{name}_{c}" for name in sets for c in "xy"]
            + [f"u_{name}_{c}" for name in sets for c in "xy"]
        )
        for k, s in enumerate(steps):
            w.writerow(
                [k, s["load"], s["iterations"], s["rve_solves"], s["wall_s"]]
                + [s["reactions"][name][c] for name in sets for c in range(2)]
                + [
                    s.get("displacements", {}).get(name, [np.nan, np.nan])[c]
                    for name in sets
                    for c in range(2)
                ]
            )


# ------------------------------------------------------------------ figures
def plot_load_displacement(path: Path, steps: list[dict], set_name: str, component: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u = [s.get("displacements", {}).get(set_name, [np.nan, np.nan])[component] for s in steps]
    R = [s["reactions"].get(set_name, [np.nan, np.nan])[component] for s in steps]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(np.abs(u), np.abs(R), "o-", ms=3)
    ax.set_xlabel(f"|u_{'xy'[component]}| of {set_name}")
    ax.set_ylabel(f"|R_{'xy'[component]}| on {set_name}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)


def plot_deformed_mesh(
    path: Path, mesh, u: np.ndarray, cell_values: np.ndarray, label: str, scale: float = 1.0
):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    x = np.asarray(mesh.nodes) + scale * np.asarray(u).reshape(-1, 2)
    polys = x[np.asarray(mesh.elements)]
    fig, ax = plt.subplots(figsize=(4.5, 6))
    pc = PolyCollection(
        polys, array=np.asarray(cell_values), cmap="viridis", edgecolors="k", linewidths=0.3
    )
    ax.add_collection(pc)
    ax.autoscale()
    ax.set_aspect("equal")
    fig.colorbar(pc, ax=ax, label=label)
    ax.set_title(f"deformed mesh (displacements × {scale:g})")
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)


# ------------------------------------------------------------------ the solver's messages
def rejected_message(step: int, rejection: dict, then: str = "") -> str:
    """The message of a rejected attempt of step ``step`` (its record in the step list's
    ``rejected``: lam_from, lam_to, iterations, message) and what follows it (``then``: the
    cut-back, or that the run stops). One wording for the progress message of the running
    job and the dashboard's ``/messages`` of its step list."""
    text = (
        f"step {step} rejected at λ {rejection['lam_from']:.6g} → {rejection['lam_to']:.6g} "
        f"after {rejection['iterations']} iteration(s): {rejection['message']}"
    )
    return f"{text}; {then}" if then else text


def accepted_message(step: int, record: dict) -> str:
    """The message of accepted step ``step`` (its record in the step list)."""
    rejected = len(record.get("rejected", ()))
    return (
        f"step {step} accepted at λ {record['load']:.6g} after "
        f"{record.get('iterations', 0)} iteration(s)"
        + (f" and {rejected} rejected attempt(s)" if rejected else "")
    )


def fallback_message(step: int, record: dict) -> str:
    """The message of the RVE fallbacks of step ``step`` ("" when there were none)."""
    n = record.get("rve_fallbacks", 0)
    if not n:
        return ""
    return f"step {step}: {n} RVE relaxation(s) took their stress from the fallback method"


def rve_snapshot(state, contact, frame=None, constraint: str = "periodic") -> dict:
    """What one RVE state shows: its particles, its contacts with their normal forces, its
    cell and frame (the dashboard's RVE view and :func:`plot_rve` draw this).

    Parameters
    ----------
    state : RVEState
    contact : the contact law (:mod:`micro_worker.dem.contact.laws`: its ``code`` and
        parameter ``array()``)
    frame : :class:`micro_worker.dem.frame.Frame` or None
        The boundary frame of a D, P or S RVE (``state`` is then its framed aggregate).
    constraint : "periodic", "D", "P" or "S"

    Returns
    -------
    dict of plain lists (JSON-ready)
        ``shape`` "disk" | "ellipse"; ``cell`` h = F H and ``F`` (2 × 2); ``particles``
        {x, y, a, b, theta}; ``contacts`` {x0, y0, x1, y1, fn}, one entry per touching pair
        of ``state.contact_pairs`` in its order: the segment from centre i to centre j's
        minimum image, the normal force fn ≥ 0 of the law at the overlap δ (disks:
        a_i + a_j − |d|; ellipses: along their common normal; linear law: k_n δ) and the
        committed tangential force ft (the pair's spring); ``frame`` None or
        {constraint, particles: the constrained copies}.
    """
    from micro_worker.dem.contact.geometry import ellipse_contact
    from micro_worker.dem.contact.laws import law_force

    code, law_params = contact.code, contact.array()
    x = np.asarray(state.positions, float)
    a = np.asarray(state.radii, float)
    b = np.asarray(state.semi_minor if state.semi_minor is not None else state.radii, float)
    theta = np.asarray(state.rotations, float)
    cell = np.asarray(state.cell, float)
    ends, forces = [], []
    for (i, j), normal in zip(np.asarray(state.contact_pairs), np.asarray(state.contact_normal)):
        d = x[j] - x[i]
        d = d - cell @ np.round(np.linalg.solve(cell, d))  # minimum image
        if np.isclose(a[i], b[i]) and np.isclose(a[j], b[j]):
            delta = a[i] + a[j] - np.linalg.norm(d)
        else:
            delta = ellipse_contact(
                0.0, 0.0, a[i], b[i], theta[i], d[0], d[1], a[j], b[j], theta[j],
                float(np.arctan2(normal[1], normal[0])), True,
            )[1]  # fmt: skip
        # the law's own normal force (one place per law), at the state's overlap
        forces.append(max(float(law_force(code, law_params, float(delta), 0.0, 0.0)[0]), 0.0))
        ends.append((*x[i], *(x[i] + d)))
    ends = np.asarray(ends, float).reshape(-1, 4)
    return {
        "shape": "disk" if np.allclose(a, b) else "ellipse",
        "cell": cell.tolist(),
        "F": np.asarray(state.F, float).tolist(),
        "particles": {
            "x": x[:, 0].tolist(),
            "y": x[:, 1].tolist(),
            "a": a.tolist(),
            "b": b.tolist(),
            "theta": theta.tolist(),
        },
        "contacts": {
            "x0": ends[:, 0].tolist(),
            "y0": ends[:, 1].tolist(),
            "x1": ends[:, 2].tolist(),
            "y1": ends[:, 3].tolist(),
            "fn": forces,
            # the committed tangential spring force of each pair (along t = ẑ × n)
            "ft": np.asarray(state.contact_spring, float).tolist(),
        },
        "frame": None
        if frame is None
        else {"constraint": constraint, "particles": np.asarray(frame.frame, int).tolist()},
    }


def plot_rve(path: Path, state, contact, title: str = ""):
    """Particles of an RVE state and its contact forces as lines (width ∝ normal force),
    from :func:`rve_snapshot`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    snap = rve_snapshot(state, contact)
    parts, contacts = snap["particles"], snap["contacts"]
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for xi, yi, ai, bi, ti in zip(parts["x"], parts["y"], parts["a"], parts["b"], parts["theta"]):
        ax.add_patch(
            Ellipse((xi, yi), 2 * ai, 2 * bi, angle=np.degrees(ti), fc="0.88", ec="0.5", lw=0.4)
        )
    forces = contacts["fn"]
    if forces:
        fmax = max(forces) or 1.0
        for x0, y0, x1, y1, f in zip(
            contacts["x0"], contacts["y0"], contacts["x1"], contacts["y1"], forces
        ):
            ax.plot([x0, x1], [y0, y1], color="firebrick", lw=0.2 + 3.0 * f / fmax)
    cell = np.asarray(snap["cell"])
    corners = np.array([[0, 0], cell[:, 0], cell[:, 0] + cell[:, 1], cell[:, 1], [0, 0]])
    ax.plot(corners[:, 0], corners[:, 1], "k--", lw=0.6)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_title(title or "RVE: contact forces (line width ∝ normal force)")
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)
