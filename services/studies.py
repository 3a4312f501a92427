"""Single-RVE studies behind ``fe2dem rve``: one loading path under one boundary
constraint, the bounds study (D, P, S and the periodic cell on one packing) and the
RVE-size study (scatter of the shear modulus over seeds against the particle count).

Plain functions on micro_worker objects, free of argument parsing, so that scripts and
benchmarks run the same studies as the command line. Progress lines go to ``log`` (a
callable taking one line, or None for silence); the CLI prints them on stderr.
"""

from __future__ import annotations

import math
import time

from micro_worker.dem.constraints import BC_NAMES
from micro_worker.dem.relax.params import BoundaryParams

BOUNDARY_CONDITIONS = tuple(BC_NAMES)
FRAME_CONSTRAINTS = BOUNDARY_CONDITIONS[1:]  # D, P, S: the constraints on a boundary frame


def frame_for(state, params, bc, eps_f, log=None):
    """The constraint ``bc`` on ``state``: (the state to relax, the frame or None, ``params``
    with ``boundary`` set to ``bc`` and penalty ``eps_f`` k_n, the ``frame`` entry of the JSON).

    For D, P and S the framed aggregate is cut from ``state`` (a packing in periodic equilibrium
    at F = I with its contacts recorded) by :func:`~micro_worker.dem.frame.build_frame`; the
    JSON entry gives its copies, frame particles and (S) those carrying the traction. The
    periodic cell returns ``state`` itself, no frame and None. Raises
    :class:`~micro_worker.dem.frame.FrameError` when no frame can be built.
    """
    from micro_worker.dem.frame import build_frame

    params = params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps_f))
    if bc == "periodic":
        return state, None, params, None
    state, frame = build_frame(state)
    total = len(set(frame.copy_of[frame.ties[:, 0]].tolist()))
    frame_info = {"copies": int(frame.n_copies), "frame_particles": total}
    extra = ""
    if bc == "S":
        tied = frame.periodic_ties(params.boundary.s_support_contacts)
        weak = len(set(frame.copy_of[frame.ties[tied, 0]].tolist()))
        frame_info["traction_particles"] = total - weak
        extra = f", {total - weak} of {total} frame particles carry the traction"
    if log is not None:
        log(
            f"{bc}: frame of {len(frame.frame)} copies ({frame.n_copies} in all{extra}), "
            f"eps_f = {eps_f:g} k_n"
        )
    return state, frame, params, frame_info


def run_constraint(state, path, params, bc, eps_f, cutbacks=0, log=None):
    """Run ``path`` under constraint ``bc`` (frame penalty ``eps_f`` k_n for D, P, S);
    returns (the ``rve shear`` JSON dict, the :class:`~micro_worker.dem.loading.PathResult`).

    ``state``: a packing in periodic equilibrium at F = I with its contacts recorded — a
    generated one, or one read from a file and settled by
    :func:`micro_worker.dem.packing.settle_packing` (``fe2dem rve --packing`` does it): the
    frame of D, P and S is cut from its contact list (:func:`frame_for`).
    """
    from micro_worker.dem.loading import run_path

    state, frame, params, frame_info = frame_for(state, params, bc, eps_f, log)
    result = run_path(state, path, params, frame=frame, max_cutbacks=cutbacks)
    data = result.to_json()
    data["bc"] = bc
    data["eps_f"] = eps_f if bc != "periodic" else None
    data["frame"] = frame_info
    return data, result


def summary(data) -> str:
    """One line on a :func:`run_constraint` result: status, increments, final stresses."""
    import numpy as np

    its = np.array(data["iterations"][1:]) if len(data["iterations"]) > 1 else np.zeros(1)
    last = data["sigma"][-1] if data["sigma"] else [[math.nan] * 2] * 2
    return (
        f"{data['status']}: {len(data['sigma']) - 1} increments, final gamma "
        f"{data['gamma'][-1] if data['gamma'] else 0:.4g}, sigma12 {last[0][1]:.6g}, "
        f"sigma22 {last[1][1]:.6g}, mean iterations {its.mean():.1f}, wall {data['wall_s']:.2f} s"
    )


