"""Local rate of the Newton steps vs active-set changes (from hybrid.py JSON, strict/nonmono/ls runs)."""
import json, sys, numpy as np
for f in sys.argv[1:]:
    R = json.load(open(f))
    rows = []
    first = []
    for r in R:
        h, ch = r["hist"], r["changes"]
        first.append(h[1] / h[0] if len(h) > 1 else np.nan)
        for j in range(min(len(ch), len(h) - 1)):
            rows.append((h[j], h[j + 1], ch[j][0], ch[j][1]))
    a = np.array(rows) if rows else np.zeros((0, 4))
    tot = a[:, 2] + a[:, 3] if len(a) else np.zeros(0)
    print(f"== {f}: increments {len(R)}, first step ratio ū1/ū0: median {np.nanmedian(first):.2f}, rose on first step in {np.sum(np.array(first) > 1)} of {len(R)}")
    for lab, sel in [("no change", tot == 0), ("1-5 changes", (tot > 0) & (tot <= 5)), (">5 changes", tot > 5)]:
        b = a[sel]
        if len(b):
            q = b[:, 1] / b[:, 0]
            quad = b[:, 1] / b[:, 0] ** 2
            print(f"   steps with {lab:11s}: n={len(b):3d}  ratio ū_k+1/ū_k median {np.median(q):.2e} [min {q.min():.1e} max {q.max():.1e}]  ū_k+1/ū_k² median {np.median(quad):.2e}")
    # per step (touch, slip) changes
    if len(a):
        print(f"   changes per step: touching median {np.median(a[:,2]):.0f} max {a[:,2].max():.0f}, stick/slip median {np.median(a[:,3]):.0f} max {a[:,3].max():.0f}")
    conv = [r for r in R if not r["handover"]]
    for r in conv:
        print(f"   converged k={r['k']}: hist " + " ".join(f"{v:.1e}" for v in r["hist"]) + f" changes {r['changes']}")
