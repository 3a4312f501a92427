"""`fe2dem rve compress`, `rve biaxial` and `rve shear --constant-pressure`: mixed stress/strain
control from the command line, in the periodic cell and on the D, P, S frames (`--bc`), its JSON
(per increment the stress error, the volumetric strain, q/p and the coordination number) and its
errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

_SCRIPT = Path(sys.executable).parent / "fe2dem"
FE2DEM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "services.cli"]
SMALL = ["--particles", "64", "--seed", "3"]


def run(*args):
    return subprocess.run([*FE2DEM, "rve", *args], capture_output=True, text=True, timeout=600)


def test_compress_to_a_pressure(tmp_path):
    out = tmp_path / "compress.json"
    proc = run("compress", *SMALL, "--pressure", "200", "--steps", "2", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["status"] == "done" and data["command"] == "compress"
    assert data["modes"] == {"11": "sigma", "12": "sigma", "22": "sigma"}
    assert len(data["sigma"]) == 3
    assert data["p"][-1] == pytest.approx(200.0, rel=1e-3)
    assert max(data["stress_error"]) <= 1e-3
    assert data["volumetric_strain"][2] < data["volumetric_strain"][1] < 0
    for key in ("q_over_p", "coordination", "outer", "relaxations"):
        assert len(data[key]) == 3
    assert "increment 2: stress error" in proc.stderr
    assert "done: 2 increments" in proc.stdout


def test_constant_pressure_shear(tmp_path):
    out = tmp_path / "shear.json"
    proc = run(
        "shear", *SMALL, "--constant-pressure", "--gamma", "0.004", "--steps", "4",
        "--json", str(out), "--plot", str(tmp_path / "shear.png"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["command"] == "shear --constant-pressure"
    assert data["gamma"] == pytest.approx([0.0, 0.001, 0.002, 0.003, 0.004])
    for sigma in data["sigma"][1:]:
        assert sigma[0][0] == pytest.approx(-100.0, rel=1e-3)
        assert sigma[1][1] == pytest.approx(-100.0, rel=1e-3)
    assert data["q_over_p"][-1] > data["q_over_p"][0]
    assert (tmp_path / "shear.png").stat().st_size > 0


def test_biaxial_at_constant_confining_pressure(tmp_path):
    out = tmp_path / "biaxial.json"
    proc = run("biaxial", *SMALL, "--strain", "0.004", "--steps", "2", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["modes"] == {"11": "sigma", "12": "F", "22": "F"}
    assert data["bc"] == "periodic" and data["eps_f"] is None and data["frame"] is None
    assert [F[1][1] for F in data["F"]] == pytest.approx([1.0, 0.998, 0.996])
    assert all(F[0][1] == 0.0 for F in data["F"])
    for sigma in data["sigma"][1:]:
        assert sigma[0][0] == pytest.approx(-100.0, rel=1e-3)
    assert data["sigma"][-1][1][1] < data["sigma"][1][1][1] < -100.0  # the axial stress grows


def test_compress_on_a_p_frame(tmp_path):
    """Isotropic compression of the P frame cut from the packing: the support-force stress meets
    every target, and the frame's numbers are in the JSON as ``rve shear --bc`` writes them."""
    out = tmp_path / "compress.json"
    proc = run(
        "compress", *SMALL, "--pressure", "200", "--steps", "2", "--bc", "P", "--json", str(out)
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["status"] == "done" and data["bc"] == "P" and data["eps_f"] == 100.0
    assert data["frame"]["copies"] > 64 and data["frame"]["frame_particles"] > 0
    assert max(data["stress_error"]) <= 1e-3
    for sigma, p in zip(data["sigma"][1:], (150.0, 200.0), strict=True):
        assert sigma[0][0] == pytest.approx(-p, rel=1e-3)
        assert sigma[1][1] == pytest.approx(-p, rel=1e-3)
        assert abs(sigma[0][1]) <= 1e-3 * p
    assert data["volumetric_strain"][2] < data["volumetric_strain"][1] < 0
    assert data["coordination"][0] == pytest.approx(4.098, abs=1e-3)  # the packing's Z (seed 3)
    assert "P: frame of" in proc.stderr


def test_constant_pressure_shear_on_a_d_frame(tmp_path):
    out = tmp_path / "shear.json"
    proc = run(
        "shear", *SMALL, "--constant-pressure", "--bc", "D", "--eps-f", "300", "--gamma", "0.004",
        "--steps", "2", "--json", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["command"] == "shear --constant-pressure"
    assert data["bc"] == "D" and data["eps_f"] == 300.0 and data["frame"]["copies"] > 64
    assert data["gamma"] == pytest.approx([0.0, 0.002, 0.004])
    assert max(data["stress_error"]) <= 1e-3
    for sigma in data["sigma"][1:]:
        assert sigma[0][0] == pytest.approx(-100.0, rel=1e-3)
        assert sigma[1][1] == pytest.approx(-100.0, rel=1e-3)
    assert data["sigma"][-1][0][1] > data["sigma"][0][0][1]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["shear", "--constant-pressure", "--bc", "X"], "argument --bc: invalid choice: 'X'"),
        (["compress", "--pressure", "200", "--bc", "X"], "argument --bc: invalid choice: 'X'"),
        (["biaxial", "--bc", "d"], "argument --bc: invalid choice: 'd'"),
        (["compress", "--pressure", "200", "--bc", "P", "--eps-f", "0"], "--eps-f must be > 0"),
        (["shear", "--constant-pressure", "--eps-f", "nan"], "--eps-f"),
        (["compress"], "--pressure"),
        (["compress", "--pressure", "-1"], "--pressure must be > 0"),
        (["compress", "--pressure", "100", "--stress-tol", "0"], "--stress-tol must be > 0"),
        (["biaxial", "--strain", "1.5"], "--strain must be < 1"),
        (["biaxial", "--generation-friction", "-0.5"], "--generation-friction must be >= 0"),
        (
            ["biaxial", "--packing", "p.csv", "--generation-friction", "0.5"],
            "--generation-friction applies to generated packings",
        ),
    ],
)
def test_bad_options(args, message):
    proc = run(*args, *SMALL)
    assert proc.returncode == 2
    assert message in proc.stderr


def test_failure_exits_nonzero_with_the_reason(tmp_path):
    """Relaxations capped at 5 iterations cannot follow the path: status 1, the reason printed
    and written (the increments followed so far kept)."""
    out = tmp_path / "c.json"
    proc = run(
        "shear", *SMALL, "--constant-pressure", "--gamma", "0.004", "--steps", "2",
        "--max-iter", "5", "--cutbacks", "1", "--json", str(out),
    )  # fmt: skip
    assert proc.returncode == 1
    assert "fe2dem: mixed control failed" in proc.stderr
    data = json.loads(out.read_text())
    assert data["status"] == "failed" and data["message"]


def test_generation_friction_gives_a_looser_packing(tmp_path):
    """--generation-friction: the packing is compressed with friction and jams looser."""
    import re

    phi = {}
    for friction in ("0", "0.5"):
        out = tmp_path / f"b{friction}.json"
        proc = run(
            "biaxial", "--particles", "128", "--seed", "4", "--generation-friction", friction,
            "--strain", "0.002", "--steps", "1", "--json", str(out),
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        phi[friction] = float(re.search(r"phi=([0-9.]+)", proc.stderr).group(1))
        assert max(json.loads(out.read_text())["stress_error"]) <= 1e-3
    assert phi["0.5"] < phi["0"] - 0.01
