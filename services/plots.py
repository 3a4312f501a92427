"""The figures of ``fe2dem rve``: a stress-strain curve, the q/p and ε_v curves of a mixed
run, the bounds study and the RVE-size study. Each is written atomically
(:func:`micro_worker.files.save_figure`), in the format named by the file's suffix (without
one: PNG, ``.png`` appended, as ``savefig`` does), with matplotlib's non-interactive backend.
"""

from __future__ import annotations

COLORS = {"D": "C3", "P": "C0", "S": "C2", "periodic": "k"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out) -> None:
    """``fig.savefig(out, dpi=120)`` atomically (:func:`micro_worker.files.save_figure`);
    the figure is closed."""
    from micro_worker.files import save_figure

    try:
        save_figure(fig, out, dpi=120)
    finally:
        _pyplot().close(fig)


def plot_shear(data, out) -> None:
    """σ12, -σ22 and -σ11 against γ = F12 of one ``rve shear`` result."""
    import numpy as np

    plt = _pyplot()
    gamma = np.array(data["gamma"])
    sigma = np.array(data["sigma"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(gamma, sigma[:, 0, 1], label=r"$\sigma_{12}$")
    ax.plot(gamma, -sigma[:, 1, 1], label=r"$-\sigma_{22}$")
    ax.plot(gamma, -sigma[:, 0, 0], label=r"$-\sigma_{11}$", lw=0.8)
    ax.set_xlabel(r"$\gamma = F_{12}$")
    ax.set_ylabel("stress (force/length)")
    ax.set_title(f"RVE simple shear ({data.get('bc', 'periodic')})")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, out)


def plot_mixed(data, out) -> None:
    """q/p (top) and ε_v = det F − 1 (bottom, dilation positive) against the abscissa of a
    mixed run (``data["abscissa_name"]``: ε_a = 1 − F22, γ = F12, or p under stress control
    throughout; :func:`services.studies.mixed_abscissa`), with the peak (largest q/p: a marker
    and a dotted vertical line on both panels) and the critical state (its window shaded, the
    mean q/p a dashed line, ε_v's least-squares line over the window) of
    :func:`services.studies.characteristic_states`."""
    import numpy as np

    from services.studies import ABSCISSAE, mixed_characteristics

    plt = _pyplot()
    if "abscissa_name" not in data:
        data = {**data, **mixed_characteristics(data)}
    name = data["abscissa_name"]
    x = np.array(data[name], dtype=np.float64)
    r = np.array(data["q_over_p"], dtype=np.float64)
    ev = np.array(data["volumetric_strain"], dtype=np.float64)
    fig, (top, bot) = plt.subplots(2, 1, sharex=True, figsize=(6, 6.4))
    top.plot(x, r, "k.-", lw=1.2, ms=3)
    bot.plot(x, ev, "C0.-", lw=1.2, ms=3)
    peak, crit = data.get("peak"), data.get("critical_state")
    if crit and crit["window"][0] is not None:
        for ax in (top, bot):
            ax.axvspan(*crit["window"], color="C2", alpha=0.15, lw=0)
        if crit["q_over_p"] is not None:
            top.axhline(
                crit["q_over_p"],
                color="C2",
                ls="--",
                lw=1.2,
                label=f"critical state q/p = {crit['q_over_p']:.3f}"
                + ("" if crit["steady"] else " (not steady)"),
            )
        if crit["dilatancy_rate"] is not None:
            xs = x[len(x) - crit["points"] :]
            fit = np.polyfit(xs, ev[len(x) - crit["points"] :], 1)  # the window's least squares
            bot.plot(
                xs[[0, -1]],
                np.polyval(fit, xs[[0, -1]]),
                color="C2",
                ls="--",
                lw=1.2,
                label=f"critical state dε_v/dx = {crit['dilatancy_rate']:.3g}",
            )
    if peak and peak["q_over_p"] is not None:
        for ax, y in ((top, peak["q_over_p"]), (bot, peak["volumetric_strain"])):
            ax.axvline(peak["abscissa"], color="C3", ls=":", lw=1)
            ax.plot([peak["abscissa"]], [y], "o", color="C3", ms=6)
        top.plot([], [], "o", color="C3", label=f"peak q/p = {peak['q_over_p']:.3f}")
    bot.axhline(0.0, color="0.6", lw=0.6)
    top.set_ylabel("q / p")
    bot.set_ylabel(r"$\varepsilon_v = \det F - 1$ (dilation > 0)")
    bot.set_xlabel(ABSCISSAE.get(name, name))
    top.set_title(
        f"RVE {data.get('command', 'mixed control')} ({data.get('measure', 'cauchy')}"
        f" control, {data.get('status', '')})"
    )
    for ax in (top, bot):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out)


