"""The macro line search past a peak: iterations and material evaluations with and without it.

The softening case is the block of tests/macro/test_fe_line_search.py: n × n quad4 unit
block of ``SofteningElastic`` (μ = 1, λ = 0.5, w₀ = 0.01, uniaxial peak at 5.7 % strain;
the element at the left edge of row n/2 w₀ = 0.005), bottom on rollers, the top moved by
±30 % (five times the peak strain) in 2, 5 or 10 nominal steps, cut-back to Δλ = 1e-3,
rtol = utol = 1e-8, at most 25 iterations (Newton) or 300 (modified Newton, initial
tangent). The exact tangent of that material makes the comparison one of the line search,
not of a tangent. Also the two neo-Hookean cases of tests/macro/test_fe_solvers.py (the
sheared block, where Newton takes full steps, and the follower-loaded cantilever, whose
first full correction overshoots).

Prints one JSON object (per case and solver: completed, λ reached, accepted and rejected
attempts, iterations, material evaluations, of them line-search trials, best-trial
fallbacks; and the totals per solver). About 3 minutes on one core, nearly all of it
modified Newton's.

``--rve``: instead, the RVE job of bench/bench_macro.py (examples/biaxial_small.toml on a
``--nx`` × ``--ny`` mesh, 64-disk RVEs, the finite-difference RVE tangent) to ``--strain``
in ``--steps`` steps by Newton (rtol = utol = 1e-2, 30 iterations, no fallback) without and
with the secant line search: per step iterations, attempts, material evaluations,
line-search trials, RVE relaxations and wall time.

    python bench/bench_linesearch.py
    python bench/bench_linesearch.py --rve --nx 2 --ny 4 --strain 0.02 --steps 8
"""

from __future__ import annotations

import argparse
import tempfile
import time
from functools import partial
from pathlib import Path

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from macro_server.fe.bc import Dirichlet, Pressure  # noqa: E402
from macro_server.fe.material import NeoHooke, SofteningElastic  # noqa: E402
from macro_server.fe.mesh import rectangle  # noqa: E402
from macro_server.fe.problem import Problem  # noqa: E402
from macro_server.fe.solvers import (  # noqa: E402
    LineSearch,
    Tolerances,
    initial_state,
    modified_newton,
    newton,
    reference_tangent,
    solve_path,
)

TOL = Tolerances(rtol=1e-8, utol=1e-8)


