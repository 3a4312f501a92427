"""Per-increment markdown table from a hybrid.py JSON, and stress-agreement stats."""
import json, sys, numpy as np
f = sys.argv[1]; R = json.load(open(f))
print(f"### {f.split('/')[-1]}")
print("| k | FIRE it | relax(predictor) it | FIRE from fixed predictor it | ū affine | ū project pred | ū fixed pred | Newton ū history | (touch, slip) changes per step | end | HO path it | HO inc it | dP hybrid vs FIRE |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for r in R:
    h = " → ".join(f"{v:.1e}" for v in r["hist"])
    ho = r.get("ho_it", "–") if r["handover"] else "–"
    hoi = r.get("hoi_it", "–") if r["handover"] else "–"
    print(f"| {r['k']} | {r['fire_it']}{'' if r['fire_ok'] else ' FAIL'} | {r['firepred_it']}{'' if r['firepred_ok'] else ' FAIL'} | {r['fp_it']}{'' if r.get('fp_ok', True) else ' FAIL'} | {r['ub_affine']:.1e} | {r.get('ub_pred_project', float('nan')):.1e} | {r['hist'][0]:.1e} | {h} | {r['changes']} | {r['newton_end']} | {ho} | {hoi} | {r['dP_vs_fire']:.1e} |")
def stats(k):
    v = np.array([r[k] for r in R], float); v = v[np.isfinite(v)]
    return f"median {np.median(v):.1e}, max {v.max():.1e}, >1e-3 in {np.sum(v > 1e-3)}/{len(v)}"
for k, lab in [("dP_fire_vs_refpath", "FIRE(tol 1e-4) vs FIRE path tight"), ("dPfp_vs_refpath", "FIRE path from fixed predictor vs FIRE path tight"), ("dPfirepred_vs_refpath", "relax(predictor) vs FIRE path tight"), ("dP_vs_fire", "hybrid (path hand-over) vs FIRE"), ("dP_vs_refpath", "hybrid (path HO) vs FIRE path tight"), ("dP_refpath_vs_refinc", "path map vs backward-Euler map (both tight)"), ("dPhoi_vs_refinc", "hybrid (Newton, or inc-FIRE HO) vs BE tight")]:
    print(f"- {lab}: {stats(k)}")
