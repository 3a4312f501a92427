"""Jobs end to end: FE² against standalone RVE relaxations, Newton with the RVE tangent,
cut-back on a failing RVE, resume, outputs and the job command's errors."""

import json
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from macro_server.fe.bc import Dirichlet, Pressure
from macro_server.fe.mesh import distort, rectangle
from macro_server.fe.problem import Problem
from macro_server.fe.solvers import Tolerances, newton, solve_path
from macro_server.job import JobFailed, run_job
from macro_server.job.schema import OutputSpec, RVEMaterialSpec, parse_job
from macro_server.rve.material import TangentSettings
from macro_server.rve.setup import build_rve_material
from services.cli import main

RVE = {"type": "rve", "particles": 64, "pressure": 100.0, "mu": 0.5, "seed": 0}


def _shear_job(steps=4, gamma=0.004, **material):
    return parse_job(
        {
            "name": "shear",
            "mesh": {"nx": 1, "ny": 1},
            "bc": {
                "displacement": [
                    {"set": "bottom", "component": "x"},
                    {"set": "bottom", "component": "y"},
                    {"set": "top", "component": "x", "value": gamma},
                    {"set": "top", "component": "y"},
                ]
            },
            "material": {**RVE, **material},
            "solver": {"steps": steps, "rtol": 1e-3, "utol": 1e-3},
            "output": {"figures": False},
        }
    )


def test_newton_with_the_rve_tangent_converges_in_few_iterations():
    """A small step (vertical strain 2e-4) of a 2×2 block of frictional RVEs under confinement,
    RVEs relaxed to 1e-7: Newton with the consistent FD tangent (relaxations from the committed
    states) reaches ‖R‖ <= 1e-7 · ‖reactions‖ in 5 corrections (measured: 10.7, 0.92, 1.4e-2,
    6.9e-5, 3.1e-7, 1.6e-9); the tangent from the trial states (friction: loading and unloading
    averaged) needs more, and so does the condensed tangent of the trial states (9: it is the
    stiffness of the relaxed state, not the derivative of the frictional relaxation path);
    its secant correction per Gauss point recovers part of the rate (7), at one relaxation
    per Gauss point and iteration instead of nine.  With the springs updated per increment
    (``material.spring_update``) the condensed tangent is the derivative of the RVE map and
    Newton takes the committed FD tangent's rate at one relaxation per point and iteration
    (measured with numba 0.68: committed 5, trial 9, condensed 9, secant 8, increment 5)."""
    counts = {}
    histories = {}
    for variant in ("committed", "trial", "condensed", "secant", "increment"):
        mesh = rectangle(1.0, 1.0, 2, 2)
        extra = {"spring_update": "increment"} if variant == "increment" else {}
        spec = RVEMaterialSpec(**{**RVE, "tol": 1e-7, **extra})
        material = build_rve_material(spec, mesh.n_elements, 4)
        fd = variant in ("committed", "trial")
        material.tangent = TangentSettings(
            step=spec.tangent_step,
            tol=spec.tangent_tol,
            origin=variant if fd else "committed",
            method="fd" if fd else "condensed",
        )
        problem = Problem(
            mesh,
            material,
            dirichlet=[
                Dirichlet("bottom", 1, 0.0),
                Dirichlet("left", 0, 0.0),
                Dirichlet("top", 1, -2e-4),
            ],
            pressures=[Pressure("right", lambda lam, p=spec.pressure: p)],
        )
        tol = Tolerances(rtol=1e-7, utol=1e-7)
        result = solve_path(
            problem,
            lambda p, s, lam, on_iteration=None, tol=tol, v=variant: newton(
                p, s, lam, on_iteration, tol=tol, max_iter=14, secant=v == "secant"
            ),
            [1.0],
            dlam_min=1.0,
        )
        assert result.completed, result.message
        step = result.accepted[0].result
        counts[variant] = step.iterations
        histories[variant] = step.residual_history
        if variant == "committed":
            history = np.array(step.residual_history)
            assert step.iterations <= 6
            # beyond the predictor every correction gains at least two orders of magnitude
            assert np.all(history[3:] < 1e-2 * history[2:-1])
    assert counts["committed"] < counts["trial"]
    assert counts["secant"] < counts["condensed"], counts
    assert counts["increment"] <= counts["committed"] + 1 < counts["condensed"], (counts, histories)
    # measured 11, 0.97, 1.6e-2, 1.3e-4, 1.1e-6, 1.0e-8: two orders per correction, as the
    # committed FD tangent's; the condensed tangent per iteration gains less than one (0.14)
    inc = np.array(histories["increment"])
    assert np.all(inc[3:] < 3e-2 * inc[2:-1]), inc


