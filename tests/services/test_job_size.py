"""The REST service's job size (``job_size``, read from the element registry without building
the mesh) equals what the run builds: elements of ``build_mesh`` and their Gauss points."""

from pathlib import Path

import pytest

from macro_server.fe.elements import Kinematics
from macro_server.job.runner import build_mesh
from macro_server.job.schema import load_job
from services.api.manager import job_size

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _variants():
    for path in sorted(EXAMPLES.glob("*.toml")):
        job = load_job(path)
        if job.mesh.type != "rectangle":
            continue
        yield pytest.param(job, id=path.stem)
        for element, pattern in (("quad4", "diagonal"), ("tri3", "diagonal"), ("tri3", "crossed")):
            mesh = job.mesh.model_copy(
                update={"element": element, "pattern": pattern, "nx": 3, "ny": 2, "fbar": False}
            )
            yield pytest.param(
                job.model_copy(update={"mesh": mesh}), id=f"{path.stem}-{element}-{pattern}"
            )


@pytest.mark.parametrize("job", list(_variants()))
def test_job_size_is_the_mesh_build_mesh_gives(job, tmp_path):
    size = job_size(job)
    mesh = build_mesh(job, tmp_path)
    points = len(Kinematics.from_mesh(mesh).points)
    assert size.elements == len(mesh.elements)
    assert size.elements * size.points_per_element == points
    # the sizes of before the registry: quad4 1 element/cell × 4 points, tri3 2 or 4 × 1
    cells = job.mesh.nx * job.mesh.ny
    if job.mesh.element == "quad4":
        assert (size.elements, size.points_per_element) == (cells, 4)
    else:
        per_cell = 4 if job.mesh.pattern == "crossed" else 2
        assert (size.elements, size.points_per_element) == (cells * per_cell, 1)
    expected_particles = job.material.particles if job.material.type == "rve" else 1
    assert size.particles == expected_particles
