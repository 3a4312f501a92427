"""Per-iteration cost of a Newton step (P, k=10) split: evaluation, pair_stiffness+COO->CSC, splu, solve; and one FIRE iteration."""
import os
import sys, time, numpy as np
sys.argv = ["x", sys.argv[1] if len(sys.argv) > 1 else "P"]
import importlib.util
spec = importlib.util.spec_from_file_location("hy", os.path.join(os.path.dirname(os.path.abspath(__file__)), "hybrid.py")); hy = importlib.util.module_from_spec(spec); spec.loader.exec_module(hy)
import scipy.sparse as sp, scipy.sparse.linalg as spla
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
    c = relax(c, hy.shear(k * hy.DG), params, frame=frame).state
F = hy.shear(10 * hy.DG)
be = hy.BE(c, F, params, frame)
def best(f, n=20):
    ts = []
    for _ in range(n):
        t = time.perf_counter(); out = f(); ts.append(time.perf_counter() - t)
    return min(ts) * 1e3, out
t_cond, cond = best(lambda: condense(c, params, frame), 5)
xs, ths = predicted_start(c, F, cond, frame is None)
t_ev, ev = best(lambda: be.evaluate(xs, ths))
t_K, (K, sl, to) = best(lambda: be.stiffness(ev))
diag = np.abs(K.diagonal()); idx = np.flatnonzero(diag > 0)
t_slice, Kf = best(lambda: (K[idx][:, idx] + sp.diags(1e-8 * diag[idx])).tocsc())
t_lu, lu = best(lambda: spla.splu(Kf, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True)))
t_solve, _ = best(lambda: lu.solve(ev["r"][idx]))
r = relax(c, F, params, frame=frame)
t_fire = r.wall_s / r.iterations * 1e3
print(f"{hy.BC}: dofs {len(idx)}, nnz(K) {Kf.nnz}, nnz(LU) {lu.L.nnz + lu.U.nnz}")
print(f"condense {t_cond:.2f} ms | evaluate {t_ev:.2f} | pair_stiffness+penalty+COO->CSC {t_K:.2f} | slice+shift {t_slice:.2f} | splu {t_lu:.2f} | solve {t_solve:.3f} ms")
print(f"Newton iteration (eval + K + slice + LU + solve) {t_ev + t_K + t_slice + t_lu + t_solve:.2f} ms = {(t_ev + t_K + t_slice + t_lu + t_solve)/t_fire:.0f} FIRE iterations; FIRE {r.iterations} it, {t_fire*1e3:.1f} us/it; condense = {t_cond/t_fire:.0f} FIRE it")
