"""Reverse hybrid: FIRE from the fixed predictor to a loose tol T, then Newton (strict: stop at first
rise) on the backward-Euler residual; if Newton fails, FIRE (increment map) on from the best iterate.
usage: polish.py BC [SEED] [ASPECT] [NINC]"""
import os
import sys, time, json, numpy as np
BC = sys.argv[1]; SEED = int(sys.argv[2]) if len(sys.argv) > 2 else 3; ASPECT = float(sys.argv[3]) if len(sys.argv) > 3 else 1.0
NINC = int(sys.argv[4]) if len(sys.argv) > 4 else 20
sys.argv = ["x", BC, str(NINC), str(SEED), str(ASPECT), "6", "strict", "0", "fixed"]
import importlib.util
spec = importlib.util.spec_from_file_location("hy", os.path.join(os.path.dirname(os.path.abspath(__file__)), "hybrid.py")); hy = importlib.util.module_from_spec(spec); spec.loader.exec_module(hy)
from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.relax.driver import _relax_once
from micro_worker.dem.tangent import condense
from micro_worker.dem.relax.predictor import predicted_start
from micro_worker.dem.packing import generate_packing
from services.studies import frame_for
base = RelaxParams(contact=LinearCoulomb(mu=0.5))
pack = generate_packing(256, pressure=100.0, seed=SEED, aspect=ASPECT)[0]
state, frame, params, info = frame_for(pack, base, BC, 100.0)
c = relax(state, np.eye(2), params, frame=frame).state
pinc = params.with_(spring_update="increment")
rows = []
for k in range(1, NINC + 1):
    F = hy.shear(k * hy.DG)
    t = time.perf_counter(); fire = relax(c, F, params, frame=frame); t_fire = time.perf_counter() - t
    cond = condense(c, params, frame)
    be = hy.BE(c, F, params, frame)
    if cond.method == "sparse":
        xs, ths = predicted_start(c, F, cond, frame is None)
        xs, ths, _ = hy.fixed_predictor(c, F, cond, frame, xs, ths)
    else:
        from micro_worker.dem.relax.driver import polar_angle
        dF = F @ np.linalg.inv(c.F); xs = np.ascontiguousarray(c.positions @ dF.T); ths = np.array(c.rotations) + polar_angle(dF)
    ref_i = relax(c, F, params.with_(tol=1e-8, stress_tol=1e-8, spring_update="increment"), frame=frame)
    line = f"k={k:2d} FIRE {fire.iterations:5d} ({t_fire/fire.iterations*1e6:.0f}us/it)"
    row = dict(k=k, fire_it=fire.iterations, fire_us=t_fire / fire.iterations * 1e6)
    for label, pr in (("path", params), ("inc", pinc)):
        for T in (1e-2, 3e-3, 1e-3):
            loose = _relax_once(c, F, pr.with_(tol=T, stress_tol=1.0), frame, None, time.perf_counter(), start=(xs, ths))
            if not loose.converged:
                line += f" | {label}{T:g}: FIRE fail"; continue
            x = np.ascontiguousarray(loose.state.positions); th = np.array(loose.state.rotations)
            best, hist, changes, nit, why, times = hy.newton(be, x, th, params.tol, 6, 0.0)
            extra = 0
            if best["ub"] >= params.tol:
                ho = _relax_once(c, F, pinc, frame, None, time.perf_counter(), start=(best["x"], best["theta"]))
                extra = ho.iterations; P = ho.P
            else:
                P = best["P"]
            dP = np.linalg.norm(P - ref_i.P) / np.linalg.norm(ref_i.P)
            row[f"{label}{T:g}"] = dict(fire=loose.iterations, hist=hist, why=why, nit=nit, ho=extra, dP=dP)
            line += f" | {label}{T:g}: {loose.iterations:4d}+N{nit}{'*' if why == 'conv' else 'x'}+{extra} [{hist[0]:.0e}>{hist[-1]:.0e}] dP {dP:.0e}"
    print(line, flush=True)
    rows.append(row)
    if not fire.converged:
        break
    c = fire.state
json.dump(rows, open(f"polish_{BC}_s{SEED}_a{ASPECT}.json", "w"), default=float, indent=1)
