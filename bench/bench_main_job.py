"""The README's main job with the example's solver and with Newton, side by side in one run.

examples/biaxial_small.toml (128 RVEs of 64 disks, crossed triangles, confining pressure, the
weak cell, 4 % axial strain in 40 nominal steps) is run through the command the README gives,
``fe2dem run JOB --workers 2`` (a zenoh router in the process and two worker processes), once
per configuration of :data:`VARIANTS`:

* ``example`` — the file as it is (modified Newton with the step tangent from the FD RVE tangent,
  Anderson mixing of depth 5, the dynamic-relaxation fallback, rtol = utol = 1e-2);
* ``newton`` — Newton on the condensed RVE tangent with its secant correction, no line search,
  at most 40 iterations, the dynamic-relaxation fallback (5000), rtol = utol = 1e-2;
* ``newton_mn`` — the same Newton with at most 12 iterations, then modified Newton with the
  step tangent and Anderson mixing, then dynamic relaxation (300 iterations each);
* ``newton_increment`` — Newton on the condensed tangent without the secant, with the
  backtracking line search, the RVEs' tangential springs updated per increment
  (``material.spring_update = "increment"``: the condensed tangent is then the derivative of
  the RVE map), the dynamic-relaxation fallback, rtol = utol = 1e-2.

Prints one JSON object (wall time, RVE relaxations, iterations and material calls per step,
the top reaction along the path) and writes docs/figures/bench_main_job.png (the
load–displacement curves).

    python bench/bench_main_job.py
    python bench/bench_main_job.py --only example newton
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import _common as C

NEWTON = {"method": "newton", "line_search": "none", "max_iter": 40, "fallback_max_iter": 5000}
VARIANTS = {
    "example": ({}, {}),
    "newton": (
        {**NEWTON, "fallback": "dynamic_relaxation", "rtol": 1e-2, "utol": 1e-2},
        {"tangent": "condensed"},
    ),
    "newton_mn": (
        {
            **NEWTON,
            "max_iter": 12,
            "fallback": "modified_newton",
            "fallback_max_iter": 300,
            "anderson": 5,
            "rtol": 1e-2,
            "utol": 1e-2,
        },
        {"tangent": "condensed"},
    ),
    "newton_increment": (
        {
            **NEWTON,
            "line_search": "backtracking",
            "secant": "none",
            "fallback": "dynamic_relaxation",
            "rtol": 1e-2,
            "utol": 1e-2,
        },
        {"tangent": "condensed", "spring_update": "increment"},
    ),
}
"""Solver and material overrides of the example, per configuration."""


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    return repr(value)


def _write_toml(data: dict, path: Path) -> None:
    """A TOML writer for the job's shape (tables of scalars and arrays of tables)."""
    lines = []
    for key, value in data.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in data.items():
        if isinstance(value, dict):
            scalars = {k: v for k, v in value.items() if not _is_table_list(v)}
            lines.append(f"\n[{key}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
            for k, v in value.items():
                if _is_table_list(v):
                    for item in v:
                        lines.append(f"\n[[{key}.{k}]]")
                        lines += [f"{a} = {_toml_value(b)}" for a, b in item.items()]
    path.write_text("\n".join(lines) + "\n")


def _is_table_list(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def run(tag: str, job: dict, folder: Path) -> dict:
    path = folder / f"{tag}.toml"
    out = folder / tag
    job = {**job, "output": {**job.get("output", {}), "folder": str(out), "figures": False}}
    _write_toml(job, path)
    fe2dem = Path(sys.executable).with_name("fe2dem")
    t0 = time.perf_counter()
    proc = subprocess.run(
        [str(fe2dem), "run", str(path), "--workers", "2", "--quiet"],
        capture_output=True,
        text=True,
        env={**os.environ, "NUMBA_NUM_THREADS": "1"},
    )
    wall = time.perf_counter() - t0
    result = json.loads((out / "result.json").read_text())
    steps = result["steps"][1:]
    return {
        "tag": tag,
        "exit": proc.returncode,
        "status": result["status"],
        "message": result["message"],
        "criteria": result.get("criteria"),
        "wall_s": wall,
        "steps": len(steps),
        "rve_solves": int(sum(s["rve_solves"] for s in result["steps"])),
        "iterations": [s["iterations"] for s in steps],
        "mean_iterations": sum(s["iterations"] for s in steps) / max(len(steps), 1),
        "material_evaluations": [s.get("material_evaluations") for s in steps],
        "attempts": [s["attempts"] for s in steps],
        "load": [s["load"] for s in result["steps"]],
        "top_reaction": [s["reactions"]["top"][1] for s in result["steps"]],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", choices=sorted(VARIANTS))
    args = ap.parse_args()
    example = tomllib.loads((C.ROOT / "examples" / "biaxial_small.toml").read_text())
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for tag, (solver, material) in VARIANTS.items():
            if args.only and tag not in args.only:
                continue
            job = {
                **example,
                "solver": {**example["solver"], **solver},
                "material": {**example["material"], **material},
            }
            runs.append(run(tag, job, Path(tmp)))
    base = next((r for r in runs if r["tag"] == "example"), None)
    ratios = {
        f"{r['tag']}_over_example": {
            "wall": r["wall_s"] / base["wall_s"],
            "rve_solves": r["rve_solves"] / base["rve_solves"],
        }
        for r in runs
        if base is not None and r is not base
    }
    # a subset of the variants gets its own figure (the documented one shows them side by side)
    fig = C.figure_path(
        "bench_main_job" + ("_" + "_".join(args.only) if args.only else "") + ".png"
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.figure(figsize=(5, 3.5))
    for r in runs:
        strain = [4.0 * lam for lam in r["load"]]
        plt.plot(strain, [-t for t in r["top_reaction"]], marker=".", label=r["tag"])
    plt.xlabel("axial strain [%]")
    plt.ylabel("top reaction")
    plt.legend()
    plt.tight_layout()
    plt.savefig(fig, dpi=120)
    C.emit({"benchmark": "main_job", "machine": C.machine(), "runs": runs, "ratios": ratios})


if __name__ == "__main__":
    main()