def test_a_failing_rve_triggers_the_cut_back(tmp_path):
    """A shear step of 0.2 in one go overlaps the RVEs' particles beyond the admissible limit
    (OVERLAP): the step is halved until they relax, and the job still reaches λ = 1."""
    job = _shear_job(steps=1, gamma=0.2)
    result = run_job(job, tmp_path)
    assert result["status"] == "done", result["message"]
    attempts = sum(s["attempts"] for s in result["steps"][1:])
    assert len(result["steps"]) > 2 and attempts > len(result["steps"]) - 1
    # with a floor at the nominal step the same failure is reported, naming the RVE status
    job = _shear_job(steps=1, gamma=0.2)
    job = job.model_copy(update={"solver": job.solver.model_copy(update={"min_step": 1.0})})
    failed = run_job(job, tmp_path / "floor")
    assert failed["status"] == "failed" and "material status nonzero" in failed["message"]
    # a material failure is the cut-back's business: the solver fallback is not tried on it
    job = job.model_copy(
        update={"solver": job.solver.model_copy(update={"fallback": "dynamic_relaxation"})}
    )
    again = run_job(job, tmp_path / "floor_fallback")
    assert again["status"] == "failed" and "material status nonzero" in again["message"]
    assert "by the fallback" not in again["message"] and "after:" not in again["message"]


@pytest.mark.parametrize("material", ["neo_hooke", "rve"])
def test_resume_gives_the_uninterrupted_result(tmp_path, material):
    if material == "rve":
        job = _shear_job(steps=4)
    else:
        job = parse_job(
            {
                "mesh": {"nx": 2, "ny": 2},
                "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
                "bc": {
                    "displacement": [
                        {"set": "bottom", "component": "x"},
                        {"set": "bottom", "component": "y"},
                        {"set": "top", "component": "x", "value": 0.3},
                    ]
                },
                "solver": {"steps": 5},
                "output": {"figures": False},
            }
        )
    whole = run_job(job, tmp_path / "whole")
    part = run_job(job, tmp_path / "part", stop_after=2)
    assert part["status"] == "interrupted" and len(part["steps"]) == 3
    # a step file written after the last checkpoint (a crash between the two) is dropped
    import shutil

    stray = tmp_path / "part" / "fields" / "step_00009.h5"
    shutil.copy(tmp_path / "part" / "fields" / "step_00002.h5", stray)
    resumed = run_job(job, tmp_path / "part", resume=True)
    assert not stray.exists()
    grids = (
        ET.parse(tmp_path / "part" / "fields.xdmf")
        .getroot()
        .findall(".//Grid[@GridType='Uniform']")
    )
    assert len(grids) == len(resumed["steps"])
    assert resumed["status"] == "done"
    assert [s["load"] for s in resumed["steps"]] == [s["load"] for s in whole["steps"]]
    for a, b in zip(resumed["steps"], whole["steps"]):
        assert a["reactions"] == b["reactions"]
    assert resumed["gauss"]["P"] == whole["gauss"]["P"]
    # a changed job refuses the old checkpoint
    other = job.model_copy(
        update={"name": "other", "solver": job.solver.model_copy(update={"steps": 7})}
    )
    with pytest.raises(JobFailed, match="another job"):
        run_job(other, tmp_path / "part", resume=True)