def run_mixed_control(
    state, control, params, mixed=None, log=None, bc="periodic", eps_f=BoundaryParams.eps_f_factor
):
    """Follow the mixed stress/strain path ``control`` (:class:`~micro_worker.dem.mixed.
    MixedControl`) under constraint ``bc`` (the periodic cell, or D, P, S on the boundary frame
    cut from ``state`` with penalty ``eps_f`` k_n, as :func:`run_constraint`); returns (the
    JSON dict, the :class:`~micro_worker.dem.mixed.MixedResult`). ``log`` gets one line per
    increment: the stress error, outer iterations, volumetric strain, p, q/p and the
    coordination number (over the packing's particles, also on a frame)."""
    from micro_worker.dem.mixed import run_mixed

    def on_step(k, out):
        if log is not None:
            log(
                f"increment {k}: stress error {out.stress_error[-1]:.2e}, outer "
                f"{out.outer[-1]}, eps_v {out.volumetric_strain[-1]:.5g}, "
                f"p {out.p[-1]:.5g}, q/p {out.q_over_p[-1]:.4f}, Z {out.coordination[-1]:.3f}"
            )

    state, frame, params, frame_info = frame_for(state, params, bc, eps_f, log)
    result = run_mixed(state, control, params, mixed, on_step=on_step, frame=frame)
    data = result.to_json()
    data["gamma"] = [float(F[0][1]) for F in result.F]
    data["targets"] = control.targets.tolist()
    data.update(mixed_characteristics(data))
    data["bc"] = bc
    data["eps_f"] = eps_f if bc != "periodic" else None
    data["frame"] = frame_info
    return data, result


ABSCISSAE = {
    "axial_strain": "axial strain ε_a = 1 − F22 (compression > 0)",
    "axial_strain_11": "axial strain ε_a = 1 − F11 (compression > 0)",
    "gamma": "shear strain γ = F12",
    "p": "pressure p = −tr σ / 2",
}
"""The abscissae of a mixed path's curves (:func:`mixed_abscissa`) and their axis labels."""

STEADY_SLOPE = 0.05
"""critical_state.steady: |dε_v/dx| over the window at most this (:func:`characteristic_states`)."""


def mixed_abscissa(modes, F, p):
    """(name, values) of the abscissa of a mixed path's curves: the strain of the F-controlled
    pair that moves farthest from F = I — 22: ε_a = 1 − F22 ("axial_strain"), 12: γ = F12
    ("gamma"), 11: 1 − F11 ("axial_strain_11"), ties in that order — and the pressure p
    ("p") when no F-controlled component moves (stress control throughout). ``modes``: the
    JSON's {"11": mode, ...}; ``F`` the per-increment F's; ``p`` the pressures."""
    import numpy as np

    F = np.asarray(F, dtype=np.float64).reshape(-1, 2, 2)
    curves = {
        "22": ("axial_strain", 1.0 - F[:, 1, 1]),
        "12": ("gamma", F[:, 0, 1]),
        "11": ("axial_strain_11", 1.0 - F[:, 0, 0]),
    }
    best, reach = None, 0.0
    for pair in ("22", "12", "11"):
        if modes.get(pair) != "F" or not len(F):
            continue
        x = curves[pair][1]
        far = float(np.max(np.abs(x - x[0])))
        if far > reach:
            best, reach = curves[pair], far
    if best is None:
        return "p", [float(v) for v in p]
    return best[0], [float(v) for v in best[1]]


def _finite(v):
    """A float for the JSON, None for NaN/inf."""
    v = float(v)
    return v if math.isfinite(v) else None


