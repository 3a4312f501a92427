"""Per-file totals for the runs with fp (FIRE from the [fixed] predictor start) always measured."""
import json, sys, glob, numpy as np
files = sys.argv[1:]
print(f"{'run':34s} | FIRE it  | predFIRE(project relax) it | FIRE from start it | ub aff/projpred/start | Newton conv/HO | N it | HO it path/inc | hybrid FIRE-equiv it | max dP hyb-refp, fp-refp, fire-refp, refp-refi, hybinc-refi")
for f in files:
    R = json.load(open(f)); n = len(R)
    g = lambda k: np.array([r[k] for r in R], float)
    ho = [r for r in R if r["handover"]]
    conv = n - len(ho)
    # FIRE iteration cost measured per run: fire_s / fire_it
    c_fire = g("fire_s").sum() / g("fire_it").sum()
    newton_equiv = (g("newton_s") + g("cond_s")) / c_fire
    hyb_it = newton_equiv + np.array([r["ho_it"] if r["handover"] else 0 for r in R])
    hyb_it_inc = newton_equiv + np.array([r["hoi_it"] if r["handover"] else 0 for r in R])
    ho_it = np.mean([r["ho_it"] for r in ho]) if ho else 0
    hoi_it = np.mean([r["hoi_it"] for r in ho]) if ho else 0
    mx = lambda k: max(r[k] for r in R)
    print(f"{f[4:-5]:34s} | {g('fire_it').mean():6.0f}  | {g('firepred_it').mean():6.0f} | {g('fp_it').mean():6.0f} | {np.median(g('ub_affine')):.1e} {np.median([r.get('ub_pred_project', np.nan) for r in R]):.1e} {np.median([r['hist'][0] for r in R]):.1e} | {conv:2d}/{n} {len(ho):2d} | {g('newton_it').mean():4.1f} | {ho_it:5.0f} {hoi_it:5.0f} | {hyb_it.mean():6.0f} ({hyb_it_inc.mean():5.0f} inc)  c_fire={c_fire*1e6:.0f}us N+cond={np.mean(g('newton_s')+g('cond_s'))*1e3:.1f}ms | {mx('dP_vs_refpath'):.1e} {mx('dPfp_vs_refpath'):.1e} {mx('dP_fire_vs_refpath'):.1e} {mx('dP_refpath_vs_refinc'):.1e} {mx('dPhoi_vs_refinc'):.1e}")
