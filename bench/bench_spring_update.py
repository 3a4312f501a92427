"""Spring update per relaxation iteration ("path") against per increment ("increment").

Simple shear of jammed bidisperse disk packings (periodic cell, k_n = 1e5, k_t = k_n/2,
μ = 0.5, tolerance 1e-4 — the job default) to ``--gamma`` in increments Δγ of
``--increments``, for both spring updates: σ12 at the checkpoints γ = gamma/4, gamma/2,
gamma, FIRE iterations and wall time per increment, failures (an increment that FIRE does not
converge is retried by damped dynamics, as jobs do, and counted). The reference is the finest
"increment" curve; printed per (update, Δγ) the largest relative difference of σ12 from it at
the checkpoints — how the two curves converge to each other as the increment shrinks.

Prints one JSON object; writes docs/figures/bench_spring_update.png (σ12(γ) and the
difference against Δγ).

    python bench/bench_spring_update.py                      # 256 disks, seeds 1 and 2
    python bench/bench_spring_update.py --n 64 --seeds 5     # another size and seed
    python bench/bench_spring_update.py --quick              # 64 disks, two increments
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.relax import relax  # noqa: E402


def curve(state, update, dgamma, gamma):
    """σ12 along simple shear to ``gamma`` in increments ``dgamma``; iterations, time, failures."""
    params = C.params(spring_update=update, fallback="damped", max_iter=200_000)
    res = relax(state, np.eye(2), params)
    assert res.converged, res.flags
    n = int(round(gamma / dgamma))
    g, s, iters, fails, retried = [0.0], [float(res.sigma[0, 1])], [], 0, 0
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        res = relax(res.state, C.shear(k * dgamma), params)
        if res.method != params.method:
            retried += 1
        if not res.converged:
            fails += 1
            break
        iters.append(res.iterations)
        g.append(k * dgamma)
        s.append(float(res.sigma[0, 1]))
    wall = time.perf_counter() - t0
    return {
        "update": update,
        "dgamma": dgamma,
        "increments": n,
        "gamma": g,
        "sigma12": s,
        "iterations_mean": float(np.mean(iters)) if iters else None,
        "iterations_max": int(max(iters)) if iters else None,
        "ms_per_increment": 1e3 * wall / max(len(iters), 1),
        "retried_by_damped": retried,
        "failed": fails,
    }


def _worst(run):
    """The largest difference from the reference at the checkpoints the run reached."""
    return max([d for d in run["difference_from_finest_increment"] if d is not None], default=0.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--gamma", type=float, default=0.02)
    ap.add_argument("--increments", type=float, nargs="*", default=[4e-4, 2e-4, 1e-4, 5e-5, 2.5e-5])
    args = ap.parse_args()
    if args.quick:
        args.n, args.seeds, args.gamma, args.increments = 64, [1], 2e-3, [4e-4, 2e-4]
    checkpoints = [args.gamma / 4, args.gamma / 2, args.gamma]
    packings = []
    for seed in args.seeds:
        state = C.packing(args.n, seed=seed)[0]
        runs = [
            curve(state, u, dg, args.gamma) for u in ("path", "increment") for dg in args.increments
        ]
        finest = min(args.increments)
        ref = next(r for r in runs if r["update"] == "increment" and r["dgamma"] == finest)
        for r in runs:
            diffs = []
            for gc in checkpoints:
                if r["gamma"][-1] < gc - 1e-12:
                    diffs.append(None)
                    continue
                a = np.interp(gc, r["gamma"], r["sigma12"])
                b = np.interp(gc, ref["gamma"], ref["sigma12"])
                diffs.append(float(abs(a / b - 1)))
            r["difference_from_finest_increment"] = diffs
        packings.append({"n": args.n, "seed": seed, "checkpoints": checkpoints, "runs": runs})
    C.emit(
        {
            "benchmark": "spring_update",
            "quick": args.quick,
            "machine": C.machine(),
            "packings": packings,
        }
    )
    plot(packings, min(args.increments), max(args.increments), args.n, args.quick)


def plot(packings, finest, coarsest, n, quick):
    """σ12(γ) of the first packing, and the difference from the reference against Δγ."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    colours = {"path": "tab:red", "increment": "tab:blue"}
    first = packings[0]
    for r in first["runs"]:
        ax.plot(
            r["gamma"], r["sigma12"], color=colours[r["update"]],
            alpha=0.35 + 0.65 * finest / r["dgamma"],
            label=f"{r['update']} Δγ={r['dgamma']:g}",
        )  # fmt: skip
    ax.set_xlabel("γ")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    ax.set_ylabel("σ12")
    ax.set_title(f"{n} disks, seed {first['seed']}", fontsize=9)
    ax.legend(fontsize=6)
    for p, marker in zip(packings, "os^v", strict=False):
        for update in ("path", "increment"):
            pts = [
                (r["dgamma"], _worst(r))
                for r in p["runs"]
                if r["update"] == update and not (
                    update == "increment" and r["dgamma"] == finest
                )
            ]  # fmt: skip
            if pts:
                x, y = zip(*pts)
                bx.loglog(
                    x, np.maximum(y, 1e-9), marker + "-", color=colours[update],
                    label=f"{update}, seed {p['seed']}",
                )  # fmt: skip
    bx.set_xlabel("Δγ")
    bx.set_ylabel("rel. difference from the finest increment curve")
    bx.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    bx.grid(alpha=0.3, which="both")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(C.figure_path("bench_spring_update.png", quick), dpi=130)


if __name__ == "__main__":
    main()
