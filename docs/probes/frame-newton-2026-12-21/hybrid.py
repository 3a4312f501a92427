"""Throw-away probe (issue 15): hybrid predictor -> Newton -> FIRE hand-over vs FIRE alone.

usage: hybrid.py BC [N_INC] [SEED] [ASPECT] [KMAX]
Per increment (common committed chain = FIRE 'path' result, the project's default):
  FIRE alone (relax), FIRE from predictor (relax(predictor=)), FIRE with spring_update=increment,
  Newton from the predictor on the backward-Euler residual (pairs re-detected every iteration,
  consistent stiffness at the iterate: pair_stiffness BRANCH_AUTO from the trial force +
  penalty_stiffness), hand-over to FIRE (_relax_once start=) from the best iterate.
"""
import json
import math
import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from micro_worker.dem.constraints import BC_PERIODIC, penalty_entries, penalty_stiffness, support_forces
from micro_worker.dem.contact.kernel import contact_forces_shaped
from micro_worker.dem.contact.laws import BRANCH_AUTO, LinearCoulomb
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.frame import frame_constraint
from micro_worker.dem.neighbors import transfer_history
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.relax.driver import _relax_once
from micro_worker.dem.relax.loop import build
from micro_worker.dem.relax.predictor import predicted_start
from micro_worker.dem.tangent import condense
from services.studies import frame_for

BC = sys.argv[1] if len(sys.argv) > 1 else "periodic"
NINC = int(sys.argv[2]) if len(sys.argv) > 2 else 20
SEED = int(sys.argv[3]) if len(sys.argv) > 3 else 3
ASPECT = float(sys.argv[4]) if len(sys.argv) > 4 else 1.0
KMAX = int(sys.argv[5]) if len(sys.argv) > 5 else 8
MODE = sys.argv[6] if len(sys.argv) > 6 else "strict"  # strict | nonmono
RISE = 3.0
LAM0 = float(sys.argv[7]) if len(sys.argv) > 7 else 1e-2
PRED = sys.argv[8] if len(sys.argv) > 8 else "project"
SHIFT = 1e-8
DG = 2e-4


def shear(g):
    return np.array([[1.0, g], [0.0, 1.0]])


