"""Probe (session 11): the constant-pressure shear of tests/micro/test_mixed_frames.py (64 disks,
seed 1, p = 100, F12 to 0.01 in 5 increments, tol 1e-5, fallback damped) on D, P, S with the
penalty mass and the stiffness preconditioner: Δσ12 per increment.

usage (from the repository root): python docs/probes/precon-2026-12-21/mixed_compare.py [path|increment]
"""
import sys

import numpy as np

sys.path.insert(0, "tests")
sys.path.insert(0, "tests/micro")
import test_mixed_frames as T  # noqa: E402

from micro_worker.dem.frame import build_frame  # noqa: E402
from micro_worker.dem.mixed import run_mixed  # noqa: E402
from micro_worker.dem.packing import generate_packing  # noqa: E402

SPRINGS = sys.argv[1] if len(sys.argv) > 1 else "path"
state, report = generate_packing(64, seed=1, pressure=100.0)
framed, frame = build_frame(state)
control = T.pressure_shear(100.0, 0.01, 5)
for pre in ("penalty", "stiffness"):
    out = {}
    for bc in ("D", "P", "S"):
        params = T._granular().with_(preconditioner=pre, spring_update=SPRINGS)
        r = run_mixed(framed, control, T.on_frame(params, bc), frame=frame)
        out[bc] = np.array(r.sigma)[1:, 0, 1] - r.sigma[0][0][1]
    print(SPRINGS, pre, {k: np.round(v, 2).tolist() for k, v in out.items()}, flush=True)
