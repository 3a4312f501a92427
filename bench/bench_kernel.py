"""Throughput of the contact kernel and of whole relaxations, on one core (disks; and the
relaxation of 256 ellipses, a/b = 1.5).

Measures particle-iterations per second (N x iterations / wall time) for
jammed bidisperse packings (radii 0.5/0.7, p = 100, k_n = 1e5, seed 0;
k_t = k_n/2, mu = 0.5) of N = 256, 1024, 4096 particles:

* kernel: ``contact_forces`` over a ``build_pairs`` list of the relaxed
  packing, called ``calls`` times from a jitted loop (no dispatch overhead;
  best of 3 after warm-up); the same through Python calls is reported too;
* relax: simple-shear increments dgamma = 2e-4 with ``relax()`` (FIRE,
  tol 1e-4), sum(iterations) x N / wall time of the relax calls, the first
  (warm-up) call excluded; also mean iterations per increment.

NUMBA_NUM_THREADS=1 is set before numba is imported.  Prints one JSON object
and writes docs/figures/bench_kernel.png (--quick: into the temp dir).

    python bench/bench_kernel.py            # N = 256, 1024, 4096 (~2 min, mostly packings)
    python bench/bench_kernel.py --quick    # N = 128, 256, a few seconds
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from micro_worker.dem.contact.kernel import contact_forces  # noqa: E402
from micro_worker.dem.contact.laws import LAW_LINEAR_COULOMB  # noqa: E402
from micro_worker.dem.neighbors import build_pairs, transfer_history  # noqa: E402
from micro_worker.dem.relax import relax  # noqa: E402


@njit(cache=False)
def _repeat(
    calls,
    x,
    theta,
    radii,
    pi,
    pj,
    sh,
    spring,
    normal,
    touching,
    law,
    law_params,
    force,
    torque,
    stress,
):
    weight = np.ones(len(pi))
    for _ in range(calls):
        contact_forces(
            x,
            theta,
            theta,
            radii,
            pi,
            pj,
            sh,
            spring,
            normal,
            touching,
            law,
            law_params,
            force,
            torque,
            stress,
            weight,
        )


def kernel_rate(state, p, target):
    """Particle-iterations/s of contact_forces (jitted loop and Python loop)."""
    x = np.ascontiguousarray(state.positions)
    theta = np.array(state.rotations)
    radii = np.asarray(state.radii)
    n = len(radii)
    pi, pj, sh, ok = build_pairs(x, radii, state.cell, p.skin * radii.min())
    assert ok
    spring, normal, touching = np.zeros(len(pi)), np.zeros((len(pi), 2)), np.zeros(len(pi), bool)
    transfer_history(
        n,
        state.contact_pairs[:, 0].copy(),
        state.contact_pairs[:, 1].copy(),
        np.array(state.contact_spring),
        np.array(state.contact_normal),
        np.array(state.contact_offset),
        np.ones(len(state.contact_pairs), bool),
        pi,
        pj,
        spring,
        normal,
        np.zeros(len(pi)),
        touching,
    )
    law = p.contact.array()
    force, torque, stress = np.zeros((n, 2)), np.zeros(n), np.zeros((2, 2))
    args = (
        x,
        theta,
        radii,
        pi,
        pj,
        sh,
        spring,
        normal,
        touching,
        LAW_LINEAR_COULOMB,
        law,
        force,
        torque,
        stress,
    )
    calls = max(20, int(target / n))
    _repeat(2, *args)  # warm-up (compiles the loop)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        _repeat(calls, *args)
        best = min(best, time.perf_counter() - t0)
    py_calls = max(10, calls // 10)
    t0 = time.perf_counter()
    for _ in range(py_calls):
        contact_forces(
            x,
            theta,
            theta,
            radii,
            pi,
            pj,
            sh,
            spring,
            normal,
            touching,
            LAW_LINEAR_COULOMB,
            law,
            force,
            torque,
            stress,
            np.ones(len(pi)),
        )
    py_time = time.perf_counter() - t0
    return {
        "pairs": len(pi),
        "contacts": int(touching.sum()),
        "calls": calls,
        "time_s": best,
        "particle_iter_per_s": n * calls / best,
        "python_loop_particle_iter_per_s": n * py_calls / py_time,
        "python_loop_us_per_call": 1e6 * py_time / py_calls,
    }


def relax_rate(state, p, increments, repeats=3):
    """Particle-iterations/s of relax() along simple shear (first call excluded).

    The same path is run ``repeats`` times (results are deterministic, so the
    iteration counts repeat exactly); the best and the median rate are reported,
    because this machine's speed varies by up to 1.5x between runs."""
    runs = [_relax_once(state, p, increments) for _ in range(repeats)]
    rates = [r["particle_iter_per_s"] for r in runs]
    best = runs[int(np.argmax(rates))]
    return {
        **best,
        "repeats": repeats,
        "particle_iter_per_s_median": float(np.median(rates)),
        "particle_iter_per_s_all": rates,
    }


