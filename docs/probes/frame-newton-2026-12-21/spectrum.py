"""Spectrum of the consistent stiffness at a converged state (k=10) periodic vs P vs S, and of M^-1 K with
the relaxation's preconditioning mass M = I + K_pen / c (c = largest Gershgorin row of the contact K):
FIRE's tail is set by the smallest nonzero eigenvalues of M^-1 K."""
import os
import sys, numpy as np, scipy.linalg as sla, scipy.sparse as sp
sys.argv = ["x", "periodic"]
import importlib.util
spec = importlib.util.spec_from_file_location("hy", os.path.join(os.path.dirname(os.path.abspath(__file__)), "hybrid.py")); hy = importlib.util.module_from_spec(spec); spec.loader.exec_module(hy)
from micro_worker.dem.contact.laws import LinearCoulomb, BRANCH_AUTO
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.constraints import penalty_entries, penalty_stiffness
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.packing import generate_packing
from services.studies import frame_for
base = RelaxParams(contact=LinearCoulomb(mu=0.5))
pack = generate_packing(256, pressure=100.0, seed=3)[0]
for BC in ("periodic", "P", "S"):
    state, frame, params, info = frame_for(pack, base, BC, 100.0)
    c = relax(state, np.eye(2), params, frame=frame).state
    for k in range(1, 11):
        r = relax(c, hy.shear(k * hy.DG), params, frame=frame); c = r.state
    be = hy.BE(c, c.F, params, frame)
    ev = be.evaluate(np.ascontiguousarray(c.positions), np.array(c.rotations))
    n = be.n; pi, pj = ev["pi"], ev["pj"]; m = len(pi)
    rows = np.empty(ENTRIES_PER_PAIR * m, np.int64); cols = np.empty_like(rows); vals = np.zeros(len(rows))
    sl = np.zeros(m, bool); to = np.zeros(m, bool)
    pair_stiffness(ev["x"], ev["theta"], be.radii, be.semi, pi, pj, ev["sh"], ev["spring"], np.ascontiguousarray(ev["normal"]), ev["w"],
                   be.law.code, be.law.array(), 1e-6, np.full(m, BRANCH_AUTO, np.int64), np.linalg.inv(be.F), rows, cols, vals,
                   np.zeros((3 * n, 4)), np.zeros((4, 3 * n)), np.zeros((4, 4)), np.zeros((2, 2)), sl, to)
    Kc = sp.csr_matrix((vals, (rows, cols)), shape=(3 * n, 3 * n)).toarray()
    Kp = np.zeros((3 * n, 3 * n))
    if frame is not None:
        e = penalty_entries(be.cons); pr = np.empty(e, np.int64); pc = np.empty(e, np.int64); pv = np.zeros(e)
        u = penalty_stiffness(be.cons, be.radii, be.V, pr, pc, pv, np.zeros((3 * n, 4)))
        Kp = sp.csr_matrix((pv[:u], (pr[:u], pc[:u])), shape=(3 * n, 3 * n)).toarray()
    K = Kc + Kp
    cmax = np.abs(Kc).sum(1).max()
    M = np.eye(3 * n) + Kp / cmax
    keep = np.flatnonzero(np.abs(np.diag(K)) > 0)
    Ks = 0.5 * (K + K.T)[np.ix_(keep, keep)]; Ms = M[np.ix_(keep, keep)]
    w, V = sla.eigh(Ks, Ms)
    o = np.argsort(w); w = w[o]; V = V[:, o]
    part = set()
    if frame is not None:
        part = set(be.cons.frame_idx.tolist()) | set(be.cons.ties.ravel().tolist())
    deg = np.bincount(pi[to], minlength=n) + np.bincount(pj[to], minlength=n)
    desc = []
    for q in np.flatnonzero((w > 1) & (w < 1e3))[:8]:
        amp = (V[:, q] ** 2).reshape(-1)
        per = np.zeros(n); np.add.at(per, keep // 3, amp)
        per /= per.sum(); top = np.argsort(-per)[:3]
        share_frame = sum(per[p] for p in range(n) if p in part)
        desc.append(f"λ={w[q]:.0f}: top particles {top.tolist()} (share {per[top].sum():.2f}, deg {deg[top].tolist()}), frame/tied share {share_frame:.2f}")
    pos = w[w > 1e-6 * w[-1]]
    print(f"{BC:8s}: FIRE {r.iterations} it at k=10; dofs {len(keep)}; sym(M^-1 K) eig: max {w[-1]:.2e}, #<0 {np.sum(w < 0)}, #|λ|<1 {np.sum(np.abs(w) < 1)}, #<100 {np.sum(w < 100)}, #<1e3 {np.sum(w < 1e3)}; smallest positive above 1e-6 max: {pos[:3].round(1)}; sqrt(max/min_pos) {np.sqrt(w[-1]/pos[0]):.0f}", flush=True)
    for d in desc: print("     ", d)