def test_outputs_open(tmp_path):
    job = _shear_job(steps=2).model_copy(update={"output": OutputSpec()})
    result = run_job(job, tmp_path)
    for name in (
        "result.json",
        "fields/mesh.h5",
        "fields/step_00002.h5",
        "fields.xdmf",
        "load_displacement.csv",
        "load_displacement.png",
        "deformed_dev_strain.png",
        "rve_0.png",
        "checkpoint.h5",
    ):
        assert (tmp_path / name).exists(), name
    root = ET.parse(tmp_path / "fields.xdmf").getroot()
    grids = root.findall(".//Grid[@GridType='Uniform']")
    assert len(grids) == 3
    for item in root.iter("DataItem"):
        file, dataset = item.text.strip().split(":")
        with h5py.File(tmp_path / file) as fh:
            assert file.startswith("fields/") and dataset in fh
    # an independent reader (meshio's XDMF time series) opens it: mesh, times, fields
    import meshio

    reader = meshio.xdmf.TimeSeriesReader(tmp_path / "fields.xdmf")
    points, cells = reader.read_points_cells()
    assert points.shape == (4, 2) and cells[0].type == "quad" and reader.num_steps == 3
    t, point_data, cell_data = reader.read_data(2)
    assert t == pytest.approx(1.0) and point_data["displacement"].shape == (4, 3)
    assert point_data["displacement"][:, 0].max() == pytest.approx(0.004)
    assert cell_data["dev_strain"][0].shape == (1,)
    data = json.loads((tmp_path / "result.json").read_text())
    assert set(data["gauss"]) >= {"x", "y", "F", "P", "sigma", "dev_strain"}
    assert data["gauss"]["dev_strain"][0] == pytest.approx(0.004, rel=1e-3)
    rows = (tmp_path / "load_displacement.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("step,load")
    assert result["steps"][-1]["rve_solves"] > 0


def test_run_command_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[material]\ntype = "rve"\nparticles = 3\n')
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(bad), "--quiet"])
    assert exit_info.value.code == 2
    assert "material.rve.particles" in capsys.readouterr().err
    missing = tmp_path / "missing_set.toml"
    missing.write_text(
        '[[bc.displacement]]\nset = "rim"\ncomponent = "x"\n'
        '[material]\ntype = "neo_hooke"\nmu = 1.0\nlam = 1.0\n'
    )
    assert main(["run", str(missing), "--quiet", "--out", str(tmp_path / "o")]) == 1
    assert "bc.displacement[0].set = 'rim'" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["quad4", "tri3"])
def test_patch_test_with_the_rve_material(kind):
    """u = (F − 1) X on the boundary of a distorted mesh of RVEs (one shared packing): the
    homogeneous field is an exact equilibrium (interior residual zero to round-off, every Gauss
    point the standalone RVE stress), and Newton from the unloaded state converges to it."""
    from macro_server.fe.mesh import boundary_nodes
    from macro_server.fe.problem import evaluate
    from macro_server.fe.solvers import initial_state
    from micro_worker.dem.relax import relax

    F_patch = np.array([[1.002, 0.0015], [-0.0005, 0.999]])
    mesh = distort(rectangle(1.0, 1.0, 2, 2, kind), 0.25, seed=3)
    boundary = boundary_nodes(mesh)
    mesh = mesh.with_sets(node_sets={"boundary": boundary})
    exact = mesh.nodes @ (F_patch - np.eye(2)).T
    spec = RVEMaterialSpec(**RVE)
    points = 4 if kind == "quad4" else 1
    material = build_rve_material(spec, mesh.n_elements, points)
    problem = Problem(
        mesh,
        material,
        (
            Dirichlet("boundary", 0, exact[boundary, 0]),
            Dirichlet("boundary", 1, exact[boundary, 1]),
        ),
    )
    start = initial_state(problem)
    ev = evaluate(problem, exact.ravel(), 1.0, start.material_states, need_tangent=False)
    assert ev.response.ok
    standalone = relax(material.initial[0], F_patch, material.params[0]).P
    np.testing.assert_allclose(
        ev.response.P,
        np.broadcast_to(standalone, ev.response.P.shape),
        rtol=0,
        atol=1e-9 * np.abs(standalone).max(),
    )
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary)
    residual = ev.residual.reshape(-1, 2)[interior]
    reaction_scale = np.abs(ev.residual.reshape(-1, 2)[boundary]).max()
    assert np.abs(residual).max() < 1e-9 * reaction_scale
    result = newton(problem, start, 1.0, tol=Tolerances(rtol=1e-4, utol=1e-4))
    assert result.converged, result.message
    u = result.u.reshape(-1, 2)
    assert np.abs(u[interior] - exact[interior]).max() < 1e-3 * np.abs(exact).max()


