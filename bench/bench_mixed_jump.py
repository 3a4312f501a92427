"""A jump of the stress response under mixed control, and what re-anchoring does with it.

The loose 400-disk packing of tests/micro/test_lab_paths.py (seed 0, compressed with friction
μ_g = 0.5, p = 100; the law k_n = 1e5, k_t = k_n/2, μ = 0.5) under drained biaxial
compression (σ11 = −100 held, Δε_a = 0.002 per increment, to ε_a = 0.15) is run once to
find its first increment that needed an anchor (or ``--increment``); the path is followed
again to the increment before it, and that increment is run once without re-anchoring
(``max_anchors = 0``) and once with the defaults, every relaxation of the outer iteration
traced: F11, whether it converged, σ11, its iterations and its rms non-affine displacement
from the committed state (in mean radii).

Prints one JSON object (no figure).

    python bench/bench_mixed_jump.py                  # ~1 min
    python bench/bench_mixed_jump.py --increment K    # trace increment K
"""

from __future__ import annotations

import argparse

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from micro_worker.dem import mixed as M  # noqa: E402
from micro_worker.dem.packing import generate_packing  # noqa: E402

PRESSURE = 100.0
STRAIN_STEP = 0.002


def traced_run(state, control, params, mp):
    trace = []
    relax = M.relax

    def traced(start, F, p, frame=None, *args, **kw):
        res = relax(start, F, p, frame, *args, **kw)
        moved = M._nonaffine(state, res.state) if res.converged else None  # noqa: SLF001
        trace.append(
            {
                "F11": float(F[0, 0]),
                "F22": float(F[1, 1]),
                "converged": bool(res.converged),
                "sigma11": float(res.sigma[0, 0]) if res.converged else None,
                "iterations": int(res.iterations),
                "nonaffine_radii": moved / float(np.mean(state.radii)) if moved else moved,
            }
        )
        return res

    M.relax = traced
    try:
        res = M.run_mixed(state, control, params, mp)
    finally:
        M.relax = relax
    return {
        "status": res.status,
        "message": res.message,
        "anchors": res.anchors[1:],
        "anchor_error": res.anchor_error[1:],
        "stress_error": res.stress_error[1:],
        "relaxations": res.relaxations[1:],
        "wall_s": res.wall_s,
        "trace": trace[1:],  # [0] is the initial relaxation at the committed F
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--increment", type=int, default=None)
    args = ap.parse_args()
    state, report = generate_packing(
        400, 0.5, 0.7, pressure=PRESSURE, seed=0, kn=C.KN, friction=0.5
    )
    params = C.params()
    if args.increment is None:
        full = M.run_mixed(
            state, M.biaxial_compression(PRESSURE, 75 * STRAIN_STEP, 75), params, M.MixedParams()
        )
        anchored = [i for i, a in enumerate(full.anchors) if a > 0]
        if not anchored:
            C.emit({"bench": "mixed_jump", "anchored": [], "status": full.status})
            return
        args.increment = anchored[0]
    else:
        anchored = None
    k = args.increment - 1
    before = M.run_mixed(
        state, M.biaxial_compression(PRESSURE, k * STRAIN_STEP, k), params, M.MixedParams()
    )
    committed = before.final_state
    F22 = float(committed.F[1, 1])
    control = M.MixedControl(("sigma", "F", "F"), [[-PRESSURE, 0.0, F22 - STRAIN_STEP]])
    out = {
        "bench": "mixed_jump",
        "machine": C.machine(),
        "packing_fraction": report.packing_fraction,
        "followed": {"increments": len(before.F) - 1, "status": before.status},
        "increment": args.increment,
        "anchored_increments": anchored,
        "committed_sigma11": before.sigma[-1][0][0],
        "without_anchoring": traced_run(committed, control, params, M.MixedParams(max_anchors=0)),
        "with_anchoring": traced_run(committed, control, params, M.MixedParams()),
    }
    C.emit(out)


if __name__ == "__main__":
    main()
