"""Cost and agreement of the homogenized tangents A = dP/dF, against one relaxation.

For jammed bidisperse disk packings (k_n = 1e5, k_t = k_n/2) and ellipses (aspect 1.5),
sheared in three increments of 2e-4 (tolerance 1e-9, so that the tangents are compared on
equilibrated states), per case: the wall time of

* the sparse condensation (``condense``: per-contact consistent stiffness, sparse LU),
* the dense condensation (kernel-differenced blocks, SVD),
* the FD tangent (four pairs of relaxations from the relaxed state, F +- 1e-6),
* one relaxation: the last increment again (Δγ = 2e-4 from the committed state, the job's
  default tolerance 1e-4) — the unit the issue prices the tangent in,

and their max relative differences.  Friction μ = 1e9 ("sticking") or 0.1/0.5 ("sliding":
contacts at the Coulomb limit); periodic cell and the D, P, S frames (ε_f = 100 k_n).

Consistency with the map the macro residual uses (the relaxation from the committed state):
``consistency`` compares the condensed tangent of the relaxed trial state with central
differences of relaxations from the committed state at the trial F (μ = 0.5, default
tolerance), for the shear component A_1212 and the whole tangent, with the tangential springs
updated per relaxation iteration ("path", the default) and per increment.

    python bench/bench_tangent.py            # N = 64, 256
    python bench/bench_tangent.py --quick    # N = 64
    python bench/bench_tangent.py --consistency-only   # the consistency rows alone
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.frame import build_frame  # noqa: E402
from micro_worker.dem.packing import generate_packing  # noqa: E402
from micro_worker.dem.relax import (  # noqa: E402
    BoundaryParams,
    LinearCoulomb,
    RelaxParams,
    fd_tangent,
    relax,
)
from micro_worker.dem.tangent import condense, condensed_tangent  # noqa: E402


def _best(f, repeat=5):
    """Smallest wall time of ``repeat`` calls (the first, warm-up, call excluded)."""
    f()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def _rel(A, B):
    return float(np.abs(A - B).max() / np.abs(B).max())


def _loaded(state, params, frame, increments=3, dg=2e-4):
    res = relax(state, np.eye(2), params, frame=frame)
    committed = res.state
    for k in range(1, increments + 1):
        committed = res.state
        res = relax(res.state, C.shear(dg * k), params, frame=frame)
        assert res.converged, res.flags
    return committed, res


def case(n, shape, bc, mu, dense=True, fd=True):
    aspect = 1.5 if shape == "ellipse" else 1.0
    state = generate_packing(n, seed=1, aspect=aspect)[0] if aspect != 1.0 else C.packing(n)[0]
    base = RelaxParams(contact=LinearCoulomb(kn=C.KN, kt=C.KT, mu=mu), max_iter=300_000)
    tight = base.with_(tol=1e-9, stress_tol=1e-9)
    frame = None
    if bc != "periodic":
        state, frame = build_frame(state)
        boundary = BoundaryParams(bc=bc, eps_f_factor=100.0)
        base, tight = base.with_(boundary=boundary), tight.with_(boundary=boundary)
    committed, res = _loaded(state, tight, frame)
    row = {"n": n, "shape": shape, "bc": bc, "mu": mu, "copies": res.state.n_particles}
    c = condense(res.state, tight, frame)
    row.update(
        dofs=c.dofs,
        removed=c.removed,
        sliding=c.sliding,
        route=c.method,
        sparse_s=_best(lambda: condense(res.state, tight, frame)),
        relax_s=_best(lambda: relax(committed, res.state.F, base, frame=frame)),
        relax_iterations=relax(committed, res.state.F, base, frame=frame).iterations,
    )
    row["sparse_per_relax"] = row["sparse_s"] / row["relax_s"]
    if dense:
        t0 = time.perf_counter()
        A_dense, _ = condensed_tangent(res.state, tight, frame, method="dense")
        row["dense_s"] = time.perf_counter() - t0
        row["sparse_vs_dense"] = _rel(c.A, A_dense)
    if fd:
        t0 = time.perf_counter()
        A_fd = fd_tangent(res.state, tight, frame=frame)
        row["fd_s"] = time.perf_counter() - t0
        row["sparse_vs_fd_trial"] = _rel(c.A, A_fd)
        # sliding: the one-sided response to further shear (the loading direction)
        F = res.state.F.copy()
        F[0, 1] += 1e-7
        ahead = relax(res.state, F, tight, frame=frame)
        column = (ahead.P - res.P) / 1e-7
        row["sparse_vs_forward_shear"] = _rel(c.A[:, :, 0, 1], column)
    return row


def consistency(n, seed, pre, dg, update="path"):
    """The condensed tangent of the trial state against the derivative of the relaxation map
    from the committed state (central differences, h = 1e-6, relaxations to 1e-8), with the
    tangential springs updated per relaxation iteration ("path") or per increment."""
    state = generate_packing(n, seed=seed)[0]
    params = RelaxParams(
        contact=LinearCoulomb(kn=C.KN, kt=C.KT, mu=0.5), spring_update=update, fallback="damped"
    )
    res = relax(state, np.eye(2), params)
    g = 0.0
    while g < pre - 1e-12:
        g += min(2e-4, pre - g)
        res = relax(res.state, C.shear(g), params)
    committed = res.state
    trial = relax(committed, C.shear(g + dg), params)
    A_map = fd_tangent(
        committed, params.with_(tol=1e-8, stress_tol=1e-8), F=trial.state.F, step=1e-6
    )
    c = condense(trial.state, params)
    return {
        "n": n,
        "seed": seed,
        "spring_update": update,
        "pre_shear": pre,
        "increment": dg,
        "sliding": c.sliding,
        "contacts": int(len(trial.state.contact_pairs)),
        "A1212_map": float(A_map[0, 1, 0, 1]),
        "A1212_condensed": float(c.A[0, 1, 0, 1]),
        "condensed_vs_map": _rel(c.A, A_map),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--consistency-only", action="store_true", help="only the consistency with the map"
    )
    args = ap.parse_args()
    sizes = [64] if args.quick else [64, 256]
    rows = []
    for n in [] if args.consistency_only else sizes:
        rows.append(case(n, "disk", "periodic", 1e9))
        rows.append(case(n, "disk", "periodic", 0.1))
        for bc in ("D", "P", "S"):
            rows.append(case(n, "disk", bc, 0.1, dense=n <= 64, fd=n <= 64))
        rows.append(case(n, "ellipse", "periodic", 0.2, fd=n <= 64))
    gaps = [
        consistency(n, 11, pre, dg, update)
        for n in sizes
        for update in ("path", "increment")
        for pre, dg in ((0.0, 1e-3), (2e-3, 2e-4), (4e-3, 1e-3))
    ]
    C.emit(
        {
            "benchmark": "tangent",
            "quick": args.quick,
            "machine": C.machine(),
            "cases": rows,
            "consistency": gaps,
        }
    )


if __name__ == "__main__":
    main()
