"""The examples run by the tests: one_element_shear to the end against standalone RVE
relaxations, biaxial_small for its first steps against the committed result, bit for bit."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from macro_server.job import run_job
from macro_server.job.schema import load_job
from macro_server.rve.setup import relax_params
from micro_worker.dem.loading import run_path
from micro_worker.dem.packing import generate_packing

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"


@pytest.mark.parametrize("spring_update", [None, "increment"])
def test_one_element_shear_equals_standalone_relaxations(tmp_path, spring_update):
    """Every node prescribed: F = [[1, γ], [0, 1]], γ = 0.01 λ, at all four Gauss points, and
    each gives the stress of a standalone relaxation of the same packing along the same path
    (what the example's header claims), to the end of the path.  The example file itself is
    run, so the job users start from is the one tested; and with the springs updated per
    increment (``material.spring_update``), which must reach the relaxations of the job."""
    job = load_job(EXAMPLES / "one_element_shear.toml")
    if spring_update is not None:
        material = job.material.model_copy(update={"spring_update": spring_update})
        job = job.model_copy(update={"material": material})
        assert relax_params(job.material).spring_update == spring_update
    steps = job.solver.steps
    result = run_job(job, tmp_path, workers=0, base=EXAMPLES)
    assert result["status"] == "done" and len(result["steps"]) == steps + 1
    spec = job.material
    state, _ = generate_packing(
        spec.particles,
        spec.radius_min,
        spec.radius_max,
        pressure=spec.pressure,
        seed=spec.seed,
        kn=spec.kn,
    )
    path = np.array([[[1.0, 0.01 * k / steps], [0.0, 1.0]] for k in range(steps + 1)])
    ref = run_path(state, path, relax_params(spec))
    assert len(ref.P) == steps + 1
    for k in range(steps + 1):
        assert result["steps"][k]["load"] == pytest.approx(k / steps, abs=1e-12)
        with h5py.File(tmp_path / "fields" / f"step_{k:05d}.h5") as fh:
            P = np.array(fh["gauss"]["P"])
            F = np.array(fh["gauss"]["F"])
        assert P.shape[0] == 4
        np.testing.assert_allclose(F, np.broadcast_to(path[k], F.shape), rtol=0, atol=1e-14)
        for g in range(4):
            np.testing.assert_allclose(
                P[g], ref.P[k], rtol=1e-9, atol=1e-9 * np.abs(ref.P[k]).max()
            )
    # reactions balance and equal the stress resultant on the top edge (width 1): R = P·N
    top = result["steps"][-1]["reactions"]["top"]
    np.testing.assert_allclose(top, [ref.P[-1][0][1], ref.P[-1][1][1]], rtol=1e-6)
    bottom = result["steps"][-1]["reactions"]["bottom"]
    np.testing.assert_allclose(np.add(top, bottom), 0.0, atol=1e-9 * np.abs(top).max())


@pytest.mark.slow  # 15 s
def test_biaxial_small_first_steps_equal_the_committed_result(tmp_path):
    """The first three steps of examples/biaxial_small.toml give the numbers of
    docs/examples/biaxial_small_result.json: the counts exactly, the reactions and
    displacements to 1e-9 (in-process and deterministic, so bit for bit with the libraries the
    file was written with; numba 0.68 / numpy 2.4 reassociate sums: 2e-13 apart, measured)."""
    committed = json.loads((ROOT / "docs" / "examples" / "biaxial_small_result.json").read_text())
    job = load_job(EXAMPLES / "biaxial_small.toml")
    result = run_job(job, tmp_path, workers=0, base=EXAMPLES, stop_after=3)
    assert result["status"] == "interrupted"
    got = result["steps"]
    assert len(got) == 4  # the initial state and three converged steps
    for k, (mine, theirs) in enumerate(zip(got, committed["steps"], strict=False)):
        for key in ("load", "iterations", "rve_solves"):
            assert mine[key] == theirs[key], (k, key, mine[key], theirs[key])
        for key in ("reactions", "displacements"):
            assert mine[key].keys() == theirs[key].keys()
            for name, value in mine[key].items():
                scale = max(np.abs(theirs[key][name]).max(), 1e-300)
                np.testing.assert_allclose(
                    value, theirs[key][name], rtol=0, atol=1e-9 * scale, err_msg=f"{k} {key}"
                )
