"""Mixed stress/strain control of the periodic cell on the laboratory paths (issue 14).

1. **Dense and loose biaxial compression.** Two 400-disk bidisperse packings (radii 0.5/0.7,
   k_n = 1e5, seed 5, p = 100): *dense* compressed frictionlessly, *loose* compressed with
   friction μ_g = 0.5 (``generate_packing(friction=...)``).  Both are run with the
   benchmark law (k_t = k_n/2, μ = 0.5) under drained biaxial compression: σ11 = −100
   held, F22 = 1 − ε_a to ε_a = 0.15 in 75 increments, F12 = 0.  Reported per packing: φ,
   the peak and critical-state values (:func:`characteristic_states`: the mean q/p over the
   last 5 % of axial strain, the dilatancy rate dε_v/dε_a there), the volumetric strain at
   the end, the largest stress error of any increment, outer iterations, re-anchorings, time.
2. **Constant pressure against constant volume in simple shear.** The jammed 256-disk packing
   of the benchmarks (seed 0, p = 100): F12 to γ = 0.1 in 100 increments, once with
   σ11 = σ22 = −100 held (``pressure_shear``), once at F = [[1, γ], [0, 1]] (constant
   volume, ``run_path``).  Reported: σ12/p over γ ∈ [0.02, 0.1] for both (mean, min, max)
   and the pressure of the constant-volume run.

3. **Packing fractions of the two preparations** over seeds 0–7 (400 disks, p = 100):
   frictionless and with μ_g = 0.5, and the generation time.

Prints one JSON object and writes docs/figures/bench_mixed_biaxial.png (q/p and ε_v against
ε_a, both packings) and docs/figures/bench_mixed_shear.png (σ12/p against γ, both controls).

    python bench/bench_mixed.py            # ~1 min on this machine
    python bench/bench_mixed.py --quick    # 100 disks, ε_a = 0.06, γ = 0.04 (figures to /tmp)
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.loading import run_path, simple_shear_path  # noqa: E402
from micro_worker.dem.mixed import (  # noqa: E402
    MixedParams,
    biaxial_compression,
    pressure_shear,
    run_mixed,
)
from micro_worker.dem.packing import generate_packing  # noqa: E402
from services.studies import characteristic_states  # noqa: E402

PRESSURE = 100.0


def biaxial(n, seed, friction, strain, steps):
    t0 = time.perf_counter()
    state, report = generate_packing(
        n, 0.5, 0.7, pressure=PRESSURE, seed=seed, kn=C.KN, friction=friction
    )
    gen_s = time.perf_counter() - t0
    res = run_mixed(state, biaxial_compression(PRESSURE, strain, steps), C.params(), MixedParams())
    ea = [1.0 - F[1][1] for F in res.F]
    chars = characteristic_states(ea, res.q_over_p, res.volumetric_strain, res.p)
    return {
        "particles": n,
        "seed": seed,
        "generation_friction": friction,
        "packing_fraction": report.packing_fraction,
        "generation_s": gen_s,
        "status": res.status,
        "message": res.message,
        "increments": len(res.F) - 1,
        "axial_strain": ea,
        "q_over_p": res.q_over_p,
        "volumetric_strain": res.volumetric_strain,
        "p": res.p,
        "coordination": res.coordination,
        "max_stress_error": max(res.stress_error),
        "mean_outer": float(np.mean(res.outer[1:])) if len(res.outer) > 1 else 0.0,
        "anchors": int(sum(res.anchors)),
        "max_anchor_error": max(res.anchor_error),
        "cutbacks": res.cutbacks,
        "wall_s": res.wall_s,
        **chars,
    }


def shear_pair(n, seed, gamma, steps):
    state, _ = generate_packing(n, 0.5, 0.7, pressure=PRESSURE, seed=seed, kn=C.KN)
    params = C.params()
    mixed = run_mixed(state, pressure_shear(PRESSURE, gamma, steps), params, MixedParams())
    volume = run_path(state, simple_shear_path(gamma, steps), params)
    out = {"particles": n, "seed": seed, "gamma_max": gamma, "steps": steps}
    for name, res in (("constant_pressure", mixed), ("constant_volume", volume)):
        g = np.array([F[0][1] for F in res.F])
        sig = np.array(res.sigma)
        p = -0.5 * (sig[:, 0, 0] + sig[:, 1, 1])
        ratio = sig[:, 0, 1] / p
        window = (g >= 0.2 * gamma - 1e-12) & (g <= gamma + 1e-12)
        out[name] = {
            "status": res.status,
            "message": res.message,
            "gamma": g.tolist(),
            "tau_over_p": ratio.tolist(),
            "p": p.tolist(),
            "window": [0.2 * gamma, gamma],
            "tau_over_p_mean": float(ratio[window].mean()) if window.any() else None,
            "tau_over_p_min": float(ratio[window].min()) if window.any() else None,
            "tau_over_p_max": float(ratio[window].max()) if window.any() else None,
            "wall_s": res.wall_s,
        }
    out["constant_pressure"]["max_stress_error"] = max(mixed.stress_error)
    out["constant_pressure"]["volumetric_strain_end"] = mixed.volumetric_strain[-1]
    return out


def generation_table(n, seeds):
    rows = []
    for seed in seeds:
        for friction in (0.0, 0.5):
            t0 = time.perf_counter()
            _, report = generate_packing(
                n, 0.5, 0.7, pressure=PRESSURE, seed=seed, kn=C.KN, friction=friction
            )
            rows.append(
                {
                    "seed": seed,
                    "generation_friction": friction,
                    "packing_fraction": report.packing_fraction,
                    "pressure": report.pressure,
                    "seconds": time.perf_counter() - t0,
                }
            )
    return rows


def plot(biax, shear, quick):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6, 6.5), sharex=True)
    for key, d in biax.items():
        ea = np.array(d["axial_strain"])
        (line,) = a1.plot(ea, d["q_over_p"], label=f"{key} (φ = {d['packing_fraction']:.3f})")
        a2.plot(ea, d["volumetric_strain"], color=line.get_color())
        pk = d["peak"]
        if pk is not None:
            a1.plot(pk["abscissa"], pk["q_over_p"], "v", color=line.get_color())
        cs = d["critical_state"]
        if cs is not None:
            a1.axhline(cs["q_over_p"], color=line.get_color(), ls=":", lw=0.8)
    a1.set_ylabel("q/p")
    a1.legend()
    a2.set_ylabel(r"$\varepsilon_v = \det F - 1$ (dilation > 0)")
    a2.set_xlabel(r"axial strain $\varepsilon_a = 1 - F_{22}$")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.set_title("drained biaxial, σ11 = −100 (▼ peak; dotted: critical state)", fontsize=10)
    fig.tight_layout()
    fig.savefig(C.figure_path("bench_mixed_biaxial.png", quick), dpi=130)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in ("constant_pressure", "constant_volume"):
        d = shear[name]
        ax.plot(d["gamma"], d["tau_over_p"], label=name.replace("_", " "))
    ax.axvspan(*shear["constant_pressure"]["window"], color="0.9", zorder=0)
    ax.set_xlabel(r"$\gamma = F_{12}$")
    ax.set_ylabel(r"$\sigma_{12} / p$")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(f"simple shear, {shear['particles']} disks")
    fig.tight_layout()
    fig.savefig(C.figure_path("bench_mixed_shear.png", quick), dpi=130)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        n, strain, steps, n_shear, gamma, shear_steps = 100, 0.06, 30, 64, 0.04, 40
    else:
        n, strain, steps, n_shear, gamma, shear_steps = 400, 0.15, 75, 256, 0.1, 100
    t0 = time.perf_counter()
    biax = {
        "dense": biaxial(n, 5, 0.0, strain, steps),
        "loose": biaxial(n, 5, 0.5, strain, steps),
    }
    shear = shear_pair(n_shear, 0, gamma, shear_steps)
    generation = generation_table(n, range(2 if args.quick else 8))
    plot(biax, shear, args.quick)
    out = {
        "bench": "mixed",
        "quick": args.quick,
        "machine": C.machine(),
        "biaxial": biax,
        "shear": shear,
        "generation": generation,
        "wall_s": time.perf_counter() - t0,
    }
    C.emit(out)


if __name__ == "__main__":
    main()
