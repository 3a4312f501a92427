"""`fe2dem rve shear|bounds --packing FILE` under D, P, S on packings fe2dem did not make.

The files are written here, as another program would: a perfect triangular lattice, and
disks (or ellipses) from a soft-disk generator in numpy (random centres, then gradient
descent on the harmonic overlap energy: close to, but not in, equilibrium under fe2dem's
contact law). Issue 14: every constraint on a frame failed on every packing file ("no
load-bearing particles"), a state read from a file having no contact list.
"""

import json

import numpy as np
import pytest

from services.cli import main

from helpers import KN, KT, lattice_csv, write_csv

SPACING = 2.0 - 1e-3  # lattice of unit disks, overlap 1e-3
P0 = np.sqrt(3) * KN * 1e-3 / SPACING
G_LATTICE = np.sqrt(3) / 4 * (KN + KT) - 0.75 * P0  # its exact shear modulus
MODEL = ["--kn", repr(KN), "--kt", repr(KT), "--mu", "0.5"]
SHEAR = ["--gamma", "0.004", "--steps", "20"]  # the command


def soft_disk_packing(n, phi, seed, steps=2000):
    """Centres, radii (uniform in [0.5, 0.7]) and side of a jammed periodic packing at φ."""
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.5, 0.7, n)
    side = np.sqrt(np.pi * np.sum(radii**2) / phi)
    x = rng.uniform(0, side, (n, 2))
    reach = radii[:, None] + radii[None, :]
    for _ in range(steps):
        d = x[:, None, :] - x[None, :, :]
        d -= side * np.round(d / side)
        dist = np.linalg.norm(d, axis=2) + np.eye(n)
        overlap = np.clip(reach - dist, 0, None) * (1 - np.eye(n))
        x = (x + 0.1 * np.sum((overlap / dist)[:, :, None] * d, axis=1)) % side
    return x, radii, side


def shear_json(tmp_path, csv, bc, *extra):
    out = tmp_path / f"{csv.stem}_{bc}.json"
    status = main(
        [
            "rve",
            "shear",
            "--packing",
            str(csv),
            "--bc",
            bc,
            *MODEL,
            *extra,
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert status == 0 and out.exists(), f"fe2dem rve shear --bc {bc} exit status {status}"
    data = json.loads(out.read_text())
    assert data["status"] == "done", data["message"]
    sigma = np.array(data["sigma"])
    return np.array(data["gamma"]), sigma[:, 0, 1] - sigma[0, 0, 1], data


@pytest.fixture(scope="module")
def lattice_file(tmp_path_factory):
    return lattice_csv(tmp_path_factory.mktemp("lattice") / "lattice.csv", 8, 8, 1.0, SPACING)


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_lattice_file_under_each_frame_constraint(tmp_path, lattice_file, bc):
    """The issue's command on a lattice file: D and P within 1 % of the exact modulus
    √3/4 (k_n + k_t) − ¾ p0 over the first (sticking) increment, S below it."""
    gamma, tau, data = shear_json(tmp_path, lattice_file, bc, *SHEAR)
    modulus = tau[1] / gamma[1]
    if bc == "S":
        assert 0.9 * G_LATTICE < modulus < G_LATTICE
    else:
        assert modulus == pytest.approx(G_LATTICE, rel=0.01)
    assert data["frame"]["frame_particles"] > 0
    # the settled lattice starts at its exact pressure
    assert -0.5 * np.trace(np.array(data["sigma"][0])) == pytest.approx(P0, rel=0.01)


@pytest.fixture(scope="module")
def jammed_file(tmp_path_factory):
    x, radii, side = soft_disk_packing(64, 0.86, seed=0)
    path = tmp_path_factory.mktemp("jammed") / "jammed.csv"
    header = f"# soft disks, numpy gradient descent, L={float(side)!r}, N=64"
    return write_csv(path, "x,y,radius", [(*p, r) for p, r in zip(x, radii)], header)


def test_jammed_file_frames_follow_the_periodic_cell(tmp_path, jammed_file, capsys):
    """P within 2 % of the periodic cell for γ ≤ 0.004 (frictional), D above, S below; the
    settling at F = I is reported."""
    gamma, periodic, _ = shear_json(tmp_path, jammed_file, "periodic", *SHEAR)
    curves = {bc: shear_json(tmp_path, jammed_file, bc, *SHEAR)[1] for bc in ("D", "P", "S")}
    np.testing.assert_allclose(curves["P"][1:], periodic[1:], rtol=0.02)
    assert curves["D"][-1] > curves["P"][-1] > curves["S"][-1]
    main(["rve", "shear", "--packing", str(jammed_file), "--bc", "P", *MODEL, "--steps", "1"])
    err = capsys.readouterr().err
    assert f"packing: {jammed_file} N=64 phi=0.8600" in err
    assert "\n  settled at F = I in its periodic cell: centres moved max" in err


def test_ellipse_file_under_each_constraint(tmp_path):
    """Ellipses (x,y,a,b,angle, a/b = 1.3, random orientations) on the soft-disk centres at
    φ = 0.89: settled, then D, P, S run and P follows the periodic cell."""
    x, radii, side = soft_disk_packing(64, 0.89, seed=0)
    angle = np.random.default_rng(100).uniform(-np.pi, np.pi, 64)
    rows = [(*p, r * 1.3**0.5, r / 1.3**0.5, t) for p, r, t in zip(x, radii, angle)]
    cell = f"# cell {float(side)!r} {float(side)!r}"
    csv = write_csv(tmp_path / "ellipses.csv", "x,y,a,b,angle", rows, cell)
    path = ["--gamma", "0.002", "--steps", "5"]
    _, periodic, _ = shear_json(tmp_path, csv, "periodic", *path)
    curves = {bc: shear_json(tmp_path, csv, bc, *path)[1] for bc in ("D", "P", "S")}
    np.testing.assert_allclose(curves["P"][1:], periodic[1:], rtol=0.02)
    assert curves["D"][-1] > curves["P"][-1] > curves["S"][-1]


def test_bounds_takes_a_packing_file(tmp_path, lattice_file):
    out = tmp_path / "bounds"
    args = ["rve", "bounds", "--packing", str(lattice_file), *MODEL, "--gamma", "0.0002"]
    assert main([*args, "--steps", "1", "--eps-study", "", "--out", str(out), "--quiet"]) == 0
    runs = json.loads((out / "bounds.json").read_text())
    moduli = {bc: runs[bc]["sigma"][1][0][1] / 2e-4 for bc in ("periodic", "D", "P", "S")}
    assert moduli["periodic"] == pytest.approx(G_LATTICE, rel=1e-4)
    assert moduli["D"] == pytest.approx(G_LATTICE, rel=0.01)
    assert moduli["P"] == pytest.approx(G_LATTICE, rel=0.01)
    assert moduli["S"] < G_LATTICE


@pytest.mark.parametrize("command", ["shear", "bounds"])
def test_loose_file_is_refused_naming_it(tmp_path, capsys, command):
    """A packing that cannot carry load (a sparse lattice: no overlaps) is refused with exit
    status 2 and a message naming the file, for every constraint."""
    csv = lattice_csv(tmp_path / "sparse.csv", 8, 8, 0.9, 2.0)
    args = ["rve", command, "--packing", str(csv), *MODEL, "--steps", "1"]
    args += ["--bc", "P"] if command == "shear" else ["--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"{csv}: the packing cannot carry load" in err and "too loose" in err
    assert "load-bearing" not in err and "Traceback" not in err