def test_run_command_with_progress_and_resume(tmp_path, capsys):
    job = tmp_path / "nh.toml"
    job.write_text(
        "[mesh]\nnx = 2\nny = 2\n"
        '[[bc.displacement]]\nset = "bottom"\ncomponent = "x"\n'
        '[[bc.displacement]]\nset = "bottom"\ncomponent = "y"\n'
        '[[bc.displacement]]\nset = "top"\ncomponent = "y"\nvalue = -0.1\n'
        '[material]\ntype = "neo_hooke"\nmu = 1.0\nlam = 2.0\n'
        '[solver]\nsteps = 3\nrtol = 1e-10\nutol = 1e-10\n[output]\nfolder = "o"\n'
    )
    assert main(["run", str(job)]) == 0
    captured = capsys.readouterr()
    assert "done: completed" in captured.out and "λ" in captured.err  # the progress bar
    first = json.loads((tmp_path / "o" / "result.json").read_text())
    assert first["status"] == "done" and len(first["steps"]) == 4
    # resuming a finished job re-writes the same result
    assert main(["run", str(job), "--resume", "--quiet"]) == 0
    again = json.loads((tmp_path / "o" / "result.json").read_text())
    assert again["steps"] == first["steps"] and again["gauss"] == first["gauss"]


def _compression_job():
    """A neo-Hookean 2 × 2 block compressed by 30 % in 5 steps (tight tolerances)."""
    return parse_job(
        {
            "mesh": {"nx": 2, "ny": 2},
            "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
            "bc": {
                "displacement": [
                    {"set": "bottom", "component": "x"},
                    {"set": "bottom", "component": "y"},
                    {"set": "top", "component": "y", "value": -0.3},
                ]
            },
            "solver": {"steps": 5, "rtol": 1e-10, "utol": 1e-10},
            "output": {"figures": False},
        }
    )


def test_an_interruption_leaves_a_resumable_checkpoint(tmp_path):
    """Ctrl-C in the middle of a job (here raised from the progress callback after the second
    converged step): status "interrupted", and --resume finishes with the uninterrupted result."""
    job = _compression_job()

    def interrupt(progress):
        if progress.step == 2 and progress.phase == "solving":
            raise KeyboardInterrupt

    part = run_job(job, tmp_path / "part", on_progress=interrupt)
    assert part["status"] == "interrupted" and len(part["steps"]) == 3
    resumed = run_job(job, tmp_path / "part", resume=True)
    whole = run_job(job, tmp_path / "whole")
    assert resumed["gauss"]["P"] == whole["gauss"]["P"]
    assert [s["reactions"] for s in resumed["steps"]] == [s["reactions"] for s in whole["steps"]]


def test_a_gmsh_job_resolves_the_mesh_next_to_the_job_file(tmp_path):
    """A job whose mesh is a Gmsh file given relative to the job file; uniaxial stretch of the
    two quads (bottom fixed vertically, anchor pinned, top pulled): the top reaction is the
    neo-Hookean P22 times the width 2."""
    import meshio

    from helpers import two_quads_meshio

    (tmp_path / "meshes").mkdir()
    meshio.write(
        tmp_path / "meshes" / "two.msh", two_quads_meshio(), file_format="gmsh22", binary=False
    )
    job_file = tmp_path / "job.toml"
    job_file.write_text(
        '[mesh]\ntype = "gmsh"\nfile = "meshes/two.msh"\n'
        '[[bc.displacement]]\nset = "bottom"\ncomponent = "y"\n'
        '[[bc.displacement]]\nset = "anchor"\ncomponent = "x"\n'
        '[[bc.displacement]]\nset = "top"\ncomponent = "y"\nvalue = 0.1\n'
        '[material]\ntype = "neo_hooke"\nmu = 1.0\nlam = 0.0\n'
        "[solver]\nsteps = 2\nrtol = 1e-12\nutol = 1e-12\n"
        '[output]\nfolder = "out"\nfigures = false\n'
    )
    assert main(["run", str(job_file), "--quiet"]) == 0
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    # Lamé λ = 0: P11 = μ (F11 − 1/F11) = 0 gives F11 = 1, so F = diag(1, 1.1),
    # P22 = μ (1.1 − 1/1.1)
    expected = 1.0 * (1.1 - 1 / 1.1) * 2.0
    assert result["steps"][-1]["reactions"]["top"][1] == pytest.approx(expected, rel=1e-9)