def characteristic_states(abscissa, q_over_p, volumetric_strain, p=None) -> dict:
    """The peak and the critical state of a q/p and ε_v curve against ``abscissa`` x (index 0
    the initial state); returns {"peak", "critical_state"} (None where a curve has no point).

    peak: the first largest q/p (NaN ignored): its ``index``, ``abscissa``, ``q_over_p``,
    ``volumetric_strain`` and ``dilatancy`` dε_v/dx there by a central difference (one-sided at
    the ends; None for a single point).

    critical_state: over the window of the trailing increments within w = min(0.05,
    |x_end − x_0| / 3) of x_end (x ≥ x_end − w on an increasing abscissa): the mean and the
    standard deviation (population) of q/p, the mean p (None without ``p``), ε_v at the end,
    ``dilatancy_rate`` the least-squares slope of ε_v over x in the window, ``steady`` =
    |slope| ≤ :data:`STEADY_SLOPE`, and ``peak_margin`` = peak q/p / critical q/p − 1. A window
    of fewer than 3 points is extended to the last 3 increments (all of them when there are
    fewer; ``extended`` True), so that the slope and the deviation are defined;
    ``points`` and ``window`` [x_first, x_end] tell which increments it holds. With fewer than
    2 distinct abscissae in it the slope is None and ``steady`` False."""
    import numpy as np

    x = np.asarray(abscissa, dtype=np.float64)
    r = np.asarray(q_over_p, dtype=np.float64)
    ev = np.asarray(volumetric_strain, dtype=np.float64)
    n = len(x)
    if n == 0 or len(r) != n or len(ev) != n or not np.any(np.isfinite(r)):
        return {"peak": None, "critical_state": None}
    i = int(np.nanargmax(r))
    lo, hi = max(i - 1, 0), min(i + 1, n - 1)
    dilatancy = (ev[hi] - ev[lo]) / (x[hi] - x[lo]) if hi > lo and x[hi] != x[lo] else math.nan
    peak = {
        "index": i,
        "abscissa": _finite(x[i]),
        "q_over_p": _finite(r[i]),
        "volumetric_strain": _finite(ev[i]),
        "dilatancy": _finite(dilatancy),
    }
    w = min(0.05, abs(x[-1] - x[0]) / 3.0) * (1 + 1e-9)  # round-off slack: x = x_end − w is in
    first = n - 1
    while first > 0 and abs(x[first - 1] - x[-1]) <= w:
        first -= 1
    extended = n - first < 3
    if extended:
        first = max(n - 3, 0)
    win = slice(first, n)
    xs, rs, es = x[win], r[win], ev[win]
    ok = np.isfinite(rs)
    mean = float(np.mean(rs[ok])) if ok.any() else math.nan
    slope = math.nan
    if len(np.unique(xs)) >= 2:
        slope = float(np.polyfit(xs, es, 1)[0])
    critical = {
        "window": [_finite(xs[0]), _finite(xs[-1])],
        "points": int(n - first),
        "extended": bool(extended),
        "q_over_p": _finite(mean),
        "q_over_p_std": _finite(np.std(rs[ok])) if ok.any() else None,
        "p": _finite(np.mean(np.asarray(p, dtype=np.float64)[win])) if p is not None else None,
        "volumetric_strain": _finite(ev[-1]),
        "dilatancy_rate": _finite(slope),
        "steady": bool(math.isfinite(slope) and abs(slope) <= STEADY_SLOPE),
        "peak_margin": _finite(r[i] / mean - 1.0) if mean else None,
    }
    return {"peak": peak, "critical_state": critical}


def mixed_characteristics(data) -> dict:
    """The JSON fields of a mixed run's curves: ``abscissa_name``, the abscissa itself under
    that name (:func:`mixed_abscissa`; "gamma" and "p" are there already), and ``peak`` and
    ``critical_state`` (:func:`characteristic_states`; both None against p: under stress
    control throughout q/p is prescribed, not a response)."""
    name, x = mixed_abscissa(data["modes"], data["F"], data["p"])
    out = {"abscissa_name": name, name: x}
    if name == "p" or not x:
        out.update(peak=None, critical_state=None)
    else:
        out.update(characteristic_states(x, data["q_over_p"], data["volumetric_strain"], data["p"]))
    return out


def mixed_summary(data) -> str:
    """One line on a :func:`run_mixed_control` result."""
    import numpy as np

    errors = data["stress_error"][1:] or [0.0]
    outer = data["outer"][1:] or [0]
    return (
        f"{data['status']}: {len(data['sigma']) - 1} increments, max stress error "
        f"{max(errors):.2e}, mean outer iterations {np.mean(outer):.2f}, final eps_v "
        f"{data['volumetric_strain'][-1] if data['sigma'] else 0:.5g}, p "
        f"{data['p'][-1] if data['sigma'] else math.nan:.5g}, q/p "
        f"{data['q_over_p'][-1] if data['sigma'] else math.nan:.4f}, wall {data['wall_s']:.2f} s"
    ) + _characteristics_line(data)


def _characteristics_line(data) -> str:
    """ "; peak q/p … at …, critical q/p … (steady|not steady)" of a mixed run, or ""."""
    peak, crit = data.get("peak"), data.get("critical_state")
    if not peak or not crit:
        return ""

    def num(v, fmt):
        return format(v, fmt) if v is not None else "n/a"

    return (
        f"; peak q/p {num(peak['q_over_p'], '.4f')} at {data['abscissa_name']} "
        f"{num(peak['abscissa'], '.4g')}, critical q/p {num(crit['q_over_p'], '.4f')} "
        f"(± {num(crit['q_over_p_std'], '.2g')}, {'steady' if crit['steady'] else 'not steady'})"
    )


