"""Does S fail where a solution exists?  The bounds study (periodic, D, P, S) over seeds.

For each seed of ``--seeds`` (default 0-19) a jammed packing of 256 ellipses a/b = 1.5 is
generated exactly as ``fe2dem rve bounds --particles 256 --shape ellipse --aspect 1.5
--seed SEED`` generates it (the script builds the ``rve bounds`` arguments with the CLI's own
parser and set-up, so every default — radii 0.5/0.7, p = 100, k_n = 1e5, k_t = k_n/2,
mu = 0.5, tol 1e-4, max_iter 100000, 4 cut-backs — is the command's) and sheared to
F12 = ``--gamma`` (0.05) in ``--steps`` (100) increments under the periodic cell and the
boundary-frame constraints D, P, S at eps_f = 100 k_n (services.studies.bounds_study, no
eps_f study), with ``--preconditioner`` (default "stiffness"; "penalty" for the old
fictitious mass).

Per seed and constraint: completed (reached F12 = gamma) or the increment where it stopped,
the failure's flags and message, the cut-backs (halvings of failing increments) and the
increments that needed them, the small-strain stiffness Delta sigma12 / Delta F12 of the
first increment, the mean FIRE iterations per increment (over the converged increments,
cut-back attempts included), the wall time. Per seed: D >= P >= S in the small-strain
stiffness (when all three have a first increment).  The JSON is rewritten after every seed
(``--out``), so an interrupted run keeps what finished.

Prints one JSON object; writes docs/figures/bench_bounds_seeds.png (penalty:
bench_bounds_seeds_penalty.png): per seed the stiffnesses of D, P, S normalized by the
periodic one, failed runs marked.  Runs with fewer than 100 steps write their figure to the
temp dir instead.

    python bench/bench_bounds_seeds.py --out docs/bench_bounds_seeds.json     # ~30 min
    python bench/bench_bounds_seeds.py --seeds 11,0-3 --preconditioner penalty \\
        --out docs/bench_bounds_seeds_penalty.json                              # slow
    python bench/bench_bounds_seeds.py --seeds 0 --steps 10                   # quick check
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.frame import FrameError  # noqa: E402
from services.cli import build_parser  # noqa: E402
from services.cli.rve import _setup  # noqa: E402
from services.studies import BOUNDARY_CONDITIONS, FRAME_CONSTRAINTS, bounds_study  # noqa: E402

N = 256
ASPECT = 1.5
EPS_F = 100.0
FLAGS_RE = re.compile(r"did not converge: (.*?) after (\d+) iterations")


def seed_list(text: str) -> list[int]:
    """'0-19' / '11,0-3' / '5' -> seeds, in the order given (duplicates dropped)."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        for s in range(int(lo), int(hi or lo) + 1):
            if s not in out:
                out.append(s)
    if not out:
        raise argparse.ArgumentTypeError(f"no seeds in {text!r}")
    return out


def cli_args(seed, gamma, steps, preconditioner):
    """The parsed arguments of ``fe2dem rve bounds`` for this run."""
    return build_parser().parse_args(
        [
            "rve",
            "bounds",
            "--particles",
            str(N),
            "--shape",
            "ellipse",
            "--aspect",
            str(ASPECT),
            "--seed",
            str(seed),
            "--gamma",
            repr(gamma),
            "--steps",
            str(steps),
            "--eps-f",
            repr(EPS_F),
            "--eps-study",
            "",
            "--preconditioner",
            preconditioner,
            "--out",
            tempfile.gettempdir(),
            "--quiet",
        ]
    )