def plot_bounds(runs, out, title: str) -> None:
    """σ12 and -σ22 against F12 of every run of :func:`services.studies.bounds_study`
    (the main curves solid, the penalty study dashed, the periodic cell dotted)."""
    import numpy as np

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, data in runs.items():
        if not data["sigma"]:
            continue
        bc = key.split("@")[0]
        main = "@" not in key
        gamma = np.array(data["gamma"])
        sigma = np.array(data["sigma"])
        style = dict(
            color=COLORS[bc],
            lw=1.6 if main else 0.8,
            ls="-" if main else "--",
            alpha=1.0 if main else 0.7,
        )
        if bc == "periodic":
            style.update(ls=":", lw=1.4)
        label = (
            key
            if not main
            else (f"{bc} (ε_f = {data['eps_f']:g} k_n)" if data["eps_f"] else "periodic cell")
        )
        axes[0].plot(gamma, sigma[:, 0, 1], label=label, **style)
        axes[1].plot(gamma, -sigma[:, 1, 1], **style)
    axes[0].set_ylabel(r"$\sigma_{12}$")
    axes[1].set_ylabel(r"$-\sigma_{22}$")
    for ax in axes:
        ax.set_xlabel(r"$F_{12}$")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Bounds D ≥ P ≥ S: {title}", fontsize=9)
    fig.tight_layout()
    _save(fig, out)


def plot_size(rows, summary, bcs, sizes, out) -> None:
    """Shear modulus over seeds (mean ± std) and CPU time against the particle count, per
    constraint, from :func:`services.studies.size_study`."""
    plt = _pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, bc in enumerate(bcs):
        shift = 1 + 0.04 * (k - len(bcs) / 2)
        pts = [r for r in rows if r.get("bc") == bc and r.get("status") == "done"]
        ax.scatter(
            [r["n"] * shift for r in pts],
            [r["shear_modulus"] for r in pts],
            s=12,
            color=COLORS[bc],
            alpha=0.6,
        )
        ns = [n for n in sizes if f"{bc}/{n}" in summary]
        ax.errorbar(
            [n * shift for n in ns],
            [summary[f"{bc}/{n}"]["mean"] for n in ns],
            [summary[f"{bc}/{n}"]["std"] for n in ns],
            color=COLORS[bc],
            capsize=3,
            label=bc,
        )
        bx.loglog(
            ns, [summary[f"{bc}/{n}"]["mean_cpu_s"] for n in ns], "o-", color=COLORS[bc], label=bc
        )
    ax.set_xscale("log")
    ax.set_xlabel("particles N")
    ax.set_ylabel("secant shear modulus Δσ12/γ")
    ax.set_title("scatter over seeds (mean ± std)")
    ax.legend(fontsize=8)
    bx.set_xlabel("particles N")
    bx.set_ylabel("CPU s per path")
    bx.set_title("cost")
    bx.legend(fontsize=8)
    for a in (ax, bx):
        a.grid(alpha=0.3, which="both")
    fig.tight_layout()
    _save(fig, out)
