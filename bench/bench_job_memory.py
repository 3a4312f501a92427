"""Peak memory of a job against its size: the constants of the REST service's memory bound.

Each run is its own process (``ru_maxrss`` is a peak): one load step of the biaxial example
(confined, the top pressed down) on n × n cells. Neo-Hookean meshes of two sizes give the bytes
per Gauss point (quad4, checked on tri3), RVE meshes of two sizes the bytes per Gauss point ×
particle (in process, ``--workers 0``: the server holds every committed and trial state).
Prints JSON (kept in docs/bench_job_memory.json); ``services.api.manager.BYTES_PER_ELEMENT``,
``BYTES_PER_POINT`` and ``BYTES_PER_PARTICLE`` come from it.

    python bench/bench_job_memory.py
"""

from __future__ import annotations

import json
import subprocess
import sys

from _common import ROOT

_RUN = r"""
import resource, sys, tempfile, pathlib, tomllib
from macro_server.job.schema import Job
from macro_server.job.runner import run_job
n, particles, element = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
d = tomllib.loads(open(sys.argv[4]).read())
d["mesh"].update(nx=n, ny=n, width=1.0, height=1.0, element=element)
d["mesh"]["pattern"] = "crossed" if element == "tri3" else "diagonal"
d["bc"]["displacement"][-1]["value"] = -0.0005
if particles == 0:
    d["material"] = {"type": "neo_hooke", "mu": 1e5, "lam": 1e5}
else:
    d["material"].update(particles=particles, imperfections=[])
d["solver"].update(steps=1)
d["name"] = "memory"
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
run_job(Job.model_validate(d), pathlib.Path(tempfile.mkdtemp()), workers=0, stop_after=1)
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) * 1024)
"""

POINTS_PER_CELL = {"quad4": 4, "tri3": 4}  # quad4: 1 element × 4 points; tri3 crossed: 4 × 1


def peak_growth(n: int, particles: int, element: str) -> int:
    """Bytes the peak RSS grew by while an n × n job ran (0 particles: neo-Hooke)."""
    out = subprocess.run(
        [sys.executable, "-c", _RUN, str(n), str(particles), element,
         str(ROOT / "examples" / "biaxial_small.toml")],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return int(out.stdout.split()[-1])


def slope(sizes, particles, element):
    a, b = (peak_growth(n, particles, element) for n in sizes)
    points = [POINTS_PER_CELL[element] * n * n for n in sizes]
    return {
        "cells": [n * n for n in sizes], "gauss_points": points, "peak_growth_bytes": [a, b],
        "bytes_per_point": (b - a) / (points[1] - points[0]),
    }  # fmt: skip


def main() -> None:
    rows = {
        "neo_hooke_quad4": slope((40, 120), 0, "quad4"),
        "neo_hooke_tri3": slope((40, 120), 0, "tri3"),
    }
    particles = 64
    rve = slope((1, 3), particles, "quad4")
    rve["particles"] = particles
    rve["bytes_per_point_particle"] = (
        rve["bytes_per_point"] - rows["neo_hooke_quad4"]["bytes_per_point"]
    ) / particles
    rows["rve_quad4"] = rve
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