NEO_HOOKE_BLOCK = {
    "mesh": {"nx": 2, "ny": 2},
    "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
    "bc": {
        "displacement": [
            {"set": "bottom", "component": "x"},
            {"set": "bottom", "component": "y"},
            {"set": "top", "component": "y", "value": -0.2},
        ]
    },
    "output": {"figures": False},
}
"""A neo-Hookean 2×2 block compressed by 20 %, for the solver fallbacks."""


def test_a_step_the_primary_solver_cannot_finish_is_retried_by_dynamic_relaxation(tmp_path):
    """Modified Newton allowed 2 iterations cannot converge a neo-Hookean block to 1e-8, not
    even with cut-backs: without a fallback the job fails at the floor; with the DR fallback
    each step converges at its nominal size, to the solution of a tight Newton run."""
    base = NEO_HOOKE_BLOCK
    solver = {
        "method": "modified_newton",
        "max_iter": 2,
        "steps": 2,
        "rtol": 1e-8,
        "utol": 1e-8,
        "min_step": 1.0 / 64,
    }
    plain = run_job(parse_job({**base, "solver": solver}), tmp_path / "plain")
    assert plain["status"] == "failed" and "floor" in plain["message"]
    fallback = run_job(
        parse_job({**base, "solver": {**solver, "fallback": "dynamic_relaxation"}}),
        tmp_path / "fallback",
    )
    assert fallback["status"] == "done"
    assert [s["attempts"] for s in fallback["steps"][1:]] == [1, 1]
    tight = run_job(
        parse_job({**base, "solver": {"steps": 2, "rtol": 1e-10, "utol": 1e-10}}),
        tmp_path / "tight",
    )
    np.testing.assert_allclose(
        fallback["steps"][-1]["reactions"]["top"], tight["steps"][-1]["reactions"]["top"], rtol=1e-6
    )


def test_newton_failures_go_to_modified_newton_then_dynamic_relaxation(tmp_path):
    """fallback = "modified_newton": Newton allowed 1 iteration cannot converge a neo-Hookean
    block to 1e-8; its steps are finished by modified Newton with the step tangent, to the
    solution of a tight Newton run; with one iteration for each fallback the job fails at
    the cut-back floor. The fallback is refused for other methods, naming the field."""
    base = NEO_HOOKE_BLOCK
    solver = {
        "method": "newton",
        "line_search": "none",
        "max_iter": 1,
        "steps": 2,
        "rtol": 1e-8,
        "utol": 1e-8,
        "fallback": "modified_newton",
        "fallback_max_iter": 200,
    }
    done = run_job(parse_job({**base, "solver": solver}), tmp_path / "mn")
    assert done["status"] == "done", done["message"]
    assert [s["attempts"] for s in done["steps"][1:]] == [1, 1]
    tight = run_job(
        parse_job({**base, "solver": {"steps": 2, "rtol": 1e-10, "utol": 1e-10}}),
        tmp_path / "tight",
    )
    top = tight["steps"][-1]["reactions"]["top"]
    np.testing.assert_allclose(done["steps"][-1]["reactions"]["top"], top, rtol=1e-6)
    # the fallbacks' own limit holds: one iteration each finishes nothing, down to the floor
    starved = run_job(
        parse_job({**base, "solver": {**solver, "fallback_max_iter": 1, "min_step": 0.25}}),
        tmp_path / "starved",
    )
    assert starved["status"] == "failed" and "floor" in starved["message"]
    with pytest.raises(ValueError, match="fallback = 'modified_newton' applies to method"):
        parse_job({**base, "solver": {"method": "modified_newton", "fallback": "modified_newton"}})


def test_an_unexpected_error_is_reported_in_the_result_and_the_run_resumes(tmp_path, caplog):
    """A defect raising mid-run (here from the progress callback at step 2) does not lose
    the converged steps: result.json says "failed" with the error, the traceback is
    logged, and --resume finishes with the uninterrupted result."""
    job = _compression_job()

    def defect(progress):
        if progress.step == 2 and progress.phase == "solving":
            raise ZeroDivisionError("a bug")

    with caplog.at_level("ERROR", logger="fe2dem.job"):
        part = run_job(job, tmp_path / "part", on_progress=defect)
    assert part["status"] == "failed" and "ZeroDivisionError: a bug" in part["message"]
    assert json.loads((tmp_path / "part" / "result.json").read_text())["status"] == "failed"
    assert any(r.exc_info for r in caplog.records)
    resumed = run_job(job, tmp_path / "part", resume=True)
    whole = run_job(job, tmp_path / "whole")
    assert resumed["status"] == "done" and resumed["gauss"]["P"] == whole["gauss"]["P"]