def softening_block(n: int, top: float) -> Problem:
    w0 = np.full(4 * n * n, 0.01)
    weak = n * (n // 2)
    w0[4 * weak : 4 * weak + 4] = 0.005
    return Problem(
        rectangle(1.0, 1.0, n, n),
        SofteningElastic(1.0, 0.5, tuple(w0)),
        (Dirichlet("bottom", 1), Dirichlet("bottom_left", 0), Dirichlet("top", 1, top)),
    )


SOLVERS = {
    "newton": lambda p: partial(newton, tol=TOL, max_iter=25, line_search=None),
    "newton+secant": lambda p: partial(newton, tol=TOL, max_iter=25, line_search=LineSearch()),
    "newton+backtracking": lambda p: partial(
        newton, tol=TOL, max_iter=25, line_search=LineSearch(kind="backtracking")
    ),
    "modified_newton": lambda p: partial(
        modified_newton, tol=TOL, max_iter=300, reference=reference_tangent(p)
    ),
    "modified_newton+secant": lambda p: partial(
        modified_newton,
        tol=TOL,
        max_iter=300,
        reference=reference_tangent(p),
        line_search=LineSearch(),
    ),
}


def run_path(problem: Problem, solver, steps: int) -> dict:
    t0 = time.perf_counter()
    path = solve_path(problem, solver, np.linspace(0.0, 1.0, steps + 1)[1:], dlam_min=1e-3)
    results = [r.result for r in path.records]
    return {
        "completed": path.completed,
        "lam": path.final.lam,
        "accepted": len(path.accepted),
        "rejected": len(path.rejected),
        "iterations": sum(r.iterations for r in results),
        "material_evaluations": sum(r.material_evaluations for r in results),
        "line_search_evaluations": sum(r.line_search_evaluations for r in results),
        "line_search_failures": sum(r.line_search_failures for r in results),
        "wall_s": time.perf_counter() - t0,
        "message": path.message,
    }


def neo_hooke_cases() -> list[dict]:
    material = NeoHooke(mu=1.0, lam=2.0)
    cases = {
        "sheared_block_8x8": Problem(
            rectangle(1.0, 1.0, 8, 8),
            material,
            (
                Dirichlet("bottom", 0),
                Dirichlet("bottom", 1),
                Dirichlet("top", 0, 0.2),
                Dirichlet("top", 1, -0.15),
            ),
        ),
        "follower_cantilever_tri3": Problem(
            rectangle(4.0, 1.0, 16, 4, "tri3"),
            material,
            (Dirichlet("left", 0), Dirichlet("left", 1)),
            (Pressure("top", 0.004, follower=True),),
        ),
    }
    rows = []
    for name, problem in cases.items():
        for label, search in (
            ("newton", None),
            ("newton+secant", LineSearch()),
            ("newton+backtracking", LineSearch(kind="backtracking")),
        ):
            r = newton(
                problem,
                initial_state(problem),
                1.0,
                tol=Tolerances(rtol=1e-10),
                line_search=search,
            )
            rows.append(
                {
                    "case": name,
                    "solver": label,
                    "converged": r.converged,
                    "iterations": r.iterations,
                    "material_evaluations": r.material_evaluations,
                    "line_search_evaluations": r.line_search_evaluations,
                }
            )
    return rows


def rve_runs(nx: int, ny: int, strain: float, steps: int) -> dict:
    from bench_macro import _job

    from macro_server.job import run_job
    from macro_server.job.schema import load_job

    base = load_job(C.ROOT / "examples" / "biaxial_small.toml")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for line_search in ("none", "secant"):
            job = _job(base, nx, ny, steps, strain, "newton", 1e-2, 1e-4, 30)
            job = job.model_copy(
                update={
                    "solver": job.solver.model_copy(
                        update={"line_search": line_search, "fallback": "none"}
                    )
                }
            )
            t0 = time.perf_counter()
            result = run_job(job, Path(tmp) / line_search)
            steps_out = result["steps"][1:]
            runs.append(
                {
                    "line_search": line_search,
                    "status": result["status"],
                    "message": result["message"],
                    "wall_s": time.perf_counter() - t0,
                    "loads": [s["load"] for s in steps_out],
                    "iterations": [s["iterations"] for s in steps_out],
                    "attempts": [s["attempts"] for s in steps_out],
                    "material_evaluations": [s["material_evaluations"] for s in steps_out],
                    "line_search_evaluations": [s["line_search_evaluations"] for s in steps_out],
                    "rve_solves": [s["rve_solves"] for s in steps_out],
                    "step_wall_s": [s["wall_s"] for s in steps_out],
                    "top_reaction": [s["reactions"]["top"][1] for s in result["steps"]],
                }
            )
    return {"mesh": [nx, ny], "strain": strain, "steps": steps, "runs": runs}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rve", action="store_true")
    ap.add_argument("--nx", type=int, default=2)
    ap.add_argument("--ny", type=int, default=4)
    ap.add_argument("--strain", type=float, default=0.02)
    ap.add_argument("--steps", type=int, default=8)
    args = ap.parse_args()
    if args.rve:
        C.emit(
            {
                "benchmark": "linesearch_rve",
                "machine": C.machine(),
                **rve_runs(args.nx, args.ny, args.strain, args.steps),
            }
        )
        return
    rows, totals = [], {}
    for n in (3, 4):
        for top in (-0.3, 0.3):
            for steps in (2, 5, 10):
                for label, make in SOLVERS.items():
                    problem = softening_block(n, top)
                    row = {"n": n, "top": top, "steps": steps, "solver": label}
                    row.update(run_path(problem, make(problem), steps))
                    rows.append(row)
                    t = totals.setdefault(
                        label,
                        {
                            "cases": 0,
                            "completed": 0,
                            "rejected": 0,
                            "material_evaluations": 0,
                            "line_search_evaluations": 0,
                            "iterations": 0,
                        },
                    )
                    t["cases"] += 1
                    t["completed"] += row["completed"]
                    for key in (
                        "rejected",
                        "material_evaluations",
                        "line_search_evaluations",
                        "iterations",
                    ):
                        t[key] += row[key]
    C.emit(
        {
            "benchmark": "linesearch",
            "machine": C.machine(),
            "softening": rows,
            "softening_totals": totals,
            "neo_hooke": neo_hooke_cases(),
        }
    )


if __name__ == "__main__":
    main()
