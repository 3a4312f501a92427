"""Time per increment on the boundary frames: the stiffness preconditioner against the penalty mass.

Packings: 256 disks (generate_packing seed 3) and 256 ellipses of aspect 1.5 (seed 11), both at
p = 100 with radii 0.5/0.7, k_n = 1e5, k_t = k_n/2, μ = 0.5. Each runs 20 simple-shear
increments Δγ = 2e-4 (to γ = 0.004) at tol 1e-4, with the springs updated per iteration ("path",
the default) or per increment (``--spring-update increment``, the backward-Euler map).

Every combination below is timed side by side in this one run:
- the constraints D, P, S at ε_f = 10, 100, 1000 k_n;
- RelaxParams.preconditioner "penalty" (the mass M = I + K_pen/c) and "stiffness" (the factored
  contact-network stiffness, micro_worker/dem/relax/precondition.py);
- the periodic cell with unit masses (the default) and with "stiffness".

Each combination runs its own chain of increments from the same relaxed start, and a chain
stops at its first failure, whose flags are recorded. Per chain it reports:
- the mean wall time and iterations per increment;
- the ratio of the time to the periodic cell's;
- σ12 along the path, and the largest deviation of the "stiffness" curve from the "penalty"
  curve of the same constraint, relative to that curve's largest |σ12|.

Two more studies on the disks: the shift δ (``precon_shift``) on P at ε_f = 100 k_n, and the
periodic cell with "stiffness" at tol 1e-6 against the default at tol 1e-4.

Prints one JSON object and writes docs/figures/bench_frames.png (``--out-figure``).

    python bench/bench_frames.py > docs/bench_frames.json                  # ~15 min
    # the backward-Euler map, without the δ and tol studies (--shifts with no value):
    python bench/bench_frames.py --spring-update increment --shifts
        --out-figure bench_frames_increment.png > docs/bench_frames_increment.json
    python bench/bench_frames.py --quick       # 5 increments, ε_f = 100 only
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.packing import generate_packing  # noqa: E402
from micro_worker.dem.relax import relax  # noqa: E402
from services.studies import frame_for  # noqa: E402

SHAPES = {"disks": (3, 1.0), "ellipses": (11, 1.5)}
PRECONDITIONERS = ("penalty", "stiffness")


def chain(state, frame, params, increments):
    """Relax increments 1..increments from ``state``; stop at the first failure."""
    times, iterations, sigma12 = [], [], []
    failed = None
    current = state
    for k in range(1, increments + 1):
        t = time.perf_counter()
        res = relax(current, C.shear_F(k), params, frame=frame)
        elapsed = time.perf_counter() - t
        if not res.converged:
            failed = {"increment": k, "flags": res.flags, "iterations": res.iterations}
            break
        times.append(elapsed)
        iterations.append(res.iterations)
        sigma12.append(float(res.sigma[0, 1]))
        current = res.state
    return {
        "increments": len(times),
        "mean_ms": 1e3 * float(np.mean(times)) if times else None,
        "mean_iterations": float(np.mean(iterations)) if iterations else None,
        "max_iterations": int(max(iterations)) if iterations else None,
        "iterations": iterations,
        "sigma12": sigma12,
        "failed": failed,
    }


def curve_deviation(test, reference):
    """max_k |σ12_k − σ12_k^ref| / max_k |σ12_k^ref| over the increments both converged."""
    k = min(len(test), len(reference))
    if k == 0:
        return None
    a, b = np.array(test[:k]), np.array(reference[:k])
    return float(np.abs(a - b).max() / np.abs(b).max())


def run_shape(shape, increments, eps_values, shifts, spring_update, log):
    seed, aspect = SHAPES[shape]
    t = time.perf_counter()
    pack = generate_packing(256, 0.5, 0.7, pressure=100.0, seed=seed, kn=C.KN, aspect=aspect)[0]
    log(f"# {shape}: packing seed {seed} aspect {aspect} in {time.perf_counter() - t:.0f} s")
    base = C.params(spring_update=spring_update)
    out = {"seed": seed, "aspect": aspect, "chains": {}}
    cases = [("periodic", None)] + [(bc, eps) for bc in ("D", "P", "S") for eps in eps_values]
    for bc, eps in cases:
        state, frame, params, _ = frame_for(pack, base, bc, 100.0 if eps is None else eps)
        start = relax(state, np.eye(2), params, frame=frame)
        if not start.converged:
            out["chains"][f"{bc}/{eps}"] = {"start_failed": start.flags}
            continue
        for name in PRECONDITIONERS:
            p = params.with_(preconditioner=name)
            relax(start.state, C.shear_F(1), p, frame=frame)  # compiled before it is timed
            result = chain(start.state, frame, p, increments)
            key = f"{bc}/{eps}/{name}"
            out["chains"][key] = result
            log(
                f"{shape:8s} {key:20s} {result['mean_ms'] or float('nan'):8.1f} ms "
                f"{result['mean_iterations'] or float('nan'):7.0f} it "
                f"{result['increments']:3d} inc"
                + (f" FAILED {result['failed']}" if result["failed"] else "")
            )
    if shape == "disks" and shifts:
        state, frame, params, _ = frame_for(pack, base, "P", 100.0)
        start = relax(state, np.eye(2), params, frame=frame)
        for shift in shifts:
            p = params.with_(preconditioner="stiffness", precon_shift=shift)
            result = chain(start.state, frame, p, increments)
            out["chains"][f"P/100.0/stiffness_shift_{shift:g}"] = result
            log(f"{shape:8s} P/100 shift {shift:g}: {result['mean_iterations']} it")
        tight = base.with_(tol=1e-6, stress_tol=1e-6)
        start = relax(pack, np.eye(2), tight)
        for name in PRECONDITIONERS:
            p = tight.with_(preconditioner=name)
            relax(start.state, C.shear_F(1), p)
            result = chain(start.state, None, p, increments)
            out["chains"][f"periodic/tol1e-6/{name}"] = result
            log(f"{shape:8s} periodic tol 1e-6 {name}: {result['mean_ms']:.1f} ms")
    reference = out["chains"]["periodic/None/penalty"]["mean_ms"]
    for key, result in out["chains"].items():
        if result.get("mean_ms") is not None:
            result["ratio_to_periodic"] = result["mean_ms"] / reference
        bc, eps, name = key.split("/")
        if name == "stiffness" and f"{bc}/{eps}/penalty" in out["chains"]:
            result["deviation_from_penalty"] = curve_deviation(
                result["sigma12"], out["chains"][f"{bc}/{eps}/penalty"]["sigma12"]
            )
    return out


def _label(key):
    """A bar's tick: 'P/100.0' → 'P' over '100', 'periodic/tol1e-6' → 'periodic' over 'tol 1e-6'."""
    bc, rest = key.split("/")
    if rest == "None":
        return bc
    if rest.startswith("tol"):
        return f"{bc}\ntol {rest[3:]}"
    return f"{bc}\n{float(rest):g}"


