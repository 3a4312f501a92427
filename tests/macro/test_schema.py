"""Job file validation: wrong fields are named with their admissible values."""

from pathlib import Path

import pytest

from macro_server.job.schema import JobError, load_job, parse_job

# the least boundary conditions a job needs (no rigid-body motion free)
SUPPORTED = {
    "bc": {
        "displacement": [
            {"set": "bottom", "component": "y"},
            {"set": "bottom_left", "component": "x"},
        ]
    }
}


def test_defaults_and_a_full_job(tmp_path):
    path = tmp_path / "job.toml"
    path.write_text("""
name = "shear"
[mesh]
type = "rectangle"
nx = 2
ny = 3
element = "tri3"
[[bc.displacement]]
set = "bottom"
component = "y"
[[bc.displacement]]
set = "bottom_left"
component = "x"
[[bc.pressure]]
set = "left"
value = 100.0
[material]
type = "rve"
particles = 64
bc = "P"
[solver]
method = "modified_newton"
steps = 4
""")
    job = load_job(path)
    assert job.mesh.nx == 2 and job.mesh.element == "tri3"
    assert job.bc.displacement[0].value == 0.0 and not job.bc.pressure[0].ramp
    assert job.material.bc == "P" and job.solver.steps == 4
    assert parse_job(SUPPORTED).material.type == "rve"


@pytest.mark.parametrize(
    "data, field, words",
    [
        (
            {"material": {"type": "rve", "particles": 3}},
            "material.rve.particles",
            "greater than or equal to 16",
        ),
        ({"solver": {"method": "magic"}}, "solver.method", "'newton'"),
        (
            {"mesh": {"type": "rectangle", "nx": 0}},
            "mesh.rectangle.nx",
            "greater than or equal to 1",
        ),
        (
            {"material": {"type": "neo_hooke", "mu": -1.0, "lam": 1.0}},
            "material.neo_hooke.mu",
            "greater than 0",
        ),
        ({"solver": {"stepz": 3}}, "solver.stepz", "Extra inputs"),
        (
            {"material": {"type": "rve", "radius_min": 0.9, "radius_max": 0.7}},
            "material.rve",
            "radius_min",
        ),
        ({"material": {"type": "rve", "mu": float("nan")}}, "material.rve.mu", "finite"),
        (
            {"material": {"type": "rve", "spring_update": "always"}},
            "material.rve.spring_update",
            "'path' or 'increment'",
        ),
        (
            {"material": {"type": "rve", "preconditioner": "jacobi"}},
            "material.rve.preconditioner = 'jacobi'",
            "'penalty' or 'stiffness'",
        ),
        (
            {"material": {"type": "rve", "precon_shift": 0.0}},
            "material.rve.precon_shift = 0.0",
            "greater than or equal to 0.000001",
        ),
        (
            {"material": {"type": "rve", "precon_shift": 20}},
            "material.rve.precon_shift = 20",
            "less than or equal to 10",
        ),
        (
            {"material": {"type": "rve", "precon_shift": float("nan")}},
            "material.rve.precon_shift",
            "finite",
        ),
        (
            {"mesh": {"type": "rectangle", "element": "tri3", "fbar": True}},
            "mesh.rectangle",
            "fbar = true applies to element = 'quad4'",
        ),
    ],
)
def test_wrong_fields_are_named(data, field, words):
    with pytest.raises(JobError) as err:
        parse_job(data, "job.toml")
    assert field in str(err.value) and words in str(err.value)


# the digests of the example job files as computed before the preconditioner fields
# (8ea4947): their checkpoints must stay valid
EXAMPLE_DIGESTS = {
    "biaxial_512.toml": "978e80e334fa9d79",
    "biaxial_512_400.toml": "3d2886907fce4f1d",
    "biaxial_small.toml": "0726fb2d6c8347bc",
    "one_element_shear.toml": "bbfc52c859006957",
}


