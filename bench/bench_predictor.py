"""The linearized predictor of the relaxation against the affine start, on a path.

A jammed bidisperse 256-disk packing (k_n = 1e5, k_t = k_n/2, p = 100) is sheared along a
path of small increments Δγ (simple shear, default 2e-5; relaxation tolerance 1e-4, the
job's default), friction μ = 0.5 ("frictional") or μ = 1e9 ("sticking").  Two chains run
on the same F path:

* the full chain: every increment relaxed from the affine map of its committed state;
* the predictor chain: every increment from its committed state's condensation
  (``relax(..., predictor=condense(committed))``), accepted without iterations or relaxed
  from the prediction.

Per increment of the predictor chain, from the same committed state: the iterations and
wall time from the affine start and from the predictor (with the condensation's cost
separately: it is free when the committed state's tangent was condensed in the step that
committed it), whether the prediction was accepted, and the relative stress differences
|P_pred − P_affine| / |P_affine| (same committed state) and |P_chain − P_full| / |P_full|
(the two chains, which accumulate their differences).

    python bench/bench_predictor.py                       # 256 disks, 20 increments of 2e-5
    python bench/bench_predictor.py --n 64 --steps 5      # quick
"""

from __future__ import annotations

import argparse
import time

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem.relax import LinearCoulomb, RelaxParams, relax  # noqa: E402
from micro_worker.dem.tangent import condense  # noqa: E402


def run_case(state, mu, steps, dgamma):
    params = RelaxParams(contact=LinearCoulomb(kn=C.KN, kt=C.KT, mu=mu))
    full_state = pred_state = state
    rows = []
    for k in range(1, steps + 1):
        F = np.array([[1.0, k * dgamma], [0.0, 1.0]])
        full = relax(full_state, F, params)
        t = time.perf_counter()
        cond = condense(pred_state, params)
        t_cond = time.perf_counter() - t
        affine = relax(pred_state, F, params)
        pred = relax(pred_state, F, params, predictor=cond)
        if not (full.converged and affine.converged and pred.converged):
            raise RuntimeError(f"increment {k}: a relaxation failed")
        rows.append(
            {
                "it_affine": affine.iterations,
                "it_pred": pred.iterations,
                "wall_affine_s": affine.wall_s,
                "wall_pred_s": pred.wall_s,
                "condense_s": t_cond,
                "accepted": pred.predicted,
                "err_same_start": float(
                    np.linalg.norm(pred.P - affine.P) / np.linalg.norm(affine.P)
                ),
                "err_chain": float(np.linalg.norm(pred.P - full.P) / np.linalg.norm(full.P)),
            }
        )
        full_state, pred_state = full.state, pred.state
    col = {key: np.array([r[key] for r in rows]) for key in rows[0]}
    return {
        "mu": mu,
        "increments": steps,
        "accepted_fraction": float(col["accepted"].mean()),
        "iterations_affine_mean": float(col["it_affine"].mean()),
        "iterations_predictor_mean": float(col["it_pred"].mean()),
        "wall_affine_ms_mean": 1e3 * float(col["wall_affine_s"].mean()),
        "wall_predictor_ms_mean": 1e3 * float(col["wall_pred_s"].mean()),
        "condense_ms_mean": 1e3 * float(col["condense_s"].mean()),
        "wall_predictor_with_condense_ms_mean": 1e3
        * float((col["wall_pred_s"] + col["condense_s"]).mean()),
        "err_same_start_max": float(col["err_same_start"].max()),
        "err_chain_max": float(col["err_chain"].max()),
        "per_increment": rows,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--dgamma", type=float, default=2e-5)
    args = ap.parse_args()
    state = C.packing(args.n)[0]
    params = RelaxParams(contact=LinearCoulomb(kn=C.KN, kt=C.KT, mu=C.MU))
    state = relax(state, np.eye(2), params).state  # committed at the job's tolerance
    relax(state, np.array([[1.0, 1e-6], [0.0, 1.0]]), params, predictor=condense(state, params))
    out = {
        "n": args.n,
        "dgamma": args.dgamma,
        "tol": params.tol,
        "machine": C.machine(),
        "cases": {
            name: run_case(state, mu, args.steps, args.dgamma)
            for name, mu in (("frictional", 0.5), ("sticking", 1e9))
        },
    }
    C.emit(out)


if __name__ == "__main__":
    main()
