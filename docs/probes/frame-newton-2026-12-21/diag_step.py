"""Why does the first Newton step from the predictor raise the residual at later increments?
usage: diag_step.py BC K   (committed chain = FIRE path, as in hybrid.py)"""
import os
import sys, numpy as np
BC, KK = sys.argv[1], int(sys.argv[2])
sys.argv = ["x", BC]
import importlib.util
spec = importlib.util.spec_from_file_location("hy", os.path.join(os.path.dirname(os.path.abspath(__file__)), "hybrid.py")); hy = importlib.util.module_from_spec(spec); spec.loader.exec_module(hy)
import scipy.sparse as sp
from micro_worker.dem.contact.laws import LinearCoulomb, BRANCH_STICK, BRANCH_AUTO
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.constraints import penalty_entries, penalty_stiffness
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.tangent import condense
from micro_worker.dem.relax.predictor import predicted_start
from micro_worker.dem.packing import generate_packing
from services.studies import frame_for
base = RelaxParams(contact=LinearCoulomb(mu=0.5))
pack = generate_packing(256, pressure=100.0, seed=3)[0]
state, frame, params, info = frame_for(pack, base, BC, 100.0)
c = relax(state, np.eye(2), params, frame=frame).state
for k in range(1, KK):
    c = relax(c, hy.shear(k * hy.DG), params, frame=frame).state
F = hy.shear(KK * hy.DG)
cond = condense(c, params, frame)
be = hy.BE(c, F, params, frame)
xs, ths = predicted_start(c, F, cond, frame is None)
print("project predictor ub", be.evaluate(xs, ths)["ub"])
if len(sys.argv) > 3 or True:
    xs, ths, nrem = hy.fixed_predictor(c, F, cond, frame, xs, ths)
    print("fixed predictor: removed", nrem)
ev = be.evaluate(xs, ths)

def K_with(ev, branch_code):
    n = be.n; pi, pj = ev["pi"], ev["pj"]; m = len(pi)
    extra = 0 if be.periodic else penalty_entries(be.cons)
    rows = np.empty(ENTRIES_PER_PAIR * m + extra, np.int64); cols = np.empty_like(rows); vals = np.zeros(len(rows))
    sl = np.zeros(m, bool); to = np.zeros(m, bool)
    pair_stiffness(ev["x"], ev["theta"], be.radii, be.semi, pi, pj, ev["sh"], ev["spring"], np.ascontiguousarray(ev["normal"]), ev["w"],
                   be.law.code, be.law.array(), 1e-6, np.full(m, branch_code, np.int64), np.linalg.inv(be.F), rows, cols, vals,
                   np.zeros((3 * n, 4)), np.zeros((4, 3 * n)), np.zeros((4, 4)), np.zeros((2, 2)), sl, to)
    used = ENTRIES_PER_PAIR * m
    if not be.periodic:
        used += penalty_stiffness(be.cons, be.radii, be.V, rows[used:], cols[used:], vals[used:], np.zeros((3 * n, 4)))
    return sp.csc_matrix((vals[:used], (rows[:used], cols[:used])), shape=(3 * n, 3 * n)), sl & to, to

K, sl, to = K_with(ev, BRANCH_AUTO)
deg = np.bincount(ev["pi"][to], minlength=be.n) + np.bincount(ev["pj"][to], minlength=be.n)
sdeg = np.bincount(ev["pi"][sl], minlength=be.n) + np.bincount(ev["pj"][sl], minlength=be.n)
pin = int(np.argmax(deg))
print(f"{BC} k={KK}: ub0 {ev['ub']:.3e} contacts {to.sum()} sliding {sl.sum()} deg1 {np.sum(deg==1)} deg2 {np.sum(deg==2)} all-sliding particles {np.sum((deg>0)&(sdeg==deg))}")
for label, code, lam in [("auto", BRANCH_AUTO, 0), ("auto lam1e-3", BRANCH_AUTO, 1e-3), ("auto lam1e-1", BRANCH_AUTO, 1e-1), ("stick", BRANCH_STICK, 0)]:
    Kb = K_with(ev, code)[0]
    dq = hy.solve(Kb, ev["r"], be.periodic, pin, lam).reshape(-1, 3)
    s = np.sqrt((dq ** 2).sum(1)); big = np.argsort(-s)[:5]
    out = []
    for a in [1.0, 0.5, 0.25, 0.1]:
        d = a * dq
        e2 = be.evaluate(ev["x"] + d[:, :2], ev["theta"] + d[:, 2] / be.radii)
        out.append(f"a={a}: {e2['ub']:.2e}")
    print(f"  {label:13s} max step {s.max():.2e} (r_min {be.radii.min():.2f}) at particles {big} deg {deg[big]} sliding-deg {sdeg[big]} | " + " ".join(out))
# what if the step is zeroed on weakly held particles (deg<=2 or all sliding)?
dq = hy.solve(K, ev["r"], be.periodic, pin, 0).reshape(-1, 3)
weak = (deg <= 2) | (sdeg == deg)
d = dq.copy(); d[weak] = 0
e2 = be.evaluate(ev["x"] + d[:, :2], ev["theta"] + d[:, 2] / be.radii)
print(f"  auto, weak particles frozen ({weak.sum()}): ub {e2['ub']:.2e}")
# residual share: where is the predictor's residual?
r = np.sqrt((ev["r"].reshape(-1, 3) ** 2).sum(1))
top = np.argsort(-r)[:8]
print("  largest residual particles", top, np.round(r[top], 2), "deg", deg[top], "sdeg", sdeg[top], "mean|r|", r.mean().round(3))