def figure(results, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(7.5 * len(results), 4.4), squeeze=False)
    for ax, (shape, res) in zip(axes[0], results.items(), strict=True):
        keys = sorted({k.rsplit("/", 1)[0] for k in res["chains"] if k.endswith("/penalty")})
        keys.sort(key=lambda k: (k != "periodic/None", k))
        pos = np.arange(len(keys))
        for offset, name, colour in ((-0.2, "penalty", "tab:grey"), (0.2, "stiffness", "tab:blue")):
            chains = [res["chains"].get(f"{k}/{name}", {}) for k in keys]
            values = [c.get("ratio_to_periodic") for c in chains]
            heights = [v if v is not None else 0.0 for v in values]
            failed = [bool(c.get("failed")) for c in chains]
            bars = ax.bar(
                pos + offset, heights, 0.4, color=colour, label=f"preconditioner = {name}"
            )
            for bar, c, bad in zip(bars, chains, failed, strict=True):
                if bad:  # the mean of the increments before the failure
                    bar.set_hatch("//")
                    bar.set_edgecolor("tab:red")
                    ax.text(
                        bar.get_x() + bar.get_width() / 2, max(bar.get_height(), 1.0),
                        f"failed at {c['failed']['increment']}", rotation=90, ha="center",
                        va="bottom", fontsize=6, color="tab:red",
                    )  # fmt: skip
        ax.axhline(3.0, color="tab:red", lw=0.8, ls="--", label="3 × periodic")
        ax.set_xticks(pos, [_label(k) for k in keys], fontsize=7)
        ax.set_xlabel("constraint and ε_f / k_n", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel("time per increment / periodic cell (penalty)")
        ax.set_title(f"256 {shape}, seed {res['seed']}: {title}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 increments, ε_f = 100 only")
    ap.add_argument("--shapes", nargs="+", choices=list(SHAPES), default=list(SHAPES))
    ap.add_argument("--spring-update", choices=["path", "increment"], default="path")
    ap.add_argument("--out-figure", default="bench_frames.png", help="file name under docs/figures")
    ap.add_argument(
        "--shifts", type=float, nargs="*", default=[1e-3, 1e-2, 3e-2, 1e-1],
        help="the δ study on the disks' P frame (none: skip it and the tol-1e-6 study)",
    )  # fmt: skip
    ap.add_argument("--plot", metavar="JSON", help="only draw the figure of a saved run")
    args = ap.parse_args()
    if args.plot:
        saved = json.loads(Path(args.plot).read_text())
        springs = saved.get("spring_update", "path")
        springs = "springs per iteration" if springs == "path" else "springs per increment"
        title = f"{saved['increments']} increments Δγ = 2e-4, tol 1e-4, {springs}"
        figure(saved["results"], C.FIGURES / args.out_figure, title)
        return
    increments = 5 if args.quick else 20
    eps_values = (100.0,) if args.quick else (10.0, 100.0, 1000.0)
    t0 = time.perf_counter()
    results = {
        shape: run_shape(
            shape,
            increments,
            eps_values,
            args.shifts,
            args.spring_update,
            lambda s: print(s, flush=True, file=C.sys.stderr),
        )  # fmt: skip
        for shape in args.shapes
    }
    C.FIGURES.mkdir(parents=True, exist_ok=True)
    springs = "springs per iteration" if args.spring_update == "path" else "springs per increment"
    title = f"{increments} increments Δγ = 2e-4, tol 1e-4, {springs}"
    figure(results, C.FIGURES / args.out_figure, title)
    C.emit(
        {
            "benchmark": "bench_frames",
            "increments": increments,
            "dgamma": C.DGAMMA,
            "tol": C.params().tol,
            "spring_update": args.spring_update,
            "results": results,
            "wall_s": time.perf_counter() - t0,
            "machine": C.machine(),
        }
    )


if __name__ == "__main__":
    main()
