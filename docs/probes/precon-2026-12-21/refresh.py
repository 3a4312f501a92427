"""Probe (session 11): iterations per increment of the stiffness preconditioner for a shift δ
and a refresh window (driver.REFRESH_WINDOW; 0: never refactor), one chain per δ.

usage: python refresh.py BC SEED ASPECT SHIFTS [INCREMENTS] [WINDOW] [path|increment]
e.g.   python refresh.py P 3 1.0 1e-2,3e-2 20 50 increment
256 particles (generate_packing(256, 0.5, 0.7, pressure=100, seed=SEED, aspect=ASPECT)), ε_f = 100 k_n,
Δγ = 2e-4, tol 1e-4, springs per iteration (the default) or per increment.
"""
import sys, time
import numpy as np
from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.relax import driver
from services.studies import frame_for

BC = sys.argv[1]; SEED = int(sys.argv[2]); ASPECT = float(sys.argv[3])
shifts = [float(v) for v in sys.argv[4].split(",")]
NINC = int(sys.argv[5]) if len(sys.argv) > 5 else 20
if len(sys.argv) > 6:
    driver.REFRESH_WINDOW = int(sys.argv[6])
SPRINGS = sys.argv[7] if len(sys.argv) > 7 else "path"
base = RelaxParams(contact=LinearCoulomb(mu=0.5), spring_update=SPRINGS)
pack = generate_packing(256, 0.5, 0.7, pressure=100.0, seed=SEED, aspect=ASPECT)[0]
if BC == "periodic":
    state, frame, params = pack, None, base
else:
    state, frame, params, info = frame_for(pack, base, BC, 100.0)
st0 = relax(state, np.eye(2), params, frame=frame).state
for shift in shifts:
    p = params.with_(preconditioner="stiffness", precon_shift=shift)
    st = st0; its = []; t = time.perf_counter()
    for k in range(1, NINC + 1):
        r = relax(st, np.array([[1, k * 2e-4], [0, 1.0]]), p, frame=frame)
        if not r.converged:
            its.append(-1); print(r.flags, r.iterations, r.unbalanced); break
        its.append(r.iterations); st = r.state
    print(f"window {driver.REFRESH_WINDOW} shift {shift:g}: mean {np.mean(its):.0f} it, "
          f"{(time.perf_counter() - t) / len(its) * 1e3:.1f} ms; {its}", flush=True)
