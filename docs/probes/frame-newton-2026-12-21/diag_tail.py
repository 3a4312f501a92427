"""From the FIRE(increment map) iterate at ū_BE ~ 1e-3 (the FIRE tail), which Newton variant reduces ū?
usage: diag_tail.py BC K"""
import os
import sys, numpy as np
BC, KK = sys.argv[1], int(sys.argv[2])
sys.argv = ["x", BC, "1", "3", "1.0", "6", "strict", "0", "fixed"]
import importlib.util
spec = importlib.util.spec_from_file_location("hy", os.path.join(os.path.dirname(os.path.abspath(__file__)), "hybrid.py")); hy = importlib.util.module_from_spec(spec); spec.loader.exec_module(hy)
import scipy.sparse as sp
from micro_worker.dem.contact.laws import LinearCoulomb, BRANCH_STICK, BRANCH_AUTO
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.constraints import penalty_entries, penalty_stiffness
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.relax.driver import _relax_once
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
xs, ths, _ = hy.fixed_predictor(c, F, cond, frame, xs, ths)
loose = _relax_once(c, F, params.with_(tol=1e-3, stress_tol=1.0, spring_update="increment"), frame, None, 0.0, start=(xs, ths))
ev = be.evaluate(np.ascontiguousarray(loose.state.positions), np.array(loose.state.rotations))
def K_with(ev, codes):
    n = be.n; pi, pj = ev["pi"], ev["pj"]; m = len(pi)
    extra = 0 if be.periodic else penalty_entries(be.cons)
    rows = np.empty(ENTRIES_PER_PAIR * m + extra, np.int64); cols = np.empty_like(rows); vals = np.zeros(len(rows))
    sl = np.zeros(m, bool); to = np.zeros(m, bool)
    pair_stiffness(ev["x"], ev["theta"], be.radii, be.semi, pi, pj, ev["sh"], ev["spring"], np.ascontiguousarray(ev["normal"]), ev["w"],
                   be.law.code, be.law.array(), 1e-6, codes, np.linalg.inv(be.F), rows, cols, vals,
                   np.zeros((3 * n, 4)), np.zeros((4, 3 * n)), np.zeros((4, 4)), np.zeros((2, 2)), sl, to)
    used = ENTRIES_PER_PAIR * m
    if not be.periodic:
        used += penalty_stiffness(be.cons, be.radii, be.V, rows[used:], cols[used:], vals[used:], np.zeros((3 * n, 4)))
    return sp.csc_matrix((vals[:used], (rows[:used], cols[:used])), shape=(3 * n, 3 * n)), sl & to, to
m = len(ev["pi"])
K, sl, to = K_with(ev, np.full(m, BRANCH_AUTO, np.int64))
deg = np.bincount(ev["pi"][to], minlength=be.n) + np.bincount(ev["pj"][to], minlength=be.n)
pin = int(np.argmax(deg))
# smallest eigenvalues of the symmetric part (dense, 870 dofs)
idx = np.flatnonzero(np.abs(K.diagonal()) > 0)
if be.periodic: idx = idx[(idx // 3) != pin]
Kd = K[idx][:, idx].toarray(); w = np.linalg.eigvals(Kd); wr = np.sort(w.real)
print(f"{BC} k={KK}: FIRE-inc to 1e-3 took {loose.iterations} it; ū_BE {ev['ub']:.2e}; sliding {sl.sum()}; eig(K) real parts smallest {wr[:6].round(2)} (max {wr[-1]:.2e}); negative {np.sum(wr < 0)}")
Ks, _, _ = K_with(ev, np.full(m, BRANCH_STICK, np.int64))
Kds = Ks[idx][:, idx].toarray(); ws = np.sort(np.linalg.eigvals(Kds).real)
print(f"   sticking K: smallest {ws[:6].round(2)}, negative {np.sum(ws < 0)}")
for label, KK_, lam in [("auto", K, 0), ("auto lam1e-4", K, 1e-4), ("auto lam1e-3", K, 1e-3), ("auto lam1e-2", K, 1e-2), ("stick", Ks, 0), ("stick lam1e-3", Ks, 1e-3)]:
    dq = hy.solve(KK_, ev["r"], be.periodic, pin, lam).reshape(-1, 3)
    s = np.sqrt((dq ** 2).sum(1))
    out = []
    for a in [1.0, 0.5, 0.25]:
        d = a * dq; e2 = be.evaluate(ev["x"] + d[:, :2], ev["theta"] + d[:, 2] / be.radii); out.append(f"{e2['ub']:.1e}")
    print(f"   {label:14s} max|dq| {s.max():.1e} (median {np.median(s):.1e}) ū(α=1,.5,.25) {out}")
# absolute shift lam*I: Newton on the stiff modes, a gradient-like step r/lam on the soft ones; iterate
def solve_abs(Kx, r, lam):
    diag = np.abs(Kx.diagonal()); free = diag > 0
    if be.periodic: free[3 * pin: 3 * pin + 2] = False
    ii = np.flatnonzero(free)
    A = (Kx[ii][:, ii] + sp.diags(np.full(len(ii), lam))).tocsc()
    import scipy.sparse.linalg as spla
    d = spla.splu(A, permc_spec="COLAMD").solve(r[ii]); out = np.zeros(len(r)); out[ii] = d; return out
for lam in [10.0, 100.0, 1000.0]:
    e = ev; hist = [e["ub"]]
    for it in range(8):
        Kx, _, _ = be.stiffness(e)
        dq = solve_abs(Kx, e["r"], lam).reshape(-1, 3)
        e2 = be.evaluate(e["x"] + dq[:, :2], e["theta"] + dq[:, 2] / be.radii)
        hist.append(e2["ub"])
        if e2["ub"] < e["ub"]:
            e = e2
        else:
            lam *= 4
    print(f"   lam*I from {hist[0]:.1e}: " + " ".join(f"{v:.1e}" for v in hist[1:]) + f" (final lam {lam:g})")
