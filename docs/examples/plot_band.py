"""Deviatoric strain of a two-scale run at chosen steps, side by side, from its field files.

    python docs/examples/plot_band.py examples/biaxial_small.toml out/biaxial_small OUT.png \
        10,20,30,40
    python docs/examples/plot_band.py JOB OUT_DIR OUT.png 10,20,30,40 increments

The first form draws the cell-averaged ε_d at each listed step; with ``increments`` each
panel is the change of ε_d since the previous listed step (the first since step 0): where
the specimen deforms at that stage, which a total hides once earlier bands have stopped.
Prints per panel: step, λ, min, max, median of the values, and max / median.
"""

import sys
from pathlib import Path

import h5py
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from macro_server.job import build_mesh  # noqa: E402
from macro_server.job.schema import load_job  # noqa: E402


def _read(out, k):
    with h5py.File(Path(out) / "fields" / f"step_{k:05d}.h5") as fh:
        return (
            float(fh.attrs["load"]),
            np.array(fh["u"]).reshape(-1, 2),
            np.array(fh["cell"]["dev_strain"]),
        )


def main(job_file, out, target, steps, mode="totals"):
    if mode not in ("totals", "increments"):
        raise SystemExit(f"mode: {mode!r}; admissible 'totals' or 'increments'")
    mesh = build_mesh(load_job(job_file), Path(job_file).parent)
    steps = [int(s) for s in steps.split(",")]
    fig, axes = plt.subplots(
        1, len(steps), figsize=(3.0 * len(steps), 4.6), constrained_layout=True
    )
    previous = 0
    for ax, k in zip(np.atleast_1d(axes), steps):
        lam, u, dev = _read(out, k)
        label = "ε_d"
        if mode == "increments":
            lam_0, _, dev_0 = _read(out, previous)
            dev, label = dev - dev_0, f"Δε_d since λ = {lam_0:.3g}"
            previous = k
        cells = PolyCollection(
            (mesh.nodes + u)[mesh.elements],
            array=dev,
            cmap="viridis",
            edgecolors="k",
            linewidths=0.2,
        )
        ax.add_collection(cells)
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(
            f"step {k}: λ = {lam:.3g}\n{label}\n{dev.min():.3f}–{dev.max():.3f}", fontsize=9
        )
        fig.colorbar(cells, ax=ax, shrink=0.7)
        print(
            k,
            lam,
            round(dev.min(), 4),
            round(dev.max(), 4),
            round(np.median(dev), 4),
            round(dev.max() / np.median(dev), 2),
        )
    fig.savefig(target, dpi=110)


if __name__ == "__main__":
    main(*sys.argv[1:6])