def _relax_once(state, p, increments):
    n = state.n_particles
    iters, times, failed = [], [], None
    current = state
    for k in range(1, increments + 2):
        t0 = time.perf_counter()
        res = relax(current, C.shear_F(k), p)
        dt = time.perf_counter() - t0
        if not res.converged:
            failed = {"increment": k, "flags": res.flags, "iterations": res.iterations}
            break
        current = res.state
        if k > 1:
            iters.append(res.iterations)
            times.append(dt)
    total = float(np.sum(times)) if times else float("nan")
    return {
        "increments": len(iters),
        "mean_iterations": float(np.mean(iters)) if iters else None,
        "time_s": total,
        "particle_iter_per_s": n * float(np.sum(iters)) / total,
        "ms_per_increment": 1e3 * total / max(len(iters), 1),
        "failed": failed,
    }


def plot(rows, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["n"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(
        ns,
        [r["kernel"]["particle_iter_per_s"] for r in rows],
        "o-",
        label="contact_forces (jitted loop)",
    )
    ax.plot(
        ns,
        [r["kernel"]["python_loop_particle_iter_per_s"] for r in rows],
        "s--",
        label="contact_forces (Python calls)",
    )
    ax.plot(
        ns, [r["relax"]["particle_iter_per_s"] for r in rows], "^-", label="relax() (FIRE, shear)"
    )
    ax.set_xscale("log", base=2)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("particles N")
    ax.set_ylabel("particle-iterations / s (one core)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args()
    sizes = [128, 256] if args.quick else [256, 1024, 4096]
    increments = 5 if args.quick else 50
    target = 2e6 if args.quick else 3e7  # particle-iterations per timed kernel batch
    p = C.params(tol=1e-4)
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        state, report = C.packing(n)
        gen = time.perf_counter() - t0
        rows.append(
            {
                "n": n,
                "packing_fraction": report.packing_fraction,
                "packing_contacts": report.n_contacts,
                "generation_s": gen,
                "kernel": kernel_rate(state, p, target),
                "relax": relax_rate(state, p, increments),
            }
        )
    # ellipses (a/b = 1.5): whole relaxations only (the timed kernel loop is the disk law)
    from micro_worker.dem.packing import generate_packing

    ellipses, _ = generate_packing(256, 0.5, 0.7, pressure=100.0, seed=0, kn=C.KN, aspect=1.5)
    out = {
        "benchmark": "kernel",
        "quick": args.quick,
        "threads": 1,
        "method": p.method,
        "tol": p.tol,
        "dgamma": C.DGAMMA,
        "machine": C.machine(),
        "sizes": rows,
        "ellipses_256_aspect_1.5": {"relax": relax_rate(ellipses, p, increments)},
    }
    if not args.no_plot:
        fig = C.figure_path("bench_kernel.png", args.quick)
        plot(rows, fig)
        out["figure"] = str(fig)
    C.emit(out)


if __name__ == "__main__":
    main()
