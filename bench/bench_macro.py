"""Macro solvers on the biaxial example: Newton vs modified Newton vs dynamic relaxation.

The job is examples/biaxial_small.toml (plane-strain biaxial compression under confining
pressure, RVEs of 64 disks, crossed triangles, the weak cell at the left edge just below mid-
height) on a coarser ``--nx`` × ``--ny`` mesh (default 2 × 4 cells, 32 RVEs), shortened to the
first ``--strain`` of axial strain (default 0.5 %, before the peak; ``--strain 0.02 --steps 16``
passes it) in ``--steps`` steps. For each solver configuration of :data:`VARIANTS` (Newton on the
condensed RVE tangent with its secant correction, with and without the line search and the
predictor, without the secant, on the FD tangent, on the tangential springs updated per
increment (``material.spring_update = "increment"``); modified Newton with the initial and the step
tangent and Anderson mixing of depth 5; dynamic relaxation; every one with the dynamic-relaxation
fallback of the example) and macro tolerance rtol (= utol): iterations, material calls, RVE
solves and wall time per step, and the error of the final top reaction against a reference
(modified Newton with the step tangent at rtol 1e-4, RVEs relaxed to 1e-6).

Prints one JSON object; writes docs/figures/bench_macro_<nx>x<ny>.png (error against wall time).

    python bench/bench_macro.py                             # 2 × 4 mesh, 0.5 %
    python bench/bench_macro.py --strain 0.02 --steps 16    # past the peak
    python bench/bench_macro.py --only newton modified_newton:step
    python bench/bench_macro.py --quick                     # 2 × 2 mesh, 2 steps
    python bench/bench_macro.py --max-wall 300              # a variant stops after 5 min
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from macro_server.job import run_job  # noqa: E402
from macro_server.job.schema import load_job  # noqa: E402


def _weak_cell_elements(mesh, nx, ny):
    """The elements of the cell at the left edge just below mid-height (the example's weak cell)."""
    cell = (ny // 2 - 1) * nx
    per_cell = {"quad4": 1, "tri3": 4 if mesh.pattern == "crossed" else 2}[mesh.element]
    return [per_cell * cell + k for k in range(per_cell)]


VARIANTS = {
    # label: (solver overrides, material overrides)
    "newton": ({"method": "newton", "line_search": "none"}, {}),
    "newton+line_search": ({"method": "newton", "line_search": "secant"}, {}),
    "newton+predictor": ({"method": "newton", "line_search": "none"}, {"predictor": True}),
    "newton, no secant": ({"method": "newton", "line_search": "none", "secant": "none"}, {}),
    "newton, FD tangent": (
        {"method": "newton", "line_search": "none", "secant": "none"},
        {"tangent": "fd"},
    ),
    "modified_newton": ({"method": "modified_newton", "tangent": "initial"}, {}),
    "modified_newton:step": ({"method": "modified_newton", "tangent": "step"}, {}),
    "modified_newton:step, FD tangent": (
        {"method": "modified_newton", "tangent": "step"},
        {"tangent": "fd"},
    ),
    "dynamic_relaxation": ({"method": "dynamic_relaxation"}, {}),
    "newton, increment springs": (
        {"method": "newton", "line_search": "none", "secant": "none"},
        {"spring_update": "increment"},
    ),
}
"""The solver configurations compared (RVE tangent "condensed" unless said otherwise)."""


def _job(base, nx, ny, steps, strain, method, rtol, rve_tol, max_iter):
    solver, material = VARIANTS[method]
    height = base.mesh.height
    bcs = base.bc.model_copy(
        update={
            "displacement": [
                d.model_copy(update={"value": -strain * height}) if d.set == "top" else d
                for d in base.bc.displacement
            ]
        }
    )
    return base.model_copy(
        update={
            "mesh": base.mesh.model_copy(update={"nx": nx, "ny": ny}),
            "bc": bcs,
            "material": base.material.model_copy(
                update={
                    "tol": rve_tol,
                    # the example pins the FD tangent for its documented results: the
                    # variants use the condensed one unless they say otherwise
                    "tangent": "condensed",
                    **material,
                    "imperfections": [
                        i.model_copy(update={"elements": _weak_cell_elements(base.mesh, nx, ny)})
                        for i in base.material.imperfections
                    ],
                }
            ),
            "solver": base.solver.model_copy(
                update={
                    "anderson": 5,
                    "fallback": "dynamic_relaxation",
                    "fallback_max_iter": 5000,
                    **solver,
                    "steps": steps,
                    "rtol": rtol,
                    "utol": rtol,
                    "max_iter": max_iter,
                    "min_step": 1.0 / 16,
                }
            ),
            "output": base.output.model_copy(update={"figures": False}),
        }
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--strain", type=float, default=0.005)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--nx", type=int, default=2)
    ap.add_argument("--ny", type=int, default=4)
    ap.add_argument("--only", nargs="*", choices=sorted(VARIANTS), help="these variants only")
    ap.add_argument(
        "--max-wall",
        type=float,
        default=None,
        help="cancel a variant's run after this many seconds (its row says so)",
    )
    args = ap.parse_args()
    base = load_job(C.ROOT / "examples" / "biaxial_small.toml")
    nx, ny = (2, 2) if args.quick else (args.nx, args.ny)
    steps = 2 if args.quick else args.steps
    runs = []
    with tempfile.TemporaryDirectory() as tmp:

        def run(method, rtol, rve_tol, max_iter, tag):
            job = _job(base, nx, ny, steps, args.strain, method, rtol, rve_tol, max_iter)
            t0 = time.perf_counter()
            cancel = threading.Event()
            timer = threading.Timer(args.max_wall, cancel.set) if args.max_wall else None
            if timer is not None:
                timer.start()
            try:
                result = run_job(job, Path(tmp) / tag, cancel=cancel)
            finally:
                if timer is not None:
                    timer.cancel()
            wall = time.perf_counter() - t0
            steps_out = result["steps"][1:]
            top = [s["reactions"]["top"][1] for s in result["steps"]]
            return {
                "method": method,
                "rve_solves_total": int(sum(s["rve_solves"] for s in result["steps"])),
                "material_evaluations": [s.get("material_evaluations") for s in steps_out],
                "rtol": rtol,
                "rve_tol": rve_tol,
                "status": result["status"],
                "message": result["message"],
                "wall_s": wall,
                "iterations": [s["iterations"] for s in steps_out],
                "rve_solves": [s["rve_solves"] for s in steps_out],
                "step_wall_s": [s["wall_s"] for s in steps_out],
                "attempts": [s["attempts"] for s in steps_out],
                "loads": [s["load"] for s in result["steps"]],
                "top_reaction": top,
            }

        reference = run("modified_newton:step", 1e-4, 1e-6, 3000, "reference")
        for method, tolerances, max_iter in (
            ("newton", (1e-2, 1e-3), 40),
            ("newton+line_search", (1e-3,), 40),
            ("newton+predictor", (1e-3,), 40),
            ("newton, no secant", (1e-3,), 40),
            ("newton, FD tangent", (1e-3,), 40),
            ("modified_newton", (1e-2,), 300),
            ("modified_newton:step", (1e-2, 1e-3), 300),
            ("modified_newton:step, FD tangent", (1e-2,), 300),
            ("dynamic_relaxation", (1e-2,), 5_000),
            ("newton, increment springs", (1e-3,), 40),
        ):
            if args.only and method not in args.only:
                continue
            for rtol in tolerances:
                tag = "".join(c if c.isalnum() else "-" for c in method) + f"-{rtol:g}"
                row = run(method, rtol, 1e-4, max_iter, tag)
                if row["status"] == "done" and reference["status"] == "done":
                    row["error"] = abs(
                        row["top_reaction"][-1] - reference["top_reaction"][-1]
                    ) / abs(reference["top_reaction"][-1] - reference["top_reaction"][0])
                runs.append(row)
    # the default path keeps its figure's name; another strain gets its own
    suffix = "" if args.strain == 0.005 else f"_to{args.strain:g}"
    fig = C.figure_path(f"bench_macro_{nx}x{ny}{suffix}.png", args.quick)
    plot(
        runs,
        fig,
        f"biaxial, {nx}×{ny} cells ({base.mesh.element}), {steps} steps to "
        f"{args.strain:g} axial strain",
    )
    C.emit(
        {
            "benchmark": "macro",
            "quick": args.quick,
            "machine": C.machine(),
            "mesh": [nx, ny],
            "steps": steps,
            "strain": args.strain,
            "reference": reference,
            "runs": runs,
            "figure": str(fig),
        }
    )


def plot(runs, fig, title):
    """Error against wall time per variant (annotated with rtol); cancelled runs have none."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f, ax = plt.subplots(figsize=(8, 4))
    for method, marker in zip(VARIANTS, "o*PXvsDd^>", strict=True):
        pts = [
            (r["wall_s"], r["error"], r["rtol"])
            for r in runs
            if r["method"] == method and "error" in r
        ]
        if pts:
            w, e, t = zip(*pts)
            ax.loglog(w, np.maximum(e, 1e-12), marker + "-", label=method)
            for wi, ei, ti in pts:
                ax.annotate(f"{ti:g}", (wi, max(ei, 1e-12)), fontsize=7)
    ax.set_xlabel("wall time of the path [s]")
    ax.set_ylabel("error of the final top reaction (rel. to its change)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    f.tight_layout()
    f.savefig(fig, dpi=130)


if __name__ == "__main__":
    main()
