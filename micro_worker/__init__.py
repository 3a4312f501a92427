"""Micro scale of fe2dem: 2D DEM RVEs relaxed under a deformation gradient."""

from micro_worker.legacy import install as _install_legacy_paths

_install_legacy_paths(
    {
        "micro_worker.batch": "micro_worker.service.batch",
        "micro_worker.wire": "micro_worker.service.wire",
        "micro_worker.keys": "micro_worker.service.keys",
        "micro_worker.transport": "micro_worker.service.transport",
        "micro_worker.store": "micro_worker.service.store",
        "micro_worker.worker": "micro_worker.service.worker",
        "micro_worker.state": "micro_worker.dem.state",
        "micro_worker.neighbors": "micro_worker.dem.neighbors",
        "micro_worker.packing": "micro_worker.dem.packing",
        "micro_worker.loading": "micro_worker.dem.loading",
        "micro_worker.homogenize": "micro_worker.dem.homogenize",
        "micro_worker.stability": "micro_worker.dem.stability",
        "micro_worker.constraints": "micro_worker.dem.constraints",
        "micro_worker.frame": "micro_worker.dem.frame",
        "micro_worker.linearize": "micro_worker.dem.linearize",
        "micro_worker.tangent": "micro_worker.dem.tangent",
        "micro_worker.contact": "micro_worker.dem.contact.kernel",
        "micro_worker.ellipse": "micro_worker.dem.contact.geometry",
        "micro_worker.relax": "micro_worker.dem.relax",
    }
)
