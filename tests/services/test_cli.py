"""`fe2dem rve shear`: the JSON contract, the plot, the state file, and clear errors."""

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from micro_worker.dem.state import load_state

_SCRIPT = Path(sys.executable).parent / "fe2dem"
FE2DEM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "services.cli"]
SMALL = ["--particles", "64", "--seed", "3"]


def run(*args, cwd=None):
    return subprocess.run(
        [*FE2DEM, "rve", "shear", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def test_shear_json_plot_and_state(tmp_path):
    out = tmp_path / "out.json"
    png = tmp_path / "out.png"
    h5 = tmp_path / "final.h5"
    proc = run(
        *SMALL,
        "--gamma",
        "0.004",
        "--steps",
        "8",
        "--json",
        str(out),
        "--plot",
        str(png),
        "--save-state",
        str(h5),
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    for key in ("gamma", "sigma", "P", "contacts", "iterations", "wall_s"):
        assert key in data
    assert len(data["gamma"]) == len(data["sigma"]) == len(data["P"]) == 9
    assert data["gamma"][0] == 0.0 and data["gamma"][-1] == pytest.approx(0.004)
    sigma = np.array(data["sigma"])
    assert sigma.shape == (9, 2, 2)
    assert np.all(np.trace(sigma, axis1=1, axis2=2) < 0)  # compressed packing: p > 0
    assert sigma[-1, 0, 1] > sigma[0, 0, 1]  # positive shear stress builds up
    # P = J σ F^-T for simple shear (J = 1)
    F = np.array([[1.0, 0.004], [0.0, 1.0]])
    np.testing.assert_allclose(np.array(data["P"][-1]), sigma[-1] @ np.linalg.inv(F).T, rtol=1e-12)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with h5py.File(h5, "r") as fh:
        state = load_state(fh["rve"])
    np.testing.assert_array_equal(state.F, F)


def test_path_file_and_packing_csv(tmp_path, packing64):
    from micro_worker.dem.packing import save_packing_csv

    csv = tmp_path / "p.csv"
    save_packing_csv(csv, packing64)
    path = tmp_path / "path.txt"
    path.write_text("# F11 F12 F21 F22\n1.001 0 0 0.999\n1.002 0 0 0.998\n")
    out = tmp_path / "o.json"
    proc = run("--packing", str(csv), "--path", str(path), "--json", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert len(data["sigma"]) == 3  # identity prepended
    sigma = np.array(data["sigma"])
    # compression along y, extension along x: σ22 more compressive than σ11
    assert sigma[-1, 1, 1] < sigma[-1, 0, 0]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--particles", "1"], "--particles must be >= 2"),
        (["--kn", "-5"], "--kn must be > 0"),
        (["--mu", "abc"], "--mu must be a number"),
        (["--method", "verlet"], "invalid choice"),
        (["--bc", "X"], "invalid choice"),
        (["--bc", "D", "--eps-f", "0"], "--eps-f must be > 0"),
        (["--radius-min", "0.8", "--radius-max", "0.5"], "--radius-min"),
        (["--tol", "3"], "--tol"),
        (["--packing", "/nonexistent/p.csv"], "cannot read"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--shape", "ellipse", "--aspect", "0.5"], "--aspect must be >= 1"),
        (["--shape", "square"], "invalid choice"),
    ],
)
def test_bad_options(args, message):
    proc = run(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


class _Stop(Exception):
    """Raised by the stand-in packing generator: the command stops before any relaxation."""


def _relax_params_of(monkeypatch, argv):
    """The RelaxParams ``fe2dem *argv`` builds, the command stopped before its packing is
    generated (nothing is relaxed)."""
    import micro_worker.dem.packing
    import micro_worker.dem.relax
    from services.cli import main

    built = []
    real = micro_worker.dem.relax.RelaxParams

    def spy(*args, **kwargs):
        built.append(real(*args, **kwargs))
        return built[-1]

    def no_packing(*args, **kwargs):
        raise _Stop

    monkeypatch.setattr(micro_worker.dem.relax, "RelaxParams", spy)
    monkeypatch.setattr(micro_worker.dem.packing, "generate_packing", no_packing)
    with pytest.raises(_Stop):
        main(argv)
    assert len(built) == 1, built
    return built[0]


RVE_COMMANDS = {
    "shear": ["rve", "shear"],
    "compress": ["rve", "compress", "--pressure", "200"],
    "biaxial": ["rve", "biaxial"],
    "bounds": ["rve", "bounds", "--out", "{out}"],
    "size-study": ["rve", "size-study", "--sizes", "32", "--out", "{out}"],
}


@pytest.mark.parametrize("command", RVE_COMMANDS)
def test_preconditioner_options_reach_relax_params(command, monkeypatch, tmp_path):
    """Every ``rve`` command that builds RelaxParams takes ``--preconditioner`` and
    ``--precon-shift`` (defaults: RelaxParams'); only the settings are checked here, no
    relaxation runs (the stiffness kernel is not part of this)."""
    from micro_worker.dem.relax import RelaxParams

    argv = [a.format(out=tmp_path) for a in RVE_COMMANDS[command]]
    params = _relax_params_of(monkeypatch, argv)
    assert (params.preconditioner, params.precon_shift) == (
        RelaxParams.preconditioner,
        RelaxParams.precon_shift,
    )
    given = [*argv, "--preconditioner", "stiffness", "--precon-shift", "0.5"]
    params = _relax_params_of(monkeypatch, given)
    assert (params.preconditioner, params.precon_shift) == ("stiffness", 0.5)


@pytest.mark.parametrize("command", RVE_COMMANDS)
@pytest.mark.parametrize(
    "option, words",
    [
        (
            ["--preconditioner", "jacobi"],
            ["argument --preconditioner: invalid choice: 'jacobi'", "penalty", "stiffness"],
        ),
        (
            ["--precon-shift", "0"],
            ["--precon-shift = 0 is outside the admissible range [1e-06, 10]"],
        ),
        (
            ["--precon-shift", "20"],
            ["--precon-shift = 20 is outside the admissible range [1e-06, 10]"],
        ),
        (["--precon-shift", "nan"], ["--precon-shift = nan is outside the admissible range"]),
        (["--precon-shift", "x"], ["--precon-shift must be a number, got 'x'"]),
    ],
    ids=["jacobi", "shift-0", "shift-20", "shift-nan", "shift-x"],
)
def test_bad_preconditioner_options_are_named_with_their_values(command, option, words, capsys):
    from services.cli import main

    argv = [a.format(out="unused") for a in RVE_COMMANDS[command]]
    with pytest.raises(SystemExit) as exit_:
        main([*argv, *option])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err


def test_bad_path_file(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("1 0 0\n")
    proc = run(*SMALL, "--path", str(path))
    assert proc.returncode == 2 and "line 1" in proc.stderr


def test_failed_relaxation_exits_nonzero_with_report(tmp_path):
    out = tmp_path / "f.json"
    proc = run(*SMALL, "--gamma", "0.004", "--steps", "2", "--max-iter", "3", "--json", str(out))
    assert proc.returncode == 1
    assert "max_iterations" in proc.stderr
    data = json.loads(out.read_text())
    assert data["status"] == "failed" and "max_iterations" in data["message"]


@pytest.mark.parametrize("bc", ["D", "P"])
def test_frame_constraints_from_the_command_line(tmp_path, bc):
    out = tmp_path / f"{bc}.json"
    proc = run(*SMALL, "--gamma", "0.002", "--steps", "4", "--bc", bc, "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["bc"] == bc and len(data["constraint_violation"]) == 5
    assert all(0 < v < 1e-3 for v in data["constraint_violation"])
    # the support-force stress equals the Love–Weber sum at equilibrium
    np.testing.assert_allclose(
        np.array(data["sigma"]),
        np.array(data["sigma_contacts"]),
        atol=2e-3 * np.abs(np.array(data["sigma"])).max(),
    )


def test_bounds_command(tmp_path):
    out = tmp_path / "b"
    proc = subprocess.run(
        [
            *FE2DEM,
            "rve",
            "bounds",
            *SMALL,
            "--gamma",
            "0.002",
            "--steps",
            "4",
            "--eps-study",
            "1000",
            "--out",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    runs = json.loads((out / "bounds.json").read_text())
    assert {"D", "P", "S", "periodic", "D@eps_f=1000"} <= set(runs)
    assert (out / "bounds.png").read_bytes()[:4] == b"\x89PNG"
    s12 = {bc: np.array(runs[bc]["sigma"])[:, 0, 1] for bc in ("D", "P", "S", "periodic")}
    gain = {bc: s[-1] - s[0] for bc, s in s12.items()}
    assert gain["D"] >= gain["P"] >= gain["S"]
    assert runs["periodic"]["bc"] == "periodic" and runs["S"]["eps_f"] == 100.0


def test_bounds_bad_options(tmp_path):
    proc = subprocess.run(
        [*FE2DEM, "rve", "bounds", *SMALL, "--eps-study", "1,x", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 2 and "--eps-study" in proc.stderr
    proc = subprocess.run(
        [*FE2DEM, "rve", "bounds", *SMALL], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 2 and "--out" in proc.stderr


def test_ellipse_shear(tmp_path):
    out = tmp_path / "e.json"
    proc = run(
        "--particles",
        "64",
        "--seed",
        "4",
        "--shape",
        "ellipse",
        "--aspect",
        "1.8",
        "--gamma",
        "0.002",
        "--steps",
        "4",
        "--json",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert "ellipses a/b=1.8" in proc.stderr
    data = json.loads(out.read_text())
    assert len(data["sigma"]) == 5 and data["sigma"][-1][0][1] > data["sigma"][0][0][1]


def test_size_study(tmp_path):
    proc = subprocess.run(
        [
            *FE2DEM,
            "rve",
            "size-study",
            "--sizes",
            "32,64",
            "--seeds",
            "2",
            "--bcs",
            "periodic,P",
            "--gamma",
            "0.001",
            "--steps",
            "2",
            "--out",
            str(tmp_path),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "size.json").read_text())
    assert len(data["runs"]) == 2 * 2 * 2
    assert set(data["summary"]) == {"periodic/32", "periodic/64", "P/32", "P/64"}
    assert all(s["samples"] == 2 and s["mean"] > 0 for s in data["summary"].values())
    assert (tmp_path / "size.png").exists()
    bad = subprocess.run(
        [*FE2DEM, "rve", "size-study", "--bcs", "Q", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bad.returncode == 2 and "--bcs" in bad.stderr
