"""``rve_snapshot`` (the dashboard's RVE view and ``plot_rve``) against the relaxation's own
stress: the snapshot's contact forces — the law's normal force at the overlap along the
pair's normal n, the committed spring along t = ẑ × n — and its branch vectors (centre i to
centre j's minimum image) give back the relaxed RVE's Cauchy stress by the Love–Weber sum
σ = −(1/|v|) Σ_c f_c ⊗ d_c (compression negative), for disks and for ellipses, whose
overlap comes from their common normal. A wrong overlap, image or force law breaks it."""

import numpy as np
import pytest

from macro_server.job.output import rve_snapshot
from micro_worker import RelaxParams, generate_packing, relax


@pytest.mark.parametrize("aspect, shape", [(1.0, "disk"), (1.5, "ellipse")])
def test_the_snapshots_forces_give_the_relaxed_stress(aspect, shape):
    packing = generate_packing(32, seed=4, aspect=aspect)[0]
    params = RelaxParams(tol=1e-7)
    result = relax(packing, np.array([[1.0, 2e-3], [0.0, 1.0]]), params)
    state = result.state
    snap = rve_snapshot(state, params.contact)
    assert snap["shape"] == shape and snap["frame"] is None
    contacts = snap["contacts"]
    d = np.column_stack(
        [np.subtract(contacts["x1"], contacts["x0"]), np.subtract(contacts["y1"], contacts["y0"])]
    )
    n = np.asarray(state.contact_normal)
    t = np.column_stack([-n[:, 1], n[:, 0]])
    f = np.asarray(contacts["fn"])[:, None] * n + np.asarray(contacts["ft"])[:, None] * t
    volume = abs(np.linalg.det(np.asarray(snap["cell"])))
    sigma = -np.einsum("ci,cj->ij", f, d) / volume
    assert np.abs(contacts["ft"]).max() > 0.0  # sheared: friction carries part of it
    np.testing.assert_allclose(sigma, result.sigma, atol=1e-6 * np.abs(result.sigma).max())