def record(data, gamma):
    """The per-constraint summary of one bounds_study run (an ``rve shear`` JSON dict)."""
    g = data["gamma"]
    sigma = data["sigma"]
    its = data["iterations"][1:]  # entry 0: the initial state at F = I
    substeps = data["substeps"][1:]
    completed = data["status"] == "done" and bool(g) and abs(g[-1] - gamma) <= 1e-9 * abs(gamma)
    stiffness = None
    if len(sigma) >= 2 and g[1] != g[0]:
        stiffness = (sigma[1][0][1] - sigma[0][0][1]) / (g[1] - g[0])
    out = {
        "completed": completed,
        "status": data["status"],
        "increments_done": len(sigma) - 1,
        "F12_reached": g[-1] if g else 0.0,
        "stiffness": stiffness,
        "mean_iterations": float(np.mean(its)) if its else None,
        "max_iterations": int(max(its)) if its else None,
        "total_iterations": int(sum(data["iterations"])),
        "cutbacks": data["cutbacks"],
        "cutback_increments": [k + 1 for k, s in enumerate(substeps) if s > 1],
        "wall_s": data["wall_s"],
        "sigma12_final": sigma[-1][0][1] if sigma else None,
        "frame": data["frame"],
    }
    if not completed:
        m = FLAGS_RE.search(data["message"])
        out["stopped_at_increment"] = len(sigma)  # the first increment not converged
        out["flags"] = [f.strip() for f in m.group(1).split(",")] if m else []
        out["last_attempt_iterations"] = int(m.group(2)) if m else None
        out["message"] = data["message"]
    return out


def run_seed(seed, gamma, steps, preconditioner, log):
    args = cli_args(seed, gamma, steps, preconditioner)
    t0 = time.perf_counter()
    try:
        params, path, state, origin = _setup(args)
    except RuntimeError as exc:
        return {"seed": seed, "error": f"packing: {exc}"}
    t_pack = time.perf_counter() - t0
    log(f"seed {seed}: {origin} ({t_pack:.1f} s)")
    try:
        runs = bounds_study(state, path, params, args.eps_f, (), args.cutbacks, log=log)
    except FrameError as exc:
        return {"seed": seed, "packing": origin, "error": f"frame: {exc}"}
    rec = {bc: record(runs[bc], gamma) for bc in BOUNDARY_CONDITIONS}
    k = {bc: rec[bc]["stiffness"] for bc in BOUNDARY_CONDITIONS}
    ordered = None
    if all(k[bc] is not None for bc in FRAME_CONSTRAINTS):
        ordered = bool(k["D"] >= k["P"] >= k["S"])
    normalized = {
        bc: (k[bc] / k["periodic"] if k[bc] is not None and k["periodic"] else None)
        for bc in FRAME_CONSTRAINTS
    }
    return {
        "seed": seed,
        "packing": origin,
        "packing_s": t_pack,
        "runs": rec,
        "D_ge_P_ge_S": ordered,
        "stiffness_over_periodic": normalized,
        "all_completed": all(r["completed"] for r in rec.values()),
        "wall_s": time.perf_counter() - t0,
    }


def totals(seeds_out):
    ok = [s for s in seeds_out if "runs" in s]
    out = {
        "seeds": len(seeds_out),
        "seeds_with_runs": len(ok),
        "seeds_all_completed": sum(s["all_completed"] for s in ok),
        "D_ge_P_ge_S": sum(s["D_ge_P_ge_S"] is True for s in ok),
        "D_ge_P_ge_S_violated": [s["seed"] for s in ok if s["D_ge_P_ge_S"] is False],
        "wall_s": sum(s["wall_s"] for s in seeds_out if "wall_s" in s),
    }
    for bc in BOUNDARY_CONDITIONS:
        runs = [s["runs"][bc] for s in ok]
        its = [r["mean_iterations"] for r in runs if r["mean_iterations"] is not None]
        out[bc] = {
            "completed": sum(r["completed"] for r in runs),
            "failed_seeds": [s["seed"] for s in ok if not s["runs"][bc]["completed"]],
            "cutbacks": sum(r["cutbacks"] for r in runs),
            "mean_iterations": float(np.mean(its)) if its else None,
            "wall_s": sum(r["wall_s"] for r in runs),
        }
    for bc in FRAME_CONSTRAINTS:
        ratio = [s["stiffness_over_periodic"][bc] for s in ok]
        ratio = [r for r in ratio if r is not None]
        out[bc]["stiffness_over_periodic_mean"] = float(np.mean(ratio)) if ratio else None
    return out