def test_preconditioner_reaches_relax_params_and_leaves_old_digests_unchanged():
    """``material.preconditioner`` and ``precon_shift`` default to RelaxParams' and reach the
    relaxation settings of the job; a job that does not set them (or states the defaults)
    keeps the digest it had before the fields, so its checkpoint stays valid."""
    from macro_server.job.runner import job_digest
    from macro_server.rve.setup import relax_params
    from micro_worker.dem.relax import RelaxParams
    from micro_worker.limits import PRECON_SHIFT_RANGE
    from micro_worker.service.store import params_from_dict, params_to_dict

    default = parse_job(SUPPORTED)
    assert default.material.preconditioner == RelaxParams.preconditioner == "penalty"
    assert default.material.precon_shift == RelaxParams.precon_shift
    params = relax_params(default.material)
    assert (params.preconditioner, params.precon_shift) == ("penalty", RelaxParams.precon_shift)
    # "auto" is the penalty mass in the periodic cell: the set-up file is that of before the
    # field; on a frame it is the stiffness, and the set-up file says so (a store written
    # before the field, by the penalty mass, then differs from the job: no silent change)
    auto = {"preconditioner": "auto"}
    periodic = relax_params(parse_job({**SUPPORTED, "material": auto}).material)
    assert "preconditioner" not in params_to_dict(periodic)
    framed = relax_params(
        parse_job({**SUPPORTED, "material": {"bc": "P", "preconditioner": "auto"}}).material
    )
    assert params_to_dict(framed)["preconditioner"] == "stiffness"
    assert params_from_dict(params_to_dict(framed)) == framed

    stiff = parse_job(
        {**SUPPORTED, "material": {"preconditioner": "stiffness", "precon_shift": 0.5}}
    )
    params = relax_params(stiff.material)
    assert (params.preconditioner, params.precon_shift) == ("stiffness", 0.5)
    # the set-up file's form (setup.h5) keeps them
    assert params_from_dict(params_to_dict(params)) == params
    assert params_to_dict(params)["preconditioner"] == "stiffness"
    # the ends of the admissible range are those of RelaxParams
    low, high = PRECON_SHIFT_RANGE
    for shift in (low, high):
        job = parse_job({**SUPPORTED, "material": {"precon_shift": shift}})
        assert relax_params(job.material).precon_shift == shift
    for shift in (low * 0.99, high * 1.01):
        with pytest.raises(ValueError, match="precon_shift"):
            RelaxParams(precon_shift=shift)

    examples = Path(__file__).resolve().parents[2] / "examples"
    for name, digest in EXAMPLE_DIGESTS.items():
        assert job_digest(load_job(examples / name)) == digest, name
    base = job_digest(default)
    stated = {"preconditioner": "penalty", "precon_shift": RelaxParams.precon_shift}
    assert job_digest(parse_job({**SUPPORTED, "material": stated})) == base
    assert job_digest(stiff) != base
    shifted = parse_job({**SUPPORTED, "material": {"precon_shift": 0.5}})
    assert job_digest(shifted) not in (base, job_digest(stiff))


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(JobError, match="cannot read"):
        load_job(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[mesh\nnx = 1")
    with pytest.raises(JobError, match="not valid TOML"):
        load_job(bad)


@pytest.mark.parametrize(
    "example",
    sorted((Path(__file__).resolve().parents[2] / "examples").glob("*.toml")),
    ids=lambda p: p.name,
)
def test_every_example_job_file_is_valid_and_builds_its_mesh(example):
    """The job files the README runs parse, and their meshes, boundary sets and
    imperfection elements exist (a stale example fails here, not after minutes of a run)."""
    from macro_server.fe.material import NeoHooke
    from macro_server.job import build_mesh, build_problem

    job = load_job(example)
    mesh = build_mesh(job, example.parent)
    build_problem(job, mesh, NeoHooke(1.0, 1.0))
    for weak in getattr(job.material, "imperfections", []):
        assert max(weak.elements) < mesh.n_elements, (example.name, weak.elements)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"mesh": {"type": "rectangle", "nx": "2"}}, "mesh.rectangle.nx"),
        ({"mesh": {"type": "rectangle", "nx": True}}, "mesh.rectangle.nx"),
        ({"mesh": {"type": "rectangle", "ny": 2.0}}, "mesh.rectangle.ny"),
        ({"solver": {"steps": "10"}}, "solver.steps"),
        ({"material": {"type": "rve", "particles": 64.0}}, "material.rve.particles"),
        ({"output": {"figures": "yes"}}, "output.figures"),
        ({"mesh": {"type": "rectangle", "fbar": 1}}, "mesh.rectangle.fbar"),
    ],
)
def test_integers_and_booleans_are_not_coerced(data, field):
    """``nx = "2"``, ``true`` and ``2.0`` were accepted as integers (pydantic's lax mode): a
    job file or REST body must say what it means (issue 13, item 8)."""
    with pytest.raises(JobError) as err:
        parse_job({**SUPPORTED, **data}, "job.toml")
    assert field in str(err.value) and "valid" in str(err.value)
    good = {**SUPPORTED, "mesh": {"type": "rectangle", "nx": 2, "ny": 2}}
    assert parse_job(good, "job.toml").mesh.nx == 2