def test_the_predictor_gives_the_steps_of_full_relaxations_to_the_rve_tolerance(tmp_path):
    """One element sheared by Δγ = 3e-5 per step (every node prescribed: the reactions are the
    RVE stresses integrated, so the macro rtol does not enter), sticking contacts: with the
    predictor on, every converged step's reactions are those of full relaxations to the RVE
    tolerance, and the counters say what the predictor did."""
    tol = RVEMaterialSpec(**RVE).tol  # the RVE relaxation tolerance, 1e-4
    runs = {}
    for predictor in (False, True):
        job = _shear_job(steps=2, gamma=6e-5, mu=1e9, predictor=predictor)
        runs[predictor] = run_job(job, tmp_path / str(predictor))
        assert runs[predictor]["status"] == "done", runs[predictor]["message"]
    off, on = runs[False]["steps"], runs[True]["steps"]
    assert [s["load"] for s in on] == [s["load"] for s in off]
    for a, b in zip(off, on):
        R_off = np.array(list(a["reactions"].values()))
        R_on = np.array(list(b["reactions"].values()))
        # a relaxation to tol is off the exact equilibrium's stress by up to 2.9e-4 |P|
        # (measured on 48-disk frames and cells, tests/micro/test_predictor.py), an accepted
        # prediction by less: the two runs agree to 5 tol of the reaction scale.  Measured
        # 1.2e-3 and 7.6e-4 on a scale of 90 (1.4e-5, 8.4e-6 of it)
        assert np.abs(R_on - R_off).max() <= 5 * tol * np.abs(R_off).max()
        assert a["rve_solves_avoided"] == 0
        assert 0 <= b["rve_solves_avoided"] <= b["rve_solves"]
    # from the committed state's tangent response a sticking increment needs fewer
    # iterations: measured 400 against 496
    assert runs[True]["rve_iterations"] < runs[False]["rve_iterations"]
    assert runs[False]["rve_solves_avoided"] == 0


def _block_job(confined: bool, **solver):
    """A 1 × 2 block of pre-stressed RVEs (packing pressure 100), bottom and top held, the
    sides free — or confined by the packing pressure."""
    bc = {
        "displacement": [
            {"set": "bottom", "component": "x"},
            {"set": "bottom", "component": "y"},
            {"set": "top", "component": "x"},
            {"set": "top", "component": "y"},
        ]
    }
    if confined:
        bc["pressure"] = [{"set": s, "value": 100.0} for s in ("left", "right")]
    return parse_job(
        {
            "name": "block",
            "mesh": {"nx": 1, "ny": 2},
            "bc": bc,
            "material": RVE,
            "solver": {"steps": 1, "max_iter": 3, "min_step": 1.0, **solver},
            "output": {"figures": False},
        }
    )


def test_an_unbalanced_unloaded_state_is_warned_about(tmp_path, caplog):
    """Free sides against pre-stressed RVEs: λ = 0 is no equilibrium (an unconfined granular
    block unjams; Newton stalls at ‖R_free‖ ~ 1 against a limit of 0.05, measured), which the
    run says at once instead of leaving the user with a stalled first step; held by the
    packing pressure most of it is balanced (the rest is the packing's deviatoric stress,
    σ_xx = −110.6 and σ_xy = −8.0 against p = 100, which the first step takes up)."""
    import logging

    with caplog.at_level(logging.WARNING, logger="fe2dem.job"):
        loose = run_job(_block_job(False), tmp_path / "free", stop_after=0)
    assert loose["steps"][0]["unbalanced_prestress"] > 0.99
    assert any("not in equilibrium" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fe2dem.job"):
        held = run_job(_block_job(True), tmp_path / "held", stop_after=0)
    assert held["steps"][0]["unbalanced_prestress"] < 0.2
    assert not any("not in equilibrium" in r.getMessage() for r in caplog.records)
