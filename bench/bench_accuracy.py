"""Speed against accuracy: stress error vs wall time, and the penalty factor's effect.

1. Relaxation tolerance 1e-2 ... 1e-6 for FIRE and damped dynamics, on disks and on ellipses
   (a/b = 1.5), N = 256, simple shear to F12 = 0.004 in 20 increments (k_n = 1e5,
   k_t = k_n/2, mu = 0.5): wall time of the path against the max error of sigma12 relative
   to the tightest run (FIRE, tol 1e-7), relative to max |sigma12|.
2. Penalty factor eps_f / k_n = 1 ... 1000 for the frame constraints D, P, S (disks, same
   path, tol 1e-4): error of P against the periodic cell, constraint violation, iterations.

Prints one JSON object; writes docs/figures/bench_accuracy.png.

    python bench/bench_accuracy.py            # a few minutes
    python bench/bench_accuracy.py --quick    # N = 64, fewer points
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.frame import build_frame  # noqa: E402
from micro_worker.dem.loading import run_path, simple_shear_path  # noqa: E402
from micro_worker.dem.packing import generate_packing  # noqa: E402
from micro_worker.dem.relax import BoundaryParams  # noqa: E402


def timed(state, path, params, frame=None):
    t0 = time.perf_counter()
    res = run_path(state, path, params, frame=frame)
    return res, time.perf_counter() - t0


def error(curve, ref):
    return float(np.max(np.abs(curve - ref)) / np.max(np.abs(ref)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args()
    n = 64 if args.quick else 256
    tols = [1e-2, 1e-3, 1e-4] if args.quick else [1e-2, 1e-3, 1e-4, 1e-5, 1e-6]
    epss = [10.0, 1000.0] if args.quick else [1.0, 10.0, 100.0, 1000.0]
    path = simple_shear_path(0.004, 20)
    shapes = {
        "disk": generate_packing(n, 0.5, 0.7, pressure=100.0, seed=0, kn=C.KN)[0],
        "ellipse": generate_packing(n, 0.5, 0.7, pressure=100.0, seed=0, kn=C.KN, aspect=1.5)[0],
    }
    runs = []
    for shape, state in shapes.items():
        run_path(state, simple_shear_path(4e-4, 2), C.params())  # warm the numba cache
        ref, _ = timed(state, path, C.params(tol=1e-7, stress_tol=1e-7, max_iter=300_000))
        ref_s12 = np.array(ref.sigma)[:, 0, 1]
        for method in ("fire", "damped"):
            for tol in tols:
                res, wall = timed(state, path, C.params(method=method, tol=tol, max_iter=300_000))
                row = {
                    "shape": shape,
                    "method": method,
                    "tol": tol,
                    "wall_s": wall,
                    "status": res.status,
                    "mean_iterations": float(np.mean(res.iterations[1:])) if res.sigma else None,
                }
                if res.status == "done":
                    row["error"] = error(np.array(res.sigma)[:, 0, 1], ref_s12)
                runs.append(row)
    disks = shapes["disk"]
    periodic = np.array(run_path(disks, path, C.params()).sigma)[:, 0, 1]
    framed, frame = build_frame(disks)
    penalty = []
    for bc in ("D", "P", "S"):
        for eps in epss:
            p = C.params(max_iter=300_000).with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps))
            res, wall = timed(framed, path, p, frame=frame)
            row = {"bc": bc, "eps_f_over_kn": eps, "status": res.status, "wall_s": wall}
            if res.status == "done":
                s12 = np.array(res.sigma)[:, 0, 1]
                row.update(
                    {
                        "max_violation": float(np.max(res.constraint_violation)),
                        "mean_iterations": float(np.mean(res.iterations[1:])),
                        "deviation_from_periodic": error(s12, periodic),
                        "final_sigma12": float(s12[-1]),
                    }
                )
            penalty.append(row)
    out = {
        "benchmark": "accuracy",
        "quick": args.quick,
        "n": n,
        "gamma": 0.004,
        "steps": 20,
        "machine": C.machine(),
        "tolerance_runs": runs,
        "penalty_runs": penalty,
        "periodic_final_sigma12": float(periodic[-1]),
    }
    if not args.no_plot:
        fig = C.figure_path("bench_accuracy.png", args.quick)
        plot(runs, penalty, fig)
        out["figure"] = str(fig)
    C.emit(out)


def plot(runs, penalty, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(15, 4.2))
    for (shape, method), mark in {
        ("disk", "fire"): "o-",
        ("disk", "damped"): "s--",
        ("ellipse", "fire"): "^-",
        ("ellipse", "damped"): "v--",
    }.items():
        rows = [r for r in runs if r["shape"] == shape and r["method"] == method and "error" in r]
        if not rows:
            continue
        ax.loglog(
            [r["wall_s"] for r in rows],
            [max(r["error"], 1e-7) for r in rows],
            mark,
            label=f"{shape}, {method}",
        )
        for r in rows:
            ax.annotate(f"{r['tol']:.0e}", (r["wall_s"], max(r["error"], 1e-7)), fontsize=6)
    ax.set_xlabel("wall time of the path (s)")
    ax.set_ylabel(r"max error of $\sigma_{12}$ / max $|\sigma_{12}|$")
    ax.set_title("tolerance: error vs cost (labels: tol)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    for bc, color in (("D", "C3"), ("P", "C0"), ("S", "C2")):
        rows = [r for r in penalty if r["bc"] == bc and r["status"] == "done"]
        eps = [r["eps_f_over_kn"] for r in rows]
        bx.loglog(eps, [r["max_violation"] for r in rows], "o-", color=color, label=bc)
        cx.semilogx(eps, [r["mean_iterations"] for r in rows], "o-", color=color, label=bc)
    p_rows = [r for r in penalty if r["bc"] == "P" and r["status"] == "done"]
    bx2 = bx.twinx()
    bx2.loglog(
        [r["eps_f_over_kn"] for r in p_rows],
        [max(r["deviation_from_periodic"], 1e-7) for r in p_rows],
        "k^:",
        label="P vs periodic cell",
    )
    bx2.set_ylabel("P: deviation from the periodic cell")
    bx.set_xlabel(r"$\epsilon_f / k_n$")
    bx.set_ylabel("max constraint violation")
    bx.set_title("penalty: violation and P error")
    bx.legend(fontsize=7, loc="lower left")
    bx2.legend(fontsize=7, loc="upper right")
    cx.set_xlabel(r"$\epsilon_f / k_n$")
    cx.set_ylabel("mean FIRE iterations per increment")
    cx.set_title("penalty: cost")
    cx.legend(fontsize=7)
    for a in (bx, cx):
        a.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