class BE:
    """Backward-Euler residual of one increment from ``committed`` under F."""

    def __init__(self, committed, F, params, frame):
        self.c = committed
        self.F = np.asarray(F, float)
        self.params = params
        self.cons = frame_constraint(frame, params, committed)
        self.periodic = frame is None
        h = self.F @ committed.H
        self.h = h if self.periodic else 3.0 * h
        self.radii = np.asarray(committed.radii)
        self.semi = np.asarray(committed.semi_minor)
        self.skin = params.skin * float(self.radii.min())
        self.law = params.contact
        self.n = committed.n_particles
        self.theta_ref = np.array(committed.rotations)
        self.J = float(np.linalg.det(self.F))
        self.V = committed.reference_volume

    def evaluate(self, x, theta):
        n = self.n
        x = np.ascontiguousarray(x)
        pi, pj, sh, ok, w = build(x, self.radii, self.h, self.skin, self.cons)
        assert ok
        m = len(pi)
        spring, normal, off, touch = np.zeros(m), np.zeros((m, 2)), np.zeros(m), np.zeros(m, bool)
        c = self.c
        transfer_history(
            n, np.ascontiguousarray(c.contact_pairs[:, 0]), np.ascontiguousarray(c.contact_pairs[:, 1]),
            np.array(c.contact_spring), np.array(c.contact_normal), np.array(c.contact_offset),
            np.ones(len(c.contact_pairs), bool), pi, pj, spring, normal, off, touch)
        force, torque, stress = np.zeros((n, 2)), np.zeros(n), np.zeros((2, 2))
        tot = contact_forces_shaped(
            x, theta, self.theta_ref.copy(), self.radii, self.semi, pi, pj, sh, spring, normal, off,
            touch, self.law.code, self.law.array(), force, torque, stress, w)
        support = np.zeros((n, 2))
        if not self.periodic:
            support_forces(self.cons, x, theta, self.F, self.V, force, torque, support)
        g = torque / self.radii
        res = np.mean(np.sqrt(force[:, 0] ** 2 + force[:, 1] ** 2 + g ** 2))
        ub = res / (tot.sum_force / tot.n_contacts)
        vol = self.J * self.V
        raw = stress / vol if self.periodic else support.T @ x / vol
        sig = 0.5 * (raw + raw.T)
        P = self.J * sig @ np.linalg.inv(self.F).T
        r = np.column_stack([force, g]).ravel()
        return dict(ub=ub, r=r, P=P, pi=pi, pj=pj, sh=np.ascontiguousarray(sh), w=w, spring=spring,
                    normal=normal, touch=touch, ncont=tot.n_contacts, overlap=tot.max_overlap, x=x,
                    theta=theta)

    def stiffness(self, ev):
        n = self.n
        pi, pj = ev["pi"], ev["pj"]
        m = len(pi)
        extra = 0 if self.periodic else penalty_entries(self.cons)
        rows = np.empty(ENTRIES_PER_PAIR * m + extra, np.int64)
        cols = np.empty_like(rows)
        vals = np.zeros(len(rows))
        dr_dF = np.zeros((3 * n, 4))
        dS_dq = np.zeros((4, 3 * n))
        dS_dF = np.zeros((4, 4))
        S = np.zeros((2, 2))
        sliding = np.zeros(m, bool)
        touching = np.zeros(m, bool)
        pair_stiffness(
            ev["x"], ev["theta"], self.radii, self.semi, pi, pj, ev["sh"], ev["spring"],
            np.ascontiguousarray(ev["normal"]), ev["w"], self.law.code, self.law.array(), 1e-6,
            np.full(m, BRANCH_AUTO, np.int64), np.linalg.inv(self.F), rows, cols, vals, dr_dF, dS_dq,
            dS_dF, S, sliding, touching)
        used = ENTRIES_PER_PAIR * m
        if not self.periodic:
            used += penalty_stiffness(self.cons, self.radii, self.V, rows[used:], cols[used:],
                                      vals[used:], np.zeros((3 * n, 4)))
        K = sp.csc_matrix((vals[:used], (rows[:used], cols[:used])), shape=(3 * n, 3 * n))
        return K, sliding & touching, touching


