"""`fe2dem rve shear --path FILE` with a mixed header (F or the stress per pair), `--measure
piola`, and the q/p–ε_v figure with the peak and the critical state in the JSON."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

_SCRIPT = Path(sys.executable).parent / "fe2dem"
FE2DEM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "services.cli"]
SMALL = ["--particles", "64", "--seed", "3"]


def run(*args):
    return subprocess.run([*FE2DEM, "rve", *args], capture_output=True, text=True, timeout=600)


def assert_png_with_content(path):
    import matplotlib.image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = matplotlib.image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 100 and pixels.shape[1] > 100
    assert float(pixels[..., :3].std()) > 0.05  # not a uniform image


def test_mixed_path_file_runs_under_mixed_control(tmp_path):
    """Shear at constant normal stress sigma22 = -100 with F11 = 1 held (a direct simple shear)."""
    path = tmp_path / "dss.txt"
    path.write_text("# F11 F12 sigma22\n1 0.001 -100\n1 0.002 -100\n")
    out = tmp_path / "dss.json"
    proc = run("shear", *SMALL, "--path", str(path), "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["command"] == "shear --path" and data["measure"] == "cauchy"
    assert data["modes"] == {"11": "F", "12": "F", "22": "sigma"}
    assert [F[0][1] for F in data["F"]] == pytest.approx([0.0, 0.001, 0.002])
    assert all(F[0][0] == 1.0 for F in data["F"])
    for sigma in data["sigma"][1:]:
        assert sigma[1][1] == pytest.approx(-100.0, rel=1e-3)
    assert data["abscissa_name"] == "gamma"
    assert data["peak"]["index"] == 2 and data["critical_state"]["extended"] is True
    assert "peak q/p" in proc.stdout and "critical q/p" in proc.stdout


def test_mixed_path_file_on_a_p_frame(tmp_path):
    """The same file under the P frame: the frame's support-force sigma22 is held."""
    path = tmp_path / "dss.txt"
    path.write_text("# F11 F12 sigma22\n1 0.001 -100\n1 0.002 -100\n")
    out = tmp_path / "dss_p.json"
    proc = run("shear", *SMALL, "--path", str(path), "--bc", "P", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["bc"] == "P" and data["frame"]["frame_particles"] > 0
    assert max(data["stress_error"]) <= 1e-3
    for sigma in data["sigma"][1:]:
        assert sigma[1][1] == pytest.approx(-100.0, rel=1e-3)


def test_constant_pressure_shear_under_piola_control(tmp_path):
    """--measure piola: P11 = P22 = -p within the tolerance (and sigma differs from P)."""
    out = tmp_path / "p.json"
    proc = run(
        "shear", *SMALL, "--constant-pressure", "--measure", "piola", "--gamma", "0.02",
        "--steps", "2", "--json", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["measure"] == "piola"
    for P, err in zip(data["P"][1:], data["stress_error"][1:], strict=True):
        assert P[0][0] == pytest.approx(-100.0, rel=1e-3)
        assert P[1][1] == pytest.approx(-100.0, rel=1e-3)
        assert err <= 1e-3
    sigma, P = np.array(data["sigma"][-1]), np.array(data["P"][-1])
    assert sigma[0, 0] != pytest.approx(P[0, 0], rel=1e-6)  # P = σ F⁻ᵀ, not σ, is held


def test_biaxial_figure_and_characteristic_states(tmp_path):
    out, png = tmp_path / "b.json", tmp_path / "b.png"
    proc = run(
        "biaxial", *SMALL, "--strain", "0.006", "--steps", "3", "--json", str(out),
        "--plot", str(png), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert_png_with_content(png)
    data = json.loads(out.read_text())
    assert data["abscissa_name"] == "axial_strain"
    assert data["axial_strain"] == pytest.approx([1 - F[1][1] for F in data["F"]])
    assert data["axial_strain"] == pytest.approx([0.0, 0.002, 0.004, 0.006])
    peak, crit = data["peak"], data["critical_state"]
    assert peak["q_over_p"] == pytest.approx(max(data["q_over_p"]))
    assert peak["abscissa"] == data["axial_strain"][peak["index"]]
    for key in ("q_over_p", "q_over_p_std", "p", "volumetric_strain", "dilatancy_rate"):
        assert isinstance(crit[key], float), key
    assert crit["volumetric_strain"] == data["volumetric_strain"][-1]
    assert crit["peak_margin"] == pytest.approx(peak["q_over_p"] / crit["q_over_p"] - 1)


def test_compress_figure_against_the_pressure(tmp_path):
    out, png = tmp_path / "c.json", tmp_path / "c.png"
    proc = run(
        "compress", *SMALL, "--pressure", "150", "--steps", "2", "--measure", "piola",
        "--json", str(out), "--plot", str(png), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert_png_with_content(png)
    data = json.loads(out.read_text())
    assert data["measure"] == "piola" and data["abscissa_name"] == "p"
    assert data["peak"] is None and data["critical_state"] is None
    assert data["P"][-1][0][0] == pytest.approx(-150.0, rel=1e-3)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("F11 F12 tau22\n1 0 -1\n", "line 1, column 3: unknown column name 'tau22'; admissible"),
        ("F11 F12 sigma22 P22\n1 0 -1 -1\n", "line 1, column 4: component 22 named twice"),
        ("# F11 sigma22\n1 -1\n", "line 1: no column for the pair 12"),
        ("F11 F12 F21 sigma22\n1 0 0 -1\n", "column 3 (F21): under mixed control F21 = 0"),
        ("sigma11 F12 P22\n-1 0 -1\n", "sigma and P columns in one file"),
        ("F11 F12 sigma22\n1 0.1 -100\n1 a -100\n", "line 3, column 2 (F12): 'a' is not a num"),
        ("F11 F12 sigma22\n-1 0 -100\n", "line 2, column 1 (F11): F11 must be > 0"),
        ("F11 F12 sigma22\n1 0 -100 4\n", "line 2: expected 3 values F11 F12 sigma22"),
        ("# F11 F12 sigma22\n", "no rows of values"),
        ("1 0 0\n", "line 1: expected 4 values F11 F12 F21 F22"),
    ],
)
def test_bad_path_files_exit_2_naming_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad_path.txt"
    path.write_text(text)
    proc = run("shear", *SMALL, "--path", str(path))
    assert proc.returncode == 2, proc.stderr
    assert str(path) in proc.stderr and message in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--constant-pressure"], "--constant-pressure shears along F12: it takes no --path"),
        (["--measure", "piola"], "--measure applies to --constant-pressure"),
    ],
)
def test_refused_combinations(tmp_path, args, message):
    path = tmp_path / "m.txt"
    path.write_text("F11 F12 sigma22\n1 0.001 -100\n")
    proc = run("shear", *SMALL, "--path", str(path), *args)
    assert proc.returncode == 2 and message in proc.stderr


@pytest.mark.parametrize(
    "text", ["# F11 F12 F22\n1 0.001 1\n1 0.002 1\n", "# F11 F12 sigma22\n1 0.001 -100\n"]
)
def test_a_path_file_is_read_once(tmp_path, monkeypatch, text):
    """`rve shear --path`: the file is read once, whether it turns out a path of F's or a
    mixed one (it used to be read for its header, then again for the path)."""
    from micro_worker.dem import mixed
    from services.cli import main

    calls = []
    real = mixed.load_path
    monkeypatch.setattr(mixed, "load_path", lambda path: calls.append(path) or real(path))
    path = tmp_path / "path.txt"
    path.write_text(text)
    args = ["rve", "shear", "--particles", "16", "--seed", "3", "--path", str(path), "--quiet"]
    assert main([*args, "--json", str(tmp_path / "out.json")]) == 0
    assert [str(p) for p in calls] == [str(path)], calls