def bounds_study(state, path, params, eps_f, eps_study=(), cutbacks=0, log=None) -> dict:
    """``path`` on one packing under the periodic cell and D, P, S at ``eps_f``, then D, P, S
    at each further penalty of ``eps_study`` (keys ``"<bc>@eps_f=<value>"``).

    Returns {key: :func:`run_constraint` JSON dict}; a run that fails is kept with its
    status. Raises :class:`~micro_worker.dem.frame.FrameError` when no frame can be built.
    """
    runs = {}
    for bc in BOUNDARY_CONDITIONS:
        runs[bc], _ = run_constraint(state, path, params, bc, eps_f, cutbacks, log)
        if log is not None:
            log(f"{bc}: {summary(runs[bc])}")
    for eps in eps_study:
        for bc in FRAME_CONSTRAINTS:
            runs[f"{bc}@eps_f={eps:g}"], _ = run_constraint(state, path, params, bc, eps, cutbacks)
    return runs


def size_study(
    sizes,
    seeds: int,
    bcs,
    *,
    shape: str = "disk",
    aspect: float = 1.5,
    gamma: float = 0.002,
    steps: int = 10,
    eps_f: float = 100.0,
    kn: float = 1.0e5,
    mu: float = 0.5,
    pressure: float = 100.0,
    tol: float = 1e-4,
    cutbacks: int = 4,
    max_iter: int = 300_000,
    preconditioner: str = "penalty",
    precon_shift: float = 3e-2,
    log=None,
):
    """Simple shear to ``gamma`` of ``seeds`` generated packings per particle count in
    ``sizes``, under each constraint of ``bcs`` (``preconditioner``, ``precon_shift``: those
    of :class:`RelaxParams`).

    Returns (rows, summary): one row per packing and constraint (``n``, ``seed``, ``bc``,
    ``status``, ``cpu_s``, ``message`` and, when done, the secant ``shear_modulus``
    Δσ12/γ, ``sigma12`` and ``pressure``; a packing that could not be generated gives one
    row with ``error``), and per ``"<bc>/<n>"`` the mean and std of the shear modulus over
    the finished seeds, their number and the mean CPU time.
    """
    import numpy as np

    from micro_worker.dem.loading import simple_shear_path
    from micro_worker.dem.packing import generate_packing
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams

    params = RelaxParams(
        contact=LinearCoulomb.from_spec(kn=kn, mu=mu),
        tol=tol,
        max_iter=max_iter,
        preconditioner=preconditioner,
        precon_shift=precon_shift,
    )
    path = simple_shear_path(gamma, steps)
    rows = []
    for n in sizes:
        for seed in range(seeds):
            try:
                state, report = generate_packing(
                    n,
                    0.5,
                    0.7,
                    pressure=pressure,
                    seed=seed,
                    kn=kn,
                    aspect=aspect if shape == "ellipse" else 1.0,
                )
            except RuntimeError as exc:
                rows.append({"n": n, "seed": seed, "error": str(exc)})
                continue
            for bc in bcs:
                t0 = time.process_time()
                data, result = run_constraint(state, path, params, bc, eps_f, cutbacks)
                row = {
                    "n": n,
                    "seed": seed,
                    "bc": bc,
                    "status": data["status"],
                    "cpu_s": time.process_time() - t0,
                    "message": data["message"],
                }
                if data["status"] == "done":
                    sigma = np.array(data["sigma"])
                    row.update(
                        {
                            "shear_modulus": float((sigma[-1, 0, 1] - sigma[0, 0, 1]) / gamma),
                            "sigma12": float(sigma[-1, 0, 1]),
                            "pressure": float(-0.5 * np.trace(sigma[-1])),
                        }
                    )
                rows.append(row)
                if log is not None:
                    log(
                        f"N={n} seed={seed} {bc}: {data['status']} "
                        f"G={row.get('shear_modulus', float('nan')):.4g} cpu {row['cpu_s']:.2f} s"
                    )
    table = {}
    for bc in bcs:
        for n in sizes:
            g = [
                r["shear_modulus"]
                for r in rows
                if r.get("bc") == bc and r["n"] == n and r.get("status") == "done"
            ]
            cost = [r["cpu_s"] for r in rows if r.get("bc") == bc and r["n"] == n]
            if g:
                table[f"{bc}/{n}"] = {
                    "mean": float(np.mean(g)),
                    "std": float(np.std(g)),
                    "samples": len(g),
                    "mean_cpu_s": float(np.mean(cost)),
                }
    return rows, table
