"""Summarize out_*.json of hybrid.py: per file, totals over increments."""
import json, sys, glob, numpy as np
files = sys.argv[1:] or sorted(glob.glob("out_*.json"))
print(f"{'file':44s} n  FIREit FIREms | predFIREit ms | incFIREit | ub_aff ub_pred | Nconv HO | N_it(avg) Nms | HOit(path) HOit(inc) vs predstart | hybrid ms (path HO) | speedup | max dP: hyb-fire hyb-refp fire-refp refp-refi hybInc-refi")
for f in files:
    R = json.load(open(f))
    n = len(R)
    fi = np.array([r["fire_it"] for r in R]); fs = np.array([r["fire_s"] for r in R]) * 1e3
    pi_ = np.array([r["firepred_it"] for r in R]); ps = np.array([r["firepred_s"] for r in R]) * 1e3
    ii = np.array([r["fireinc_it"] for r in R])
    ua = np.array([r["ub_affine"] for r in R]); up = np.array([r["hist"][0] for r in R])
    conv = sum(not r["handover"] for r in R)
    nit = np.array([r["newton_it"] for r in R]); ns = np.array([r["newton_s"] for r in R]) * 1e3
    ho = [r for r in R if r["handover"]]
    hoi = np.array([r["ho_it"] for r in ho]) if ho else np.zeros(1)
    hoinc = np.array([r.get("hoi_it", np.nan) for r in ho]) if ho else np.zeros(1)
    fp = np.array([r["fp_it"] for r in R])
    hyb = np.array([r["hybrid_total_s"] for r in R]) * 1e3
    # the hybrid with the increment-FIRE hand-over
    hybi = np.array([r["cond_s"] * 1e3 + r["newton_s"] * 1e3 + (r["hoi_s"] * 1e3 if r["handover"] else 0) for r in R])
    mx = lambda k: max(r[k] for r in R)
    name = f.split("/")[-1][4:-5]
    print(f"{name:44s} {n:2d} {fi.mean():6.0f} {fs.mean():6.1f} | {pi_.mean():6.0f} {ps.mean():5.1f} | {ii.mean():6.0f} | {np.median(ua):.1e} {np.median(up):.1e} | {conv:2d}/{n} {len(ho):2d} | {nit.mean():4.1f} {ns.mean():5.1f} | {hoi.mean():6.0f} {hoinc.mean():6.0f} {fp.mean():6.0f} | {hyb.mean():6.1f} ({hybi.mean():6.1f} inc) | {fs.mean()/hyb.mean():4.2f} | {mx('dP_vs_fire'):.1e} {mx('dP_vs_refpath'):.1e} {mx('dP_fire_vs_refpath'):.1e} {mx('dP_refpath_vs_refinc'):.1e} {mx('dPhoi_vs_refinc'):.1e}")
