"""Iterations per increment of FIRE vs damped (Cundall) relaxation, and their stability.

For a jammed N = 256 bidisperse packing (radii 0.5/0.7, p = 100, k_n = 1e5,
k_t = k_n/2, mu = 0.5) under simple shear increments dgamma = 2e-4, tol 1e-4:

1. comparison: both methods at their default step (t_c/6), damping 0.7,
   over 50 increments: mean/median/max iterations per increment, wall time;
2. stability sweep: mean iterations per converged increment vs dt/dt_crit, and the
   deviation of the end point sigma12 from a tol = 1e-6 default-FIRE reference,
   dt_crit = critical_time_step(packing) = 2/omega_max, for FIRE
   (FireParams(dt_max_factor = f dt_crit / t_c, dt_start_factor 0.5)) and
   damped (DampedParams(dt_factor = f dt_crit / t_c)); a run stops at its
   first failed increment, whose status flags are recorded.  If FireParams
   has ``limit_dt`` (cap at the Gershgorin-bound step, on by default), FIRE
   is also swept with the cap off ("fire_unlimited").

Prints one JSON object; writes docs/figures/bench_methods.png (iterations vs
dt/dt_crit, failed runs marked; per-increment iterations at the default step).

    python bench/bench_methods.py            # ~30 s
    python bench/bench_methods.py --quick    # fewer increments/factors, max_iter 20000
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.relax import DampedParams, FireParams, relax  # noqa: E402
from micro_worker.dem.stability import critical_time_step  # noqa: E402

FACTORS = [0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.1, 1.5]
# FireParams.limit_dt (when present) caps dt_max at the Gershgorin-bound step;
# the sweep then also runs FIRE with the cap off ("fire_unlimited").
HAS_LIMIT = "limit_dt" in FireParams.__dataclass_fields__


def shear_run(state, p, increments):
    """Relax increments 1..increments; stop at the first failure."""
    iters, failed, dt_limit, sigma12 = [], None, None, None
    current = state
    t0 = time.perf_counter()
    for k in range(1, increments + 1):
        res = relax(current, C.shear_F(k), p)
        if dt_limit is None:
            dt_limit = getattr(res, "dt_limit", None)  # Gershgorin-bound step, newer API
        if not res.converged:
            failed = {
                "increment": k,
                "flags": res.flags,
                "status": res.status,
                "iterations": res.iterations,
                "unbalanced": res.unbalanced,
            }
            break
        current = res.state
        iters.append(res.iterations)
        sigma12 = float(res.sigma[0, 1])
    wall = time.perf_counter() - t0
    its = np.array(iters, float)
    return {
        "increments": len(iters),
        "failed": failed,
        "wall_s": wall,
        "dt_limit": dt_limit,
        "mean_iterations": its.mean() if len(its) else None,
        "median_iterations": float(np.median(its)) if len(its) else None,
        "max_iterations": its.max() if len(its) else None,
        "sigma12_final": sigma12,
        "iterations": iters,
    }


def plot(compare, sweep, dt_default, dt_cap, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    style = {"fire": ("o-", "C0"), "damped": ("s-", "C1"), "fire_unlimited": ("^--", "C2")}
    for method, runs in sweep.items():
        mark, color = style[method]
        ok = [r for r in runs if r["failed"] is None]
        ax.plot(
            [r["factor"] for r in ok],
            [r["mean_iterations"] for r in ok],
            mark,
            color=color,
            label=f"{method}",
        )
        for r in runs:
            if r["failed"] is None:
                continue
            y = r["mean_iterations"] or r["failed"]["iterations"]
            ax.plot(r["factor"], y, "x", color=color, ms=11, mew=2.5)
            ax.annotate(
                ",".join(r["failed"]["flags"]),
                (r["factor"], y),
                fontsize=7,
                color=color,
                xytext=(4, 4),
                textcoords="offset points",
            )
    ax.plot([], [], "kx", ms=9, mew=2, label="failed (first failed increment's flags)")
    ax.axvline(1.0, color="k", lw=0.8, ls=":")
    ax.axvline(dt_default, color="grey", lw=0.8, ls="--", label=r"default $t_c/6$")
    if dt_cap is not None and np.isfinite(dt_cap):
        ax.axvline(dt_cap, color="C0", lw=0.8, ls="-.", label=r"FIRE cap $2/\sqrt{\lambda_G}$")
    ax.set_yscale("log")
    ax.set_ylim(3, 3e6)
    ax.set_xlabel(r"$\Delta t / \Delta t_{crit}$  (FIRE: $\Delta t_{max}$)")
    ax.set_ylabel("mean iterations per increment")
    ax.set_title("stability sweep (N = 256, tol 1e-4)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    for method, run in compare.items():
        mark, color = style[method]
        bx.plot(
            np.arange(1, len(run["iterations"]) + 1),
            run["iterations"],
            mark[0] + "-",
            color=color,
            ms=3,
            lw=0.8,
            label=f"{method} (mean {run['mean_iterations']:.0f})",
        )
    bx.set_xlabel("increment (dgamma = 2e-4)")
    bx.set_ylabel("iterations")
    bx.set_title(r"default step $t_c/6$, damping 0.7")
    bx.set_yscale("log")
    bx.grid(alpha=0.3, which="both")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="few increments and factors, a few seconds"
    )
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args()
    n = 256
    compare_increments = 10 if args.quick else 50
    sweep_increments = 5 if args.quick else 20
    factors = [0.2, 0.5, 0.9, 1.5] if args.quick else FACTORS
    max_iter = 20_000 if args.quick else 100_000
    state, report = C.packing(n)
    base = C.params(tol=1e-4, max_iter=max_iter)
    tc = base.contact.contact_time()
    dt_crit = critical_time_step(state, base)
    relax(state, C.shear_F(1), base)  # warm-up (numba cache)
    relax(state, C.shear_F(1), base.with_(method="damped"))

    compare = {
        m: shear_run(
            state, base.with_(method=m, damped=DampedParams(damping=0.7)), compare_increments
        )
        for m in ("fire", "damped")
    }
    # reference end point of the sweep's path: default FIRE, tol 1e-6
    reference = shear_run(state, base.with_(tol=1e-6), sweep_increments)["sigma12_final"]
    sweep = {m: [] for m in ("fire", "damped") + (("fire_unlimited",) if HAS_LIMIT else ())}
    for f in factors:
        dt = f * dt_crit
        runs = {
            "fire": base.with_(
                method="fire", fire=FireParams(dt_max_factor=dt / tc, dt_start_factor=0.5)
            ),
            "damped": base.with_(
                method="damped", damped=DampedParams(dt_factor=dt / tc, damping=0.7)
            ),
        }
        if HAS_LIMIT:
            runs["fire_unlimited"] = base.with_(
                method="fire",
                fire=FireParams(dt_max_factor=dt / tc, dt_start_factor=0.5, limit_dt=False),
            )
        for method, p in runs.items():
            r = shear_run(state, p, sweep_increments)
            r["factor"] = f
            r["dt"] = dt
            if r["failed"] is None:
                # a transient beyond the limit slides contacts: the end point moves
                r["sigma12_rel_dev_from_reference"] = abs(r["sigma12_final"] - reference) / abs(
                    reference
                )
            sweep[method].append(r)
    dt_default = base.time_step() / dt_crit
    out = {
        "benchmark": "methods",
        "quick": args.quick,
        "n": n,
        "tol": base.tol,
        "dgamma": C.DGAMMA,
        "damping": 0.7,
        "max_iter": max_iter,
        "packing_fraction": report.packing_fraction,
        "contact_time": tc,
        "dt_crit": dt_crit,
        "dt_crit_over_tc": dt_crit / tc,
        "default_dt_over_dt_crit": dt_default,
        "sigma12_reference": reference,
        "fire_limit_dt_default": HAS_LIMIT and FireParams().limit_dt,
        "dt_limit_over_dt_crit": (compare["fire"]["dt_limit"] or np.nan) / dt_crit,
        "compare": {
            m: {k: v for k, v in r.items() if k != "iterations"} for m, r in compare.items()
        },
        "iteration_ratio_damped_over_fire": (compare["damped"]["mean_iterations"] or np.nan)
        / (compare["fire"]["mean_iterations"] or np.nan),
        "sweep": {
            m: [{k: v for k, v in r.items() if k != "iterations"} for r in runs]
            for m, runs in sweep.items()
        },
        "failed_runs": [
            {"method": m, "factor": r["factor"], **r["failed"]}
            for m, runs in sweep.items()
            for r in runs
            if r["failed"]
        ],
        "machine": C.machine(),
    }
    if not args.no_plot:
        fig = C.figure_path("bench_methods.png", args.quick)
        plot(compare, sweep, dt_default, out["dt_limit_over_dt_crit"], fig)
        out["figure"] = str(fig)
    C.emit(out)


if __name__ == "__main__":
    main()