def solve(K, r, periodic, pin, lam=0.0):
    n3 = K.shape[0]
    diag = np.abs(K.diagonal())
    free = diag > 0
    if periodic:
        free[3 * pin: 3 * pin + 2] = False
    idx = np.flatnonzero(free)
    Kf = K[idx][:, idx]
    Kf = (Kf + sp.diags((SHIFT + lam) * diag[idx] + 1e-300)).tocsc()
    try:
        lu = spla.splu(Kf, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
        d = lu.solve(r[idx])
        if not np.all(np.isfinite(d)):
            raise RuntimeError
    except RuntimeError:
        d = spla.splu(Kf, permc_spec="COLAMD").solve(r[idx])
    dq = np.zeros(n3)
    dq[idx] = d
    return dq


def fixed_predictor(committed, F, cond, frame, xs, ths):
    """The predictor with the particles condense() removed (dq_dF = 0: rattlers, one-contact
    particles and chains of them) moved with their committed contact neighbours (mean of their
    increments, propagated along chains); rattlers without neighbours: affine increment."""
    n = committed.n_particles
    x0 = np.asarray(committed.positions); th0 = np.asarray(committed.rotations)
    dF = F @ np.linalg.inv(committed.F)
    xa = x0 @ dF.T
    dx = xs - xa  # increment beyond the affine map (periodic) ...
    if frame is not None:
        dx = xs - xa  # ... and on a frame too: absolute x = x0 + dq, so beyond-affine = x0 + dq - dF x0
    removed = np.all(cond.dq_dF.reshape(n, -1) == 0.0, axis=1)
    pi, pj = committed.contact_pairs[:, 0], committed.contact_pairs[:, 1]
    known = ~removed
    dx = dx.copy(); dth = (ths - th0).copy()
    dx[removed] = 0.0; dth[removed] = 0.0
    for _ in range(10):
        todo = np.flatnonzero(~known)
        if len(todo) == 0:
            break
        acc = np.zeros((n, 2)); cnt = np.zeros(n)
        for a, b in ((pi, pj), (pj, pi)):
            sel = known[b] & ~known[a]
            np.add.at(acc, a[sel], dx[b[sel]]); np.add.at(cnt, a[sel], 1)
        new = (cnt > 0) & ~known
        if not new.any():
            break
        dx[new] = acc[new] / cnt[new, None]
        known |= new
    return np.ascontiguousarray(xa + dx), np.ascontiguousarray(th0 + dth), int(removed.sum())


def keyset(ev, mask):
    n = len(ev["x"])
    return set((ev["pi"][mask] * n + ev["pj"][mask]).tolist())


def newton(be, x, theta, tol, kmax, r_min):
    """Full Newton steps (clipped at half the skin per particle); stops at tol, at kmax,
    or when ū rises above the best (then returns the best iterate)."""
    hist, changes = [], []
    ev = be.evaluate(x, theta)
    hist.append(ev["ub"])
    best = ev
    pin = None
    t_asm = t_sol = t_ev = 0.0
    prev_sets = None
    P_prev = ev["P"]
    it = 0
    lam = LAM0
    lams = []
    for it in range(1, kmax + 1):
        if best["ub"] < tol and it > 1:
            break
        t = time.perf_counter()
        K, sliding, touching = be.stiffness(ev)
        sets = (keyset(ev, touching), keyset(ev, sliding))
        if prev_sets is not None:
            changes.append((len(sets[0] ^ prev_sets[0]), len(sets[1] ^ prev_sets[1])))
        prev_sets = sets
        if pin is None:
            deg = np.bincount(ev["pi"][touching], minlength=be.n) + np.bincount(ev["pj"][touching], minlength=be.n)
            pin = int(np.argmax(deg))
        t_asm += time.perf_counter() - t
        t = time.perf_counter()
        dq = solve(K, ev["r"], be.periodic, pin, lam if MODE in ("lm", "lmfix") else 0.0).reshape(-1, 3)
        t_sol += time.perf_counter() - t
        step = np.sqrt(dq[:, 0] ** 2 + dq[:, 1] ** 2 + dq[:, 2] ** 2).max()
        lim = 0.5 * be.skin
        if step > lim:
            dq *= lim / step
        t = time.perf_counter()
        alpha = 1.0
        for _ls in range(4 if MODE == "ls" else 1):
            x = ev["x"] + alpha * dq[:, :2]
            theta = ev["theta"] + alpha * dq[:, 2] / be.radii
            new = be.evaluate(x, theta)
            if new["ub"] <= ev["ub"]:
                break
            alpha *= 0.5
        t_ev += time.perf_counter() - t
        hist.append(new["ub"])
        limit = best["ub"] * (RISE if MODE == "nonmono" else 1.0)
        if MODE == "lmfix":
            lam = LAM0
            if not (new["ub"] < best["ub"]):
                return best, hist, changes, it, "rose", (t_asm, t_sol, t_ev)
        elif MODE == "lm":
            lams.append(lam)
            if not (new["ub"] < ev["ub"]):
                lam *= 4.0
                continue  # rejected: same iterate, stiffer damping (the stiffness is reassembled; cheap vs solve)
            lam /= 3.0
        elif not np.isfinite(new["ub"]) or new["ub"] > limit:
            ev = new
            if True:
                # rose: stop, hand over from the best
                return best, hist, changes, it, "rose", (t_asm, t_sol, t_ev)
        ev = new
        if new["ub"] < best["ub"]:
            best = new
        if new["ub"] < tol:
            dP = np.linalg.norm(new["P"] - P_prev) / np.linalg.norm(new["P"])
            if dP < 1e-4:
                K2, sl2, to2 = be.stiffness(new)
                changes.append((len(keyset(new, to2) ^ prev_sets[0]), len(keyset(new, sl2) ^ prev_sets[1])))
                return best, hist, changes, it, "conv", (t_asm, t_sol, t_ev)
        P_prev = new["P"]
    return best, hist, changes, it, ("conv" if best["ub"] < tol else "kmax"), (t_asm, t_sol, t_ev)


def main():
    law = LinearCoulomb(mu=0.5)
    base = RelaxParams(contact=law)
    t = time.perf_counter()
    pack = generate_packing(256, pressure=100.0, seed=SEED, aspect=ASPECT)[0]
    print(f"# packing seed {SEED} aspect {ASPECT}: {time.perf_counter()-t:.1f}s", flush=True)
    state, frame, params, info = frame_for(pack, base, BC, 100.0)
    print("# frame", info, flush=True)
    res = relax(state, np.eye(2), params, frame=frame)
    assert res.converged, res.flags
    committed = res.state
    r_min = float(committed.radii.min())
    pinc = params.with_(spring_update="increment")
    rows = []
    for k in range(1, NINC + 1):
        F = shear(k * DG)
        row = dict(k=k)
        ho = hoi = None
        t = time.perf_counter()
        fire = relax(committed, F, params, frame=frame)
        row["fire_it"], row["fire_s"], row["fire_ok"] = fire.iterations, time.perf_counter() - t, fire.converged
        t = time.perf_counter()
        cond = condense(committed, params, frame)
        row["cond_s"] = time.perf_counter() - t
        row["cond_method"] = cond.method
        t = time.perf_counter()
        firep = relax(committed, F, params, frame=frame, predictor=cond)
        row["firepred_it"], row["firepred_s"], row["firepred_ok"], row["firepred_start"] = (
            firep.iterations, time.perf_counter() - t, firep.converged, firep.start)
        t = time.perf_counter()
        fireinc = relax(committed, F, pinc, frame=frame)
        row["fireinc_it"], row["fireinc_s"], row["fireinc_ok"], row["fireinc_path_from"] = (
            fireinc.iterations, time.perf_counter() - t, fireinc.converged, fireinc.path_from)
        be = BE(committed, F, params, frame)
        # start residuals
        xa = np.ascontiguousarray(committed.positions @ (F @ np.linalg.inv(committed.F)).T)
        from micro_worker.dem.relax.driver import polar_angle
        tha = np.array(committed.rotations) + polar_angle(F @ np.linalg.inv(committed.F))
        row["ub_affine"] = be.evaluate(xa, tha)["ub"]
        if cond.method == "sparse":
            xs, ths = predicted_start(committed, F, cond, frame is None)
            row["ub_pred_project"] = be.evaluate(xs, ths)["ub"]
            if PRED == "fixed":
                xs, ths, row["removed"] = fixed_predictor(committed, F, cond, frame, xs, ths)
        else:
            xs, ths = xa, tha
        t = time.perf_counter()
        best, hist, changes, nit, why, times = newton(be, xs, ths, params.tol, KMAX, r_min)
        row["newton_s"] = time.perf_counter() - t
        row["newton_it"], row["newton_end"], row["hist"], row["changes"] = nit, why, hist, changes
        row["newton_times"] = times
        row["newton_best"] = best["ub"]
        if best["ub"] < params.tol:
            P_n = best["P"]
            P_hoi = P_n
            row["handover"] = False
            row["hybrid_total_s"] = row["cond_s"] + row["newton_s"]
        else:
            row["handover"] = True
            t = time.perf_counter()
            ho = _relax_once(committed, F, params, frame, None, t, start=(best["x"], best["theta"]))
            row["ho_it"], row["ho_s"], row["ho_ok"] = ho.iterations, time.perf_counter() - t, ho.converged
            row["hybrid_total_s"] = row["cond_s"] + row["newton_s"] + row["ho_s"]
            P_n = ho.P
            t = time.perf_counter()
            hoi = _relax_once(committed, F, pinc, frame, None, t, start=(best["x"], best["theta"]))
            row["hoi_it"], row["hoi_s"], row["hoi_ok"], row["hoi_pf"] = hoi.iterations, time.perf_counter() - t, hoi.converged, hoi.path_from
            P_hoi = hoi.P
        tight = params.with_(tol=1e-8, stress_tol=1e-8)
        ref_p = relax(committed, F, tight, frame=frame)
        ref_i = relax(committed, F, tight.with_(spring_update="increment"), frame=frame)
        t = time.perf_counter()
        fp = _relax_once(committed, F, params, frame, None, t, start=(xs, ths))
        row["fp_it"], row["fp_s"], row["fp_ok"] = fp.iterations, time.perf_counter() - t, fp.converged
        row["dPfp_vs_refpath"] = float(np.linalg.norm(fp.P - ref_p.P) / np.linalg.norm(fire.P))
        nrm = np.linalg.norm(fire.P)
        row["ref_ok"] = (ref_p.converged, ref_i.converged, ref_i.path_from)
        row["dP_vs_refpath"] = float(np.linalg.norm(P_n - ref_p.P) / nrm)
        row["dP_vs_refinc"] = float(np.linalg.norm(P_n - ref_i.P) / nrm)
        row["dP_fire_vs_refpath"] = float(np.linalg.norm(fire.P - ref_p.P) / nrm)
        row["dP_refpath_vs_refinc"] = float(np.linalg.norm(ref_p.P - ref_i.P) / nrm)
        row["dP_vs_fire"] = float(np.linalg.norm(P_n - fire.P) / nrm)
        row["dP_vs_fireinc"] = float(np.linalg.norm(P_n - fireinc.P) / nrm)
        row["dP_fire_vs_fireinc"] = float(np.linalg.norm(fire.P - fireinc.P) / nrm)
        row["P12_fire"] = float(fire.P[0, 1])
        row["dPhoi_vs_refinc"] = float(np.linalg.norm(P_hoi - ref_i.P) / nrm)
        row["dPfirepred_vs_refpath"] = float(np.linalg.norm(firep.P - ref_p.P) / nrm)
        rows.append(row)
        h = " ".join(f"{v:.1e}" for v in hist)
        print(f"k={k:2d} FIRE {fire.iterations:5d} it {row['fire_s']*1e3:7.1f}ms | pred {firep.iterations:5d} "
              f"({firep.start}) | inc {fireinc.iterations:5d} pf={fireinc.path_from} | ub_aff {row['ub_affine']:.1e} "
              f"| N {nit} {why} [{h}] ch={changes} | {row['newton_s']*1e3:.0f}ms cond {row['cond_s']*1e3:.0f}ms"
              + (f" | HO {row['ho_it']} it {row['ho_s']*1e3:.0f}ms ok={row['ho_ok']} vs pred-start {row['fp_it']} HOinc {row['hoi_it']} {row['hoi_s']*1e3:.0f}ms ok={row['hoi_ok']} pf={row['hoi_pf']}" if row["handover"] else "")
              + f" | dPhoi-refi {row['dPhoi_vs_refinc']:.1e} firepred-refp {row['dPfirepred_vs_refpath']:.1e}"
              + f" | dP fire {row['dP_vs_fire']:.1e} inc {row['dP_vs_fireinc']:.1e} (fire-inc {row['dP_fire_vs_fireinc']:.1e})"
              + f" refp {row['dP_vs_refpath']:.1e} refi {row['dP_vs_refinc']:.1e} fire-refp {row['dP_fire_vs_refpath']:.1e} refp-refi {row['dP_refpath_vs_refinc']:.1e} {row['ref_ok']}"
              + " t(asm,sol,ev)=" + ",".join(f"{v*1e3:.0f}" for v in times),
              flush=True)
        if not fire.converged:
            print("# FIRE failed:", fire.flags, flush=True)
            alt = [r for r in (firep, locals().get("ho"), locals().get("hoi")) if r is not None and r.converged]
            if not alt:
                break
            print("# chain continues from", "firepred" if alt[0] is firep else "hand-over", flush=True)
            committed = alt[0].state
            continue
        committed = fire.state
    out = f"out_{BC}_s{SEED}_a{ASPECT}_k{KMAX}_{MODE}{LAM0 if MODE in ('lm', 'lmfix') else ''}_{PRED}.json"
    json.dump(rows, open(out, "w"), indent=1, default=float)
    print("# wrote", out)


if __name__ == "__main__":
    main()
