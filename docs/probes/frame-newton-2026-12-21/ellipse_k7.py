"""Ellipses a/b=1.5, S, seed 11: chain with relax(predictor=) to k=6, then at k=7 (where FIRE,
predictor-FIRE and the strict hybrid all fail) try longer Newton variants on the BE residual."""
import os
import sys, time, numpy as np
sys.argv = ["x", "S", "7", "11", "1.5", "30", "lm", "0.1", "fixed"]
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
pack = generate_packing(256, pressure=100.0, seed=11, aspect=1.5)[0]
state, frame, params, info = frame_for(pack, base, "S", 100.0)
c = relax(state, np.eye(2), params, frame=frame).state
for k in range(1, 7):
    F = hy.shear(k * hy.DG)
    r = relax(c, F, params, frame=frame)
    if not r.converged:
        r = relax(c, F, params, frame=frame, predictor=condense(c, params, frame))
    print("chain", k, r.converged, r.iterations, r.start, flush=True)
    c = r.state
F = hy.shear(7 * hy.DG)
be = hy.BE(c, F, params, frame)
cond = condense(c, params, frame)
xs, ths = predicted_start(c, F, cond, False)
xs, ths, _ = hy.fixed_predictor(c, F, cond, frame, xs, ths)
for mode, lam, kmax in [("lm", 0.1, 40)]:
    hy.MODE, hy.LAM0 = mode, lam
    t = time.perf_counter()
    best, hist, changes, nit, why, times = hy.newton(be, xs, ths, params.tol, kmax, 0.0)
    print(f"k=7 {mode} lam0={lam}: {why} it={nit} best {best['ub']:.2e} {time.perf_counter()-t:.2f}s hist " + " ".join(f"{v:.1e}" for v in hist), flush=True)
    r = np.sqrt((best["r"].reshape(-1, 3) ** 2).sum(1)); top = np.argsort(-r)[:10]
    fr = set(be.cons.frame_idx.tolist()); tied = set(be.cons.ties.ravel().tolist())
    print("   residual share of top-10 particles %.2f" % (r[top].sum() / r.sum()), "top", top, np.round(r[top], 1), "frame copy", [int(p in fr) for p in top], "tied", [int(p in tied) for p in top], "copy_of", be.cons.copy_of[top])
    K, sl, to = be.stiffness(best)
    deg = np.bincount(best["pi"][to], minlength=be.n) + np.bincount(best["pj"][to], minlength=be.n)
    print("   deg of top", deg[top])
    if True:
        t = time.perf_counter()
        ho = _relax_once(c, F, params.with_(max_iter=20000), frame, None, t, start=(best["x"], best["theta"]))
        print(f"   HO FIRE path from best: {ho.converged} {ho.iterations} it {time.perf_counter()-t:.2f}s flags {ho.flags}", flush=True)
