"""Cost and agreement of the two homogenized tangents A = dP/dF.

For jammed bidisperse disk packings (k_n = 1e5, k_t = k_n/2, sticking contacts so that the
state is elastic), relaxed at F12 = 1e-3 to tol 1e-9: wall time of
``condensed_tangent`` (static condensation of the kernel's stiffness) and of ``fd_tangent``
(four pairs of relaxations at F +- 1e-6), and their max relative difference.  Also a
framed aggregate under the P constraint (eps_f = 100 k_n, N = 64): the same two tangents
with the penalty support forces and the support-force stress.

    python bench/bench_tangent.py            # N = 64, 256; frame P at N = 64
    python bench/bench_tangent.py --quick    # N = 64; frame P at N = 64
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.frame import build_frame  # noqa: E402
from micro_worker.dem.relax import (  # noqa: E402
    BoundaryParams,
    LinearCoulomb,
    RelaxParams,
    fd_tangent,  # noqa: E402
    relax,
)
from micro_worker.dem.tangent import condensed_tangent  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    params = RelaxParams(contact=LinearCoulomb(kn=C.KN, kt=C.KT, mu=1e9), tol=1e-9, stress_tol=1e-9)
    rows = []
    for n in [64] if args.quick else [64, 256]:
        state, _ = C.packing(n)
        res = relax(state, np.array([[1.0, 1e-3], [0.0, 1.0]]), params)
        condensed_tangent(res.state, params)  # warm-up
        fd_tangent(res.state, params)
        t0 = time.perf_counter()
        A_c, info = condensed_tangent(res.state, params)
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        A_fd = fd_tangent(res.state, params)
        t_fd = time.perf_counter() - t0
        rows.append(
            {
                "n": n,
                "dofs": info["dofs"],
                "condensed_s": t_c,
                "fd_s": t_fd,
                "max_rel_diff": float(np.abs(A_c - A_fd).max() / np.abs(A_fd).max()),
                "A_1212": float(A_c[0, 1, 0, 1]),
            }
        )
    frames = []
    for n in [64]:
        state, _ = C.packing(n)
        framed, frame = build_frame(state)
        fparams = params.with_(
            boundary=BoundaryParams(bc="P", eps_f_factor=100.0), max_iter=300_000
        )
        r0 = relax(framed, np.eye(2), fparams, frame=frame)
        res = relax(r0.state, np.array([[1.0, 1e-3], [0.0, 1.0]]), fparams, frame=frame)
        condensed_tangent(res.state, fparams, frame=frame)  # warm-up
        fd_tangent(res.state, fparams, frame=frame)
        t0 = time.perf_counter()
        A_c, info = condensed_tangent(res.state, fparams, frame=frame)
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        A_fd = fd_tangent(res.state, fparams, frame=frame)
        t_fd = time.perf_counter() - t0
        frames.append(
            {
                "bc": "P",
                "eps_f_factor": 100.0,
                "n": n,
                "copies": framed.n_particles,
                "dofs": info["dofs"],
                "zero_modes": info["zero_modes"],
                "condensed_s": t_c,
                "fd_s": t_fd,
                "max_rel_diff": float(np.abs(A_c - A_fd).max() / np.abs(A_fd).max()),
                "A_1212": float(A_c[0, 1, 0, 1]),
            }
        )
    C.emit(
        {
            "benchmark": "tangent",
            "quick": args.quick,
            "machine": C.machine(),
            "sizes": rows,
            "frames": frames,
        }
    )


if __name__ == "__main__":
    main()