def plot(seeds_out, preconditioner, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [s for s in seeds_out if "runs" in s]
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(ok) + 2), 4))
    style = {"D": ("v", "C3"), "P": ("o", "C0"), "S": ("^", "C2")}
    x = np.arange(len(ok))
    for bc, (mark, color) in style.items():
        y = [s["stiffness_over_periodic"][bc] for s in ok]
        y = np.array([np.nan if v is None else v for v in y], float)
        ax.plot(x, y, mark, color=color, ls="none", label=bc)
        for xi, s in zip(x, ok):
            r = s["runs"][bc]
            if r["completed"]:
                continue
            yi = s["stiffness_over_periodic"][bc]
            yi = 1.0 if yi is None else yi
            ax.plot(xi, yi, "x", color=color, ms=11, mew=2.2)
            ax.annotate(
                f"{bc}@{r['stopped_at_increment']}",
                (xi, yi),
                fontsize=7,
                color=color,
                xytext=(4, -10 if bc == "S" else 4),
                textcoords="offset points",
            )
    for xi, s in zip(x, ok):
        if s["D_ge_P_ge_S"] is False:
            ax.axvspan(xi - 0.4, xi + 0.4, color="orange", alpha=0.25, lw=0)
        if s["runs"]["periodic"]["completed"] is False:
            ax.annotate("periodic failed", (xi, 1.0), fontsize=7, rotation=90)
    ax.plot([], [], "kx", ms=9, mew=2, label="failed before F12 = end (@ increment)")
    ax.fill_between([], [], color="orange", alpha=0.25, label="D ≥ P ≥ S violated")
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xticks(x, [str(s["seed"]) for s in ok])
    ax.set_xlabel("seed")
    ax.set_ylabel(r"first-increment $\Delta\sigma_{12}/\Delta F_{12}$ / periodic")
    ax.set_title(
        f"{N} ellipses a/b = {ASPECT:g}, eps_f = {EPS_F:g} k_n, preconditioner {preconditioner}"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=5, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=seed_list, default=list(range(20)), help="e.g. 0-19, 11,0-3")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--gamma", type=float, default=0.05)
    ap.add_argument("--preconditioner", choices=("stiffness", "penalty"), default="stiffness")
    ap.add_argument("--out", type=Path, help="also write the JSON here (after every seed)")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args()
    quick = args.steps < 100
    suffix = "" if args.preconditioner == "stiffness" else f"_{args.preconditioner}"
    fig = C.figure_path(f"bench_bounds_seeds{suffix}.png", quick=quick)

    def log(line):
        print(f"[{time.strftime('%H:%M:%S')}] {line}", file=sys.stderr, flush=True)

    result = {
        "benchmark": "bounds_seeds",
        "n": N,
        "shape": "ellipse",
        "aspect": ASPECT,
        "gamma": args.gamma,
        "steps": args.steps,
        "eps_f": EPS_F,
        "preconditioner": args.preconditioner,
        "command": "fe2dem rve bounds --particles 256 --shape ellipse --aspect 1.5 "
        f"--seed SEED --gamma {args.gamma:g} --steps {args.steps} --eps-f {EPS_F:g} "
        f"--eps-study '' --preconditioner {args.preconditioner}",
        "machine": C.machine(),
        "seeds": [],
    }
    for seed in args.seeds:
        result["seeds"].append(run_seed(seed, args.gamma, args.steps, args.preconditioner, log))
        result["totals"] = totals(result["seeds"])
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(C._clean(result), indent=1, allow_nan=False) + "\n")
        if not args.no_plot:
            plot(result["seeds"], args.preconditioner, fig)
    result["figure"] = str(fig) if not args.no_plot else None
    if args.out:
        args.out.write_text(json.dumps(C._clean(result), indent=1, allow_nan=False) + "\n")
    C.emit(result)


if __name__ == "__main__":
    main()
