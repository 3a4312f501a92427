"""Debug: is the Newton direction a descent direction at the predictor start? FD check of K."""
import os
import sys, numpy as np
sys.argv = ["x", sys.argv[1] if len(sys.argv) > 1 else "periodic"]
import importlib.util
spec = importlib.util.spec_from_file_location("hy", os.path.join(os.path.dirname(os.path.abspath(__file__)), "hybrid.py")); hy = importlib.util.module_from_spec(spec); spec.loader.exec_module(hy)
from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.tangent import condense
from micro_worker.dem.relax.predictor import predicted_start
from micro_worker.dem.packing import generate_packing
from services.studies import frame_for
base = RelaxParams(contact=LinearCoulomb(mu=0.5))
pack = generate_packing(256, pressure=100.0, seed=3)[0]
state, frame, params, info = frame_for(pack, base, hy.BC, 100.0)
c = relax(state, np.eye(2), params, frame=frame).state
for k in range(1, 10):
    F = hy.shear(k * hy.DG); res = relax(c, F, params, frame=frame)
    if k < 9: c = res.state
cond = condense(c, params, frame)
be = hy.BE(c, F, params, frame)
xs, ths = predicted_start(c, F, cond, frame is None)
ev = be.evaluate(xs, ths)
K, sl, to = be.stiffness(ev)
deg = np.bincount(ev["pi"][to], minlength=be.n) + np.bincount(ev["pj"][to], minlength=be.n)
pin = int(np.argmax(deg))
dq = hy.solve(K, ev["r"], True, pin)
print("ub0", ev["ub"], "|dq|max", np.abs(dq).max(), "contacts", to.sum(), "sliding", sl.sum(), "deg<=1:", np.sum(deg == 1), "rattlers", np.sum(deg == 0))
lin = ev["r"] - K @ dq
print("linear model residual max", np.abs(lin).max(), "r max", np.abs(ev["r"]).max())
big = np.argsort(-np.abs(dq.reshape(-1,3)).max(1))[:8]
print("largest steps particles", big, np.abs(dq.reshape(-1,3)).max(1)[big], "deg", deg[big])
for a in [1e-4, 1e-3, 1e-2, 0.1, 0.25, 0.5, 1.0]:
    d = (a * dq).reshape(-1, 3)
    e2 = be.evaluate(ev["x"] + d[:, :2], ev["theta"] + d[:, 2] / be.radii)
    pred = ev["r"] - a * (K @ dq)
    err = np.abs(e2["r"] - pred).max()
    print(f"alpha {a:g}: ub {e2['ub']:.3e}  |r_actual - r_linear|max {err:.2e}  |r|max {np.abs(e2['r']).max():.2e}")
# FD check of K on random direction
rng = np.random.default_rng(0); v = rng.standard_normal(3 * be.n) * 1e-7
d = v.reshape(-1, 3)
ep = be.evaluate(ev["x"] + d[:, :2], ev["theta"] + d[:, 2] / be.radii)
em = be.evaluate(ev["x"] - d[:, :2], ev["theta"] - d[:, 2] / be.radii)
fd = -(ep["r"] - em["r"]) / 2
Kv = K @ v
i = np.argsort(-np.abs(fd - Kv))[:5]
print("FD check: max|fd-Kv|", np.abs(fd - Kv).max(), "max|Kv|", np.abs(Kv).max(), "worst dofs", i, fd[i], Kv[i])
a = 1e-3
d = (a * dq).reshape(-1, 3)
e2 = be.evaluate(ev["x"] + d[:, :2], ev["theta"] + d[:, 2] / be.radii)
err = np.abs(e2["r"] - (ev["r"] - a * (K @ dq)))
worst = np.argsort(-err)[:6]
print("worst dofs", worst, err[worst])
kn, kt, mu = params.contact.array()
for p in sorted(set((worst // 3).tolist())):
    sel = np.flatnonzero(((ev["pi"] == p) | (ev["pj"] == p)))
    for s in sel:
        i, j = ev["pi"][s], ev["pj"][s]
        # delta from fn: compute via normal-force probe not available; use spring/cap from stiffness arrays
        print(f"p{p} pair({i},{j}) touch={ev['touch'][s]} slide={sl[s]} spring={ev['spring'][s]:.4g} -> after {e2['spring'][np.flatnonzero((e2['pi']==i)&(e2['pj']==j))[0]] if np.any((e2['pi']==i)&(e2['pj']==j)) else None}")
