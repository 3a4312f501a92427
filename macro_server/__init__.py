"""Macro scale of fe2dem: total-Lagrangian finite elements in 2D (plane, unit thickness).

Modules, each usable alone:

* :mod:`~macro_server.mesh` — :class:`Mesh`, ``rectangle``, ``read_gmsh``, ``distort``;
* :mod:`~macro_server.elements` — Gauss rules, shape functions, :class:`Kinematics`, F;
* :mod:`~macro_server.assembly` — f_int = ∫ Bᵀ P dV and K = ∫ Bᵀ A B dV (CSR);
* :mod:`~macro_server.material` — the batched :class:`Material` protocol, ``NeoHooke``;
* :mod:`~macro_server.bc` — ``Dirichlet``, ``Pressure`` (dead / follower), ``BodyForce``,
  reactions;
* :mod:`~macro_server.problem` — :class:`Problem` and its residual/tangent ``evaluate``;
* :mod:`~macro_server.solvers` — ``newton``, ``modified_newton``, ``dynamic_relaxation``
  and ``solve_path`` (load stepping with cut-back).
"""
