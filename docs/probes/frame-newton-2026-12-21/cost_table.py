"""Cost per increment in FIRE-iteration equivalents, with best-case unit costs from cost.py:
Newton iteration = NEQ FIRE iterations, condense = CEQ FIRE iterations; plus measured wall ms."""
import json, sys, numpy as np
f, NEQ, CEQ = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
R = json.load(open(f))
fire = np.array([r["fire_it"] for r in R], float)
pred = CEQ + np.array([r["firepred_it"] for r in R], float)
fixp = CEQ + np.array([r["fp_it"] for r in R], float)
solves = np.array([len(r["hist"]) - 1 for r in R], float)
ho = np.array([r["ho_it"] if r["handover"] else 0 for r in R], float)
hoi = np.array([r["hoi_it"] if r["handover"] else 0 for r in R], float)
hyb = CEQ + NEQ * solves + ho
hybi = CEQ + NEQ * solves + hoi
ok = np.array([r["fire_ok"] for r in R])
def s(v):
    v = v[ok]; return f"{v.mean():7.0f} (median {np.median(v):5.0f})"
print(f"{f.split('/')[-1]}  [{ok.sum()} increments where FIRE converged; Newton solves mean {solves[ok].mean():.1f}, hand-over in {sum(r['handover'] for r in R)}/{len(R)}]")
print(f"  FIRE alone (affine)                 {s(fire)}")
print(f"  condense + relax(predictor=)        {s(pred)}   ratio FIRE/this {fire[ok].mean()/pred[ok].mean():.2f}")
print(f"  condense + FIRE from fixed predictor {s(fixp)}   ratio {fire[ok].mean()/fixp[ok].mean():.2f}")
print(f"  hybrid (path-FIRE hand-over)        {s(hyb)}   ratio {fire[ok].mean()/hyb[ok].mean():.2f}")
print(f"  hybrid (inc-FIRE hand-over)         {s(hybi)}   ratio {fire[ok].mean()/hybi[ok].mean():.2f}")
w = lambda k: np.array([r[k] for r in R], float)[ok] * 1e3
print(f"  measured wall ms (this probe's python Newton, loaded machine): FIRE {w('fire_s').mean():.1f}, cond+relax(pred) {(w('cond_s') + w('firepred_s')).mean():.1f}, hybrid {w('hybrid_total_s').mean():.1f}")
