"""The figures of ``fe2dem rve``: a stress-strain curve, the bounds study and the RVE-size
study. Each is written atomically (:func:`micro_worker.files.save_figure`), in the format
named by the file's suffix (without one: PNG, ``.png`` appended, as ``savefig`` does), with
matplotlib's non-interactive backend.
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
