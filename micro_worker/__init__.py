"""Micro scale of fe2dem: 2D DEM RVEs (disks, ellipses) relaxed under a deformation gradient.

Layers: :mod:`micro_worker.dem` is the physics (states, packings, contact laws, the
relaxation, the boundary frame and its constraints, tangents); :mod:`micro_worker.service`
is the worker service (wire schema, store, zenoh transport) built on it;
:mod:`micro_worker.status` names every outcome flag; :mod:`micro_worker.files` writes files
atomically. The public names below are importable from here::

    import numpy as np
    from micro_worker import BoundaryParams, RelaxParams, build_frame, generate_packing, relax

    state, report = generate_packing(64, seed=1)                # periodic, isotropic, jammed
    shear = np.array([[1.0, 0.01], [0.0, 1.0]])                # F of 1 % simple shear
    result = relax(state, shear, RelaxParams())                 # periodic cell h = F H
    print(result.status, result.sigma)                         # 0, Love–Weber Cauchy stress
    framed, frame = build_frame(state)                          # boundary frame of the packing
    params = RelaxParams(boundary=BoundaryParams(bc="D"))       # or "P", "S"
    print(relax(framed, shear, params, frame=frame).P)          # first Piola–Kirchhoff stress
"""

import importlib

from micro_worker.legacy import install as _install_legacy_paths

_PUBLIC = {
    "RVEState": "micro_worker.dem.state",
    "disk_state": "micro_worker.dem.state",
    "ellipse_state": "micro_worker.dem.state",
    "save_state": "micro_worker.dem.state",
    "load_state": "micro_worker.dem.state",
    "generate_packing": "micro_worker.dem.packing",
    "load_packing": "micro_worker.dem.packing:load_packing_csv",
    "load_packing_csv": "micro_worker.dem.packing",
    "save_packing_csv": "micro_worker.dem.packing",
    "settle_packing": "micro_worker.dem.packing",
    "LinearCoulomb": "micro_worker.dem.contact.laws",
    "relax": "micro_worker.dem.relax",
    "RelaxParams": "micro_worker.dem.relax",
    "RelaxResult": "micro_worker.dem.relax",
    "BoundaryParams": "micro_worker.dem.relax",
    "FireParams": "micro_worker.dem.relax",
    "DampedParams": "micro_worker.dem.relax",
    "fd_tangent": "micro_worker.dem.relax",
    "condensed_tangent": "micro_worker.dem.tangent",
    "build_frame": "micro_worker.dem.frame",
    "run_path": "micro_worker.dem.loading",
    "simple_shear_path": "micro_worker.dem.loading",
    "run_mixed": "micro_worker.dem.mixed",
    "MixedControl": "micro_worker.dem.mixed",
    "MixedParams": "micro_worker.dem.mixed",
    "load_mixed_path": "micro_worker.dem.mixed",
    "love_weber_stress": "micro_worker.dem.homogenize",
    "Status": "micro_worker.status",
    "describe_status": "micro_worker.status",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name):
    # imported on first use: the services import this package without compiling the DEM
    where = _PUBLIC.get(name)
    if where is None:
        raise AttributeError(f"module 'micro_worker' has no attribute {name!r}")
    module, _, attr = where.partition(":")
    return getattr(importlib.import_module(module), attr or name)


# old module paths (before dem/ and service/), kept for one release: README changelog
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
    },
    extra={
        "micro_worker.tangent": {"fd_tangent": "micro_worker.dem.relax"},
        "micro_worker.frame": {
            name: "micro_worker.dem.constraints"
            for name in ("BC_PERIODIC", "BC_D", "BC_P", "BC_S", "BC_CODES")
        },
    },
)
