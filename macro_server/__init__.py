"""Macro scale of fe2dem: total-Lagrangian finite elements in 2D (plane, unit thickness).

Modules, each usable alone:

* :mod:`~macro_server.fe.element_types` — the registry of element types (one entry each);
* :mod:`~macro_server.fe.mesh` — :class:`Mesh`, ``rectangle``, ``read_gmsh``, ``distort``;
* :mod:`~macro_server.fe.elements` — Gauss rules, shape functions, :class:`Kinematics`, F;
* :mod:`~macro_server.fe.assembly` — f_int = ∫ Bᵀ P dV and K = ∫ Bᵀ A B dV (CSR);
* :mod:`~macro_server.fe.material` — the batched :class:`Material` protocol, ``NeoHooke``;
* :mod:`~macro_server.fe.bc` — ``Dirichlet``, ``Pressure`` (dead / follower), ``BodyForce``,
  reactions;
* :mod:`~macro_server.fe.problem` — :class:`Problem` and its residual/tangent ``evaluate``;
* :mod:`~macro_server.fe.solvers` — ``newton``, ``modified_newton``, ``dynamic_relaxation``
  and ``solve_path`` (load stepping with cut-back).

Above the FE core: :mod:`macro_server.rve` (the RVE material), :mod:`macro_server.distributed`
(zenoh dispatch; its ``errors`` need no zenoh) and :mod:`macro_server.job` (schema, run,
checkpoint, output); docs/architecture.md says where to change what.
"""

from micro_worker.legacy import install as _install_legacy_paths

_install_legacy_paths(
    {
        "macro_server.mesh": "macro_server.fe.mesh",
        "macro_server.elements": "macro_server.fe.elements",
        "macro_server.fbar": "macro_server.fe.fbar",
        "macro_server.assembly": "macro_server.fe.assembly",
        "macro_server.bc": "macro_server.fe.bc",
        "macro_server.problem": "macro_server.fe.problem",
        "macro_server.material": "macro_server.fe.material",
        "macro_server.solvers": "macro_server.fe.solvers",
        "macro_server.rve_material": "macro_server.rve.material",
        "macro_server.rve_setup": "macro_server.rve.setup",
        "macro_server.remote_material": "macro_server.rve.remote",
        "macro_server.dispatch": "macro_server.distributed.dispatch",
        "macro_server.progress": "macro_server.distributed.progress",
        "macro_server.schema": "macro_server.job.schema",
        "macro_server.output": "macro_server.job.output",
    }
)
