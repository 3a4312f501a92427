"""Wall and CPU time of a full ``fe2dem rve shear`` run, and the effect of the tolerance.

A jammed N = 256 bidisperse packing (radii 0.5/0.7, p = 100, k_n = 1e5, seed 0)
is written with ``save_packing_csv``; then

    fe2dem rve shear --packing FILE --json OUT --quiet --kn 1e5 --kt 5e4 --mu 0.5
                     --gamma 0.1 --steps 500 --tol TOL

runs as a child process (pinned with ``taskset -c 0`` when available), once
to warm numba's cache, then timed (wall clock, and user + system CPU of the
child from os.wait4) for tol = 1e-4 and 1e-5, plus tol = 1e-4 unpinned.
Reported: times, iterations, and the max |sigma12(1e-4) - sigma12(1e-5)|
relative to max |sigma12(1e-5)|, for gamma <= 0.004 and over the whole curve.

Prints one JSON object; writes docs/figures/bench_shear.png (sigma12 and
-sigma22 vs gamma for both tolerances).

    python bench/bench_shear.py            # ~15 s
    python bench/bench_shear.py --quick    # N = 64, gamma = 0.004 in 20 steps
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.packing import save_packing_csv  # noqa: E402

EARLY_GAMMA = 0.004


def fe2dem_command():
    exe = Path(sys.executable).with_name("fe2dem")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("fe2dem")
    return [found] if found else [sys.executable, "-m", "services.cli"]


def run_child(cmd):
    """Run cmd; return (exit code, wall s, user s, sys s, max RSS MB, stderr)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=C.ROOT, env=dict(os.environ)
    )
    stderr = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stderr.close()
    return {
        "exit_code": proc.returncode,
        "wall_s": wall,
        "user_s": usage.ru_utime,
        "sys_s": usage.ru_stime,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "max_rss_mb": usage.ru_maxrss / 1024.0,
        "stderr": stderr.strip()[-2000:],
    }


def shear(packing, out_json, tol, gamma, steps, pin):
    cmd = (
        (["taskset", "-c", "0"] if pin else [])
        + fe2dem_command()
        + [
            "rve",
            "shear",
            "--packing",
            str(packing),
            "--json",
            str(out_json),
            "--quiet",
            "--kn",
            repr(C.KN),
            "--kt",
            repr(C.KT),
            "--mu",
            repr(C.MU),
            "--gamma",
            repr(gamma),
            "--steps",
            str(steps),
            "--tol",
            repr(tol),
        ]
    )
    timing = run_child(cmd)
    data = json.loads(out_json.read_text()) if out_json.exists() else None
    summary = {"command": " ".join(cmd), "tol": tol, "pinned": pin, **timing}
    if data is not None:
        its = np.array(data["iterations"][1:], float)
        summary.update(
            {
                "status": data["status"],
                "message": data["message"],
                "increments": len(data["sigma"]) - 1,
                "run_path_wall_s": data["wall_s"],
                "mean_iterations": its.mean() if len(its) else None,
                "max_iterations": its.max() if len(its) else None,
                "total_iterations": its.sum(),
            }
        )
    return summary, data


def curve_difference(a, b):
    """Max |s12_a - s12_b| / max |s12_b| over the common increments (all, gamma <= 0.004)."""
    m = min(len(a["sigma"]), len(b["sigma"]))
    g = np.array(b["gamma"][:m])
    s_a = np.array(a["sigma"][:m])[:, 0, 1]
    s_b = np.array(b["sigma"][:m])[:, 0, 1]
    scale = np.abs(s_b).max()
    diff = np.abs(s_a - s_b) / scale
    early = g <= EARLY_GAMMA + 1e-12
    return {
        "compared_increments": m - 1,
        "max_abs_sigma12_ref": scale,
        "max_rel_diff_sigma12_all": diff.max(),
        "max_rel_diff_sigma12_early": diff[early].max(),
        "gamma_of_max_diff": g[int(np.argmax(diff))],
        "early_gamma": EARLY_GAMMA,
    }


def plot(curves, n, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (tol, data), ls in zip(curves.items(), ("-", "--")):
        g = np.array(data["gamma"])
        s = np.array(data["sigma"])
        ax.plot(g, s[:, 0, 1], ls, color="C0", label=rf"$\sigma_{{12}}$, tol {tol:g}")
        ax.plot(g, -s[:, 1, 1], ls, color="C1", label=rf"$-\sigma_{{22}}$, tol {tol:g}")
    ax.set_xlabel(r"$\gamma = F_{12}$")
    ax.set_ylabel("stress (force/length)")
    ax.set_title(f"fe2dem rve shear, N = {n}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 64, 20 increments")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args()
    n, steps = (64, 20) if args.quick else (256, 500)
    gamma = steps * C.DGAMMA
    pin = shutil.which("taskset") is not None
    state, report = C.packing(n)
    with tempfile.TemporaryDirectory(prefix="fe2dem-bench-") as tmp:
        tmp = Path(tmp)
        packing = tmp / "packing.csv"
        save_packing_csv(packing, state)
        warm, _ = shear(packing, tmp / "warm.json", 1e-4, 2 * C.DGAMMA, 2, pin)
        runs, curves = {}, {}
        for name, tol in (("tol_1e-4", 1e-4), ("tol_1e-5", 1e-5)):
            runs[name], curves[tol] = shear(packing, tmp / f"{name}.json", tol, gamma, steps, pin)
        # the machine's speed drifts: repeat the headline run, report best and median CPU
        repeats = [
            shear(packing, tmp / f"rep{k}.json", 1e-4, gamma, steps, pin)[0]["cpu_s"]
            for k in range(3)
        ]
        runs["tol_1e-4"]["cpu_s_repeats"] = [runs["tol_1e-4"]["cpu_s"], *repeats]
        runs["tol_1e-4"]["cpu_s_best"] = min(runs["tol_1e-4"]["cpu_s_repeats"])
        runs["tol_1e-4"]["cpu_s_median"] = float(np.median(runs["tol_1e-4"]["cpu_s_repeats"]))
    out = {
        "benchmark": "shear",
        "quick": args.quick,
        "n": n,
        "gamma": gamma,
        "steps": steps,
        "packing_fraction": report.packing_fraction,
        "packing_contacts": report.n_contacts,
        "taskset": pin,
        "warmup_wall_s": warm["wall_s"],
        "warmup_exit_code": warm["exit_code"],
        "runs": runs,
        "machine": C.machine(),
    }
    if all(c is not None and c["sigma"] for c in curves.values()):
        out["tolerance_effect"] = curve_difference(curves[1e-4], curves[1e-5])
        if not args.no_plot:
            fig = C.figure_path("bench_shear.png", args.quick)
            plot(curves, n, fig)
            out["figure"] = str(fig)
    C.emit(out)


if __name__ == "__main__":
    main()
